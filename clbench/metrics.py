"""Continual-learning metrics as pure functions of the success matrix (numpy only).

R has one row per evaluation point — row 0 is ``init`` (before any training) and row i+1 is
"after learning task i" — and one column per task.  Keeping the init row inside R means forward
transfer needs no side channel.  The conventions (the README's Metrics section) are echoed in
``conventions()`` so every metrics.json says which ones it used.

The 95 % interval of the average success A = mean_j p_j combines the tasks' Wilson intervals
(l_j, u_j) by MOVER (Newcombe 1998; Zou & Donner 2008): A - sqrt(sum_j (p_j - l_j)^2) / T and
A + sqrt(sum_j (u_j - p_j)^2) / T.  It is the interval of A itself, whatever the tasks' test-set
sizes (pooling every episode estimates another number when they differ), and it is closed form
and deterministic, stays in [0, 1], always contains A and is Wilson's for one task; where every
task's rate is 0 or 1 it is wider than the pooled interval, so it errs on the safe side.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np


def _check(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=float)
    if R.ndim != 2 or R.shape[0] != R.shape[1] + 1:
        raise ValueError(f"R must have shape (T+1, T) with the init row first, got {R.shape}")
    return R


def after(R: np.ndarray, i: int) -> np.ndarray:
    """Row "after learning task i" (0-based task index)."""
    return _check(R)[i + 1]


def average_success(R: np.ndarray) -> float:
    """A = mean_j R[after T-1][j]."""
    R = _check(R)
    return float(np.mean(R[-1]))


def forgetting_per_task(R: np.ndarray) -> np.ndarray:
    """F_j = R[after j][j] - R[after T-1][j] for j < T-1 (after-learning reference)."""
    R = _check(R)
    T = R.shape[1]
    return np.array([R[j + 1, j] - R[-1, j] for j in range(T - 1)])


def forgetting(R: np.ndarray) -> float | None:
    """Mean after-learning forgetting over j < T-1; None for a single task (nothing is
    learned after it, so there is nothing it could be forgotten by)."""
    f = forgetting_per_task(R)
    return float(np.mean(f)) if f.size else None


def max_forgetting_per_task(R: np.ndarray) -> np.ndarray:
    """Chaudhry et al. 2018 (RWalk, eq. 10): f_j = max_{l<T-1} R[after l][j] - R[after T-1][j]
    for j < T-1.  The max runs over every row after a task before the last one, rows before
    task j included (a task can be solved before it is learned); the init row is not a
    learning stage and does not count."""
    R = _check(R)
    T = R.shape[1]
    return np.array([np.max(R[1:T, j]) - R[-1, j] for j in range(T - 1)])


def max_forgetting(R: np.ndarray) -> float | None:
    f = max_forgetting_per_task(R)
    return float(np.mean(f)) if f.size else None


def backward_transfer(R: np.ndarray) -> float | None:
    """BWT = -mean_{j<T-1} F_j (GEM form): negative when tasks are forgotten; None for one task."""
    f = forgetting(R)
    return None if f is None else 0.0 - f + 0.0  # + 0.0 turns -0.0 into 0.0


def forward_transfer_per_task(R: np.ndarray) -> np.ndarray:
    """GEM forward transfer R[after j-1][j] - R[init][j] for j >= 1."""
    R = _check(R)
    T = R.shape[1]
    return np.array([R[j, j] - R[0, j] for j in range(1, T)])


def forward_transfer(R: np.ndarray) -> float | None:
    """Mean GEM forward transfer; None for a single task (no task comes after another)."""
    f = forward_transfer_per_task(R)
    return float(np.mean(f)) if f.size else None


def wilson_interval(successes: float, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The 95 % Wilson score interval of a success rate from n episodes (Wilson 1927): unlike
    the normal approximation it stays inside [0, 1] and is not empty at 0 or n successes."""
    if n <= 0:
        return float("nan"), float("nan")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def mover_mean(values: Sequence[float], lows: Sequence[float], highs: Sequence[float]) -> tuple[float, float]:
    """The interval of the mean of independent rates from each one's own interval, by MOVER
    (Newcombe 1998; Zou & Donner 2008): each end moves from the mean by the root sum of squares
    of the rates' distances to their own ends.  Rates outside their interval count as at its
    end, so the result always contains the mean; it stays in [0, 1] because it lies between
    the mean of the lows and the mean of the highs.  NaN if any end is NaN."""
    v, lo, hi = (np.asarray(x, float) for x in (values, lows, highs))
    if v.size == 0 or np.isnan(lo).any() or np.isnan(hi).any():
        return float("nan"), float("nan")
    mean = float(np.mean(v))
    below = float(np.sqrt(np.sum(np.clip(v - lo, 0.0, None) ** 2))) / v.size
    above = float(np.sqrt(np.sum(np.clip(hi - v, 0.0, None) ** 2))) / v.size
    return max(0.0, mean - below), min(1.0, mean + above)


