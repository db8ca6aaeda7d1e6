"""The loop end to end on the pendulum: run dir, determinism, resume, checkpoints, recordings."""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from clbench.errors import ClbenchError
from clbench.protocol import RunRequest, execute, load_checkpoint, resolve, run

from .conftest import SEQ, SMALL

RUN_FILES = ["config.json", "versions.json", "teachers.json", "metrics.json", "matrix.csv", "grids.csv", "taskid.csv", "log.txt",
             "curves.csv", "timing.json"]


def test_run_dir_is_complete(finished_run):
    path = finished_run.path
    for name in RUN_FILES:
        assert (path / name).is_file(), name
    assert sorted(p.name for p in (path / "checkpoints").iterdir()) == ["after-task-0.pt", "after-task-1.pt"]
    config = json.loads((path / "config.json").read_text())
    assert config["method_config"]["pendulum@0"]["epochs"] == 5 and config["method_config"]["pendulum@0"]["lr"] == 1e-3
    assert config["tasks"]["pendulum@1"]["config"]["torque_limit"] == 3.0
    versions = json.loads((path / "versions.json").read_text())
    assert versions["mujoco"] == "3.3.0" and versions["torch"].startswith("2.13")
    matrix = pd.read_csv(path / "matrix.csv")
    assert list(matrix["after"]) == ["init", "pendulum@0", "pendulum@1"]
    grids = pd.read_csv(path / "grids.csv", keep_default_na=False)
    assert len(grids) == 3 * 2 * 8  # rows x tasks x eval_limit points
    assert {"after_task", "eval_task", "point", "cond_theta0", "cond_omega0", "success", "score", "return", "failure"} <= set(grids.columns)
    # the matrix is the mean of the grid
    for after in ("init", "pendulum@0", "pendulum@1"):
        for task in ("pendulum@0", "pendulum@1"):
            sel = grids[(grids.after_task == after) & (grids.eval_task == task)]
            assert matrix.loc[matrix.after == after, task].item() == pytest.approx(sel.success.astype(str).eq("True").mean())
    metrics = json.loads((path / "metrics.json").read_text())
    assert metrics["conventions"]["forgetting"].startswith("R[after j][j]")
    assert np.asarray(metrics["R"]).shape == (3, 2)


def test_same_seed_same_bytes_other_seed_differs(finished_run, tmp_path: Path):
    again = run("finetune", SEQ, seed=0, out=tmp_path, overrides=SMALL)
    for name in ("metrics.json", "grids.csv", "matrix.csv"):
        assert (again.path / name).read_bytes() == (finished_run.path / name).read_bytes(), name
    other = run("finetune", SEQ, seed=1, out=tmp_path, overrides=SMALL)
    assert (other.path / "grids.csv").read_bytes() != (finished_run.path / "grids.csv").read_bytes()


def test_finished_run_is_refused_without_resume_or_force(finished_run):
    out = finished_run.path.parents[2]
    with pytest.raises(ClbenchError, match="finished run"):
        resolve(RunRequest(method="finetune", seq=SEQ, out=out, overrides=SMALL))
    again = execute(resolve(RunRequest(method="finetune", seq=SEQ, out=out, overrides=SMALL, resume=True)))
    assert again.metrics == json.loads((finished_run.path / "metrics.json").read_text())


def test_task_aware_hands_true_ids(tmp_path: Path):
    res = run("finetune", "pendulum@0", seed=0, out=tmp_path, overrides=["epochs=1", "protocol.eval_limit=2"], task_aware=True)
    assert pd.read_csv(res.path / "taskid.csv").empty
    assert res.metrics["task_aware"] is True and res.metrics["task_id_accuracy"] is None


def _default_sigint() -> None:
    # a suite started in the background of a non-interactive shell passes SIGINT on ignored, and
    # Python then installs no Ctrl-C handler: the child gets the disposition a terminal's has
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _cli(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "clbench", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_sigint)


KILL_ARGS = ["--method", "finetune", "--seq", SEQ, "--seed", "3", "--quiet", "--no-record", "--set", "epochs=15", "--set", "protocol.eval_limit=8"]


