"""Teacher datasets: arrays plus metadata, cached on disk under a content hash.

A dataset is keyed by everything that produced it (task fingerprint, teacher configuration,
format version, simulator version), so changing any of them regenerates it.  The arrays file
carries a SHA-256 in the metadata; a truncated or corrupted cache fails that check and is
regenerated with a one-line warning instead of being trusted.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clbench.atomic import atomic_write_bytes, write_json

FORMAT_VERSION = 1
_ARRAYS = ("states", "actions", "condition", "success")


@dataclass
class TeacherDataset:
    """Trajectories of a teacher on a task's training conditions, stored unpadded.

    states (N, T, state_dim) are the observations the actions were taken at; actions
    (N, T, action_dim) are the labels (the teacher's noise-free feedback action at the visited
    state); condition (N,) indexes ``task.train_conditions()``; success (N,) is the closed-loop
    success of each (noisy) trajectory.  Failed trajectories are kept and flagged.
    """

    states: np.ndarray
    actions: np.ndarray
    condition: np.ndarray
    success: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def n_pairs(self) -> int:
        return int(self.states.shape[0] * self.states.shape[1])

    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Flattened (state, action) pairs, shapes (N*T, state_dim) and (N*T, action_dim)."""
        s, a = self.states, self.actions
        return s.reshape(-1, s.shape[-1]), a.reshape(-1, a.shape[-1])

    def to_bytes(self, compressed: bool = False) -> bytes:
        """The arrays as an ``.npz`` archive (zip-deflated for the shipped datasets)."""
        buf = io.BytesIO()
        (np.savez_compressed if compressed else np.savez)(buf, **{k: getattr(self, k) for k in _ARRAYS})
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, raw: bytes, metadata: dict[str, Any]) -> TeacherDataset:
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            arrays = {k: np.array(z[k]) for k in _ARRAYS}
        return cls(**arrays, metadata=metadata)


def cache_root() -> Path:
    """``$CLBENCH_CACHE`` or the user cache dir; never inside the repository."""
    env = os.environ.get("CLBENCH_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "clbench"


def canonical_hash(obj: Any, length: int = 16) -> str:
    """A short stable hash of a JSON-able object (sorted keys, no whitespace)."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:length]


def dataset_key(task_fingerprint: dict[str, Any], teacher: dict[str, Any]) -> str:
    import mujoco

    return canonical_hash(
        {
            "format": FORMAT_VERSION,
            "task": task_fingerprint,
            "teacher": teacher,
            "mujoco": mujoco.__version__,
        }
    )


def _paths(key: str, task_name: str) -> tuple[Path, Path]:
    folder = cache_root() / "teachers" / task_name.replace("/", "_")
    return folder / f"{key}.npz", folder / f"{key}.json"


def load_cached(key: str, task_name: str) -> TeacherDataset | None:
    """The cached dataset, or None when absent; a damaged cache warns and returns None."""
    arrays_path, meta_path = _paths(key, task_name)
    if not arrays_path.exists() and not meta_path.exists():
        return None
    try:
        metadata = json.loads(meta_path.read_text())
        if not isinstance(metadata, dict):
            raise ValueError(f"its metadata is a JSON {type(metadata).__name__}, not an object")
        raw = arrays_path.read_bytes()
        if hashlib.sha256(raw).hexdigest() != metadata.get("sha256"):
            raise ValueError("content hash mismatch")
        return TeacherDataset.from_bytes(raw, metadata)
    except Exception as exc:  # whatever a damaged file raises (OSError, BadZipFile, KeyError, ...)
        warnings.warn(
            f"teacher cache for {task_name} ({arrays_path.name}) is damaged ({type(exc).__name__}: {exc}); regenerating",
            stacklevel=2,
        )
        _remove(arrays_path, meta_path)
        return None


def _remove(*paths: Path) -> None:
    """Clear a damaged cache entry, whatever took its place (a file or a directory)."""
    for path in paths:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


def store(key: str, task_name: str, dataset: TeacherDataset) -> None:
    arrays_path, meta_path = _paths(key, task_name)
    raw = dataset.to_bytes()
    dataset.metadata["sha256"] = hashlib.sha256(raw).hexdigest()
    dataset.metadata["key"] = key
    atomic_write_bytes(arrays_path, raw)
    write_json(meta_path, dataset.metadata)


def get_or_create(
    key: str, task_name: str, make: Callable[[], TeacherDataset]
) -> tuple[TeacherDataset, bool]:
    """The dataset under ``key``, generated by ``make`` if missing or damaged; (dataset, hit)."""
    cached = load_cached(key, task_name)
    if cached is not None:
        return cached, True
    dataset = make()
    store(key, task_name, dataset)
    return dataset, False
