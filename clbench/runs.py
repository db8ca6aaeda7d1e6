"""Run directories: where a run lives, what makes a folder one of ours, and the files in it.

A run dir is ``<out>/<sequence>/<method>/seed<k>-<confighash>/``.  ``config.json`` (with
``"clbench_run": true``) is written first, so a folder without it is not ours and is never
written into.  ``metrics.json`` marks a run whose outputs were written; ``manifest.json``
(``clbench.integrity``), written after everything else, is what makes those outputs trusted.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import tempfile
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from clbench.errors import ClbenchError

CONFIG = "config.json"
METRICS = "metrics.json"
VERSIONS = "versions.json"
TEACHERS = "teachers.json"  # each task's dataset: SHA-256, source, quality (outside the hashed config)
CHECKPOINTS = "checkpoints"

_VERSIONED = ("clbench", "mujoco", "torch", "numpy", "gymnasium", "pandas", "metaworld", "robosuite", "rerun-sdk", "stable-baselines3")


def sequence_slug(tasks: list[str]) -> str:
    """Folder and leaderboard name of a sequence: commas become dashes, '@' stays readable."""
    return "-".join(tasks).replace("@", "_")


def run_dir(out: Path, sequence: str, method: str, seed: int, config_hash: str) -> Path:
    return out / sequence / method / f"seed{seed}-{config_hash}"


def check_writable(out: Path) -> None:
    """Refuse an ``--out`` we could not write to, before anything is created."""
    probe = out
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise ClbenchError(f"--out {out} is not a directory ({probe} is a file)")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ClbenchError(f"--out {out} is not writable")
    try:  # permission bits do not tell a read-only file system (or a full disk): try it
        fd, name = tempfile.mkstemp(prefix=".clbench-write-check-", dir=probe)
        os.close(fd)
        os.unlink(name)
    except OSError as exc:
        raise ClbenchError(f"--out {out} is not writable ({exc.strerror or type(exc).__name__})") from None


def is_run_dir(path: Path) -> bool:
    try:
        return bool(json.loads((path / CONFIG).read_text()).get("clbench_run"))
    except (OSError, ValueError, AttributeError):
        return False


def is_finished(path: Path) -> bool:
    return (path / METRICS).exists()


def prepare(path: Path, *, resume: bool, force: bool) -> None:
    """Check that the run may go into ``path``; raises before touching anything."""
    if not path.exists():
        return
    if not path.is_dir() or (any(path.iterdir()) and not is_run_dir(path)):
        raise ClbenchError(f"{path} exists and is not a clbench run directory; refusing to write into it")
    if force or resume:
        return
    if is_finished(path):
        raise ClbenchError(f"{path} holds a finished run; pass --resume to reuse it or --force to redo it")
    if is_run_dir(path):
        raise ClbenchError(f"{path} holds an unfinished run; pass --resume to continue it or --force to restart it")


def clear(path: Path) -> None:
    """Remove a previous run's outputs (``--force``), keeping the folder."""
    import shutil

    for child in path.iterdir():
        if child.is_dir():
            shutil.rmtree(child)
        else:
            child.unlink()


def versions() -> dict[str, Any]:
    out: dict[str, Any] = {"python": platform.python_version()}
    for name in _VERSIONED:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    out["git_commit"] = git_commit()
    out["git_modified"] = git_modified()
    from clbench import blas

    out["blas"] = blas.configuration()
    return out


def _git(*args: str) -> str | None:
    """A git command's output in the package's own folder; None outside a checkout."""
    here = Path(__file__).resolve().parent
    try:
        res = subprocess.run(["git", "-C", str(here), *args], capture_output=True, text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return res.stdout if res.returncode == 0 else None


def git_commit() -> str | None:
    out = _git("rev-parse", "HEAD")
    return out.strip() or None if out is not None else None


def git_modified() -> bool | None:
    """Whether the package's source differs from that commit (a run made by uncommitted code
    must not be credited to the commit); None outside a checkout."""
    out = _git("status", "--porcelain", "--untracked-files=no", "--", ".")
    return bool(out.strip()) if out is not None else None
