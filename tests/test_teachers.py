"""Shipped teacher datasets, the quality gate, selection by success, and where runs get their data."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from clbench import leaderboard as lb
from clbench import teachers
from clbench.cli import main
from clbench.control.teacher import most_successful
from clbench.data import TeacherDataset
from clbench.errors import ClbenchError
from clbench.protocol import run
from clbench.registry import expand_sequence, make_task

PAPER_TASKS = ("peg", "door", "pendulum@0", "pendulum@1", "pendulum@2", "pendulum@3", "peg@0", "peg@1", "peg@2", "peg@3")
TINY = ["epochs=2", "protocol.eval_limit=4"]


def _refuse_generation(monkeypatch) -> None:
    def refuse(self, config, seed):
        raise AssertionError(f"teacher code ran for {self.name}")

    monkeypatch.setattr(teachers, "generate", refuse)


def _shipped_default(name: str, monkeypatch) -> tuple:
    """The task, its shipped manifest and the dataset a default run resolves, with generation
    refused: the shipped data must be what the default teacher would make."""
    _refuse_generation(monkeypatch)
    task = make_task(name)
    manifest = teachers.shipped_manifest(name)
    assert manifest is not None, f"no shipped dataset for {name}"
    assert manifest["key"] == teachers.key_for(task, teachers.config_for(task))  # the default teacher's data
    resolved = teachers.resolve(task, teachers.config_for(task), message=lambda _: None)
    assert resolved.source == "shipped"
    return task, manifest, resolved


@pytest.mark.parametrize("name", PAPER_TASKS)
def test_every_paper_task_ships_a_dataset_that_matches_its_manifest(name: str, monkeypatch):
    task, manifest, resolved = _shipped_default(name, monkeypatch)
    assert min(teachers.success_per_condition(resolved.dataset)) >= 0.9  # the gate's threshold
    assert manifest["success_per_condition"] == teachers.success_per_condition(resolved.dataset)
    assert manifest["made_by"]["blas"]["cpu"] and manifest["made_by"]["clbench"]
    assert len(manifest["nominal_success_per_condition"]) == len(task.train_conditions())


# mw-peg-door, rs-lift-door and CW10's ten
EXTENSION_TASKS = ("mw-peg-insert-side", "mw-door-open", "rs-lift", "rs-door", *expand_sequence("cw10", load=False))


@pytest.mark.parametrize("name", EXTENSION_TASKS)
def test_the_extension_pairs_ship_their_scripted_experts_data(name: str, monkeypatch):
    task, manifest, resolved = _shipped_default(name, monkeypatch)
    assert resolved.dataset.states.shape[0] == len(task.train_conditions())
    threshold, per = task.teacher_gate()
    assert per == "mean" and float(np.mean(resolved.dataset.success)) >= threshold
    assert manifest["gate"]["threshold"] == threshold and manifest["made_by"]["clbench"]


def test_a_damaged_shipped_dataset_is_an_error(tmp_path: Path, monkeypatch, capsys):
    shipped = tmp_path / "datasets"
    shutil.copytree(teachers.SHIPPED, shipped)
    monkeypatch.setattr(teachers, "SHIPPED", shipped)
    monkeypatch.setenv("CLBENCH_CACHE", str(tmp_path / "cache"))
    raw = (shipped / "pendulum_1.npz").read_bytes()
    (shipped / "pendulum_1.npz").write_bytes(raw[:-20] + bytes(20))
    task = make_task("pendulum@1")
    with pytest.raises(ClbenchError, match="shipped teacher dataset .*pendulum_1.npz is damaged"):
        teachers.resolve(task, teachers.config_for(task))
    out = tmp_path / "runs"
    assert main(["run", "--method", "finetune", "--seq", "pendulum@1", "--out", str(out), "--quiet", "--no-record",
                 *[a for o in TINY for a in ("--set", o)]]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "damaged" in err[0]
    assert not out.exists() or not any(out.rglob("config.json"))  # nothing of the run was written
    # the wrong structure with a matching checksum is refused too
    manifest = json.loads((shipped / "pendulum_1.json").read_text())
    bad = TeacherDataset(np.zeros((2, 3, 4)), np.zeros((2, 3, 1)), np.zeros(2, np.int64), np.ones(2, bool)).to_bytes(True)
    (shipped / "pendulum_1.npz").write_bytes(bad)
    manifest["sha256"] = teachers.hashlib.sha256(bad).hexdigest()
    (shipped / "pendulum_1.json").write_text(json.dumps(manifest))
    with pytest.raises(ClbenchError, match="dims 4/1"):
        teachers.resolve(task, teachers.config_for(task))


def test_headline_run_from_shipped_data_with_generation_refused(tmp_path: Path, monkeypatch):
    monkeypatch.setenv("CLBENCH_CACHE", str(tmp_path / "empty-cache"))
    _refuse_generation(monkeypatch)
    res = run("pgpl", "peg,door", seed=0, out=tmp_path / "runs", overrides=TINY)
    record = json.loads((res.path / "teachers.json").read_text())
    assert {t: r["source"] for t, r in record.items()} == {"peg": "shipped", "door": "shipped"}
    for name, r in record.items():
        assert r["sha256"] == teachers.shipped_manifest(name)["sha256"] and r["shipped"]
    row = lb.row_from_run(res.path)
    assert json.loads(row["teachers"]) == {t: r["sha256"] for t, r in record.items()}
    assert not (tmp_path / "empty-cache").exists() or not any((tmp_path / "empty-cache").rglob("*.npz"))


def test_regenerated_teachers_are_used_and_recorded_when_asked(tmp_path: Path, monkeypatch):
    monkeypatch.setenv("CLBENCH_CACHE", str(tmp_path / "cache"))
    messages: list[str] = []
    task = make_task("pendulum@0")
    resolved = teachers.resolve(task, teachers.config_for(task), messages.append, source="regenerated")
    assert resolved.source == "generated" and any("not the shipped dataset" in m for m in messages)
    assert any(m.startswith("teacher pendulum@0 seed 0: noisy success per condition") for m in messages)
    res = run("finetune", "pendulum@0", seed=0, out=tmp_path / "runs", overrides=[*TINY, "protocol.teachers=regenerated"])
    record = json.loads((res.path / "teachers.json").read_text())["pendulum@0"]
    assert record["source"] == "cache" and not record["shipped"] and record["sha256"] == resolved.dataset.metadata["sha256"]


def _fake_dataset(success: list[bool], n_conditions: int = 1) -> TeacherDataset:
    n = len(success)
    return TeacherDataset(np.zeros((n, 3, 3)), np.zeros((n, 3, 1)), np.arange(n, dtype=np.int64) % n_conditions,
                          np.asarray(success, bool), metadata={"seed": None})


def test_the_gate_retries_the_next_teacher_seed_then_stops_in_one_line(monkeypatch):
    task = make_task("pendulum@2")
    seeds: list[int] = []
    quality = {0: [True] * 8 + [False] * 2, 1: [True] * 10}

    def fake(self, config, seed):
        seeds.append(seed)
        return _fake_dataset(quality.get(seed, [False] * 10))

    monkeypatch.setattr(teachers, "generate", fake)
    messages: list[str] = []
    dataset = teachers.generate_gated(task, teachers.config_for(task), messages.append)
    assert seeds == [0, 1]  # 0.8 < 0.9 at seed 0: retried with seed 1
    assert [a["seed"] for a in dataset.metadata["gate"]["attempts"]] == [0, 1]
    assert "noisy success per condition 0.80" in messages[1]
    quality.clear()
    seeds.clear()
    with pytest.raises(ClbenchError, match=r"pendulum@2: condition 0 .* reached noisy success 0.00 < 0.9 with teacher seeds 0-2"):
        teachers.generate_gated(task, teachers.config_for(task), lambda _: None)
    assert seeds == [0, 1, 2]


def test_selection_by_success_prefers_success_then_cost_then_the_recent():
    assert most_successful([0.4, 1.0, 0.6], [1.0, 5.0, 0.0]) == 1
    assert most_successful([1.0, 1.0, 0.2], [3.0, 2.0, 0.0]) == 1  # tie: the lower cost
    assert most_successful([0.8, 0.8], [2.0, 2.0]) == 0  # full tie: the more recent
    assert most_successful([0.0, 0.2], [float("inf"), float("inf")]) == 1


def test_a_v1_leaderboard_reads_with_the_new_columns_as_na(finished_run, tmp_path: Path):
    row = lb.row_from_run(finished_run.path)
    old = {k: v for k, v in row.items() if lb.ADDED_IN.get(k, 1) <= 1}
    old["schema"] = 1
    path = tmp_path / "v1.csv"
    pd.DataFrame([old]).to_csv(path, index=False)
    frame = lb.read(path)
    assert list(frame.columns) == list(lb.COLUMNS) and frame["teachers"].iloc[0] == lb.NOT_AVAILABLE
    assert lb.publish([finished_run.path], path) == 0  # same run, same results: already present
    assert main(["leaderboard", "show", "--dir", str(tmp_path)]) == 0


def test_the_package_carries_the_datasets(tmp_path: Path):
    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path), str(root)],
                   check=True, capture_output=True)
    (wheel,) = tmp_path.glob("clbench-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for name in PAPER_TASKS:
        stem = name.replace("@", "_")
        assert {f"clbench/datasets/{stem}.npz", f"clbench/datasets/{stem}.json"} <= names
