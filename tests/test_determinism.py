"""One seed channel: no global random state read or left changed, cold cache = warm cache."""

from __future__ import annotations

import json
import random
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import rich.style  # noqa: F401  (its import draws from ``random``: a library's import, not a method's draw)
import torch

from clbench import config as cfg
from clbench import leaderboard as lb
from clbench import protocol, teachers
from clbench.cli import main
from clbench.errors import ClbenchError
from clbench.nets import mlp
from clbench.protocol import run
from clbench.registry import make_task

from .conftest import SEQ, aware

OUTPUTS = ("metrics.json", "grids.csv", "matrix.csv")
# tiny budgets that still run every method's real code path
BUDGETS = {
    "finetune": ["epochs=2", "protocol.eval_limit=4"],
    "ewc": ["epochs=2", "protocol.eval_limit=4"],
    "imm": ["epochs=2", "protocol.eval_limit=4", "drop_transfer=0.5"],
    "pgpl": ["epochs=2", "protocol.eval_limit=4"],
    "packnet": ["epochs=2", "retrain_epochs=1", "protocol.eval_limit=4"],
    "smt_gps": ["max_iterations=2", "min_iterations=1", "samples=3", "sstep_iterations=60", "success_samples=3", "protocol.eval_limit=4"],
    "mdgps": ["iterations=2", "samples=3", "sstep_iterations=60", "success_samples=3", "protocol.eval_limit=4"],
    "ddpg": ["steps=150", "learning_starts=50", "batch_size=32", "net=32,32", "protocol.eval_limit=4"],
}
# the headline sequence with a teacher budget small enough to generate in seconds
SMALL_TEACHERS = ["teacher.mdgps.iterations@peg=1", "teacher.pilqr.iterations@door=1", "teacher.mdgps.samples=2",
                  "teacher.pilqr.samples=2", "teacher.trajectories_per_condition=2", "teacher.mdgps.sstep_iterations@peg=20",
                  "teacher.min_success=0"]
HEADLINE = ["epochs=2", "protocol.eval_limit=4", *SMALL_TEACHERS]


def _global_states() -> tuple[torch.Tensor, np.ndarray, object]:
    return torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate()


def _assert_unchanged(before: tuple[torch.Tensor, np.ndarray, object]) -> None:
    after = _global_states()
    assert torch.equal(before[0], after[0]), "torch's global generator moved"
    assert np.array_equal(before[1], after[1]), "numpy's global generator moved"
    assert before[2] == after[2], "random's global state moved"


def _same_outputs(a: Path, b: Path) -> None:
    for name in OUTPUTS:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_mlp_draws_torch_default_initialisation_from_its_own_generator():
    before = _global_states()
    net = mlp([26, 100, 7], torch.Generator().manual_seed(3))
    _assert_unchanged(before)
    with torch.random.fork_rng():
        torch.random.manual_seed(3)
        ref = torch.nn.Sequential(torch.nn.Linear(26, 100), torch.nn.ReLU(), torch.nn.Linear(100, 7))
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), ref.state_dict().values()))
    other = mlp([26, 100, 7], torch.Generator().manual_seed(4))
    assert not torch.equal(net[0].weight, other[0].weight)


def test_generating_a_gps_teacher_leaves_global_random_state_unchanged():
    task = make_task("peg")  # MDGPS: its global policy once reseeded torch's global generator
    config = cfg.with_values(teachers.config_for(task), {"mdgps.iterations": 1, "mdgps.samples": 2, "trajectories_per_condition": 2,
                                                         "mdgps.sstep_iterations": 20})
    before = _global_states()
    data = teachers.generate(task, config, 0)
    _assert_unchanged(before)
    assert data.pairs()[0].shape == (4 * 2 * task.horizon, task.state_dim)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BUDGETS))
def test_no_method_reads_or_moves_global_random_state(name: str, tmp_path: Path):
    # a global state no run should see: if a method drew from it, a second run from another
    # global state would differ; if it reseeded it, the state after the run would differ
    with torch.random.fork_rng():
        torch.random.manual_seed(11)
        np_state = np.random.get_state()
        np.random.seed(11)
        try:
            before = _global_states()
            a = run(name, SEQ, seed=0, out=tmp_path / "a", overrides=BUDGETS[name], task_aware=aware(name))
            _assert_unchanged(before)
            torch.rand(5)  # move every global state
            np.random.random(5)
            random.random()
            b = run(name, SEQ, seed=0, out=tmp_path / "b", overrides=BUDGETS[name], task_aware=aware(name))
        finally:
            np.random.set_state(np_state)
    _same_outputs(a.path, b.path)


@pytest.mark.slow
def test_pgpl_after_mdgps_in_one_process_equals_pgpl_alone(tmp_path: Path):
    alone = run("pgpl", SEQ, seed=3, out=tmp_path / "alone", overrides=BUDGETS["pgpl"])
    run("mdgps", SEQ, seed=3, out=tmp_path / "mdgps", overrides=BUDGETS["mdgps"])
    after = run("pgpl", SEQ, seed=3, out=tmp_path / "after", overrides=BUDGETS["pgpl"])
    _same_outputs(alone.path, after.path)


