"""Metrics on matrices worked out by hand."""

import numpy as np
import pytest

from clbench import metrics as m

# init row, after task 0, after task 1, after task 2
R3 = np.array(
    [
        [0.1, 0.0, 0.2],
        [0.9, 0.1, 0.3],
        [0.6, 0.8, 0.4],
        [0.5, 0.7, 1.0],
    ]
)


def test_average_success_is_mean_of_last_row():
    assert m.average_success(R3) == pytest.approx((0.5 + 0.7 + 1.0) / 3)


def test_forgetting_after_learning_reference():
    # F_0 = R[after 0][0] - R[last][0] = 0.9 - 0.5; F_1 = 0.8 - 0.7
    np.testing.assert_allclose(m.forgetting_per_task(R3), [0.4, 0.1])
    assert m.forgetting(R3) == pytest.approx(0.25)
    assert m.backward_transfer(R3) == pytest.approx(-0.25)


def test_max_forgetting_uses_best_earlier_row():
    R = np.array([[0, 0, 0], [0.5, 0, 0], [0.9, 0.6, 0], [0.2, 0.3, 1.0]], dtype=float)
    # task 0: max(0.5, 0.9) - 0.2 = 0.7 while the after-learning form gives 0.3
    np.testing.assert_allclose(m.max_forgetting_per_task(R), [0.7, 0.3])
    np.testing.assert_allclose(m.forgetting_per_task(R), [0.3, 0.3])


def test_forward_transfer_gem_form():
    # FT_1 = R[after 0][1] - R[init][1] = 0.1 - 0.0; FT_2 = R[after 1][2] - R[init][2] = 0.4 - 0.2
    np.testing.assert_allclose(m.forward_transfer_per_task(R3), [0.1, 0.2])
    assert m.forward_transfer(R3) == pytest.approx(0.15)


def test_single_task_has_no_forgetting_or_transfer_at_all():
    R = np.array([[0.0], [0.8]])
    assert m.forgetting(R) is None and m.max_forgetting(R) is None
    assert m.backward_transfer(R) is None and m.forward_transfer(R) is None
    assert m.average_success(R) == pytest.approx(0.8)
    s = m.summarize(R)
    assert s["forgetting"] is None and s["bwt"] is None and s["forward_transfer"] is None


def test_max_forgetting_counts_rows_before_the_task_but_not_init():
    """Chaudhry et al. 2018: the max runs over every learning stage l < T-1, so a task solved
    by transfer before it is learned counts; the init row does not.  On this matrix the
    reading "rows from after task j on" gives 0.0 for task 1, and counting init gives 0.9."""
    R = np.array([[0.0, 0.9, 0.0],   # init: task 1 solved by the untrained policy
                  [1.0, 0.7, 0.0],   # after task 0: task 1 solved by transfer
                  [1.0, 0.2, 0.0],   # after task 1: learning it made it worse
                  [0.6, 0.2, 1.0]])  # after task 2
    np.testing.assert_allclose(m.max_forgetting_per_task(R), [0.4, 0.5])
    assert m.max_forgetting(R) == pytest.approx(0.45)
    np.testing.assert_allclose(m.forgetting_per_task(R), [0.4, 0.0])


def test_wilson_interval_matches_hand_values():
    # 8 of 10: centre (0.8 + 1.92 / 10) / 1.384 = 0.7168, half-width 0.2266 (Wilson 1927)
    lo, hi = m.wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    lo, hi = m.wilson_interval(0, 81)
    assert lo == 0.0 and 0.0 < hi < 0.05  # not empty at zero successes
    assert m.wilson_interval(120, 120)[1] == pytest.approx(1.0) and m.wilson_interval(120, 120)[0] < 1.0


