"""The continual-learning loop: learn tasks in order, evaluate every task after each.

``resolve`` turns a request into a fully validated run (every name, key and value checked)
without touching the disk, so bad input never leaves a partial run dir.  ``execute`` then runs
it: row ``init`` first, then for each task ``learn`` and a full evaluation, with a checkpoint
after each task.  Randomness comes from generators derived from the run seed alone at fixed
points (run start, each task start; ``seeding``), never from global random state, so a run
resumed from a checkpoint ends byte-identical to an unbroken one, whatever ran before it in
the process and whether its teacher data was generated or cached.
"""

from __future__ import annotations

import dataclasses
import io
import pickle
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from clbench import config as cfg
from clbench import data as datamod
from clbench import metrics, runs, seeding, teachers
from clbench.atomic import atomic_write_bytes, atomic_write_text
from clbench.errors import ClbenchError
from clbench.evaluation import Evaluation, probe, rollout
from clbench.methods.base import LearnContext, Method, SequenceSpec
from clbench.registry import METHODS, expand_sequence, make_task
from clbench.tasks.base import Task

CHECKPOINT_FORMAT = 1


@dataclass
class RunRequest:
    method: str
    seq: str
    seed: int = 0
    out: Path = Path("runs")
    overrides: list[str] = field(default_factory=list)
    task_aware: bool = False
    resume: bool = False
    force: bool = False
    record: bool = False  # recording.rrd and figures/*.png (on by default from the CLI)


@dataclass
class ResolvedRun:
    request: RunRequest
    task_names: list[str]
    tasks: list[Task]
    method_cls: type[Method]
    method_config: Any
    method_configs: list[Any]  # per task, with key@task values applied
    teacher_configs: list[Any]
    protocol: cfg.ProtocolConfig
    spec: SequenceSpec
    config: dict[str, Any]
    config_hash: str
    path: Path
    sims: dict[tuple[int, str], Any] = field(default_factory=dict)  # reused evaluation batches


class Reporter:
    """Progress callbacks; the CLI shows them with rich, tests and sweeps stay silent."""

    def task_started(self, index: int, name: str, n_tasks: int) -> None: ...
    def progress(self, done: int, total: int) -> None: ...
    def task_finished(self, index: int, name: str, row: list[float], seconds: float) -> None: ...
    def message(self, text: str) -> None: ...


def resolve(req: RunRequest) -> ResolvedRun:
    """Validate a request completely, with no side effects."""
    if isinstance(req.seed, bool) or not isinstance(req.seed, int) or req.seed < 0:
        raise ClbenchError(f"seed must be a non-negative integer, got {req.seed!r}")
    names = expand_sequence(req.seq)
    method_cls = METHODS.get(req.method)
    overrides = cfg.parse_overrides(req.overrides)
    cfg.check_scopes(overrides, names)

    where = f"method {req.method}"
    method_config = cfg.apply(method_cls.Config(), overrides, "method", None, where)
    method_configs = []
    for n in names:
        # paper values that differ per task (PGPL: 150 epochs on the door) sit under the user's
        # global --set values, which sit under the user's KEY@TASK values
        family = n.split("@")[0]
        paper = method_cls.task_defaults.get(n, method_cls.task_defaults.get(family, {}))
        per_task = dataclasses.replace(method_cls.Config(), **paper)
        per_task = cfg.apply(per_task, overrides, "method", None, where)
        method_configs.append(cfg.apply(per_task, overrides, "method", n, where))
        method_cls.check_config(method_configs[-1], n)

    tasks: list[Task] = []
    teacher_configs: list[Any] = []
    from clbench.registry import TASKS

    for name in names:
        task_cls = TASKS.get(name)
        task_config = cfg.apply(task_cls.Config(), overrides, "task", name, f"task {name}")
        task = make_task(name, task_config)
        missing = sorted(set(method_cls.needs) - set(task.provides))
        if missing:
            raise ClbenchError(f"method {req.method!r} needs {', '.join(missing)}, which task {name!r} does not provide")
        tasks.append(task)
        teacher = task.teacher_config() if "teacher_data" in task.provides else None
        if teacher is not None:
            teacher = cfg.apply(teacher, overrides, "teacher", name, f"teacher of {name}")
        elif any(o.namespace == "teacher" for o in overrides):
            raise ClbenchError(f"--set teacher.*: task {name!r} has no teacher")
        teacher_configs.append(teacher)
    protocol = cfg.apply(cfg.ProtocolConfig(), overrides, "protocol", None, "protocol")

    spec = SequenceSpec(
        tasks=tuple(names),
        state_dim=max(t.state_dim for t in tasks),
        action_dim=max(t.action_dim for t in tasks),
        state_dims=tuple(t.state_dim for t in tasks),
        action_dims=tuple(t.action_dim for t in tasks),
    )
    config = {
        "clbench_run": True,
        "method": req.method,
        "upper_bound": bool(method_cls.upper_bound),
        "sequence": names,
        "seed": req.seed,
        "task_aware": req.task_aware,
        "method_config": {n: cfg.to_jsonable(c) for n, c in zip(names, method_configs)},
        "tasks": {t.name: t.fingerprint() for t in tasks},
        "teachers": {n: (cfg.to_jsonable(c) if c is not None else None) for n, c in zip(names, teacher_configs)},
        "protocol": cfg.to_jsonable(protocol),
        "overrides": list(req.overrides),
    }
    hashed = {k: v for k, v in config.items() if k not in ("seed", "overrides")}
    config_hash = datamod.canonical_hash(hashed, 10)
    config["config_hash"] = config_hash
    path = runs.run_dir(Path(req.out), runs.sequence_slug(names), req.method, req.seed, config_hash)
    runs.check_writable(Path(req.out))
    runs.prepare(path, resume=req.resume, force=req.force)
    return ResolvedRun(req, names, tasks, method_cls, method_config, method_configs, teacher_configs, protocol, spec, config, config_hash, path)


