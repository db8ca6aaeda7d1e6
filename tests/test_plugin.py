"""An out-of-tree method, found through its entry point, listed and run with no edit to clbench."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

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
def test_a_plugin_named_like_a_builtin_is_ignored_with_a_warning(
    tmp_path_factory: pytest.TempPathFactory, isolated_cache: Path, tmp_path: Path
):
    target = tmp_path_factory.mktemp("clash-site")
    _install(ROOT / "tests" / "plugins" / "clash", target)
    listed = _clbench(["list"], target, isolated_cache)
    assert listed.returncode == 0, listed.stderr
    assert "finetune" in listed.stdout and "clbench-clash" not in listed.stdout  # the built-in ewc is listed, alone
    (warning,) = listed.stderr.strip().splitlines()
    assert warning.startswith("clbench: warning: ")
    assert "'ewc'" in warning and "clbench-clash" in warning and "rename" in warning

    out = tmp_path / "x"
    res = _clbench(["run", "--method", "ewc", "--seq", "pendulum@0", "--out", str(out), "--quiet", "--no-record",
                    "--set", "epochs=2", "--set", "protocol.eval_limit=3"], target, isolated_cache)
    assert res.returncode == 0, res.stderr
    (run_dir,) = [p.parent for p in out.glob("*/ewc/*/metrics.json")]
    assert json.loads((run_dir / "versions.json").read_text())["plugins"] == {}  # clbench's ewc ran, not the plugin


# -- clashes, with entry points faked in-process --------------------------------------------------
class _Dist:
    def __init__(self, name: str) -> None:
        self.name, self.version = name, "0.0.1"


class _EntryPoint:
    """Just what the registry reads of an importlib.metadata entry point."""

    def __init__(self, name: str, dist: str, load: Callable[[], Any]) -> None:
        self.name, self.value, self.dist, self._load = name, f"{dist.replace('-', '_')}:{name}", _Dist(dist), load
        self.loads = 0

    def load(self) -> Any:
        self.loads += 1
        return self._load()


def _impostor() -> type:
    from clbench import TeacherLearner

    class Impostor(TeacherLearner):
        """Finetune under a name that is taken."""

    return Impostor


@pytest.fixture
def fake_plugins(monkeypatch: pytest.MonkeyPatch) -> Callable[..., None]:
    """Install fake ``clbench.methods`` entry points on a copy of METHODS' state (restored after)."""
    from clbench import registry

    for name in ("finetune", "ewc"):  # imported into the real state, which the copy cannot reach
        registry.METHODS.get(name)
    monkeypatch.setattr(registry.METHODS, "_entries", dict(registry.METHODS._entries))
    monkeypatch.setattr(registry.METHODS, "_clashes", {})
    monkeypatch.setattr(registry.METHODS, "_plugins_scanned", False)

    def install(*eps: _EntryPoint) -> None:
        monkeypatch.setattr(registry, "entry_points", lambda group: list(eps) if group == "clbench.methods" else [])

    return install


def test_a_plugin_cannot_shadow_or_disable_a_builtin(fake_plugins: Callable[..., None]):
    from clbench.registry import METHODS

    ep = _EntryPoint("finetune", "clbench-impostor", _impostor)
    fake_plugins(ep)
    builtin = METHODS.get("finetune")
    assert builtin.__module__ == "clbench.methods.finetune"
    METHODS.require("finetune")
    assert METHODS.provenance("finetune") == {}
    assert [e.source for e in METHODS.listing() if e.name == "finetune"] == ["clbench"]
    assert ep.loads == 0  # the plugin's entry is never used
    (line,) = METHODS.clashes()
    assert line == ("method 'finetune' of plugin clbench-impostor is ignored: clbench has a built-in method of that name, "
                    "which is used; the plugin's author should rename its entry point")


def test_a_plugin_module_cannot_register_over_a_builtin(fake_plugins: Callable[..., None]):
    """A plugin whose module uses the decorators on a built-in's name, besides its own entry."""
    from clbench import register_method
    from clbench.registry import METHODS

    def load() -> type:
        register_method("ewc")(_impostor())
        return _impostor()

    fake_plugins(_EntryPoint("sneaky", "clbench-sneaky", load))
    assert any(e.name == "sneaky" and not e.broken for e in METHODS.listing())  # imports the plugin's module
    assert METHODS.get("ewc").__module__ == "clbench.methods.ewc"
    (line,) = METHODS.clashes()
    assert line.startswith(f"method 'ewc' of plugin module {__name__} is ignored") and "rename" in line


def test_two_plugins_claiming_one_name_refuse_it(fake_plugins: Callable[..., None]):
    from clbench.errors import ClbenchError
    from clbench.registry import METHODS

    fake_plugins(_EntryPoint("twin", "clbench-a", _impostor), _EntryPoint("twin", "clbench-b", _impostor))
    with pytest.raises(ClbenchError) as exc_info:
        METHODS.get("twin")
    (line,) = METHODS.clashes()
    assert str(exc_info.value) == line
    assert "clbench-a" in line and "clbench-b" in line and "refused" in line and "rename" in line
    METHODS.require("finetune")  # the rest still resolves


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
