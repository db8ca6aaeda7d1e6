"""What clbench checks before it trusts a file it wrote earlier.

A finished run directory carries ``manifest.json``, written after everything else: the SHA-256
of each of its files.  ``verify_finished`` refuses, in one line, a run whose files were edited,
deleted, truncated or added to its list since, and then re-derives the success matrix from
``grids.csv`` and the metrics from that matrix, so a published number is what the episodes
say, never what an edited summary says.  The ``robustness/<perturbation>/`` folders of
``clbench evaluate`` are written after the run and carry manifests of their own.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from clbench.atomic import write_json
from clbench.errors import ClbenchError

MANIFEST = "manifest.json"
FORMAT = 1
_OWN_MANIFESTS = ("robustness",)  # subfolders written later, each with its own manifest
_REQUIRED = ("config.json", "versions.json", "teachers.json", "metrics.json", "matrix.csv", "grids.csv", "taskid.csv",
             "timing.json")


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _listed(folder: Path) -> list[str]:
    """The files a manifest of ``folder`` covers: every regular file below it but the manifest,
    temporary files of an atomic write (hidden names) and the folders with manifests of their own."""
    out = []
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder)
        if not path.is_file() or rel.parts[0] in _OWN_MANIFESTS or any(p.startswith(".") for p in rel.parts):
            continue
        if rel.as_posix() != MANIFEST:
            out.append(rel.as_posix())
    return out


def write_manifest(folder: Path) -> None:
    """Hash every file of ``folder`` into its manifest (the folder's last write)."""
    folder = Path(folder)
    write_json(folder / MANIFEST, {"format": FORMAT, "files": {name: sha256_file(folder / name) for name in _listed(folder)}})


def verify_manifest(folder: Path, required: tuple[str, ...] = ()) -> list[str]:
    """Every file the manifest lists is present with its hash, and every ``required`` file is
    listed (else one line naming the first file that differs); returns the listed names."""
    folder = Path(folder)
    where = folder / MANIFEST
    try:
        manifest = json.loads(where.read_text())
        files = manifest["files"]
        if manifest.get("format") != FORMAT or not isinstance(files, dict):
            raise ValueError("not a manifest")
    except FileNotFoundError:
        raise ClbenchError(f"{folder} has no {MANIFEST} (made by an older clbench, or cut short): "
                           "rerun with --resume to rebuild it from the checkpoints") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ClbenchError(f"{where} is damaged ({type(exc).__name__}); rerun with --resume to rebuild it") from None
    for name in required:
        if name not in files:
            raise ClbenchError(f"{where} does not list {name}; rerun with --resume to rebuild it")
    for name, digest in files.items():
        path = folder / name
        if not path.is_file():
            raise ClbenchError(f"{path} is missing since the run finished; rerun with --resume to rebuild it")
        if sha256_file(path) != digest:
            raise ClbenchError(f"{path} was changed since the run finished (its SHA-256 is not the manifest's); "
                               "rerun with --resume to rebuild it")
    return list(files)


def _close(a: Any, b: Any) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return bool(np.allclose(np.asarray(a, float), np.asarray(b, float), rtol=0.0, atol=1e-9, equal_nan=True))


def verify_finished(folder: Path) -> dict[str, Any]:
    """A finished run's ``metrics.json`` after checking it against the manifest and against what
    its ``grids.csv`` and ``matrix.csv`` say; one line naming the disagreement otherwise."""
    import pandas as pd

    from clbench import metrics

    folder = Path(folder)
    listed = verify_manifest(folder, _REQUIRED)
    try:
        summary = json.loads((folder / "metrics.json").read_text())
        config = json.loads((folder / "config.json").read_text())
        names = list(summary["sequence"])
        R = np.asarray(summary["R"], float)
        grid = pd.read_csv(folder / "grids.csv", usecols=["after_task", "eval_task", "success"])
        matrix = pd.read_csv(folder / "matrix.csv")
    except (OSError, ValueError, KeyError, TypeError, pd.errors.ParserError) as exc:
        raise ClbenchError(f"{folder} has a file that does not read ({type(exc).__name__}: {exc})") from None
    unlisted = [f"checkpoints/after-task-{i}.pt" for i in range(len(names)) if f"checkpoints/after-task-{i}.pt" not in listed]
    if unlisted:
        raise ClbenchError(f"{folder / MANIFEST} does not list {unlisted[0]}; rerun with --resume to rebuild it")
    if R.shape != (len(names) + 1, len(names)):
        raise ClbenchError(f"{folder / 'metrics.json'}: R has shape {R.shape}, not ({len(names) + 1}, {len(names)})")
    for key in ("method", "seed", "config_hash", "task_aware"):
        if config.get(key) != summary.get(key):
            raise ClbenchError(f"{folder}: config.json and metrics.json disagree on {key} "
                               f"({config.get(key)!r} vs {summary.get(key)!r})")
    if list(config.get("sequence", [])) != names:
        raise ClbenchError(f"{folder}: config.json and metrics.json disagree on the sequence")
    rates = grid.assign(success=grid["success"].astype(str).str.lower().eq("true")) \
        .groupby(["after_task", "eval_task"], sort=False)["success"].mean()
    for i, after in enumerate(["init", *names]):
        for j, task in enumerate(names):
            if (after, task) not in rates.index:
                raise ClbenchError(f"{folder / 'grids.csv'} has no episodes of {task} after {after}")
            if abs(float(rates[(after, task)]) - R[i, j]) > 1e-9:
                raise ClbenchError(f"{folder}: R[{after}][{task}] is {R[i, j]:.6g} in metrics.json but "
                                   f"{float(rates[(after, task)]):.6g} in grids.csv")
    if list(matrix.columns) != ["after", *names] or not _close(matrix[names].to_numpy(float), R):
        raise ClbenchError(f"{folder / 'matrix.csv'} does not hold the R of metrics.json")
    derived = metrics.summarize(R)
    for key in ("average_success", *(m.name for m in metrics.METRICS), "final_success_per_task", "forgetting_per_task",
                "forward_transfer_per_task"):
        if not _close(summary.get(key), derived[key]):
            raise ClbenchError(f"{folder / 'metrics.json'}: {key} is {summary.get(key)!r}, but its R gives {derived[key]!r}")
    return summary