# --------------------------------------------------------------------------------------------
def resolve_teachers(run: ResolvedRun, message: Callable[[str], None]) -> list[teachers.Resolved | None]:
    """Every task's teacher dataset (shipped, cached or generated behind the gate), or None
    where the method needs none; done before anything of the run is written."""
    if "teacher_data" not in run.method_cls.needs:
        return [None] * len(run.tasks)
    return [teachers.resolve(t, c, message, run.protocol.teachers) if c is not None else None
            for t, c in zip(run.tasks, run.teacher_configs)]


@dataclass
class _Results:
    rows: list[list[float]] = field(default_factory=list)  # R, init row first
    grid: list[dict[str, Any]] = field(default_factory=list)
    taskid: list[dict[str, Any]] = field(default_factory=list)
    curves: list[dict[str, Any]] = field(default_factory=list)
    timing: list[dict[str, Any]] = field(default_factory=list)


def _evaluate_all(run: ResolvedRun, method: Method, after: int, results: _Results) -> list[float]:
    """Row ``after`` (-1 = init) of R, with grid and task-id records."""
    row = []
    after_name = "init" if after < 0 else run.task_names[after]
    for j, task in enumerate(run.tasks):
        inferred = -1
        if run.request.task_aware or after < 0:
            task_id = j if run.request.task_aware else 0
        else:
            candidates = list(range(after + 1))
            p = probe(task, run.protocol.probe_rollouts, run.protocol.probe_steps, run.spec.state_dim)
            guess = method.infer_task(p, candidates)
            inferred = -1 if guess is None else int(guess)
            task_id = inferred if guess is not None else after
            results.taskid.append(
                {"after_task": after_name, "eval_task": task.name, "true_id": j, "inferred_id": inferred, "counted": j <= after}
            )
        conditions, sim = _eval_batch(run, j)
        ev = rollout(method, task, task_id, conditions, run.spec.state_dim, sim=sim)
        row.append(ev.success_rate)
        results.grid.extend(_grid_records(after_name, task.name, ev))
    results.rows.append(row)
    return row


def _eval_batch(run: ResolvedRun, j: int) -> tuple[list[Any], Any]:
    """Task j's evaluation conditions and their batch, built once per run and reused."""
    task = run.tasks[j]
    conditions = task.test_conditions() if run.protocol.eval_set == "test" else task.validation_conditions()
    if not conditions:
        raise ClbenchError(f"task {task.name} has no {run.protocol.eval_set} conditions")
    conditions = conditions[: run.protocol.eval_limit] if run.protocol.eval_limit else conditions
    key = (j, run.protocol.eval_set)
    if key not in run.sims:
        run.sims[key] = task.batch(conditions)
    return conditions, run.sims[key]


def _grid_records(after_name: str, task_name: str, ev: Evaluation) -> list[dict[str, Any]]:
    out = []
    o = ev.outcome
    for k, cond in enumerate(ev.conditions):
        rec: dict[str, Any] = {"after_task": after_name, "eval_task": task_name, "point": k}
        rec.update(cond.as_columns())
        rec.update(success=bool(o.success[k]), score=float(o.score[k]), **{"return": float(o.ret[k])}, failure=o.failure[k])
        rec.update({name: float(v[k]) for name, v in o.extras.items()})
        out.append(rec)
    return out


