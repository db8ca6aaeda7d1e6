"""Figures of a run dir (matplotlib, headless): success grids, the R matrix, training curves."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from clbench.atomic import atomic_write_bytes


def save(fig: Any, path: Path) -> None:
    """A figure as PNG at 100 dpi, written atomically (the run's figures and the leaderboard page's)."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    atomic_write_bytes(path, buf.getvalue())


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _legend_outside(ax) -> None:
    """The legend to the right of the axes, where it covers no data."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7, frameon=False, borderaxespad=0.0)


def grid_figure(grid: pd.DataFrame, after: str, task: str, labels: dict[str, str] | None = None,
                training: list[dict[str, float]] | None = None):
    """Success of every test condition of ``task`` in row ``after``, placed by its parameters
    (axes named by ``labels``, the task's ``condition_labels``), with the ``training``
    conditions' parameters marked."""
    plt = _pyplot()
    labels = labels or {}
    rows = grid[(grid["after_task"] == after) & (grid["eval_task"] == task)]
    cond_cols = [c for c in rows.columns if c.startswith("cond_") and rows[c].notna().all()]
    fig, ax = plt.subplots(figsize=(5.4, 3.8))
    x = rows[cond_cols[0]].to_numpy() if cond_cols else rows["point"].to_numpy()
    y = rows[cond_cols[1]].to_numpy() if len(cond_cols) > 1 else np.zeros(len(rows))
    ok = rows["success"].astype(bool).to_numpy()
    ax.scatter(x[ok], y[ok], c="tab:green", marker="o", s=40, label="success")
    ax.scatter(x[~ok], y[~ok], c="tab:red", marker="x", s=40, label="failure")
    if training and cond_cols:
        keys = [c[5:] for c in cond_cols[:2]]
        tx = [c.get(keys[0], np.nan) for c in training]
        ty = [c.get(keys[1], 0.0) for c in training] if len(keys) > 1 else [0.0] * len(training)
        ax.scatter(tx, ty, facecolors="none", edgecolors="black", marker="s", s=140, linewidths=1.5,
                   label="training condition")
    xname = cond_cols[0][5:] if cond_cols else "point"
    ax.set_xlabel(labels.get(xname, xname) if cond_cols else "test condition")
    ax.set_ylabel(labels.get(cond_cols[1][5:], cond_cols[1][5:]) if len(cond_cols) > 1 else "")
    ax.set_title(f"{task} after learning {after}: success {ok.mean():.2f}", fontsize=9)
    _legend_outside(ax)
    fig.tight_layout()
    return fig


def matrix_figure(R: np.ndarray, names: list[str]):
    """R with its values; rows are the evaluations after each task (init first), columns the tasks."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(1.6 + 1.1 * len(names), 1.6 + 0.9 * (len(names) + 1)))
    im = ax.imshow(R, vmin=0, vmax=1, cmap="viridis")
    ax.set_xticks(range(len(names)), names, rotation=30, ha="right")
    ax.set_yticks(range(len(names) + 1), ["init", *names])
    ax.set_xlabel("evaluated task j")
    ax.set_ylabel("after learning task i")
    ax.set_title("R[i][j]: success rate", fontsize=9)
    for i in range(R.shape[0]):
        for j in range(R.shape[1]):
            ax.text(j, i, f"{R[i, j]:.2f}", ha="center", va="center", color="white" if R[i, j] < 0.6 else "black", fontsize=8)
    fig.colorbar(im, ax=ax, fraction=0.046, label="success rate")
    fig.text(0.01, 0.01, "forgetting F_j = R[j][j] - R[last][j]; the init row is before any learning", fontsize=6)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    return fig


def curves_figure(curves: pd.DataFrame):
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    losses = curves[curves["name"].str.contains("loss") & (curves["value"] > 0)]
    for (task, name), rows in losses.groupby(["task", "name"], sort=False):
        ax.plot(rows["step"], rows["value"], label=f"{task} {name}")
    ax.set_yscale("log")
    ax.set_xlabel("epoch of the task's training")
    ax.set_ylabel("training loss (log scale)")
    ax.set_title("training curves", fontsize=9)
    _legend_outside(ax)
    fig.tight_layout()
    return fig


def write_figures(run_dir: Path, tasks: list[Any] | None = None) -> list[Path]:
    """All figures of a finished run dir into ``figures/``; returns the files written.  With the
    run's ``tasks`` the grids name their axes with units and mark the training conditions."""
    plt = _pyplot()
    run_dir = Path(run_dir)
    out = run_dir / "figures"
    matrix = pd.read_csv(run_dir / "matrix.csv")
    names = list(matrix.columns[1:])
    written = []
    fig = matrix_figure(matrix[names].to_numpy(float), names)
    save(fig, out / "matrix.png")
    plt.close(fig)
    written.append(out / "matrix.png")
    grid = pd.read_csv(run_dir / "grids.csv", keep_default_na=False, na_values=[""])
    last = names[-1]
    by_name = {t.name: t for t in tasks or ()}
    for task in names:
        known = by_name.get(task)
        fig = grid_figure(grid, last, task, known.condition_labels if known else None,
                          [dict(c.params) for c in known.train_conditions()] if known else None)
        path = out / f"grid-after-{last}-{task}.png".replace("@", "_")
        save(fig, path)
        plt.close(fig)
        written.append(path)
    curves = pd.read_csv(run_dir / "curves.csv")
    if len(curves):
        fig = curves_figure(curves)
        save(fig, out / "curves.png")
        plt.close(fig)
        written.append(out / "curves.png")
    return written
