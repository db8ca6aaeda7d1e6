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


def test_single_task_has_nothing_to_forget():
    R = np.array([[0.0], [0.8]])
    assert m.forgetting(R) == 0.0
    assert m.max_forgetting(R) == 0.0
    assert m.forward_transfer(R) == 0.0
    assert m.average_success(R) == pytest.approx(0.8)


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