# -- checkpoints --------------------------------------------------------------------------------
def _checkpoint_path(run: ResolvedRun, index: int) -> Path:
    return run.path / runs.CHECKPOINTS / f"after-task-{index}.pt"


def save_checkpoint(run: ResolvedRun, index: int, method: Method, results: _Results) -> None:
    payload = {
        "format": CHECKPOINT_FORMAT,
        "config_hash": run.config_hash,
        "task_index": index,
        "method": method.state_dict(),
        "results": dataclasses.asdict(results),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(_checkpoint_path(run, index), buf.getvalue())


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint, loaded safely (tensors and plain containers only)."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise ClbenchError(f"checkpoint {path} refused: it is not a plain-data checkpoint ({str(exc).splitlines()[0]})") from None
    except Exception as exc:  # truncated zip, bad magic, ...
        raise ClbenchError(f"checkpoint {path} is corrupted or truncated ({type(exc).__name__}); delete it or rerun with --force") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT or "method" not in payload:
        raise ClbenchError(f"checkpoint {path} is not a clbench checkpoint of format {CHECKPOINT_FORMAT}")
    return payload


def _latest_checkpoint(run: ResolvedRun) -> tuple[int, dict[str, Any]] | None:
    for index in range(len(run.tasks) - 1, -1, -1):
        path = _checkpoint_path(run, index)
        if path.exists():
            payload = load_checkpoint(path)
            if payload.get("config_hash") != run.config_hash or payload.get("task_index") != index:
                raise ClbenchError(f"checkpoint {path} belongs to another run configuration")
            return index, payload
    return None


# -- the loop -------------------------------------------------------------------------------------
@dataclass
class RunResult:
    path: Path
    R: np.ndarray
    metrics: dict[str, Any]
    task_names: list[str]
    resumed_from: int | None


def execute(run: ResolvedRun, reporter: Reporter | None = None) -> RunResult:
    reporter = reporter or Reporter()
    req = run.request
    if req.resume and runs.is_finished(run.path):
        return _finished_result(run)

    torch.set_num_threads(1)
    # torch.use_deterministic_algorithms(True) would also import the compiler (1.5 s, measured)
    # only to set its flag; clbench never compiles, so set the ATen switch alone.
    torch._C._set_deterministic_algorithms(True)
    log_lines: list[str] = []

    def message(text: str) -> None:
        log_lines.append(f"[{time.strftime('%Y-%m-%d %H:%M:%S')}] {text}")
        reporter.message(text)

    datasets = resolve_teachers(run, message)  # before anything is written: a failing teacher leaves no run dir
    if req.force and run.path.exists():
        runs.clear(run.path)
    method = run.method_cls(run.method_config, run.spec, seeding.run_streams(req.seed))
    results = _Results()
    start = 0
    resumed_from = None
    latest = _latest_checkpoint(run) if req.resume and run.path.exists() else None
    if latest is not None:
        index, payload = latest
        method.load_state_dict(payload["method"])
        results = _Results(**payload["results"])
        start, resumed_from = index + 1, index
        message(f"resumed after task {index} ({run.task_names[index]})")
    else:
        run.path.mkdir(parents=True, exist_ok=True)
        runs.write_json(run.path / runs.CONFIG, run.config)
        runs.write_json(run.path / "versions.json", runs.versions())
        runs.write_json(run.path / runs.TEACHERS, {t.name: (d.record() if d is not None else None) for t, d in zip(run.tasks, datasets)})
        message(f"run {req.method} on {','.join(run.task_names)} seed {req.seed} -> {run.path}")
        t0 = time.perf_counter()
        _evaluate_all(run, method, -1, results)
        results.timing.append({"phase": "eval", "after_task": "init", "seconds": time.perf_counter() - t0})

    for i in range(start, len(run.tasks)):
        task = run.tasks[i]
        reporter.task_started(i, task.name, len(run.tasks))
        message(f"learning task {i} ({task.name})")
        streams = seeding.task_streams(req.seed, i)

        def log(name: str, value: float, step: int, _task: str = task.name) -> None:
            results.curves.append({"task": _task, "name": name, "step": int(step), "value": float(value)})

        def evaluate_now(task_index: int, head: int, _i: int = i) -> float:
            """Success on a task's evaluation set with the method as it is now (for curves)."""
            conds, sim = _eval_batch(run, task_index)
            return rollout(method, run.tasks[task_index], head, conds, run.spec.state_dim, sim=sim).success_rate

        ctx = LearnContext(
            task=task,
            task_index=i,
            config=run.method_configs[i],
            rng=streams.numpy,
            torch_rng=streams.torch,
            spec=run.spec,
            teacher_data=lambda _d=datasets[i]: _d.dataset if _d is not None else _no_teacher(),
            log=log,
            progress=reporter.progress,
            evaluate=evaluate_now,
            tasks=tuple(run.tasks),
        )
        t0 = time.perf_counter()
        method.learn(ctx)
        t1 = time.perf_counter()
        row = _evaluate_all(run, method, i, results)
        t2 = time.perf_counter()
        results.timing.append({"phase": "learn", "after_task": task.name, "seconds": t1 - t0})
        results.timing.append({"phase": "eval", "after_task": task.name, "seconds": t2 - t1})
        save_checkpoint(run, i, method, results)
        message(f"after {task.name}: " + ", ".join(f"{n}={r:.3f}" for n, r in zip(run.task_names, row)))
        _write_log(run, log_lines)
        reporter.task_finished(i, task.name, row, t2 - t0)

    if req.record:
        from clbench.recording import write_recording

        write_recording(run, method, results, run.path / "recording.rrd")
    result = _write_outputs(run, results, resumed_from)
    if req.record:
        from clbench.figures import write_figures

        write_figures(run.path)
    message(f"finished: average success {result.metrics['average_success']:.3f}")
    _write_log(run, log_lines)
    return result


def _no_teacher() -> Any:
    raise ClbenchError("this method declared no need of teacher data (add 'teacher_data' to its needs)")


def _write_log(run: ResolvedRun, lines: list[str]) -> None:
    path = run.path / "log.txt"
    previous = path.read_text() if path.exists() else ""
    text = previous + "".join(line + "\n" for line in lines)
    lines.clear()
    atomic_write_text(path, text)


def _matrix_frame(R: np.ndarray, names: list[str]) -> pd.DataFrame:
    frame = pd.DataFrame(R, columns=names)
    frame.insert(0, "after", ["init", *names])
    return frame


def _write_outputs(run: ResolvedRun, results: _Results, resumed_from: int | None) -> RunResult:
    R = np.asarray(results.rows, dtype=float)
    counted = [r for r in results.taskid if r["counted"]]
    true_ids = np.array([r["true_id"] for r in counted], dtype=int)
    inferred = np.array([r["inferred_id"] for r in counted], dtype=int)
    has_inference = bool(counted) and bool(np.any(inferred >= 0))
    summary = metrics.summarize(R, true_ids if has_inference else None, inferred if has_inference else None)
    summary.update(
        method=run.request.method,
        sequence=run.task_names,
        seed=run.request.seed,
        config_hash=run.config_hash,
        task_aware=run.request.task_aware,
        upper_bound=bool(run.method_cls.upper_bound),
        setting="batch upper bound (not continual)" if run.method_cls.upper_bound else "continual",
        R=R.tolist(),
        conventions=metrics.conventions(),
    )
    runs.write_frame(run.path / "matrix.csv", _matrix_frame(R, run.task_names))
    runs.write_frame(run.path / "grids.csv", pd.DataFrame(results.grid))
    runs.write_frame(
        run.path / "taskid.csv",
        pd.DataFrame(results.taskid, columns=["after_task", "eval_task", "true_id", "inferred_id", "counted"]),
    )
    runs.write_frame(run.path / "curves.csv", pd.DataFrame(results.curves, columns=["task", "name", "step", "value"]))
    runs.write_json(run.path / "timing.json", {"phases": results.timing, "resumed_from": resumed_from})
    runs.write_json(run.path / runs.METRICS, summary)  # last: marks the run finished
    return RunResult(run.path, R, summary, run.task_names, resumed_from)


def _finished_result(run: ResolvedRun) -> RunResult:
    import json

    summary = json.loads((run.path / runs.METRICS).read_text())
    return RunResult(run.path, np.asarray(summary["R"], float), summary, run.task_names, None)


def run(method: str, seq: str, seed: int = 0, out: str | Path = "runs", overrides: list[str] | None = None, **kwargs: Any) -> RunResult:
    """Python API: resolve and execute one run (``clbench.run``)."""
    req = RunRequest(method=method, seq=seq, seed=seed, out=Path(out), overrides=list(overrides or []), **kwargs)
    return execute(resolve(req))
