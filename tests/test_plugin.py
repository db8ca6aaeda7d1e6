"""An out-of-tree method, found through its entry point, listed and run with no edit to clbench."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def plugin_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    target = tmp_path_factory.mktemp("plugin-site")
    for package in (ROOT / "examples" / "plugin", ROOT / "tests" / "plugins" / "broken"):
        _install(package, target)
    return target


def _install(package: Path, target: Path) -> None:
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--target", str(target), str(package)],
        check=True, capture_output=True,
    )


def _clbench(args: list[str], plugin_path: Path, cache: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(plugin_path), CLBENCH_CACHE=str(cache))
    return subprocess.run([sys.executable, "-m", "clbench", *args], capture_output=True, text=True, env=env, timeout=600)


@pytest.mark.slow
def test_plugin_is_listed_and_runs_a_four_task_sequence(plugin_path: Path, isolated_cache: Path, tmp_path: Path):
    listed = _clbench(["list"], plugin_path, isolated_cache)
    assert listed.returncode == 0, listed.stderr
    line = next(ln for ln in listed.stdout.splitlines() if ln.strip().startswith("replay"))
    assert "Experience replay" in line and "clbench-replay" in line

    # four tasks: the memory's mask is the union over three earlier tasks by the third
    res = _clbench(
        ["run", "--method", "replay", "--seq", "pendulum", "--out", str(tmp_path), "--quiet", "--no-record",
         "--set", "epochs=2", "--set", "protocol.eval_limit=4", "--set", "memory_per_task=50"],
        plugin_path, isolated_cache,
    )
    assert res.returncode == 0, res.stderr
    (run_dir,) = [p.parent for p in tmp_path.glob("*/replay/*/metrics.json")]
    assert len(json.loads((run_dir / "metrics.json").read_text())["final_success_per_task"]) == 4
    assert json.loads((run_dir / "versions.json").read_text())["plugins"] == {"clbench-replay": "0.1.0"}

    from clbench.leaderboard import row_from_run

    assert json.loads(row_from_run(run_dir)["plugins"]) == {"clbench-replay": "0.1.0"}


def test_a_builtin_run_records_no_plugin(finished_run):
    from clbench.leaderboard import row_from_run

    assert json.loads((finished_run.path / "versions.json").read_text())["plugins"] == {}
    assert row_from_run(finished_run.path)["plugins"] == "{}"


@pytest.mark.slow
def test_a_plugin_named_like_a_builtin_is_an_error(tmp_path_factory: pytest.TempPathFactory, isolated_cache: Path, tmp_path: Path):
    target = tmp_path_factory.mktemp("clash-site")
    _install(ROOT / "tests" / "plugins" / "clash", target)
    listed = _clbench(["list"], target, isolated_cache)
    assert listed.returncode == 2
    assert "finetune" in listed.stdout  # the listing itself still prints
    (error,) = listed.stderr.strip().splitlines()
    assert "'ewc'" in error and "clbench-clash" in error and "rename" in error

    res = _clbench(["run", "--method", "ewc", "--seq", "pendulum@0", "--out", str(tmp_path / "x")], target, isolated_cache)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and "clbench-clash" in res.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_broken_plugins_are_listed_as_broken_and_refused(plugin_path: Path, isolated_cache: Path, tmp_path: Path):
    listed = _clbench(["list"], plugin_path, isolated_cache)
    assert listed.returncode == 0, listed.stderr
    lines = {ln.split()[0]: ln for ln in listed.stdout.splitlines() if ln.startswith("  ")}
    assert "broken: RuntimeError: boom at import" in lines["broken_import"]
    assert "broken: TypeError" in lines["wrong_interface"] and "not a subclass of clbench.Method" in lines["wrong_interface"]
    assert "finetune" in lines and "replay" in lines  # the rest still lists

    for name, reason in (("broken_import", "boom at import"), ("wrong_interface", "not a subclass")):
        res = _clbench(["run", "--method", name, "--seq", "pendulum@0", "--out", str(tmp_path / name)], plugin_path, isolated_cache)
        assert res.returncode == 2
        assert len(res.stderr.strip().splitlines()) == 1 and reason in res.stderr
        assert not (tmp_path / name).exists()
