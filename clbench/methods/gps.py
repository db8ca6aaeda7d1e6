"""What the GPS methods (``smt_gps``, ``mdgps``) share: the MDGPS settings they pass on, how
an MDGPS instance is started for them, and their global policy as a checkpoint and an actor."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from clbench.config import shared_field, shared_values
from clbench.control.lingauss import LinGauss
from clbench.control.mdgps import MDGPS, GlobalPolicy, MDGPSConfig
from clbench.errors import ClbenchError
from clbench.methods.base import MethodConfig, SequenceSpec, pad_to
from clbench.tasks.view import TaskView


@dataclass(frozen=True)
class GPSMethodConfig(MethodConfig):
    """What ``smt_gps`` and ``mdgps`` share: the MDGPS settings they pass on (declared by
    ``MDGPSConfig``, shared by name) and the method keys around them."""

    samples: int = shared_field(MDGPSConfig, "samples", help="rollouts per condition and iteration (paper: 5 peg, 10 pendulum)")
    success_samples: int = field(default=20, metadata={"min": 1, "max": 10_000, "help": "rollouts of the final controllers; their successful ones train the final S-step"})
    kl_step: float = shared_field(MDGPSConfig, "kl_step")
    init_var: float = shared_field(MDGPSConfig, "init_var")
    policy_hidden: tuple[int, ...] = shared_field(MDGPSConfig, "policy_hidden")
    policy_time: bool = shared_field(MDGPSConfig, "policy_time")
    sstep_iterations: int = shared_field(MDGPSConfig, "sstep_iterations")
    sstep_weight_decay: float = shared_field(MDGPSConfig, "sstep_weight_decay")
    sstep_inputs: str = field(default="first", metadata={"choices": ("first", "declared"), "help": "global-policy input scale: the first S-step's data statistics, frozen (GPS), or the task's declared observation scale, fixed before any condition"})
    sstep_weighting: str = shared_field(MDGPSConfig, "sstep_weighting")
    sstep_output: str = shared_field(MDGPSConfig, "sstep_output")
    sstep_history: int = shared_field(MDGPSConfig, "sstep_history")
    dagger_rounds: int = field(default=0, metadata={"min": 0, "max": 1000, "help": "after the successful-sample S-step: rounds of global-policy rollouts labelled by the local controllers (0 = the paper)"})
    sample_on_policy: bool = shared_field(MDGPSConfig, "sample_on_policy")
    policy_selection: str = shared_field(MDGPSConfig, "policy_selection", help="per condition, end with the last global policy (GPS) or with the iterate (or the successful-sample fit) that succeeds most on the task's validation conditions")
    local_init: str = field(default="lqr", metadata={"choices": ("lqr", "ilqr"), "help": "initial local controllers: GPS init_lqr holding the pose, or iLQR on the simulator (pendulum default)"})

    def mdgps_config(self, iterations: int) -> MDGPSConfig:
        """The MDGPS settings of this config (every key both declare), run for ``iterations``."""
        return MDGPSConfig(**{**shared_values(self, MDGPSConfig), "iterations": iterations})


def ilqr_controller(task: Any, condition: Any, init_var: float, seed: int) -> LinGauss:
    """A local controller from the teacher's iLQR solve on the task's own simulator and cost
    derivatives: u = u_t + K_t (x - x_t) + N(0, init_var I).  GPS's init_lqr only holds the
    start pose, and from there the KL-bounded MDGPS steps never find the pendulum's pumping
    swing-up (measured: 0 of 10 samples after 12 iterations from the hanging start), which the
    paper's "iLQR ... to optimize local policies" does."""
    from clbench.control.teacher import TeacherConfig, solve_condition

    sol = solve_condition(task, condition, TeacherConfig(), np.random.default_rng(seed))
    res, K = sol["result"], np.asarray(sol["K"], dtype=np.float64)
    T = K.shape[0]
    k = res.controls - np.einsum("tux,tx->tu", K, res.states[:T])
    return LinGauss(K, k, np.broadcast_to(init_var * np.eye(K.shape[1]), (T, K.shape[1], K.shape[1])).copy())


