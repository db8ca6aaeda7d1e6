"""An out-of-tree method, found through its entry point, listed and run with no edit to clbench."""

from __future__ import annotations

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
        subprocess.run(
            [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
             "--target", str(target), str(package)],
            check=True, capture_output=True,
        )
    return target


def _clbench(args: list[str], plugin_path: Path, cache: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(plugin_path), CLBENCH_CACHE=str(cache))
    return subprocess.run([sys.executable, "-m", "clbench", *args], capture_output=True, text=True, env=env, timeout=600)


def test_plugin_is_listed_and_runs(plugin_path: Path, isolated_cache: Path, tmp_path: Path):
    listed = _clbench(["list"], plugin_path, isolated_cache)
    assert listed.returncode == 0, listed.stderr
    line = next(ln for ln in listed.stdout.splitlines() if ln.strip().startswith("replay"))
    assert "Experience replay" in line and "clbench-replay" in line

    res = _clbench(
        ["run", "--method", "replay", "--seq", "pendulum@0,pendulum@1", "--out", str(tmp_path), "--quiet",
         "--set", "epochs=3", "--set", "protocol.eval_limit=4", "--set", "memory_per_task=50"],
        plugin_path, isolated_cache,
    )
    assert res.returncode == 0, res.stderr
    metrics = list(tmp_path.glob("*/replay/*/metrics.json"))
    assert len(metrics) == 1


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
