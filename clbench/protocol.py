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
import json
import pickle
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from clbench import config as cfg
from clbench import data as datamod
from clbench import integrity, metrics, runs, seeding, teachers
from clbench.atomic import atomic_write_bytes, atomic_write_text, write_csv, write_json
from clbench.errors import ClbenchError
from clbench.evaluation import Evaluation, probe, rollout
from clbench.methods.base import LearnContext, Method, SequenceSpec
from clbench.registry import METHODS, expand_sequence, make_task, plugins_behind
from clbench.tasks.base import Task
from clbench.tasks.view import TaskView

CHECKPOINT_FORMAT = 2  # 2: the run's identity and its start files' hashes
START_FILES = (runs.CONFIG, runs.VERSIONS, runs.TEACHERS)
MAX_SEED = 2**63  # torch generators take 64-bit seeds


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
    method_configs: list[Any]  # per task, with key@task values applied: the only configs a method gets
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
    run = _resolve_config(req)
    runs.check_writable(Path(req.out))
    runs.prepare(run.path, resume=req.resume, force=req.force)
    return run


def _resolve_config(req: RunRequest) -> ResolvedRun:
    """The run a request describes, every name, key and value checked; touches no file."""
    if isinstance(req.seed, bool) or not isinstance(req.seed, int) or not 0 <= req.seed < MAX_SEED:
        raise ClbenchError(f"seed must be a non-negative integer below 2**63, got {req.seed!r}")
    names = expand_sequence(req.seq)
    method_cls = METHODS.get(req.method)
    if method_cls.needs_task_identity and not req.task_aware:
        raise ClbenchError(f"method {req.method!r} needs the true task identity to act: run it with --task-aware")
    overrides = cfg.parse_overrides(req.overrides)
    cfg.check_scopes(overrides, names)

    where = f"method {req.method}"
    method_configs = []
    for n in names:
        # paper values that differ per task (PGPL: 150 epochs on the door) sit under the user's
        # global --set values, which sit under the user's KEY@TASK values
        family = n.split("@")[0]
        paper = method_cls.task_defaults.get(n, method_cls.task_defaults.get(family, {}))
        per_task = dataclasses.replace(method_cls.Config(), **paper)
        per_task = cfg.apply(per_task, overrides, "method", None, where)
        method_configs.append(cfg.apply(per_task, overrides, "method", n, where))
    _check_build_keys(method_cls, req.method, names, method_configs)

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
        teacher = teachers.config_for(task) if "teacher_data" in task.provides else None
        if teacher is not None:
            teacher = cfg.apply(teacher, overrides, "teacher", name, f"teacher of {name}")
        elif any(o.namespace == "teacher" for o in overrides):
            raise ClbenchError(f"--set teacher.*: task {name!r} has no teacher")
        teacher_configs.append(teacher)
    for method_config, task in zip(method_configs, tasks):  # on the tasks as configured, as the method sees them
        method_cls.check_config(method_config, TaskView(task))
    protocol = cfg.apply(cfg.ProtocolConfig(), overrides, "protocol", None, "protocol")
    # an empty evaluation set, or probe set (the task-inference probe starts from test
    # conditions), must fail here, before anything is written
    for which in dict.fromkeys((protocol.eval_set, *(() if req.task_aware else ("test",)))):
        for task in tasks:
            if not _conditions(task, which):
                raise ClbenchError(f"task {task.name} has no {which} conditions")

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
    return ResolvedRun(req, names, tasks, method_cls, method_configs, teacher_configs, protocol, spec, config, config_hash, path)


def _conditions(task: Task, which: str) -> list[Any]:
    """A task's ``test`` or ``validation`` conditions."""
    return task.test_conditions() if which == "test" else task.validation_conditions()


def _check_build_keys(method_cls: type[Method], method: str, names: list[str], configs: list[Any]) -> None:
    """A key the method reads once, at build, must not differ between the run's tasks."""
    for key in method_cls.build_keys:
        values = [getattr(c, key) for c in configs]
        if any(v != values[0] for v in values[1:]):
            where = ", ".join(f"{n}: {v!r}" for n, v in zip(names, values))
            raise ClbenchError(f"method {method}: {key} is fixed when the method is built and must be the same for "
                               f"every task of a run ({where})")


