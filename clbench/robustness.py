"""``clbench evaluate RUN_DIR --perturb KEY=VALUE``: does what a method kept survive a changed world?

A finished run's checkpoints are evaluated again, on the same test sets with the same protocol,
under perturbed dynamics or sensing, and beside them, in the same call, without the perturbation
(the control arm, which must equal the run's own ``matrix.csv``: a difference is then the
perturbation, not run-to-run spread).  The model perturbations scale a copy of each evaluation
model; sensing and acting perturbations sit between the simulation and the method:

- ``mass``: link masses and inertias times s (1 = none);
- ``damping``: joint damping times s (1 = none);
- ``friction``: contact friction (sliding, torsional, rolling; geoms and explicit pairs) times s;
- ``gain``: actuator gear times s, so every applied force or torque (1 = none);
- ``obs_noise``: Gaussian noise of this std added to each real observation entry, in the
  observation's own units, seeded per run, row and task (0 = none), the task probe included;
- ``action_delay``: the action applied at step t is the one the method chose at t - k, zero
  before that (0 = none).

Outputs go to ``RUN_DIR/robustness/<perturbation>/`` (never over the run's files):
``matrix.csv``, ``grids.csv`` and ``taskid.csv`` of the perturbed arm, ``control_matrix.csv`` and
``control_grids.csv`` of the control arm, and ``robustness.json`` (written last).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from clbench.errors import ClbenchError, did_you_mean


@dataclass(frozen=True)
class Perturbation:
    neutral: float
    low: float
    high: float
    help: str
    integer: bool = False


PERTURBATIONS: dict[str, Perturbation] = {
    "mass": Perturbation(1.0, 0.1, 10.0, "link masses and inertias times s"),
    "damping": Perturbation(1.0, 0.0, 100.0, "joint damping times s"),
    "friction": Perturbation(1.0, 0.0, 100.0, "contact friction times s"),
    "gain": Perturbation(1.0, 0.0, 10.0, "actuator gear (applied forces and torques) times s"),
    "obs_noise": Perturbation(0.0, 0.0, 10.0, "std of Gaussian noise on each observation entry"),
    "action_delay": Perturbation(0, 0, 100, "control steps between choosing an action and applying it", integer=True),
}
_MODEL_KEYS = ("mass", "damping", "friction", "gain")


def parse_perturbations(items: list[str]) -> dict[str, float]:
    """``KEY=VALUE`` strings -> values, each key known, numeric and in range (one-line errors)."""
    if not items:
        raise ClbenchError(f"evaluate needs at least one --perturb KEY=VALUE (keys: {', '.join(PERTURBATIONS)})")
    out: dict[str, float] = {}
    for item in items:
        key, eq, raw = item.partition("=")
        key = key.strip()
        if not eq:
            raise ClbenchError(f"--perturb wants KEY=VALUE, got {item!r}")
        if key not in PERTURBATIONS:
            raise ClbenchError(f"unknown perturbation {key!r}{did_you_mean(key, PERTURBATIONS)}; known: {', '.join(PERTURBATIONS)}")
        if key in out:
            raise ClbenchError(f"--perturb {key} given twice")
        spec = PERTURBATIONS[key]
        try:
            value = float(raw)
        except ValueError:
            raise ClbenchError(f"--perturb {key} wants a number, got {raw!r}") from None
        if not math.isfinite(value) or not spec.low <= value <= spec.high or (spec.integer and value != int(value)):
            kind = "an integer" if spec.integer else "a number"
            raise ClbenchError(f"--perturb {key} must be {kind} in [{spec.low:g}, {spec.high:g}], got {raw!r}")
        out[key] = int(value) if spec.integer else value
    return out


def slug(perturb: dict[str, float]) -> str:
    return ",".join(f"{k}={v:g}" for k, v in sorted(perturb.items()))


def perturb_model(model: Any, perturb: dict[str, float]) -> Any:
    """A copy of an ``MjModel`` with the model perturbations applied (a neutral one changes nothing)."""
    m = copy.copy(model)
    s = perturb.get("mass", 1.0)
    if s != 1.0:
        m.body_mass[:] *= s
        m.body_inertia[:] *= s
    if perturb.get("damping", 1.0) != 1.0:
        m.dof_damping[:] *= perturb["damping"]
    if perturb.get("friction", 1.0) != 1.0:
        m.geom_friction[:] *= perturb["friction"]
        m.pair_friction[:] *= perturb["friction"]
    if perturb.get("gain", 1.0) != 1.0:
        m.actuator_gear[:, 0] *= perturb["gain"]
    return m


def perturbed_task(task: Any, perturb: dict[str, float]) -> Any:
    """The task with every evaluation model perturbed: a copy whose class overrides ``model_for``
    (batches build their models through it)."""
    if not any(perturb.get(k, PERTURBATIONS[k].neutral) != PERTURBATIONS[k].neutral for k in _MODEL_KEYS):
        return task
    from clbench.tasks.base import MujocoTask

    if not isinstance(task, MujocoTask):
        raise ClbenchError(f"task {task.name} has no MuJoCo model clbench can perturb (--perturb {', '.join(_MODEL_KEYS)})")
    base = type(task)

    def model_for(self: Any, condition: Any) -> Any:
        return perturb_model(base.model_for(self, condition), perturb)

    twin = copy.copy(task)
    twin.__class__ = type(f"Perturbed{base.__name__}", (base,), {"model_for": model_for, "__module__": base.__module__})
    return twin


class _Sensing:
    """The method behind noisy observations and a delayed actuator, for one evaluation row."""

    def __init__(self, method: Any, perturb: dict[str, float], rng: np.random.Generator, real_dims: list[int]) -> None:
        self.method, self.rng, self.real_dims = method, rng, real_dims
        self.noise = float(perturb.get("obs_noise", 0.0))
        self.delay = int(perturb.get("action_delay", 0))
        self._queue: list[np.ndarray] = []
        self._task = 0

    def follow(self, task_index: int) -> None:
        """The protocol's call before it evaluates a task: the noise covers that task's real dims."""
        self._task = task_index

    def _noisy(self, obs: np.ndarray, dims: int) -> np.ndarray:
        if not self.noise:
            return obs
        out = np.array(obs, dtype=np.float64)
        out[..., :dims] += self.noise * self.rng.standard_normal(out[..., :dims].shape)
        return out

    def infer_task(self, probe: np.ndarray, candidates: list[int]) -> int | None:
        return self.method.infer_task(self._noisy(probe, self.real_dims[self._task]), candidates)

    def act_at(self, obs: np.ndarray, task_id: int, t: int) -> np.ndarray:
        if t == 0:
            self._queue = []
        action = np.asarray(self.method.act_at(self._noisy(obs, self.real_dims[self._task]), task_id, t), dtype=np.float64)
        if not self.delay:
            return action
        self._queue.append(action)
        return self._queue.pop(0) if len(self._queue) > self.delay else np.zeros_like(action)


def _frames(run: Any, rows: list[int], results: Any) -> tuple[Any, Any]:
    import pandas as pd

    matrix = pd.DataFrame(np.asarray(results.rows, dtype=float), columns=run.task_names)
    matrix.insert(0, "after", ["init" if r < 0 else run.task_names[r] for r in rows])
    return matrix, pd.DataFrame(results.grid)


def _existing(out: Path, perturb: dict[str, float], rows: list[str], force: bool) -> bool:
    """Whether ``out`` already holds this evaluation (verified); refuses another one in its place
    unless ``force``."""
    from clbench import integrity

    if not (out / "robustness.json").exists() or force:
        return False
    integrity.verify_manifest(out, ("robustness.json",))
    import json

    done = json.loads((out / "robustness.json").read_text())
    if done.get("perturbation") == perturb and done.get("rows") == rows:
        return True
    raise ClbenchError(f"{out} holds the evaluation of rows {', '.join(done.get('rows') or [])}; "
                       "pass --force to replace it")


def evaluate(run_dir: str | Path, perturb: dict[str, float], after_task: int | None = None,
             message: Callable[[str], None] = lambda text: None, force: bool = False) -> Path:
    """Evaluate a finished run's rows (every one, or the one after ``after_task``) with and
    without ``perturb``; returns the output directory (an evaluation already there is reused)."""
    import pandas as pd

    from clbench import integrity, protocol, runs, seeding
    from clbench.atomic import write_csv, write_json

    run_dir = Path(run_dir)
    if not runs.is_finished(run_dir):
        raise ClbenchError(f"{run_dir} is not a finished clbench run (no {runs.METRICS})")
    integrity.verify_finished(run_dir)
    run = protocol.resolve_run_dir(run_dir)
    n = len(run.tasks)
    if after_task is not None and not 0 <= after_task < n:
        raise ClbenchError(f"--after-task must be in 0..{n - 1} for this {n}-task run, got {after_task}")
    rows = [after_task] if after_task is not None else list(range(-1, n))
    out = run_dir / "robustness" / slug(perturb)
    if _existing(out, perturb, ["init" if r < 0 else run.task_names[r] for r in rows], force):
        message(f"{out} already holds this evaluation (verified); reusing it")
        return out
    runs.check_writable(out)  # a read-only run dir fails here, not after the evaluation
    twin = copy.copy(run)
    twin.tasks = [perturbed_task(t, perturb) for t in run.tasks]
    twin.sims = {}
    control, perturbed = protocol.EvaluationRecords(), protocol.EvaluationRecords()
    real_dims = [t.state_dim for t in run.tasks]
    with seeding.deterministic_torch():  # the run's own numerics, so the control arm can equal it
        for i in rows:
            method = protocol.build_method(run) if i < 0 else protocol.load_method_of(run, i)
            protocol.evaluate_row(run, method, i, control)
            rng = np.random.default_rng([run.request.seed, i + 1, 7])  # the noise of this row, the same every call
            sensing = _Sensing(method, perturb, rng, real_dims)
            protocol.evaluate_row(twin, sensing, i, perturbed, on_task=sensing.follow)
            message(f"after {'init' if i < 0 else run.task_names[i]}: control {np.mean(control.rows[-1]):.3f}, "
                    f"perturbed {np.mean(perturbed.rows[-1]):.3f}")
    out.mkdir(parents=True, exist_ok=True)
    matrix, grids = _frames(run, rows, perturbed)
    c_matrix, c_grids = _frames(run, rows, control)
    write_csv(out / "matrix.csv", matrix)
    write_csv(out / "grids.csv", grids)
    write_csv(out / "taskid.csv", pd.DataFrame(perturbed.taskid, columns=["after_task", "eval_task", "true_id", "inferred_id", "counted"]))
    write_csv(out / "control_matrix.csv", c_matrix)
    write_csv(out / "control_grids.csv", c_grids)
    own = (run_dir / "matrix.csv").read_text().splitlines()  # the same writer: equal rows are equal lines
    reproduced = (out / "control_matrix.csv").read_text().splitlines() == [own[0], *(own[r + 2] for r in rows)]
    if not reproduced:
        message(f"warning: the control arm differs from {run_dir / 'matrix.csv'} (other numerical kernels?)")
    write_json(out / "robustness.json", {
        "perturbation": perturb, "rows": ["init" if r < 0 else run.task_names[r] for r in rows],
        "control_average": float(np.mean(control.rows[-1])), "perturbed_average": float(np.mean(perturbed.rows[-1])),
        "control_per_task": [float(v) for v in control.rows[-1]], "perturbed_per_task": [float(v) for v in perturbed.rows[-1]],
        "control_equals_run": reproduced, "versions": runs.versions(),
    })
    integrity.write_manifest(out)
    return out
