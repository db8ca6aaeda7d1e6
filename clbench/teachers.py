"""The teacher datasets a run learns from: shipped with the package, else cached, else made.

A task's dataset is keyed by everything that produced it (``data.dataset_key``).  Resolution:
1. the **shipped** canonical dataset (``clbench/datasets/<task>.npz`` with its manifest
   ``<task>.json``) when its key equals the requested one: every machine learns from the same
   bytes.  A shipped file that fails its SHA-256 or structure check is an error;
2. else the user cache (``data.cache_root()``; a damaged entry is regenerated with a warning);
3. else the teacher is run now, behind a **quality gate**: per training condition the noisy
   success of the dataset's rollouts must reach the task's threshold (``Task.teacher_gate``:
   0.9 at every condition for the paper tasks); below it the teacher retries with its next
   seed, up to ``MAX_ATTEMPTS`` seeds, then stops with one line naming the condition.

``protocol.teachers=regenerated`` skips step 1 (a run on data made on this machine); so does
``clbench teacher --regenerate``, which rebuilds into the cache and compares with the shipped
dataset.  ``ship`` writes a dataset and its manifest into the package.
"""

from __future__ import annotations

import hashlib
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from clbench import config as cfg
from clbench import data as datamod
from clbench.atomic import atomic_write_bytes, write_json
from clbench.errors import ClbenchError
from clbench.tasks.base import Task

SHIPPED = Path(__file__).resolve().parent / "datasets"
MAX_ATTEMPTS = 3  # teacher seeds tried before the gate gives up


@dataclass(frozen=True)
class Resolved:
    """A dataset with where it came from (``shipped``, ``cache`` or ``generated``)."""

    dataset: datamod.TeacherDataset
    source: str
    key: str

    def record(self) -> dict[str, Any]:
        """What ``teachers.json`` and the leaderboard keep of it."""
        meta = self.dataset.metadata
        return {
            "sha256": meta.get("sha256"),
            "key": self.key,
            "source": self.source,
            "shipped": self.source == "shipped",
            "teacher_seed": meta.get("seed"),
            "success_per_condition": success_per_condition(self.dataset),
            "nominal_success_per_condition": meta.get("nominal_success_per_condition"),
        }


def key_for(task: Task, teacher_config: Any) -> str:
    version = getattr(sys.modules[type(teacher_config).__module__], "TEACHER_VERSION", None)
    return datamod.dataset_key(
        task.fingerprint(),
        {"config": cfg.to_jsonable(teacher_config), "class": type(teacher_config).__qualname__, "version": version},
    )


def success_per_condition(dataset: datamod.TeacherDataset) -> list[float]:
    """Noisy success of the dataset's rollouts per training condition (index order)."""
    n = int(dataset.condition.max()) + 1 if dataset.condition.size else 0
    return [float(np.mean(dataset.success[dataset.condition == k])) for k in range(n)]


def check_structure(dataset: datamod.TeacherDataset, task: Task) -> None:
    """Raise ValueError saying what does not fit the task (shapes, dims, indices, values)."""
    s, a, c, ok = dataset.states, dataset.actions, dataset.condition, dataset.success
    if s.ndim != 3 or a.ndim != 3 or c.ndim != 1 or ok.ndim != 1:
        raise ValueError(f"array ranks {s.ndim}, {a.ndim}, {c.ndim}, {ok.ndim} (want 3, 3, 1, 1)")
    if not (s.shape[0] == a.shape[0] == c.shape[0] == ok.shape[0]) or s.shape[1] != a.shape[1]:
        raise ValueError(f"shapes {s.shape}, {a.shape}, {c.shape}, {ok.shape} do not agree")
    if s.shape[2] != task.state_dim or a.shape[2] != task.action_dim:
        raise ValueError(f"dims {s.shape[2]}/{a.shape[2]}, task {task.name} has {task.state_dim}/{task.action_dim}")
    n_cond = len(task.train_conditions())
    if c.size == 0 or not np.issubdtype(c.dtype, np.integer) or c.min() < 0 or c.max() >= n_cond:
        raise ValueError(f"condition indices outside 0..{n_cond - 1}")
    if ok.dtype != bool or not (np.all(np.isfinite(s)) and np.all(np.isfinite(a))):
        raise ValueError("success flags are not boolean or states/actions are not finite")


# -- shipped datasets ----------------------------------------------------------------------------
def _shipped_paths(task_name: str) -> tuple[Path, Path]:
    stem = task_name.replace("/", "_").replace("@", "_")
    return SHIPPED / f"{stem}.npz", SHIPPED / f"{stem}.json"


def shipped_manifest(task_name: str) -> dict[str, Any] | None:
    """The shipped manifest of a task, or None if the package ships none."""
    _, manifest_path = _shipped_paths(task_name)
    if not manifest_path.exists():
        return None
    try:
        manifest = json.loads(manifest_path.read_text())
        if not isinstance(manifest, dict) or not isinstance(manifest.get("key"), str):
            raise ValueError("no key")
        return manifest
    except (OSError, ValueError) as exc:
        raise ClbenchError(f"shipped teacher manifest {manifest_path} is damaged ({exc}); reinstall clbench") from None


