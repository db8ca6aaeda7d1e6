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
    assert s["average_success_wilson95"] == list(m.wilson_interval(1 + 8, 12))  # pooled final episodes
    for row, cells in zip(R, s["R_wilson95"]):
        for rate, (lo, hi) in zip(row, cells):
            assert lo <= rate <= hi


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
