"""The documentation says what exists: its paths and links resolve, the README's results table
is the one the reports give, and the README's plugin runs as written."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from clbench import summary

ROOT = Path(__file__).resolve().parents[1]
TOP = ("clbench", "docs", "benchmarks", "scripts", "studies", "examples", "tests", "leaderboards")
# a repo path as prose names it: a top folder, then path characters up to a space or punctuation
PATH = re.compile(r"(?<![\w./~-])((?:" + "|".join(TOP) + r")/[\w./@-]*)")
LINK = re.compile(r"\]\(([^)\s]+)\)")
GYM_ID = re.compile(r"clbench/[A-Z]\w*-v\d+")
FORBIDDEN = re.compile(r"[Ss]essions? [0-9]|[Aa]nother engineer|[Ii]ssue #?[0-9]|this b[o]x|[0-9]-core b[o]x"
                       r"|design\.md|\.\./shared|reference/[\w-]+\.md")  # the last three: notes outside the repository


def _files(*patterns: str) -> list[Path]:
    skip = {".venv", "build", "__pycache__", ".git"}
    found = {p for pattern in patterns for p in ROOT.glob(pattern)}
    return sorted(p for p in found if p.is_file() and not skip & set(p.relative_to(ROOT).parts) and "egg-info" not in str(p))


MARKDOWN = _files("*.md", "docs/**/*.md", "benchmarks/*.md", "leaderboards/*.md", "examples/**/*.md")
SOURCES = _files("clbench/**/*.py", "benchmarks/*.py", "studies/*.py", "scripts/*.py", "scripts/*.sh", "examples/**/*.py")


def _named_paths(text: str) -> set[str]:
    out = set()
    for match in PATH.finditer(text):
        path = match.group(1).rstrip(".")
        following = text[match.end(1):match.end(1) + 1]
        if following in "<*{" and following or GYM_ID.fullmatch(path) or path.endswith("/.."):
            continue  # a pattern (leaderboards/<target>.md), not a file
        out.add(path)
    return out


@pytest.mark.parametrize("path", MARKDOWN + SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_named_path_exists(path: Path):
    missing = sorted(p for p in _named_paths(path.read_text()) if not (ROOT / p).exists())
    assert not missing, f"{path.relative_to(ROOT)} names paths that do not exist: {missing}"


WRITTEN = {"index.md", "README.md"}  # names of files clbench writes (a leaderboard page) or of every folder's readme


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_markdown_file_a_docstring_names_exists(path: Path):
    names = {p.name for p in MARKDOWN} | WRITTEN
    missing = sorted(set(re.findall(r"``([\w.-]+\.md)``", path.read_text())) - names)
    assert not missing, f"{path.relative_to(ROOT)} names markdown files that are not in the repository: {missing}"


@pytest.mark.parametrize("path", MARKDOWN, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_markdown_link_resolves(path: Path):
    broken = []
    for target in LINK.findall(path.read_text()):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        if not (path.parent / target.split("#")[0]).exists():
            broken.append(target)
    assert not broken, f"{path.relative_to(ROOT)} links to what does not exist: {broken}"


def test_the_path_check_sees_a_missing_file():
    assert _named_paths("see `docs/nosuch.md` and clbench/tasks/peg.py.") == {"docs/nosuch.md", "clbench/tasks/peg.py"}
    assert _named_paths("leaderboards/<target>.md, clbench/PegInsertion-v0") == set()


@pytest.mark.parametrize("path", MARKDOWN + SOURCES + _files("tests/*.py"), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_file_speaks_of_how_the_project_is_made(path: Path):
    hits = [m.group(0) for m in FORBIDDEN.finditer(path.read_text())]
    assert not hits, f"{path.relative_to(ROOT)}: {hits}"


def test_the_readme_results_table_is_the_reports(tmp_path: Path):
    readme = (ROOT / "README.md").read_text()
    block = readme.split(summary.BEGIN, 1)[1].split(summary.END, 1)[0].strip()
    assert block == (summary.validity_table(ROOT / "leaderboards", ROOT) + summary.table(ROOT / "leaderboards", ROOT)).strip()
    assert block.count("\n") >= 5  # the reports are there and were read

    copy = tmp_path / "README.md"
    copy.write_text(readme.replace("| pgpl |", "| stale |"))
    assert summary.update(copy, ROOT / "leaderboards") and "| stale |" not in copy.read_text()


def _readme_files() -> dict[str, str]:
    """The README's plugin: each fenced block whose first line is ``# clbench-anchor/<path>``."""
    blocks = re.findall(r"```[a-z]*\n# (clbench-anchor/[^\n]+)\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    return {path.strip(): body for path, body in blocks}


@pytest.mark.slow
@pytest.mark.integration
def test_the_readme_plugin_runs_as_written(tmp_path: Path, isolated_cache: Path):
    files = _readme_files()
    assert set(files) == {"clbench-anchor/pyproject.toml", "clbench-anchor/clbench_anchor/__init__.py"}
    imports = re.findall(r"^(?:from|import) (\S+)", files["clbench-anchor/clbench_anchor/__init__.py"], re.M)
    assert set(imports) <= {"dataclasses", "torch", "clbench"}  # only what the README names
    for rel, body in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(body)
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--target", str(site),
                    str(tmp_path / "clbench-anchor")], check=True, capture_output=True)
    env = dict(os.environ, PYTHONPATH=str(site), CLBENCH_CACHE=str(isolated_cache))

    def clbench(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "clbench", *args], capture_output=True, text=True, env=env, timeout=600)

    listed = clbench("list")
    assert listed.returncode == 0, listed.stderr
    assert any(ln.split()[:1] == ["anchor"] and "clbench-anchor" in ln for ln in listed.stdout.splitlines())
    out = tmp_path / "runs"
    res = clbench("run", "--method", "anchor", "--seq", "pendulum", "--out", str(out), "--quiet", "--no-record",
                  "--set", "strength=10", "--set", "epochs=2", "--set", "protocol.eval_limit=4")
    assert res.returncode == 0, res.stderr
    (metrics,) = out.glob("*/anchor/*/metrics.json")
    assert '"forgetting"' in metrics.read_text()