def test_every_success_rate_carries_its_interval():
    R = np.array([[0.0, 0.0], [0.5, 0.25], [0.25, 1.0]])
    s = m.summarize(R, episodes=[4, 8])
    assert s["episodes_per_task"] == [4, 8]
    assert np.shape(s["R_wilson95"]) == (3, 2, 2)
    assert s["final_success_wilson95"][1] == list(m.wilson_interval(8, 8))
    assert s["average_success_ci95"] == list(m.average_success_interval([0.25, 1.0], [4, 8]))
    assert "average_success_wilson95" not in s and "average_success_ci95" in m.conventions()
    for row, cells in zip(R, s["R_wilson95"]):
        for rate, (lo, hi) in zip(row, cells):
            assert lo <= rate <= hi


def test_the_average_interval_is_wilsons_for_one_task():
    for wins, n in [(0, 81), (8, 10), (121, 121), (17, 30)]:
        assert m.average_success_interval([wins / n], [n]) == pytest.approx(m.wilson_interval(wins, n), abs=1e-12)


def test_the_average_interval_is_the_interval_of_the_average():
    # peg solved (81 of 81), door failed (0 of 121): A = 0.5, which the pooled 81 of 202 misses
    lo, hi = m.average_success_interval([1.0, 0.0], [81, 121])
    pooled = m.wilson_interval(81, 202)
    assert not pooled[0] <= 0.5 <= pooled[1]
    assert lo < 0.5 < hi
    # MOVER by hand: 0.5 - (1 - l_peg) / 2 and 0.5 + u_door / 2 (Newcombe 1998)
    assert lo == pytest.approx(0.5 - (1 - m.wilson_interval(81, 81)[0]) / 2)
    assert hi == pytest.approx(0.5 + m.wilson_interval(0, 121)[1] / 2)


def test_the_average_interval_contains_the_average_and_stays_in_0_1():
    rng = np.random.default_rng(0)
    for _ in range(500):
        T = int(rng.integers(1, 6))
        n = rng.integers(1, 150, size=T)
        rates = rng.integers(0, n + 1) / n
        rates[rng.random(T) < 0.3] = rng.choice([0.0, 1.0])  # the boundaries, where intervals are lopsided
        lo, hi = m.average_success_interval(rates, n.tolist())
        assert 0.0 <= lo <= np.mean(rates) <= hi <= 1.0
        assert hi - lo > 0  # an average from finitely many episodes is never certain
    assert np.isnan(m.average_success_interval([0.5], [0])).all()  # no episodes, no interval
    with pytest.raises(ValueError):
        m.average_success_interval([0.5, 0.5], [10])


def test_the_mean_over_seeds_of_mover_intervals_is_mover_over_all_tasks():
    """Combining the seeds' intervals again gives the interval of every seed's tasks at once."""
    rates, n = np.array([[0.2, 1.0], [0.6, 0.0], [0.9, 0.5]]), np.array([10, 20])
    per_seed = [m.average_success_interval(r, n.tolist()) for r in rates]
    nested = m.mover_mean(rates.mean(axis=1), [c[0] for c in per_seed], [c[1] for c in per_seed])
    flat = m.average_success_interval(rates.ravel(), np.tile(n, 3).tolist())
    assert nested == pytest.approx(flat, abs=1e-12)


def test_all_zeros():
    R = np.zeros((4, 3))
    s = m.summarize(R)
    assert s["average_success"] == 0.0 and s["forgetting"] == 0.0 and s["bwt"] == 0.0


def test_task_never_learned_shows_negative_forgetting_not_crash():
    # task 1 never reached any success, then is solved by transfer later: F_1 = 0 - 0.6
    R = np.array([[0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 0.6, 1]], dtype=float)
    np.testing.assert_allclose(m.forgetting_per_task(R), [0.0, -0.6])


def test_shape_is_checked():
    with pytest.raises(ValueError):
        m.average_success(np.zeros((3, 3)))


def test_task_id_accuracy_and_confusion():
    true = np.array([0, 0, 1, 1, 1])
    pred = np.array([0, 1, 1, 1, 0])
    assert m.task_id_accuracy(true, pred) == pytest.approx(3 / 5)
    np.testing.assert_array_equal(m.confusion_matrix(true, pred, 2), [[1, 1], [1, 2]])
    assert np.isnan(m.task_id_accuracy(np.array([]), np.array([])))


