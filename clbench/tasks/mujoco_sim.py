"""Batched MuJoCo simulation and the Gymnasium env built on the same stepping code.

Evaluation, teachers and the Gymnasium envs all step a ``MujocoTask`` through ``MujocoBatch``
(or, for single trajectories, ``control_step``, which takes the same physics steps),
so there is one definition of a control step (hold the clipped control for ``frame_skip``
physics steps), one observation function and one fault test.  Each row may be its own model
variant: conditions move bodies (``body_pos``), so a grid of 81 conditions is 81 models.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from clbench.tasks.base import Condition, MujocoTask, Outcome, surely_finite

_STATE_LIMIT = 1e6  # |qpos|, |qvel| beyond this is a blown-up simulation
_ALL_OK = object()  # MujocoBatch's checks: every stepped row is sound
_MIN = np.minimum.reduce
_log = logging.getLogger("clbench.mujoco")


def _mujoco_warning(message: str) -> None:
    """MuJoCo's text warnings (a blown-up qacc, too many contacts) go to the debug log.

    clbench detects those states itself from the per-data warning counters, which this does not
    touch, and records the row as ``unstable_sim``; MuJoCo's default handler would instead print
    every one and append it to MUJOCO_LOG.TXT in the user's working directory.
    """
    _log.debug("%s", message.strip())


if mujoco.get_mju_user_warning() is None:  # a handler the user installed stays
    mujoco.set_mju_user_warning(_mujoco_warning)


def set_physical_state(model: mujoco.MjModel, data: mujoco.MjData, x: np.ndarray) -> None:
    """Write x = (qpos, qvel) into ``data`` and recompute derived quantities."""
    mujoco.mj_resetData(model, data)
    data.qpos[:] = x[: model.nq]
    data.qvel[:] = x[model.nq : model.nq + model.nv]
    mujoco.mj_forward(model, data)


def physical_state(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    return np.concatenate([data.qpos, data.qvel])


_RESET_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)


def _reset_warning_count(data: mujoco.MjData) -> int:
    return sum(int(data.warning[w].number) for w in _RESET_WARNINGS)


def control_step(model: mujoco.MjModel, data: mujoco.MjData, u: np.ndarray, frame_skip: int) -> bool:
    """One control step; False when the simulation became unstable (NaN, blow-up, warnings).

    A bad qpos, qvel or qacc makes MuJoCo reset the data (the state then looks fine), so any of
    those warnings counts as unstable.  ``mj_step(m, d, frame_skip)`` is the same sequence of
    physics steps as ``frame_skip`` calls, in one Python call.
    """
    warnings_before = _reset_warning_count(data)
    data.ctrl[:] = u
    mujoco.mj_step(model, data, frame_skip)
    bad_warning = _reset_warning_count(data) > warnings_before
    state_ok = bool(np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel)))
    state_ok = state_ok and float(np.max(np.abs(data.qvel), initial=0.0)) < _STATE_LIMIT
    return state_ok and not bad_warning


def clip_to_ctrlrange(model: mujoco.MjModel, u: np.ndarray) -> np.ndarray:
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    return np.clip(u, lo, hi)


_RESET_WARNING_IDS = np.array([int(w) for w in _RESET_WARNINGS])
_TIME_QPOS_QVEL = int(
    mujoco.mjtState.mjSTATE_TIME | mujoco.mjtState.mjSTATE_QPOS | mujoco.mjtState.mjSTATE_QVEL
)
_FULL = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)


class MujocoBatch:
    """N conditions of a ``MujocoTask`` stepped in lockstep (the ``BatchSim`` protocol).

    ``FastMujocoBatch`` is a drop-in ``BatchSim`` for any ``MujocoTask`` and gives the same
    observations, returns, faults and outcomes as stepping each row with ``control_step`` (the
    stepping is the same ``mj_step`` sequence on per-row ``MjData``, warm starts included):

    - actions are checked and clipped for all rows at once; a row with a non-finite action fails
      with ``nan_action`` and keeps its last observation;
    - each live row then costs ``ctrl = u``, one ``mj_step(m, d, frame_skip)`` (one Python call
      instead of ``frame_skip``, same physics) and one ``mj_getState`` of (time, qpos, qvel);
    - a row fails with ``unstable_sim`` when MuJoCo reset its data after a bad qpos / qvel / qacc
      (the state alone would then look fine; the reset rewinds the physics time, and at the first
      step, where a rewind can go unseen, the warning counters are read), when ``mujoco.rollout``
      stopped it early (it freezes a row at its first warning: its time falls behind), when
      (qpos, qvel) is not finite or |qvel| >= 1e6, or when the observation is not finite (tested
      only if the task does not declare ``finite_observations``); it keeps its last observation
      and earns no more reward;
    - rewards are minus the task's step cost of the clipped action.  The costs of an episode are
      computed together, one ``step_cost_batch`` call over every step not yet paid, when the
      returns are read (``returns``, ``outcome``): the same per-row costs, subtracted in the same
      order, without a call per control step; an evaluation's episode (every row alive, nothing
      paid before ``outcome``) is costed and judged by one ``episode_costs_and_judgements`` call;
    - the common case (every row alive and within limits) is checked with two whole-batch
      reductions (a sum of squares of every row's state, the earliest row time against the
      rows' shared clock, ``t`` control steps from 0); only when one fails are the rows told
      apart.

    The task's vectorised hooks (``MujocoTask``): with ``obs_sites`` set, the batch runs
    ``mj_kinematics`` per row (so site positions belong to the new qpos), gathers the sites'
    world positions and builds all observations with one ``observe_arrays`` call; otherwise it
    calls ``observe`` row by row.

    ``backend="rollout"`` steps the live rows with one ``mujoco.rollout`` call per control step
    (C loop, optional threads).  Warm starts are then reset at every control step, so results
    differ slightly from ``MujocoBatch`` (up to 7e-4 in an observation after 100 random-torque
    steps on peg); faults are detected from the state and the physics time.  On 2 busy cores it
    was no faster than the loop backend, which is the default.
    """

    fails_non_finite_actions = True  # BatchSim: ``step`` marks them, the evaluation need not
    pads_observations = True  # BatchSim: ``reset(width=...)``

    def __init__(
        self, task: MujocoTask, conditions: list[Condition], backend: str = "loop", nthread: int = 0
    ) -> None:
        if backend not in ("loop", "rollout"):
            raise ValueError(f"backend must be 'loop' or 'rollout', got {backend!r}")
        self.task = task
        self.conditions = list(conditions)
        self.n = len(self.conditions)
        if self.n == 0:
            raise ValueError("a batch needs at least one condition")
        self.backend = backend
        self.models = [task.model_for(c) for c in self.conditions]
        self._initial_states = [task.initial_state(c) for c in self.conditions]  # a function of the condition
        self._datas = [mujoco.MjData(m) for m in self.models]
        self._datas_stale = False  # rollout backend without sites: MjData synced only when read
        m0 = self.models[0]
        self.nq, self.nv, self.nu = m0.nq, m0.nv, m0.nu
        self._dt = m0.opt.timestep  # read once: each access through the binding builds an object
        if any(m.opt.timestep != self._dt for m in self.models):  # the rows' shared clock needs one
            raise ValueError(f"task {task.name!r}: the rows of a batch must share one timestep")
        self._step_time = task.frame_skip * self._dt  # one control step of physics time
        self._action_shape = (self.n, self.nu)
        self._lo = np.stack([m.actuator_ctrlrange[:, 0] for m in self.models])
        self._hi = np.stack([m.actuator_ctrlrange[:, 1] for m in self.models])
        sites = task.obs_sites
        self._finite_obs = bool(task.finite_observations)
        self._vector_obs = sites is not None
        self._needs_sites = bool(sites)  # site positions to gather after each step
        self._site_ids = (
            np.array([mujoco.mj_name2id(m0, mujoco.mjtObj.mjOBJ_SITE, s) for s in sites], dtype=int)
            if self._vector_obs
            else np.zeros(0, dtype=int)
        )
        if np.any(self._site_ids < 0):
            raise ValueError(f"task {task.name!r}: unknown site in obs_sites {sites}")
        # per row: time, qpos, qvel (the mjSTATE_TIME | QPOS | QVEL layout) and all site positions
        self._phys = np.zeros((self.n, 1 + self.nq + self.nv))
        self._all_sites = np.zeros((self.n, m0.nsite, 3))
        self._no_sites = np.zeros((self.n, 0))
        self._warn = np.zeros((self.n, len(self._datas[0].warning.number)), dtype=np.int64)
        self._warn0 = np.zeros_like(self._warn)
        autoreset_off = int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
        self._check_warnings = any(m.opt.disableflags & autoreset_off for m in self.models)
        self._t = 0
        self._obs: list[np.ndarray] = []  # one (n, state_dim) array per time step
        self._returns = np.zeros(self.n)
        # steps whose costs are not yet in _returns: (observations, actions as kept, paying rows
        # or None for all)
        self._unpaid: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]] = []
        self._failure = [""] * self.n
        self._padded: tuple[int, int] | None = None  # the shape returned observations are padded to (reset's width)
        self._alive = np.ones(self.n, dtype=bool)
        self._all_alive = True
        self._every = np.arange(self.n)
        self._pool: Any = None
        self._raw_control = False
        if backend == "rollout":
            from mujoco import rollout

            self._nthread = int(nthread)
            self._pool = rollout.Rollout(nthread=self._nthread)
            self._rdatas = [mujoco.MjData(m0) for _ in range(max(1, self._nthread))]
            self._nstate = mujoco.mj_stateSize(m0, _FULL)
            fs = task.frame_skip
            # every substep's full state of a step; the last substep's is the batch's state and the
            # next step's start (mujoco.rollout copies a strided start before it writes)
            self._substeps = np.zeros((self.n, fs, self._nstate))
            self._full = self._substeps[:, -1]
            # MuJoCo clamps each control to its range itself (the same value np.clip gives): the
            # rollout can take the actions as they are, and the costs clip them when paid
            clamp_off = int(mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL)
            # (step's control array then holds the actions as they are)
            self._raw_control = all(m.actuator_ctrllimited.all() and not m.opt.disableflags & clamp_off for m in self.models)
            self._control_ones = np.ones(self.n * fs * self.nu)
            # the full physics state begins with (time, qpos, qvel): a view, not a second copy
            self._phys = self._full[:, : 1 + self.nq + self.nv]
        self._q, self._v = self._phys[:, 1 : 1 + self.nq], self._phys[:, 1 + self.nq :]  # views, fixed buffers
        self._times = self._phys[:, 0]
        # every row's stepped states in one flat view (with the rollout backend, every substep's
        # full state: a test of them all bounds the last)
        self._flat_state = (self._substeps if backend == "rollout" else self._phys).reshape(-1)
        self._views = [
            (m, d, d.ctrl, d.site_xpos, self._phys[i], self._all_sites[i])
            for i, (m, d) in enumerate(zip(self.models, self._datas))
        ]

    @property
    def datas(self) -> list[mujoco.MjData]:
        """Each row's MjData at the current state (positions and geom poses computed)."""
        if self._datas_stale:
            for k, (m, d) in enumerate(zip(self.models, self._datas)):
                mujoco.mj_setState(m, d, self._full[k], _FULL)
                mujoco.mj_kinematics(m, d)
            self._datas_stale = False
        return self._datas

    # -- helpers ---------------------------------------------------------------------------
    def _read_row(self, i: int) -> None:
        m, d, _, site_src, phys_row, site_dst = self._views[i]
        mujoco.mj_getState(m, d, phys_row, _TIME_QPOS_QVEL)
        if self._needs_sites:
            mujoco.mj_kinematics(m, d)
            np.copyto(site_dst, site_src)

    def _clipped(self, actions: np.ndarray) -> np.ndarray:
        """Actions (..., n, nu) clipped to each row's control range: np.clip's values, one call less."""
        return np.minimum(np.maximum(actions, self._lo), self._hi)

    def _take(self, array: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """``array[rows]``, without the copy when ``rows`` is every row (the common case)."""
        return array if rows.size == self.n else array[rows]

    def _observe_rows(self, rows: np.ndarray, prev: np.ndarray | None) -> np.ndarray:
        """Observations of ``rows`` from the state already in their data."""
        if self._vector_obs:
            if rows.size == self.n:
                q, v, before = self._q, self._v, prev
            else:
                p = self._phys[rows]
                q, v, before = p[:, 1 : 1 + self.nq], p[:, 1 + self.nq :], None if prev is None else prev[rows]
            if self._site_ids.size:
                sites = self._take(self._all_sites, rows)[:, self._site_ids].reshape(rows.size, 3 * self._site_ids.size)
            else:
                sites = self._no_sites if rows.size == self.n else np.zeros((rows.size, 0))
            obs = np.asarray(self.task.observe_arrays(q, v, sites, before), dtype=np.float64)
            # q and v may be views of the batch's own buffers now: the history must not alias them
            if obs.base is not None and (np.may_share_memory(obs, self._phys) or np.may_share_memory(obs, self._all_sites)):
                obs = obs.copy()
            return obs
        return np.stack(
            [
                self.task.observe(self.models[i], self._datas[i], None if prev is None else prev[i])
                for i in rows
            ]
        )

    # -- BatchSim --------------------------------------------------------------------------
    def reset(self, width: int | None = None) -> np.ndarray:
        """The initial observations; with ``width``, this episode's observations are returned
        padded with zeros to that many columns (the copy each step makes anyway does it)."""
        self._returns[:] = 0.0
        self._unpaid = []
        self._failure = [""] * self.n
        self._alive[:] = True
        self._all_alive = True
        self._t = 0
        self._datas_stale = False
        for i, (x0, model, data) in enumerate(zip(self._initial_states, self.models, self._datas)):
            set_physical_state(model, data, x0)
            if self.backend == "rollout":  # _phys is a view of the full state's first columns
                mujoco.mj_getState(model, data, self._full[i], _FULL)
                if self._needs_sites:
                    np.copyto(self._all_sites[i], data.site_xpos)  # mj_forward computed them
            else:
                self._warn0[i] = data.warning.number  # the loop's reset-warning baseline
                self._read_row(i)
        first = self._observe_rows(np.arange(self.n), None)
        self._obs = [first]
        extra = 0 if width is None else width - first.shape[1]
        if extra < 0:
            raise ValueError(f"cannot pad dim {first.shape[1]} down to {width}")
        self._padded = (self.n, width) if extra else None
        return self._returned(first)

    def _returned(self, obs: np.ndarray) -> np.ndarray:
        """What the caller gets of a step's observations: a copy (the history keeps the array),
        padded with zeros when ``reset`` was given a width (zeros, then the observations: one
        call less than concatenating a block of zeros)."""
        if self._padded is None:
            return obs.copy()
        out = np.zeros(self._padded)
        out[:, : obs.shape[1]] = obs
        return out

    def step(self, action: np.ndarray) -> np.ndarray:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self._action_shape:
            raise ValueError(f"action must have shape {self._action_shape}, got {action.shape}")
        prev = self._obs[-1]
        # with the rollout backend and MuJoCo's own clamp the control array holds the actions as
        # they are: their sum as one BLAS dot with ones (contiguous) is the cheaper finiteness test
        control = action[:, None, :].repeat(self.task.frame_skip, axis=1) if self._raw_control else None
        if self._all_alive and (  # the common case, without row bookkeeping
            surely_finite(action) if control is None else math.isfinite(float(np.dot(control.reshape(-1), self._control_ones)))
        ):
            rows = self._every
        else:
            bad = np.flatnonzero(self._alive & ~np.isfinite(action).all(axis=1))
            if bad.size:
                self.mark_failure(bad, "nan_action")
            rows = np.flatnonzero(self._alive)
        out = prev
        if rows.size:
            # every live row's physics time: all start at 0 and take the same steps together (a
            # product, not the rows' accumulated sum, which _checked allows half a timestep)
            clock = self._t * self._step_time
            # kept: this step's actions for the costs, which clip them to the control range when
            # they are paid (np.clip's values; clipping twice changes nothing)
            if self.backend == "rollout":
                ok, kept = self._step_rollout(rows, action, clock, control)
            else:
                kept = self._clipped(action)
                ok = self._step_loop(rows, kept, clock)
            obs = self._observe_rows(rows, prev)
            if ok is _ALL_OK and rows.size == self.n and (self._finite_obs or surely_finite(obs)):
                out = obs
                self._unpaid.append((obs, kept, None))
            else:
                ok = (np.ones(rows.size, dtype=bool) if ok is _ALL_OK else ok) & np.isfinite(obs).all(axis=1)
                good, failed = rows[ok], rows[~ok]
                out = prev.copy()
                out[good] = obs[ok]
                if failed.size:
                    self.mark_failure(failed, "unstable_sim")
                if good.size:
                    self._unpaid.append((out, kept, good))
        self._obs.append(out)
        self._t += 1
        return self._returned(out)

    def _step_loop(self, rows: np.ndarray, u: np.ndarray, clock: float) -> np.ndarray | object:
        fs = self.task.frame_skip
        step, get_state, kin, copyto = mujoco.mj_step, mujoco.mj_getState, mujoco.mj_kinematics, np.copyto
        check_warnings = self._check_warnings or self._t == 0
        needs_sites, views, us = self._vector_obs and self._site_ids.size > 0, self._views, list(u)
        for i in rows.tolist():
            m, d, ctrl, site_src, phys_row, site_dst = views[i]
            copyto(ctrl, us[i])
            step(m, d, fs)
            get_state(m, d, phys_row, _TIME_QPOS_QVEL)
            if needs_sites:
                kin(m, d)
                copyto(site_dst, site_src)
            if check_warnings:
                self._warn[i] = d.warning.number
        if check_warnings:
            new = np.any(self._warn[rows][:, _RESET_WARNING_IDS] > self._warn0[rows][:, _RESET_WARNING_IDS], axis=1)
        else:
            new = None
        return self._checked(rows, clock, new)

    def _step_rollout(
        self, rows: np.ndarray, action: np.ndarray, clock: float, control: np.ndarray | None
    ) -> tuple[np.ndarray | object, np.ndarray]:
        """Step ``rows``; returns their soundness and the step's actions kept for the costs (every
        row's, a view of this step's own control array when every row steps).  ``control`` is
        the step's control array of unclipped actions if ``step`` built it."""
        fs = self.task.frame_skip
        everyone = rows.size == self.n
        start = self._full if everyone else np.ascontiguousarray(self._full[rows])
        if everyone:  # the states land where the next step starts
            if control is None:  # MuJoCo does not clamp these controls itself
                control = self._clipped(action)[:, None, :].repeat(fs, axis=1)
            state, kept = self._substeps, control[:, 0]
        else:
            kept = self._clipped(action)
            control = np.repeat(kept[rows][:, None, :], fs, axis=1)
            state = np.empty((rows.size, fs, self._nstate))
        # no sensor data is read; a chunk size only matters with threads
        self._pool.rollout(
            self.models if everyone else [self.models[i] for i in rows], self._rdatas, start, control,
            skip_checks=True, nstep=fs, state=state,
            chunk_size=max(1, rows.size // (4 * self._nthread)) if self._nthread else None,
        )
        if not everyone:  # (with everyone, they are there already)
            self._full[rows] = state[:, -1]
        if self._vector_obs and not self._needs_sites:  # observations come from _phys alone
            self._datas_stale = True
            return self._checked(rows, clock, None), kept
        final = state[:, -1]
        for k, i in enumerate(rows):
            m, d, _, site_src, _, site_dst = self._views[i]
            mujoco.mj_setState(m, d, final[k], _FULL)
            if self._vector_obs:
                mujoco.mj_kinematics(m, d)
                np.copyto(site_dst, site_src)
        return self._checked(rows, clock, None), kept

    def _checked(self, rows: np.ndarray, clock: float, reset_warned: np.ndarray | None) -> np.ndarray | object:
        """Which stepped rows are sound: (qpos, qvel) finite, |qvel| < 1e6, the physics time
        advanced from ``clock`` by one control step to within dt / 2 (MuJoCo's automatic reset
        after a bad qpos / qvel / qacc rewinds it; ``mujoco.rollout`` leaves a row it stopped
        behind), no reset warning.

        Live rows share one physics time: all start at 0 and take the same steps of one timestep,
        and a row whose time fell behind is dead.  ``_ALL_OK`` when every row is sound, decided by
        two whole-batch tests: the sum of squares of every row's stepped state (the time too,
        which is small) below 1e12, which bounds each |qpos|, |qvel| below 1e6 and is NaN or inf
        if any entry is not finite; and the earliest row time.  Only when one fails are the rows
        told apart.  NaN compares False.
        """
        step, half_dt = self._step_time, 0.5 * self._dt
        if (rows.size == self.n
                and np.dot(self._flat_state, self._flat_state) < _STATE_LIMIT * _STATE_LIMIT
                and _MIN(self._times) > clock + step - half_dt  # time only moves on by dt or falls behind
                and (reset_warned is None or not reset_warned.any())):
            return _ALL_OK
        p = self._phys[rows]
        finite = np.isfinite(p[:, 1:]).all(axis=1)
        calm = np.abs(p[:, 1 + self.nq :]).max(axis=1, initial=0.0) < _STATE_LIMIT
        ok = finite & calm & (np.abs(p[:, 0] - clock - step) < half_dt)
        return ok if reset_warned is None else ok & ~reset_warned

    @property
    def returns(self) -> np.ndarray:
        """Each row's return so far (minus the summed step costs of its live steps)."""
        self._pay()
        return self._returns

    def _pay(self) -> None:
        """Subtract the costs of the unpaid steps: one ``step_cost_batch`` call for all of them,
        then per step in order, as a call per step would have (costs are per row)."""
        if not self._unpaid:
            return
        obs = np.concatenate([o for o, _, _ in self._unpaid])
        u = self._unpaid_actions().reshape(-1, self.nu)
        with np.errstate(all="ignore"):  # the rows that do not pay may hold NaN actions
            costs = np.asarray(self.task.step_cost_batch(self.conditions * len(self._unpaid), obs, u), dtype=np.float64)
        costs = costs.reshape(len(self._unpaid), self.n)
        if any(paying is not None for _, _, paying in self._unpaid):
            pays = np.ones(costs.shape, dtype=bool)
            for step, (_, _, paying) in enumerate(self._unpaid):
                if paying is not None:
                    pays[step] = False
                    pays[step, paying] = True
            costs = np.where(pays, costs, 0.0)  # r - 0.0 is r, bit for bit
        self._subtract_in_order(costs)

    def _unpaid_actions(self) -> np.ndarray:
        """The unpaid steps' kept actions, (k, n, nu), clipped to the control range (again, for
        some: clipping twice changes nothing)."""
        return self._clipped(np.concatenate([a for _, a, _ in self._unpaid]).reshape(len(self._unpaid), self.n, self.nu))

    def _subtract_in_order(self, costs: np.ndarray) -> None:
        """returns - c_1 - c_2 - ... for the (k, n) costs of the unpaid steps, in that order for
        every row at once (accumulate is sequential); they are paid then."""
        self._returns[:] = np.subtract.accumulate(np.vstack([self._returns[None], costs]), axis=0)[-1]
        self._unpaid = []

    def mark_failure(self, rows: np.ndarray, reason: str) -> None:
        for i in np.atleast_1d(rows):
            if not self._failure[int(i)]:
                self._failure[int(i)] = reason
            self._alive[int(i)] = False
            self._all_alive = False

    def outcome(self) -> Outcome:
        """The episode's judgement and returns.  When every row paid for every step and no step
        is paid yet (an evaluation's episode), one ``episode_costs_and_judgements`` call scores
        the whole episode; otherwise the unpaid steps are paid (``returns``) and the rows judged
        by ``judge_batch``: the same values."""
        k = len(self._unpaid)
        if k and k == len(self._obs) - 1 and all(paying is None for _, _, paying in self._unpaid):
            history = np.concatenate(self._obs).reshape(k + 1, self.n, -1)
            with np.errstate(all="ignore"):  # as ``_pay``: the same warnings, or none
                costs, judged = self.task.episode_costs_and_judgements(self.conditions, history, self._unpaid_actions())
            self._subtract_in_order(np.asarray(costs, dtype=np.float64))
        else:
            judged = self.task.judge_batch(self.conditions, self.observations())
        return Outcome.from_judgements(judged, self._failure, self.returns)

    def observations(self) -> np.ndarray:
        """All observations so far, shape (n, t+1, state_dim), C-contiguous (one concatenation
        of the steps and one transposing copy: faster than stacking a hundred arrays)."""
        return np.ascontiguousarray(np.concatenate(self._obs).reshape(len(self._obs), self.n, -1).transpose(1, 0, 2))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None


class MujocoConditionEnv(gym.Env):
    """A Gymnasium env for one condition of a ``MujocoTask``; episodes truncate at the horizon.

    Reward is minus the task's running cost; ``info['success']`` is set on the last step.
    A condition fixes the initial state, so ``reset``'s seed changes nothing but Gymnasium's own
    generator.
    """

    metadata = {"render_modes": []}

    def __init__(self, task: MujocoTask, condition: Condition) -> None:
        super().__init__()
        self.task = task
        self.condition = condition
        self._batch = MujocoBatch(task, [condition])
        model = self._batch.models[0]
        lo = model.actuator_ctrlrange[:, 0].astype(np.float32)
        hi = model.actuator_ctrlrange[:, 1].astype(np.float32)
        self.action_space = gym.spaces.Box(lo, hi, dtype=np.float32)
        # finite bounds: past |1e6| the simulation has blown up and the episode has failed
        self.observation_space = gym.spaces.Box(-_STATE_LIMIT, _STATE_LIMIT, shape=(task.state_dim,), dtype=np.float64)
        self._t = 0
        self._rescale: tuple[np.ndarray, np.ndarray] | None = None  # normalised action -> torque

    def normalize_actions(self) -> None:
        """Act in [-1, 1] from now on: -1 and 1 are the actuators' control limits."""
        lo, hi = self.action_space.low.astype(np.float64), self.action_space.high.astype(np.float64)
        self._rescale = ((hi + lo) / 2, (hi - lo) / 2)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=lo.shape, dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._t = 0
        obs = self._batch.reset()[0]
        return obs.astype(np.float64), {}

    def step(self, action):
        before = float(self._batch.returns[0])
        action = np.asarray(action, dtype=np.float64)
        if self._rescale is not None:
            centre, half = self._rescale
            action = centre + half * action  # the batch clips to the control limits
        obs = self._batch.step(action[None, :])[0]
        self._t += 1
        reward = float(self._batch.returns[0]) - before
        failed = bool(self._batch._failure[0])
        truncated = self._t >= self.task.horizon
        info: dict[str, Any] = {"failure": self._batch._failure[0]}
        if truncated or failed:
            info["success"] = bool(self._batch.outcome().success[0])
        return obs.astype(np.float64), float(reward), failed, truncated, info