@pytest.mark.slow
@pytest.mark.integration
def test_sigkill_mid_task_2_then_resume_is_byte_identical(tmp_path: Path):
    broken, whole = tmp_path / "broken", tmp_path / "whole"
    proc = _cli(["run", *KILL_ARGS, "--out", str(broken)])
    deadline = time.time() + 300
    first = None
    while time.time() < deadline and proc.poll() is None:
        found = list(broken.glob("*/*/*/checkpoints/after-task-0.pt"))
        if found:
            first = found[0]
            break
        time.sleep(0.05)
    assert first is not None, proc.communicate()
    time.sleep(0.5)  # well inside the second task's training
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    run_dir = first.parents[1]
    assert not (run_dir / "metrics.json").exists() and not (run_dir / "checkpoints" / "after-task-1.pt").exists()

    resumed = subprocess.run([sys.executable, "-m", "clbench", "run", *KILL_ARGS, "--out", str(broken), "--resume"], capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert "resumed after task 0" in (run_dir / "log.txt").read_text()
    unbroken = execute(resolve(RunRequest(method="finetune", seq=SEQ, seed=3, out=whole, overrides=["epochs=15", "protocol.eval_limit=8"])))
    for name in ("metrics.json", "grids.csv", "matrix.csv", "taskid.csv", "curves.csv"):
        assert (run_dir / name).read_bytes() == (unbroken.path / name).read_bytes(), name


@pytest.mark.slow
@pytest.mark.integration
def test_ctrl_c_leaves_a_resumable_run_and_says_how(tmp_path: Path):
    # a longer second task than KILL_ARGS', so that on a loaded machine the signal still lands in it
    args = [a if a != "epochs=15" else "epochs=50" for a in KILL_ARGS]
    proc = _cli(["run", *args, "--out", str(tmp_path)])
    deadline = time.time() + 300
    while time.time() < deadline and not list(tmp_path.glob("*/*/*/checkpoints/after-task-0.pt")):
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before the signal could be sent"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130
    assert "--resume" in err and "Traceback" not in err


def _unfinished(tmp_path: Path):
    res = run("finetune", SEQ, seed=5, out=tmp_path, overrides=["epochs=2", "protocol.eval_limit=2"])
    (res.path / "metrics.json").unlink()
    return res.path


def test_truncated_checkpoint_on_resume_is_a_clear_error(tmp_path: Path):
    path = _unfinished(tmp_path)
    ckpt = path / "checkpoints" / "after-task-1.pt"
    ckpt.write_bytes(ckpt.read_bytes()[:200])
    with pytest.raises(ClbenchError, match="corrupted or truncated"):
        execute(resolve(RunRequest(method="finetune", seq=SEQ, seed=5, out=tmp_path, overrides=["epochs=2", "protocol.eval_limit=2"], resume=True)))


def test_crafted_pickle_checkpoint_is_refused(tmp_path: Path):
    class Exploit:
        def __reduce__(self):
            return (os.system, ("touch " + str(tmp_path / "pwned"),))

    import torch

    bad = tmp_path / "bad.pt"
    torch.save({"format": 1, "method": Exploit()}, bad)
    with pytest.raises(ClbenchError, match="refused"):
        load_checkpoint(bad)
    assert not (tmp_path / "pwned").exists()
    raw = tmp_path / "raw.pt"
    raw.write_bytes(pickle.dumps(Exploit()))
    with pytest.raises(ClbenchError):
        load_checkpoint(raw)
    assert not (tmp_path / "pwned").exists()


def test_the_evaluation_calls_act_at_only_when_a_policy_reads_the_time():
    """A method whose class overrides ``act_at`` gets every step's index; one that only has
    ``act`` (or inherits the base ``act_at``) is called through ``act``; a stand-in with only
    ``act_at`` is called through it."""
    from clbench.evaluation import rollout
    from clbench.methods.base import Method
    from clbench.registry import make_task

    task = make_task("pendulum@0")
    conds = task.test_conditions()[:3]
    calls: list[object] = []

    class Timed:
        def act(self, obs, task_id):
            calls.append("act")
            return np.zeros((obs.shape[0], 1))

        def act_at(self, obs, task_id, t):
            calls.append(t)
            return self.act(obs, task_id)

    class Plain(Timed):
        act_at = Method.act_at  # the base class's: a Method that does not read the time

    class OnlyAtTime:
        def act_at(self, obs, task_id, t):
            calls.append(t)
            return np.zeros((obs.shape[0], 1))

    for policy, expected in ((Timed(), [x for t in range(task.horizon) for x in (t, "act")]),
                             (Plain(), ["act"] * task.horizon),
                             (OnlyAtTime(), list(range(task.horizon)))):
        calls.clear()
        rollout(policy, task, 0, conds, task.state_dim)
        assert calls == expected


def test_nan_actions_fail_the_episode_and_the_run_goes_on(tmp_path: Path):
    from clbench.evaluation import rollout
    from clbench.registry import make_task

    class NaNPolicy:
        def act(self, obs, task_id):
            a = np.zeros((obs.shape[0], 1))
            a[::2] = np.nan
            return a

    task = make_task("pendulum@0")
    ev = rollout(NaNPolicy(), task, 0, task.test_conditions()[:4], task.state_dim)
    assert ev.outcome.failure == ["nan_action", "", "nan_action", ""]
    assert not ev.outcome.success[0] and not ev.outcome.success[2]