def average_success_interval(rates: Sequence[float], episodes: Sequence[int]) -> tuple[float, float]:
    """The 95 % interval of the average success, the mean of per-task success rates each
    from ``episodes[j]`` test episodes: the tasks' Wilson intervals combined by ``mover_mean``."""
    p, n = np.asarray(rates, float), np.asarray(episodes, int)
    if p.shape != n.shape:
        raise ValueError(f"{p.size} rates but {n.size} episode counts")
    cells = [wilson_interval(float(np.rint(r * k)), int(k)) for r, k in zip(p, n)]
    return mover_mean(p, [c[0] for c in cells], [c[1] for c in cells])


def success_intervals(R: np.ndarray, episodes: list[int]) -> dict[str, object]:
    """95 % intervals of every success rate of a run: Wilson's for each R entry (task j from
    ``episodes[j]`` test episodes) and each task's final success, and for the average success
    ``average_success_interval``."""
    R = _check(R)
    n = np.asarray(episodes, int)
    wins = np.rint(R * n)  # a rate is a count of successes out of n
    cells = [[list(wilson_interval(wins[i, j], int(n[j]))) for j in range(R.shape[1])] for i in range(R.shape[0])]
    return {
        "episodes_per_task": n.tolist(),
        "R_wilson95": cells,
        "final_success_wilson95": cells[-1],
        "average_success_ci95": list(average_success_interval(R[-1], n.tolist())),
    }


def normalized_forward_transfer(auc_cl: np.ndarray, auc_ref: np.ndarray) -> float:
    """Continual World's form: mean_j (AUC_cl - AUC_ref) / (1 - AUC_ref); needs reference runs."""
    auc_cl, auc_ref = np.asarray(auc_cl, float), np.asarray(auc_ref, float)
    denom = 1.0 - auc_ref
    ft = np.where(denom > 0, (auc_cl - auc_ref) / np.where(denom > 0, denom, 1.0), 0.0)
    return float(np.mean(ft))


def confusion_matrix(true_ids: np.ndarray, inferred_ids: np.ndarray, n_tasks: int) -> np.ndarray:
    """C[t][p] = how often true task t was inferred as p; an unknown inference (-1) is dropped."""
    C = np.zeros((n_tasks, n_tasks), dtype=int)
    for t, p in zip(np.asarray(true_ids, int), np.asarray(inferred_ids, int)):
        if 0 <= p < n_tasks:
            C[t, p] += 1
    return C


def task_id_accuracy(true_ids: np.ndarray, inferred_ids: np.ndarray) -> float:
    """Fraction of evaluations whose inferred id equals the true one (NaN when there are none)."""
    true_ids, inferred_ids = np.asarray(true_ids, int), np.asarray(inferred_ids, int)
    if true_ids.size == 0:
        return float("nan")
    return float(np.mean(true_ids == inferred_ids))


def bootstrap_ci(
    values: np.ndarray, level: float = 0.90, n_boot: int = 10_000, seed: int = 0
) -> tuple[float, float, float]:
    """(mean, low, high): percentile bootstrap CI of the mean across seeds, fixed random state."""
    values = np.asarray(values, float)
    if values.size == 0:
        raise ValueError("no values to aggregate")
    mean = float(np.mean(values))
    if values.size == 1:
        return mean, mean, mean
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, values.size, size=(n_boot, values.size))
    means = values[idx].mean(axis=1)
    alpha = (1.0 - level) / 2.0
    return mean, float(np.quantile(means, alpha)), float(np.quantile(means, 1.0 - alpha))


@dataclass(frozen=True)
class Metric:
    """One number of a run computed from R: ``metrics.json``'s key and convention, the
    leaderboard column's help, and how ``show`` and ``render`` present it (``label``: the column
    header of an aggregated metric, None for not shown; ``aggregated``: mean and CI across seeds).  Adding an entry to
    ``METRICS`` adds the number to every run's metrics.json, the leaderboard CSV (a new schema
    version, ``added_in``), ``show`` and ``render``."""

    name: str
    compute: Callable[[np.ndarray], float | None]
    convention: str
    column_help: str
    label: str | None = None
    aggregated: bool = False
    added_in: int = 1