@pytest.mark.slow
def test_headline_run_with_teachers_generated_equals_the_same_run_warm(tmp_path: Path, monkeypatch):
    monkeypatch.setenv("CLBENCH_CACHE", str(tmp_path / "empty-cache"))
    made: list[str] = []
    generate = teachers.generate

    def counting(task, config, seed):
        made.append(task.name)
        return generate(task, config, seed)

    monkeypatch.setattr(teachers, "generate", counting)
    cold = run("pgpl", "peg,door", seed=0, out=tmp_path / "cold", overrides=HEADLINE)
    assert made == ["peg", "door"]  # both teachers were made inside the run
    warm = run("pgpl", "peg,door", seed=0, out=tmp_path / "warm", overrides=HEADLINE)
    assert made == ["peg", "door"]  # and read from the cache the second time
    _same_outputs(cold.path, warm.path)


def test_versions_record_the_blas_configuration(finished_run):
    blas = json.loads((finished_run.path / "versions.json").read_text())["blas"]
    apis = {p["internal_api"] for p in blas["threadpools"]}
    assert "openblas" in apis  # numpy's BLAS, with the kernel it chose
    assert all(p["architecture"] for p in blas["threadpools"] if p["internal_api"] == "openblas")
    assert blas["torch"]["cpu_capability"] and blas["torch"]["threads"] == 1
    assert blas["cpu"]


def test_global_seeding_lives_in_one_helper():
    """Only ``clbench.seeding.global_seed`` may seed process-global random state."""
    root = Path(__file__).resolve().parents[1] / "clbench"
    pattern = re.compile(r"torch\.manual_seed\(|np\.random\.seed\(|(?<![\w.])random\.seed\(|set_random_seed\(")
    found = [f"{p.relative_to(root)}:{k + 1}" for p in sorted(root.rglob("*.py")) if p.name != "seeding.py"
             for k, line in enumerate(p.read_text().splitlines()) if pattern.search(line)]
    assert found == []


def _with_results(src: Path, dst: Path, final_success_per_task: list[float]) -> Path:
    shutil.copytree(src, dst)
    m = json.loads((dst / "metrics.json").read_text())
    m["final_success_per_task"] = list(final_success_per_task)
    m["average_success"] = sum(final_success_per_task) / len(final_success_per_task)  # a consistent row
    (dst / "metrics.json").write_text(json.dumps(m))
    return dst


def test_publish_refuses_a_run_id_present_with_other_results(finished_run, tmp_path: Path, capsys, monkeypatch):
    from clbench import integrity

    # the copy stands for the same run id made elsewhere with other numbers: its own files are
    # taken as consistent (their checks are tests/test_trust_on_read.py's)
    monkeypatch.setattr(integrity, "verify_finished", lambda p: json.loads((Path(p) / "metrics.json").read_text()))
    board = tmp_path / "board.csv"
    assert lb.publish([finished_run.path], board) == 1
    assert lb.publish([finished_run.path], board) == 0  # same results: already present
    per_task = list(finished_run.metrics["final_success_per_task"])
    per_task[0] += 0.25 if per_task[0] <= 0.75 else -0.25  # other results, every rate still in [0, 1]
    changed = _with_results(finished_run.path, tmp_path / "x" / "seed0-copy", per_task)
    with pytest.raises(ClbenchError, match="present with other results.*average_success"):
        lb.publish([changed], board)
    assert len(lb.read(board)) == 1
    assert main(["leaderboard", "publish", str(changed), "--dir", str(tmp_path / "cli")]) == 0
    assert main(["leaderboard", "publish", str(changed), "--dir", str(tmp_path / "cli")]) == 0
    capsys.readouterr()
    code = main(["leaderboard", "publish", str(finished_run.path), "--dir", str(tmp_path / "cli")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "--replace" in err
    assert lb.publish([changed], board, replace=True) == 1
    frame = lb.read(board)
    assert len(frame) == 1 and frame["average_success"].iloc[0] == pytest.approx(sum(per_task) / len(per_task))


def test_a_run_puts_torchs_threads_and_determinism_back(tmp_path: Path):


    before = torch.are_deterministic_algorithms_enabled(), torch.get_num_threads()
    seen = []
    original = protocol._execute

    def spy(*args, **kwargs):
        seen.append((torch.are_deterministic_algorithms_enabled(), torch.get_num_threads()))
        return original(*args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(protocol, "_execute", spy)
        run("finetune", "pendulum@0", out=tmp_path, overrides=["epochs=1", "protocol.eval_limit=2"])
    assert seen == [(True, 1)]  # deterministic on one thread while it runs
    assert (torch.are_deterministic_algorithms_enabled(), torch.get_num_threads()) == before