@pytest.mark.slow
@pytest.mark.integration
def test_the_readme_sb3_snippet_runs_as_written(isolated_cache: Path, tmp_path: Path):
    (code,) = [b for b in re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S) if "SAC(" in b]
    # one torch thread, as clbench runs: SB3's default of every core is 20x slower on a shared machine
    # SB3's default logger, which the snippet keeps, makes a log folder: in the test's own directory
    logs = tmp_path / "sb3-logs"
    env = dict(os.environ, CLBENCH_CACHE=str(isolated_cache), PYTHONWARNINGS="error::UserWarning", OMP_NUM_THREADS="1",
               SB3_LOGDIR=str(logs))
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]  # both checkers pass without a warning
    assert logs.is_dir()  # SB3 logged there, not to a new SB3-<date> folder in the temp dir


@pytest.mark.parametrize("code", [
    "import gymnasium as gym; env = gym.make('clbench:clbench/PegInsertion-v0')",
    "import clbench, gymnasium as gym; env = gym.make('clbench/DoorOpening-v0')",
    "import gymnasium as gym, clbench; env = gym.make('clbench/Pendulum-v0', normalize_actions=True)",
])
@pytest.mark.integration
def test_gymnasium_finds_the_ids_without_glue(code: str):
    probe = code + "; import sys; print(env.action_space.shape, sorted(m for m in ('torch',) if m in sys.modules))"
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip().endswith("[]")  # making an env does not load torch


@pytest.mark.integration
def test_import_clbench_registers_the_ids_without_loading_gymnasium_or_a_simulator():
    probe = ("import sys, clbench; loaded = [m for m in ('gymnasium', 'mujoco', 'torch') if m in sys.modules]; "
             "import gymnasium; from clbench.gym_ids import GYM_IDS; "
             "print(loaded, all(i in gymnasium.registry for i in GYM_IDS))")
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["[]", "True"]