# --------------------------------------------------------------------------------------------
def resolve_teachers(run: ResolvedRun, message: Callable[[str], None]) -> list[teachers.Resolved | None]:
    """Every task's teacher dataset (shipped, cached or generated behind the gate), or None
    where the method needs none; done before anything of the run is written."""
    if "teacher_data" not in run.method_cls.needs:
        return [None] * len(run.tasks)
    return [teachers.resolve(t, c, message, run.protocol.teachers) if c is not None else None
            for t, c in zip(run.tasks, run.teacher_configs)]


@dataclass
class EvaluationRecords:
    rows: list[list[float]] = field(default_factory=list)  # R, init row first
    grid: list[dict[str, Any]] = field(default_factory=list)
    taskid: list[dict[str, Any]] = field(default_factory=list)
    curves: list[dict[str, Any]] = field(default_factory=list)
    timing: list[dict[str, Any]] = field(default_factory=list)


def evaluate_row(run: ResolvedRun, method: Method, after: int, results: EvaluationRecords,
                 on_task: Callable[[int], None] | None = None) -> list[float]:
    """Row ``after`` (-1 = init) of R, with grid and task-id records (``on_task(j)`` before task
    j is evaluated: the robustness evaluation's sensing wrapper follows the evaluated task)."""
    row = []
    after_name = "init" if after < 0 else run.task_names[after]
    for j, task in enumerate(run.tasks):
        if on_task is not None:
            on_task(j)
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


def _eval_conditions(run: ResolvedRun, j: int) -> list[Any]:
    """Task j's evaluation conditions (its test or validation set, ``eval_limit`` applied;
    ``resolve`` has checked that there are some)."""
    conditions = _conditions(run.tasks[j], run.protocol.eval_set)
    return conditions[: run.protocol.eval_limit] if run.protocol.eval_limit else conditions


def _eval_batch(run: ResolvedRun, j: int) -> tuple[list[Any], Any]:
    """Task j's evaluation conditions and their batch, built once per run and reused."""
    task = run.tasks[j]
    conditions = _eval_conditions(run, j)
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
def _checkpoint_path(run_dir: Path, index: int) -> Path:
    return run_dir / runs.CHECKPOINTS / f"after-task-{index}.pt"


def _identity(run: ResolvedRun) -> dict[str, Any]:
    """What a checkpoint must share with the run that loads it (the config hash leaves out the seed)."""
    return {"config_hash": run.config_hash, "seed": run.request.seed, "method_name": run.request.method,
            "sequence": list(run.task_names), "task_aware": run.request.task_aware}


def _start_files(run: ResolvedRun) -> dict[str, str | None]:
    """The SHA-256 of each file written when the run started (None: absent)."""
    return {name: integrity.sha256_file(run.path / name) if (run.path / name).is_file() else None for name in START_FILES}


