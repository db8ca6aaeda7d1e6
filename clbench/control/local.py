"""What MDGPS and PILQR share: one linear-Gaussian controller per training condition, its
pose-holding initialisation (GPS's ``init_lqr``), the GMM dynamics prior and the sampling
noise.  ``LocalConfig`` declares those settings once; ``MDGPSConfig`` and ``PILQRConfig``
inherit them with their algorithms' defaults (``shared_field``).  ``LocalControllers`` is the
runtime both build on (set-up, sampling, cost and dynamics fit of the samples, the iteration
loop, evaluation); the subclasses add their controller update.

Initial controllers: ``init_lqr`` holding the initial pose, with guessed gains
``task.gps_init_gains(condition)``, else 1 / ``task.teacher_noise_scale(condition)``, else 1
(``MujocoTask``'s hooks).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar, Generic, TypeVar

import numpy as np

from clbench.blas import single_threaded_blas
from clbench.control.dynamics import DynamicsPriorGMM, LinearDynamics, fit_dynamics
from clbench.control.lingauss import LinGauss, Samples, actuator_joint_map, init_lqr, sample, unit_noise
from clbench.control.lqr import QuadCost, average_cost, quad_from_expansion
from clbench.tasks.base import Condition, MujocoTask


@dataclass(frozen=True)
class LocalConfig:
    iterations: int = field(default=12, metadata={"min": 1, "max": 1000, "help": "iterations of the algorithm"})
    samples: int = field(default=5, metadata={"min": 2, "max": 1000, "help": "rollouts per condition and iteration"})
    noise_smoothing: float = field(default=2.0, metadata={"min": 0.0, "max": 1000.0, "help": "sampling noise: Gaussian filter sigma in control steps (0 = white)"})
    init_var: float = field(default=1.0, metadata={"gt": 0.0, "max": 1e4, "help": "variance of the initial controllers (init_lqr)"})
    init_stiffness: float = field(default=1.0, metadata={"min": 0.0, "max": 1e6, "help": "init_lqr: position gain multiplier"})
    init_stiffness_vel: float = field(default=0.5, metadata={"min": 0.0, "max": 1e6, "help": "init_lqr: velocity gain multiplier"})
    init_final_weight: float = field(default=50.0, metadata={"min": 0.0, "max": 1e6, "help": "init_lqr: weight of the final state"})
    prior_max_clusters: int = field(default=20, metadata={"min": 1, "max": 1000, "help": "dynamics prior: most GMM clusters"})
    prior_min_samples_per_cluster: int = field(default=40, metadata={"min": 1, "max": 1_000_000, "help": "dynamics prior: least samples per cluster"})
    prior_max_samples: int = field(default=20, metadata={"min": 1, "max": 1_000_000, "help": "dynamics prior: rollouts kept in the prior's data"})
    prior_strength: float = field(default=1.0, metadata={"min": 0.0, "max": 1e6, "help": "dynamics prior: strength of the normal-inverse-Wishart prior"})
    dynamics_regularization: float = field(default=1e-6, metadata={"min": 0.0, "max": 1.0, "help": "ridge added to the dynamics fit's covariance"})


# -- helpers -------------------------------------------------------------------------------
def init_gains(task: MujocoTask, condition: Condition, nu: int) -> np.ndarray:
    """Guessed acceleration per unit action for ``init_lqr`` (the task's hooks, else 1)."""
    gains = task.gps_init_gains(condition)
    if gains is not None:
        return np.asarray(gains, dtype=np.float64)
    scale = task.teacher_noise_scale(condition)
    if scale is not None:
        return 1.0 / np.asarray(scale, dtype=np.float64)
    return np.ones(nu)


def initial_controller(task: MujocoTask, condition: Condition, init_var: float, stiffness: float,
                       stiffness_vel: float, final_weight: float) -> LinGauss:
    """GPS's ``init_lqr`` controller holding the condition's initial pose."""
    model = task.model_for(condition)
    amap = actuator_joint_map(model)
    return init_lqr(
        task.initial_state(condition), task.horizon, float(model.opt.timestep) * task.frame_skip, amap,
        init_gains=init_gains(task, condition, model.nu), init_var=init_var, stiffness=stiffness,
        stiffness_vel=stiffness_vel, final_weight=final_weight,
    )


def sample_costs(task: MujocoTask, condition: Condition, s: Samples) -> tuple[QuadCost, np.ndarray]:
    """Averaged quadratic cost around the samples and each sample's cost per step (N, T+1)."""
    quads, terms = [], []
    for n in range(s.N):
        ce = task.cost_expansion(condition, s.X[n], s.U[n])
        quads.append(quad_from_expansion(ce, s.X[n], s.U[n]))
        terms.append(np.asarray(ce.l, dtype=np.float64))
    return average_cost(quads), np.stack(terms)


# -- runtime -------------------------------------------------------------------------------
@dataclass
class LocalCondition:
    """One training condition's local controller and dynamics prior."""

    condition: Condition
    traj: LinGauss
    prior: DynamicsPriorGMM
    samples: Samples | None = field(default=None, kw_only=True)
    # controllers that were sampled, with the mean cost of their samples (inf after a fault)
    tested: list[tuple[float, LinGauss]] = field(default_factory=list, kw_only=True)


@dataclass
class LocalRecord:
    """What every iteration reports, per condition."""

    iteration: int
    sample_cost: list[float]  # mean sample cost
    sample_success: list[float]  # success rate of the noisy samples


StateT = TypeVar("StateT", bound=LocalCondition)
RecordT = TypeVar("RecordT", bound=LocalRecord)
Rollouts = Callable[[list[Condition], np.ndarray], Samples]


class LocalControllers(Generic[StateT, RecordT]):
    """One linear-Gaussian controller per training condition (GPS's local policies), sampled
    with smoothed noise through ``task.batch`` and refit each iteration by a subclass's
    ``_iteration`` (MDGPS, PILQR)."""

    # children of SeedSequence(seed): noise, GMM, then the subclass's (``seed_streams``)
    streams: ClassVar[int] = 2
    # GMM seeds per condition: the dynamics prior's, then the subclass's (``_new_state``)
    gmm_seeds: ClassVar[int] = 1

    def __init__(self, task: MujocoTask, config: LocalConfig, seed: int = 0,
                 conditions: list[Condition] | None = None) -> None:
        self.task = task
        self.config = config
        self.conditions = list(conditions) if conditions is not None else task.train_conditions()
        noise_ss, gmm_ss, *self.seed_streams = np.random.SeedSequence(seed).spawn(self.streams)
        self.noise_rng = np.random.default_rng(noise_ss)
        k = self.gmm_seeds
        seeds = gmm_ss.spawn(k * len(self.conditions))
        self.states: list[StateT] = []
        for i, cond in enumerate(self.conditions):
            traj = initial_controller(task, cond, config.init_var, config.init_stiffness,
                                      config.init_stiffness_vel, config.init_final_weight)
            prior = DynamicsPriorGMM(config.prior_max_clusters, config.prior_min_samples_per_cluster,
                                     config.prior_max_samples, config.prior_strength,
                                     seed=np.random.default_rng(seeds[k * i]))
            self.states.append(self._new_state(cond, traj, prior, seeds[k * i + 1 : k * (i + 1)]))
        self.itr = 0
        self.history: list[RecordT] = []

    def _new_state(self, condition: Condition, traj: LinGauss, prior: DynamicsPriorGMM,
                   seeds: list[np.random.SeedSequence]) -> StateT:
        """A condition's state; ``seeds``: its ``gmm_seeds - 1`` further GMM seeds."""
        raise NotImplementedError

    # -- sampling ----------------------------------------------------------------------------
    def _noise(self, n: int) -> np.ndarray:
        """n unit-noise sequences (n, T, nu) from the sampling stream."""
        return unit_noise(self.noise_rng, n, self.task.horizon, self.states[0].traj.nu, self.config.noise_smoothing)

    def _per_condition(self, s: Samples, n: int) -> list[Samples]:
        """A batch of n rollouts per condition, condition-major, split by condition."""
        return [s.subset(np.arange(i * n, (i + 1) * n)) for i in range(len(self.states))]

    def _draw(self, n: int, rollouts: Rollouts | None = None) -> list[Samples]:
        """n samples per condition (one batch for all): the local controllers with unit noise,
        or ``rollouts(rows, eps)`` (MDGPS's global policy)."""
        eps = self._noise(n * len(self.states))
        rows = [st.condition for st in self.states for _ in range(n)]
        if rollouts is not None:
            alls = rollouts(rows, eps)
        else:
            alls = sample(self.task, rows, [st.traj for st in self.states for _ in range(n)], eps)
        return self._per_condition(alls, n)

    def draw(self, n: int) -> list[Samples]:
        """n noisy samples per condition from the local controllers."""
        return self._draw(n)

    def _take_samples(self, st: StateT, s: Samples, tested: bool = True) -> tuple[float, float, QuadCost, np.ndarray]:
        """Keep a condition's new samples (faulted rollouts, from an unstable simulation, dropped
        while two remain) and note the sampled controller in ``tested``; returns the success
        rate, the mean cost, the averaged quadratic cost and the costs per step (N, T+1)."""
        success = float(np.mean(s.outcome.success))
        faulted = not bool(np.all(s.ok))
        if int(np.sum(s.ok)) >= 2:
            s = s.subset(np.flatnonzero(s.ok))
        st.samples = s
        quad, terms = sample_costs(self.task, st.condition, s)
        cost = float(np.mean(terms.sum(axis=1)))
        if tested:  # the controllers that were sampled, for the dataset's and SMT-GPS's choice
            st.tested = (st.tested + [(np.inf if faulted else cost, st.traj)])[-3:]
        return success, cost, quad, terms

    def _fit_dynamics(self, st: StateT) -> LinearDynamics:
        """GMM prior update and per-step linear-Gaussian fit to the condition's samples."""
        s = st.samples
        assert s is not None
        st.prior.update(s.X, s.U)
        return fit_dynamics(s.X, s.U, st.prior, self.config.dynamics_regularization)

    # -- iterations --------------------------------------------------------------------------
    def iteration(self) -> RecordT:
        with single_threaded_blas():
            return self._iteration()

    def _iteration(self) -> RecordT:
        raise NotImplementedError

    def run(self, callback: Callable[[RecordT], None] | None = None) -> list[RecordT]:
        for _ in range(self.config.iterations - self.itr):
            rec = self.iteration()
            if callback is not None:
                callback(rec)
        return self.history

    def evaluate_local(self, n: int = 1, noise: bool = False) -> list[Samples]:
        """Local controllers per condition: n rollouts, noise-free (nominal) or noisy."""
        if noise:
            return self.draw(n)
        T, nu = self.task.horizon, self.states[0].traj.nu
        rows = [st.condition for st in self.states for _ in range(n)]
        pols = [st.traj for st in self.states for _ in range(n)]
        return self._per_condition(sample(self.task, rows, pols, np.zeros((len(rows), T, nu))), n)