METRICS: list[Metric] = [
    Metric("forgetting", forgetting,
           "R[after j][j] - R[after last][j], mean over j < T-1 (after-learning reference); null for one task",
           "mean of R[after j][j] - R[after last][j] over j < T-1 (empty for one task)", "forgetting", True),
    Metric("max_forgetting", max_forgetting,
           "max over l < T-1 of R[after l][j] - R[after last][j], mean over j < T-1 (Chaudhry et al. 2018); "
           "rows after tasks before j count, the init row does not; null for one task",
           "mean of max_{l<T-1} R[after l][j] - R[after last][j] over j < T-1 (Chaudhry et al. 2018; empty for one task)"),
    Metric("bwt", backward_transfer, "-forgetting (GEM form); null for one task",
           "backward transfer, -forgetting (GEM form; empty for one task)", "BWT", True),
    Metric("forward_transfer", forward_transfer,
           "R[after j-1][j] - R[init][j], mean over j >= 1 (GEM form); null for one task",
           "mean of R[after j-1][j] - R[init][j] over j >= 1 (GEM form; empty for one task)", "FWT", True),
]


def conventions() -> dict[str, str]:
    return {
        "R": "rows: init, then after learning each task; columns: evaluated task; success rate over the test set",
        **{m.name: m.convention for m in METRICS},
        "wilson95": "95 % Wilson score interval (Wilson 1927) of a success rate (an R cell, a task's final success) from its test episodes",
        "average_success_ci95": "95 % interval of average_success: the tasks' final Wilson intervals (l_j, u_j) combined by MOVER "
                                "(Newcombe 1998; Zou & Donner 2008), A - sqrt(sum_j (p_j - l_j)^2) / T to "
                                "A + sqrt(sum_j (u_j - p_j)^2) / T; Wilson's for one task",
        "task_id_accuracy": "over evaluated pairs (after i, task j <= i) of task-agnostic runs",
        "ci": "percentile bootstrap of the mean across seeds, 90 %, 10000 resamples, seed 0",
    }


def summarize(R: np.ndarray, true_ids: np.ndarray | None = None, inferred: np.ndarray | None = None,
              episodes: list[int] | None = None) -> dict:
    """All single-run metrics of section 4 as plain floats (for metrics.json); with the number
    of test episodes per task, the 95 % interval of every success rate too."""
    R = _check(R)
    out = {
        "average_success": average_success(R),
        **{m.name: m.compute(R) for m in METRICS},
        "forgetting_per_task": forgetting_per_task(R).tolist(),
        "forward_transfer_per_task": forward_transfer_per_task(R).tolist(),
        "final_success_per_task": R[-1].tolist(),
    }
    if true_ids is not None and inferred is not None and len(true_ids):
        out["task_id_accuracy"] = task_id_accuracy(true_ids, inferred)
        out["task_id_confusion"] = confusion_matrix(true_ids, inferred, R.shape[1]).tolist()
    else:
        out["task_id_accuracy"] = None
    if episodes is not None:
        out.update(success_intervals(R, episodes))
    return out


def iqm(scores: np.ndarray) -> float:
    """Interquartile mean of all (run, task) scores (Agarwal et al. 2021): the mean of the middle
    50 %, ``int(0.25 n)`` dropped at each end, as rliable's ``aggregate_iqm``."""
    flat = np.sort(np.asarray(scores, float).ravel())
    k = int(0.25 * flat.size)
    return float(flat[k: flat.size - k].mean())


def iqm_stratified_ci(scores: np.ndarray, level: float = 0.90, reps: int = 2000, seed: int = 0) -> tuple[float, float]:
    """rliable's stratified-bootstrap percentile CI of the IQM of a (runs, tasks) score matrix:
    each replicate redraws the runs within every task, from numpy's legacy stream seeded with
    ``seed`` as rliable 1.2 draws them (``StratifiedBootstrap.update_indices``), so the bounds
    equal ``rliable.library.get_interval_estimates``'s (a test holds this); all replicates in
    one vectorised pass instead of one statistic call each."""
    from clbench.seeding import numpy_global_seed

    scores = np.asarray(scores, float)
    runs, tasks = scores.shape
    with numpy_global_seed(seed):
        picks = np.random.choice(runs, (reps, runs, tasks), replace=True)
    samples = np.sort(scores[picks, np.arange(tasks)].reshape(reps, -1), axis=1)
    k = int(0.25 * samples.shape[1])
    estimates = samples[:, k: samples.shape[1] - k].mean(axis=1)
    alpha = 100 * (1.0 - level) / 2
    lo, hi = np.percentile(estimates, [alpha, 100 - alpha])
    return float(lo), float(hi)