def save_checkpoint(run: ResolvedRun, index: int, method: Method, results: EvaluationRecords) -> None:
    payload = {
        "format": CHECKPOINT_FORMAT,
        **_identity(run),
        "task_index": index,
        "start_files": _start_files(run),
        "method": method.state_dict(),
        "results": dataclasses.asdict(results),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(_checkpoint_path(run.path, index), buf.getvalue())


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint, loaded safely (tensors and plain containers only)."""
    try:
        with warnings.catch_warnings():  # torch warns about a foreign pickle before refusing it
            warnings.simplefilter("ignore")
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise ClbenchError(f"checkpoint {path} refused: it is not a plain-data checkpoint ({str(exc).splitlines()[0]})") from None
    except Exception as exc:  # truncated zip, bad magic, ...
        raise ClbenchError(f"checkpoint {path} is corrupted or truncated ({type(exc).__name__}); delete it or rerun with --force") from None
    if isinstance(payload, dict) and isinstance(payload.get("format"), int) and payload["format"] < CHECKPOINT_FORMAT:
        raise ClbenchError(f"checkpoint {path} was written by an older clbench (format {payload['format']}, now "
                           f"{CHECKPOINT_FORMAT}); rerun with --force")
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT or "method" not in payload:
        raise ClbenchError(f"checkpoint {path} is not a clbench checkpoint of format {CHECKPOINT_FORMAT}")
    return payload


def checkpoint_of(run: ResolvedRun, index: int) -> dict[str, Any]:
    """Checkpoint ``index`` of ``run``, refused in one line when it was written by another run
    (another seed, method, sequence or configuration) or for another task."""
    path = _checkpoint_path(run.path, index)
    payload = load_checkpoint(path)
    if payload.get("task_index") != index:
        raise ClbenchError(f"checkpoint {path} is the one after task {payload.get('task_index')!r}, not {index}")
    for key, value in _identity(run).items():
        if payload.get(key) != value:
            raise ClbenchError(f"checkpoint {path} belongs to another run ({key} {payload.get(key)!r}, this run's "
                               f"{value!r}); delete it or rerun with --force")
    return payload


def _latest_checkpoint(run: ResolvedRun) -> tuple[int, dict[str, Any]] | None:
    for index in range(len(run.tasks) - 1, -1, -1):
        if _checkpoint_path(run.path, index).exists():
            return index, checkpoint_of(run, index)
    return None


def _check_start_files(run: ResolvedRun, payload: dict[str, Any], datasets: list[teachers.Resolved | None]) -> None:
    """Before a run resumes: the files written at its start are as they were when its last
    checkpoint was written, and its teacher datasets are the ones ``teachers.json`` names."""
    stored = payload.get("start_files")
    now = _start_files(run)
    for name in START_FILES:
        if not isinstance(stored, dict) or stored.get(name) != now[name]:
            state = "is missing" if now[name] is None else "was changed"
            raise ClbenchError(f"{run.path / name} {state} since the run's last checkpoint; rerun with --force")
    named = json.loads((run.path / runs.TEACHERS).read_text())
    for task, d in zip(run.tasks, datasets):
        recorded = named.get(task.name)
        want = d.record()["sha256"] if d is not None else None
        if (recorded or {}).get("sha256") != want:
            raise ClbenchError(f"the teacher dataset of {task.name} resolved now (sha256 {want}) is not the one "
                               f"{run.path / runs.TEACHERS} names; rerun with --force")


# -- the loop -------------------------------------------------------------------------------------
@dataclass
class RunResult:
    path: Path
    R: np.ndarray
    metrics: dict[str, Any]
    task_names: list[str]
    resumed_from: int | None


def execute(run: ResolvedRun, reporter: Reporter | None = None) -> RunResult:
    """Run (or resume, or rebuild the outputs of) ``run``: torch deterministic on one thread
    while it runs, the process's settings put back after."""
    reporter = reporter or Reporter()
    damaged = None  # why a finished run's outputs are rebuilt, said once the checkpoint is checked
    if run.request.resume and runs.is_finished(run.path):
        finished, damaged = _finished_result(run)
        if finished is not None:
            return finished
    with seeding.deterministic_torch():
        return _execute(run, reporter, damaged)


def _execute(run: ResolvedRun, reporter: Reporter, damaged: str | None) -> RunResult:
    req = run.request
    log_lines: list[str] = []

    def message(text: str) -> None:
        log_lines.append(f"[{time.strftime('%Y-%m-%d %H:%M:%S')}] {text}")
        reporter.message(text)

    t_teacher = time.perf_counter()
    datasets = resolve_teachers(run, message)  # before anything is written: a failing teacher leaves no run dir
    teacher_seconds = time.perf_counter() - t_teacher
    if req.force and run.path.exists():
        runs.clear(run.path)
    method = build_method(run)
    results = EvaluationRecords()
    start = 0
    resumed_from = None
    latest = _latest_checkpoint(run) if req.resume and run.path.exists() else None
    if latest is not None:
        _check_start_files(run, latest[1], datasets)  # refused before any warning is printed
    if damaged is not None:
        message(f"warning: {damaged}: rebuilding the outputs from the last checkpoint")
    if latest is not None:
        index, payload = latest
        _load_state(method, payload, _checkpoint_path(run.path, index))
        results = _results_from(payload, _checkpoint_path(run.path, index))
        start, resumed_from = index + 1, index
        message(f"resumed after task {index} ({run.task_names[index]})")
    else:
        run.path.mkdir(parents=True, exist_ok=True)
        write_json(run.path / runs.CONFIG, run.config)
        write_json(run.path / runs.VERSIONS, {**runs.versions(), "plugins": plugins_behind(req.method, run.task_names)})
        write_json(run.path / runs.TEACHERS, {t.name: (d.record() if d is not None else None) for t, d in zip(run.tasks, datasets)})
        message(f"run {req.method} on {','.join(run.task_names)} seed {req.seed} -> {run.path}")
        t0 = time.perf_counter()
        evaluate_row(run, method, -1, results)
        results.timing.append({"phase": "eval", "after_task": "init", "seconds": time.perf_counter() - t0})

    results.timing.append({"phase": "teacher", "after_task": "start", "seconds": teacher_seconds})  # load or make
    views = tuple(TaskView(t) for t in run.tasks)
    for i in range(start, len(run.tasks)):
        task = run.tasks[i]
        reporter.task_started(i, task.name, len(run.tasks))
        message(f"learning task {i} ({task.name})")
        streams = seeding.task_streams(req.seed, i)

        def log(name: str, value: float, step: int, _task: str = task.name) -> None:
            results.curves.append({"task": _task, "name": name, "step": int(step), "value": float(value)})

        ctx = LearnContext(
            task=views[i],
            task_index=i,
            config=run.method_configs[i],
            rng=streams.numpy,
            torch_rng=streams.torch,
            spec=run.spec,
            teacher_data=lambda _d=datasets[i]: _d.dataset if _d is not None else _no_teacher(),
            log=log,
            progress=_progress_with_curves(run, method, i, reporter, log),
            tasks=views if run.method_cls.upper_bound else (),
        )
        t0 = time.perf_counter()
        method.learn(ctx)
        t1 = time.perf_counter()
        row = evaluate_row(run, method, i, results)
        t2 = time.perf_counter()
        results.timing.append({"phase": "learn", "after_task": task.name, "seconds": t1 - t0})
        results.timing.append({"phase": "eval", "after_task": task.name, "seconds": t2 - t1})
        message(f"after {task.name}: " + ", ".join(f"{n}={r:.3f}" for n, r in zip(run.task_names, row)))
        _write_log(run, log_lines)  # before the checkpoint: a task that counts as learned is in the log
        save_checkpoint(run, i, method, results)
        reporter.task_finished(i, task.name, row, t2 - t0)

    if req.record:
        from clbench.recording import write_recording

        write_recording(run, method, results, run.path / "recording.rrd")
    result = _write_outputs(run, results, resumed_from)
    if req.record:
        from clbench.figures import write_figures

        write_figures(run.path, run.tasks)
    message(f"finished: average success {result.metrics['average_success']:.3f}")
    _write_log(run, log_lines)
    integrity.write_manifest(run.path)  # the run's last write: what it finished with
    return result


def build_method(run: ResolvedRun) -> Method:
    """The run's method as built at run start (the first task's config, the run-start streams)."""
    return run.method_cls(run.method_configs[0], run.spec, seeding.run_streams(run.request.seed))


def _progress_with_curves(run: ResolvedRun, method: Method, i: int, reporter: Reporter,
                          log: Callable[[str, float, int], None]) -> Callable[[int, int], None]:
    """The progress callback of task i's learning.  With ``protocol.curve_every=N`` it also
    records a learning-curve point every N units and at the last one: each task learned so far,
    with its own task id, on the evaluation set (the PGPL paper's Figure 7).  The protocol does
    the rollouts; the method never sees their results."""
    every = run.protocol.curve_every
    recorded: set[int] = set()

    def progress(done: int, total: int) -> None:
        if every and done > 0 and done not in recorded and (done % every == 0 or done == total):
            recorded.add(done)
            for j in range(i + 1):
                conditions, sim = _eval_batch(run, j)
                ev = rollout(method, run.tasks[j], j, conditions, run.spec.state_dim, sim=sim)
                log(f"eval/success/{run.task_names[j]}", ev.success_rate, done)
        reporter.progress(done, total)

    return progress


def resolve_run_dir(run_dir: str | Path) -> ResolvedRun:
    """The resolved run behind an existing run directory (tasks configured as in the run),
    checked against its config hash; touches no file."""
    run_dir = Path(run_dir)
    try:
        config = json.loads((run_dir / runs.CONFIG).read_text())
        req = RunRequest(method=config["method"], seq=",".join(config["sequence"]), seed=int(config["seed"]),
                         out=run_dir, overrides=list(config["overrides"]), task_aware=bool(config["task_aware"]))
        stored_hash = str(config["config_hash"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ClbenchError(f"{run_dir / runs.CONFIG} is not a readable clbench run config ({type(exc).__name__}: {exc})") from None
    run = _resolve_config(req)
    if run.config_hash != stored_hash:
        raise ClbenchError(f"{run_dir} was made by another version of {req.method} or its tasks "
                           f"(config hash {stored_hash}, now {run.config_hash})")
    run.path = run_dir
    return run


def load_method(run_dir: str | Path, after_task: int | None = None) -> Method:
    """The method of a run as it was after task ``after_task`` (default: the last checkpoint),
    rebuilt from the run's ``config.json`` and loaded from its checkpoint."""
    return load_method_of(resolve_run_dir(run_dir), after_task)


def load_method_of(run: ResolvedRun, after_task: int | None = None) -> Method:
    """``load_method`` for a run already resolved."""
    if after_task is None:
        latest = _latest_checkpoint(run)
        if latest is None:
            raise ClbenchError(f"{run.path} has no checkpoint")
        after_task, payload = latest
    else:
        if not _checkpoint_path(run.path, after_task).exists():
            raise ClbenchError(f"{run.path} has no checkpoint after task {after_task}")
        payload = checkpoint_of(run, after_task)
    method = build_method(run)
    _load_state(method, payload, _checkpoint_path(run.path, after_task))
    return method


def _load_state(method: Method, payload: dict[str, Any], path: Path) -> None:
    """``method.load_state_dict`` on a checkpoint's state, a ClbenchError if it does not fit."""
    try:
        method.load_state_dict(payload["method"])
    except (KeyError, IndexError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
        first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
        raise ClbenchError(f"checkpoint {path} does not fit method {method.name!r} ({type(exc).__name__}: {first}); "
                           "delete it or rerun with --force") from None


def _results_from(payload: dict[str, Any], path: Path) -> EvaluationRecords:
    try:
        return EvaluationRecords(**payload["results"])
    except (KeyError, TypeError) as exc:
        raise ClbenchError(f"checkpoint {path} holds no valid results ({type(exc).__name__}: {exc}); "
                           "delete it or rerun with --force") from None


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


def _write_outputs(run: ResolvedRun, results: EvaluationRecords, resumed_from: int | None) -> RunResult:
    R = np.asarray(results.rows, dtype=float)
    counted = [r for r in results.taskid if r["counted"]]
    true_ids = np.array([r["true_id"] for r in counted], dtype=int)
    inferred = np.array([r["inferred_id"] for r in counted], dtype=int)
    has_inference = bool(counted) and bool(np.any(inferred >= 0))
    episodes = [len(_eval_conditions(run, j)) for j in range(len(run.tasks))]
    summary = metrics.summarize(R, true_ids if has_inference else None, inferred if has_inference else None, episodes)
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
    write_csv(run.path / "matrix.csv", _matrix_frame(R, run.task_names))
    write_csv(run.path / "grids.csv", pd.DataFrame(results.grid))
    write_csv(
        run.path / "taskid.csv",
        pd.DataFrame(results.taskid, columns=["after_task", "eval_task", "true_id", "inferred_id", "counted"]),
    )
    write_csv(run.path / "curves.csv", pd.DataFrame(results.curves, columns=["task", "name", "step", "value"]))
    write_json(run.path / "timing.json", {"phases": results.timing, "resumed_from": resumed_from})
    write_json(run.path / runs.METRICS, summary)  # last: marks the run finished
    return RunResult(run.path, R, summary, run.task_names, resumed_from)


def _finished_result(run: ResolvedRun) -> tuple[RunResult | None, str]:
    """The finished run's result, or None and why its files do not read as this run's."""
    try:
        summary = integrity.verify_finished(run.path)
    except ClbenchError as exc:
        return None, str(exc).split("; rerun")[0]
    if summary.get("config_hash") != run.config_hash or summary.get("seed") != run.request.seed:
        return None, f"{run.path / runs.METRICS} is another run's"
    return RunResult(run.path, np.asarray(summary["R"], float), summary, run.task_names, None), ""


def run(method: str, seq: str, seed: int = 0, out: str | Path = "runs", overrides: list[str] | None = None, **kwargs: Any) -> RunResult:
    """Python API: resolve and execute one run (``clbench.run``)."""
    req = RunRequest(method=method, seq=seq, seed=seed, out=Path(out), overrides=list(overrides or []), **kwargs)
    return execute(resolve(req))