def test_normalized_forward_transfer():
    assert m.normalized_forward_transfer(np.array([0.75]), np.array([0.5])) == pytest.approx(0.5)


def test_bootstrap_ci_contains_mean_and_is_reproducible():
    vals = np.array([0.8, 0.9, 0.85, 0.95, 0.7])
    mean, lo, hi = m.bootstrap_ci(vals)
    assert mean == pytest.approx(0.84)
    assert lo < mean < hi and lo >= 0.7 and hi <= 0.95
    assert m.bootstrap_ci(vals) == (mean, lo, hi)
    assert m.bootstrap_ci(np.array([0.5])) == (0.5, 0.5, 0.5)


def test_metrics_module_needs_no_torch_or_mujoco():
    import subprocess
    import sys

    code = "import sys, clbench.metrics; sys.exit(int('torch' in sys.modules or 'mujoco' in sys.modules))"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


@pytest.mark.parametrize("shape,seed", [((5, 2), 0), ((10, 4), 0), ((3, 1), 7), ((2, 12), 1)])
def test_the_iqm_and_its_stratified_ci_are_rliables(shape: tuple[int, int], seed: int):
    """The vectorised bootstrap draws rliable's indices and gives its bounds (the boards use it)."""
    import warnings

    from rliable import library as rly
    from rliable import metrics as rmetrics

    from clbench.seeding import numpy_global_seed

    scores = np.random.default_rng(seed).uniform(size=shape).round(2)
    with numpy_global_seed(seed), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        point, ci = rly.get_interval_estimates({"m": scores}, lambda x: np.array([rmetrics.aggregate_iqm(x)]),
                                               reps=500, confidence_interval_size=0.90, random_state=np.random.RandomState(seed))
    assert m.iqm(scores) == pytest.approx(float(point["m"][0]), abs=1e-12)
    lo, hi = m.iqm_stratified_ci(scores, 0.90, 500, seed)
    assert lo == pytest.approx(float(ci["m"][0][0]), abs=1e-12) and hi == pytest.approx(float(ci["m"][1][0]), abs=1e-12)
    state = np.random.get_state()[1].copy()
    m.iqm_stratified_ci(scores, 0.90, 50, seed)
    assert (np.random.get_state()[1] == state).all()  # the caller's global state is put back


def test_a_metric_added_in_one_place_reaches_metrics_json_the_csv_show_and_render(tmp_path):
    """One ``Metric`` entry: computed into every run's metrics.json, a leaderboard column, a column
    of ``show`` and of the rendered page (the leaderboard's tables are derived when it is imported)."""
    import importlib
    import json

    from clbench import leaderboard as lb
    from clbench.cli import main
    from clbench.protocol import run

    extra = m.Metric("last_task_success", lambda R: float(np.asarray(R)[-1, -1]), "R[after last][last task]",
                     "success on the last task after learning it", "last", aggregated=True)
    m.METRICS.append(extra)
    try:
        importlib.reload(lb)
        res = run("finetune", "pendulum@0,pendulum@1", out=tmp_path / "runs", overrides=["epochs=1", "protocol.eval_limit=2"])
        summary = json.loads((res.path / "metrics.json").read_text())
        assert summary["last_task_success"] == summary["R"][-1][-1]
        assert "last_task_success" in summary["conventions"]
        board = tmp_path / "boards" / "b.csv"
        lb.publish([res.path], board)
        assert "last_task_success" in lb.read(board).columns
        assert main(["leaderboard", "show", "--dir", str(board.parent)]) == 0
        assert "| last |" in lb.render_markdown(lb.read(board))
        md, _ = lb.render(board.parent)
        assert "| last |" in md.read_text()
    finally:
        m.METRICS.remove(extra)
        importlib.reload(lb)
    assert "last_task_success" not in lb.COLUMNS
