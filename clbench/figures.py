"""Figures of a run dir (matplotlib, headless): success grids, the R matrix, training curves."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from clbench.atomic import atomic_write_bytes


def _save(fig, path: Path) -> None:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    atomic_write_bytes(path, buf.getvalue())


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def grid_figure(grid: pd.DataFrame, after: str, task: str):
    """Success of every test condition of ``task`` in row ``after``, placed by its parameters."""
    plt = _pyplot()
    rows = grid[(grid["after_task"] == after) & (grid["eval_task"] == task)]
    cond_cols = [c for c in rows.columns if c.startswith("cond_") and rows[c].notna().all()]
    fig, ax = plt.subplots(figsize=(4.2, 3.8))
    x = rows[cond_cols[0]].to_numpy() if cond_cols else rows["point"].to_numpy()
    y = rows[cond_cols[1]].to_numpy() if len(cond_cols) > 1 else np.zeros(len(rows))
    ok = rows["success"].astype(bool).to_numpy()
    ax.scatter(x[ok], y[ok], c="tab:green", marker="o", s=60, label="success")
    ax.scatter(x[~ok], y[~ok], c="tab:red", marker="x", s=60, label="failure")
    ax.set_xlabel(cond_cols[0][5:] if cond_cols else "point")
    ax.set_ylabel(cond_cols[1][5:] if len(cond_cols) > 1 else "")
    ax.set_title(f"{task} after {after}: {ok.mean():.2f}")
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    return fig


def matrix_figure(R: np.ndarray, names: list[str]):
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(1.2 + 1.1 * len(names), 1.0 + 0.9 * (len(names) + 1)))
    im = ax.imshow(R, vmin=0, vmax=1, cmap="viridis")
    ax.set_xticks(range(len(names)), names, rotation=30, ha="right")
    ax.set_yticks(range(len(names) + 1), ["init", *names])
    ax.set_xlabel("evaluated task")
    ax.set_ylabel("after learning")
    for i in range(R.shape[0]):
        for j in range(R.shape[1]):
            ax.text(j, i, f"{R[i, j]:.2f}", ha="center", va="center", color="white" if R[i, j] < 0.6 else "black", fontsize=8)
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    return fig


def curves_figure(curves: pd.DataFrame):
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    losses = curves[curves["name"].str.contains("loss") & (curves["value"] > 0)]
    for (task, name), rows in losses.groupby(["task", "name"], sort=False):
        ax.plot(rows["step"], rows["value"], label=f"{task} {name}")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def write_figures(run_dir: Path) -> list[Path]:
    """All figures of a finished run dir into ``figures/``; returns the files written."""
    plt = _pyplot()
    run_dir = Path(run_dir)
    out = run_dir / "figures"
    matrix = pd.read_csv(run_dir / "matrix.csv")
    names = list(matrix.columns[1:])
    written = []
    fig = matrix_figure(matrix[names].to_numpy(float), names)
    _save(fig, out / "matrix.png")
    plt.close(fig)
    written.append(out / "matrix.png")
    grid = pd.read_csv(run_dir / "grids.csv", keep_default_na=False, na_values=[""])
    last = names[-1]
    for task in names:
        fig = grid_figure(grid, last, task)
        path = out / f"grid-after-{last}-{task}.png".replace("@", "_")
        _save(fig, path)
        plt.close(fig)
        written.append(path)
    curves = pd.read_csv(run_dir / "curves.csv")
    if len(curves):
        fig = curves_figure(curves)
        _save(fig, out / "curves.png")
        plt.close(fig)
        written.append(out / "curves.png")
    return written