def start_mdgps(task: Any, cfg: GPSMethodConfig, iterations: int, conditions: list[Any], seed: int,
                validation_tasks: Sequence[Any] = (), **kw: Any) -> MDGPS:
    """An MDGPS instance on these conditions, its local controllers from ``cfg.local_init``;
    with ``policy_selection="validation"`` it chooses on ``validation_tasks``' validation
    conditions (a one-line error if they have none)."""
    if cfg.policy_selection == "validation":
        kw["validation"] = [c for t in validation_tasks for c in t.validation_conditions()]
        if not kw["validation"]:
            raise ClbenchError("policy_selection=validation needs validation conditions; "
                               f"{', '.join(t.name for t in validation_tasks)} define none")
    alg = MDGPS(task, cfg.mdgps_config(iterations), seed=seed, conditions=conditions, **kw)
    if cfg.local_init == "ilqr":
        for i, st in enumerate(alg.states):
            st.traj = ilqr_controller(task, st.condition, cfg.init_var, seed + i)
    return alg


def check_declared_scales(config: GPSMethodConfig, method: str, task: TaskView) -> None:
    """``declared`` input or output scales need the task, as configured, to declare them: a
    one-line error before the run starts, not a failure inside the first S-step."""
    if "declared" not in (config.sstep_inputs, config.sstep_output):
        return
    for key, mode, hook, declared in (("sstep_inputs", config.sstep_inputs, "observation_scale", task.observation_scale),
                                      ("sstep_output", config.sstep_output, "action_scale", task.action_scale)):
        if mode == "declared" and declared() is None:
            raise ClbenchError(f"method {method} ({task.name}): {key}=declared needs the task's {hook}(), "
                               f"which {task.name!r} does not declare")


def check_uniform_dims(spec: SequenceSpec, name: str) -> None:
    """The GPS methods fit one global policy to the tasks' own observations and torques."""
    if len(set(spec.state_dims)) > 1 or len(set(spec.action_dims)) > 1:
        raise ClbenchError(f"method {name!r} needs one state and action dim across the sequence, got {spec.state_dims} / {spec.action_dims}")


def policy_state(policy: GlobalPolicy | None) -> dict[str, Any] | None:
    """A global policy as tensors (checkpoints load with weights_only=True)."""
    if policy is None:
        return None
    st = policy.state_dict()
    return {
        "net": st["net"], "obs_dim": policy.obs_dim, "act_dim": policy.act_dim, "hidden": list(policy.hidden),
        "scale": None if st["scale"] is None else torch.from_numpy(st["scale"]),
        "bias": None if st["bias"] is None else torch.from_numpy(st["bias"]),
        "var": torch.from_numpy(st["var"]), "horizon": policy.horizon,
        "out_centre": None if st["out_centre"] is None else torch.from_numpy(st["out_centre"]),
        "out_scale": None if st["out_scale"] is None else torch.from_numpy(st["out_scale"]),
    }


def load_policy(state: dict[str, Any] | None) -> GlobalPolicy | None:
    if state is None:
        return None
    hidden = tuple(int(h) for h in state["hidden"])
    policy = GlobalPolicy(int(state["obs_dim"]), int(state["act_dim"]), hidden, 0, int(state.get("horizon", 0)))
    policy.load_state_dict({k: (v.numpy() if isinstance(v, torch.Tensor) and k != "net" else v) for k, v in state.items()})
    return policy


def policy_act(policy: GlobalPolicy | None, obs: np.ndarray, spec: SequenceSpec, t: int | None) -> np.ndarray:
    """The global policy's mean action at step t on padded observations, padded to the sequence's dims."""
    if policy is None:
        return np.zeros((obs.shape[0], spec.action_dim))
    return pad_to(policy.act(np.asarray(obs, dtype=np.float64)[:, : policy.obs_dim], t), spec.action_dim)