def load_shipped(task: Task, manifest: dict[str, Any]) -> datamod.TeacherDataset:
    """The shipped dataset, checked against its manifest's SHA-256 and the task's structure."""
    arrays_path, manifest_path = _shipped_paths(task.name)
    try:
        raw = arrays_path.read_bytes()
        if hashlib.sha256(raw).hexdigest() != manifest.get("sha256"):
            raise ValueError("SHA-256 differs from the manifest")
        dataset = datamod.TeacherDataset.from_bytes(raw, manifest)
        check_structure(dataset, task)
    except Exception as exc:  # whatever a damaged file raises (OSError, BadZipFile, KeyError, ...)
        raise ClbenchError(f"shipped teacher dataset {arrays_path} is damaged ({type(exc).__name__}: {exc}); "
                           "reinstall clbench") from None
    return dataset


# -- the teacher of a task ------------------------------------------------------------------------
def config_for(task: Task) -> Any:
    """The task's default teacher configuration: its own teacher's (``Task.TeacherConfig``) or
    the trajectory-optimisation teachers' (``clbench.control.teacher``), with the task's
    ``teacher_defaults``."""
    if "teacher_data" not in task.provides:
        raise ClbenchError(f"task {task.name!r} has no teacher")
    if task.TeacherConfig is not None:
        base = task.TeacherConfig()
    else:
        from clbench.control.teacher import TeacherConfig

        base = TeacherConfig()
    return cfg.with_values(base, task.teacher_defaults())


def generate(task: Task, teacher_config: Any, seed: int) -> datamod.TeacherDataset:
    """One teacher dataset of ``task`` at this teacher seed, not cached."""
    if task.TeacherConfig is not None:
        return task.generate_teacher(teacher_config, seed)
    from clbench.control import teacher

    return teacher.generate(task, teacher_config, seed)


# -- generation behind the gate --------------------------------------------------------------------
def generate_gated(task: Task, teacher_config: Any, message: Callable[[str], None] = print) -> datamod.TeacherDataset:
    """The task's teacher from its configured seed on, until a dataset passes the task's gate."""
    threshold, per = task.teacher_gate()
    if getattr(teacher_config, "min_success", None) is not None:  # a config's own gate (tiny test budgets)
        threshold = float(teacher_config.min_success)
    first = int(getattr(teacher_config, "seed", 0))
    attempts = []
    for seed in range(first, first + MAX_ATTEMPTS):
        message(f"generating teacher data for {task.name} (teacher seed {seed})")
        dataset = generate(task, teacher_config, seed)
        check_structure(dataset, task)
        success = success_per_condition(dataset)
        attempts.append({"seed": seed, "success_per_condition": success})
        message(f"teacher {task.name} seed {seed}: noisy success per condition " + " ".join(f"{v:.2f}" for v in success))
        values = success if per == "condition" else [float(np.mean(dataset.success))]
        if min(values) >= threshold:
            dataset.metadata.update(gate={"threshold": threshold, "per": per, "attempts": attempts})
            return dataset
    worst = int(np.argmin(success)) if per == "condition" else None
    where = (f"condition {worst} ({task.train_conditions()[worst].params})" if worst is not None else "the dataset")
    raise ClbenchError(f"teacher of {task.name}: {where} reached noisy success {min(values):.2f} < {threshold} "
                       f"with teacher seeds {first}-{first + MAX_ATTEMPTS - 1}; see `clbench teacher --task {task.name}`")


def resolve(task: Task, teacher_config: Any, message: Callable[[str], None] = print, source: str = "shipped") -> Resolved:
    """The dataset a run of ``task`` learns from (see the module docstring)."""
    key = key_for(task, teacher_config)
    manifest = shipped_manifest(task.name)
    if source == "shipped" and manifest is not None and manifest["key"] == key:
        return Resolved(load_shipped(task, manifest), "shipped", key)
    dataset, hit = datamod.get_or_create(key, task.name, lambda: generate_gated(task, teacher_config, message))
    if hit:
        try:
            check_structure(dataset, task)
        except ValueError as exc:
            message(f"warning: teacher cache for {task.name} does not fit the task ({exc}); regenerating")
            dataset = generate_gated(task, teacher_config, message)
            datamod.store(key, task.name, dataset)
            hit = False
    if manifest is not None:
        why = "protocol.teachers=regenerated" if source != "shipped" else "its teacher or task config differs from the shipped dataset's"
        message(f"warning: {task.name}: teacher data from this machine ({'cache' if hit else 'generated'}), not the shipped dataset: {why}")
    return Resolved(dataset, "cache" if hit else "generated", key)


def teacher_dataset(task: Task, teacher_config: Any, message: Callable[[str], None] = print) -> datamod.TeacherDataset:
    """The dataset alone (scripts and benchmarks)."""
    return resolve(task, teacher_config, message).dataset


def ship(task: Task, teacher_config: Any, message: Callable[[str], None] = print) -> Path:
    """Make the task's dataset behind the gate and write it with its manifest into the package."""
    from clbench import blas
    from clbench.version import __version__

    key = key_for(task, teacher_config)
    dataset = generate_gated(task, teacher_config, message)
    raw = dataset.to_bytes(compressed=True)
    meta = dict(dataset.metadata)
    meta.update(
        key=key, sha256=hashlib.sha256(raw).hexdigest(), task_name=task.name,
        success_per_condition=success_per_condition(dataset),
        made_by={"clbench": __version__, "blas": blas.configuration()},
    )
    arrays_path, manifest_path = _shipped_paths(task.name)
    atomic_write_bytes(arrays_path, raw)
    write_json(manifest_path, meta)
    return arrays_path
