"""Sweeps: the cross product, skipping finished runs, and the same numbers under local and Ray."""

from __future__ import annotations

from pathlib import Path

import pytest

from clbench import leaderboard as lb
from clbench import sweep as sw
from clbench.errors import ClbenchError

from .conftest import SEQ

BUDGET = ("epochs=2", "protocol.eval_limit=3")


def _spec(out: Path, **kw) -> sw.SweepSpec:
    base = dict(methods=("finetune",), sequences=(SEQ,), seeds=(0, 1), out=out, overrides=BUDGET)
    base.update(kw)
    return sw.SweepSpec(**base)


def test_seeds_and_variations_parse():
    assert sw.parse_seeds("0:3") == (0, 1, 2) and sw.parse_seeds("4,7") == (4, 7)
    with pytest.raises(ClbenchError):
        sw.parse_seeds("a:b")
    assert sw.variations(["lr=1e-3,1e-4", "epochs=2,3"]) == [
        ["lr=1e-3", "epochs=2"], ["lr=1e-3", "epochs=3"], ["lr=1e-4", "epochs=2"], ["lr=1e-4", "epochs=3"]]


def test_a_bad_job_fails_the_sweep_before_anything_runs(tmp_path: Path):
    with pytest.raises(ClbenchError, match="must be >= 1"):
        sw.jobs(_spec(tmp_path, vary=("epochs=2,0",)))
    assert not tmp_path.joinpath("pendulum_0-pendulum_1").exists()


@pytest.mark.slow
@pytest.mark.integration
def test_local_and_ray_give_the_same_numbers_and_finished_runs_are_skipped(tmp_path: Path):
    local = sw.sweep(_spec(tmp_path / "local", vary=("lr=1e-3,3e-3",)), "local", workers=2)
    assert len(local) == 4 and not any(r.skipped for r in local)
    ray = sw.sweep(_spec(tmp_path / "ray", vary=("lr=1e-3,3e-3",)), "ray", workers=2)
    for a, b in zip(local, ray):
        rel = Path(a.path).relative_to(tmp_path / "local")
        assert rel == Path(b.path).relative_to(tmp_path / "ray")
        for name in ("metrics.json", "grids.csv"):
            assert (Path(a.path) / name).read_bytes() == (Path(b.path) / name).read_bytes()
    board = lb.read(tmp_path / "local" / "leaderboards" / lb.leaderboard_name(SEQ.split(",")))
    assert len(board) == 4 and board["config_hash"].nunique() == 2
    again = sw.sweep(_spec(tmp_path / "local", vary=("lr=1e-3,3e-3",)), "local", workers=1)
    assert all(r.skipped for r in again)
    assert len(lb.read(tmp_path / "local" / "leaderboards" / lb.leaderboard_name(SEQ.split(",")))) == 4
