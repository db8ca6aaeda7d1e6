"""Recordings, figures and leaderboards made from a finished run."""

from __future__ import annotations

import json
import multiprocessing as mp
import shutil
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from clbench import integrity
from clbench import leaderboard as lb
from clbench.errors import ClbenchError
from clbench.protocol import RunRequest, execute, resolve

from .conftest import SEQ, SMALL


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("recorded")
    return execute(resolve(RunRequest(method="finetune", seq=SEQ, seed=0, out=out, overrides=SMALL, record=True)))


def _entities(rrd: Path) -> dict[str, list]:
    from rerun.chunk import RrdReader

    found: dict[str, list] = {}
    for chunk in RrdReader(str(rrd)).stream().to_chunks():
        path = str(chunk.entity_path).replace("\\@", "@")
        found.setdefault(path, []).append(chunk.to_record_batch())
    return found


@pytest.mark.slow
def test_recording_has_the_entities(recorded_run):
    rrd = recorded_run.path / "recording.rrd"
    assert rrd.stat().st_size > 10_000
    entities = _entities(rrd)
    names = set(entities)
    for needed in ("/eval/R", "/eval/grid/pendulum@0/tensor", "/eval/grid/pendulum@1/image", "/train/pendulum@0/train/policy_loss", "/eval/success/pendulum@1"):
        assert needed in names, sorted(names)[:40]
    assert any(n.startswith("/rollouts/pendulum@1/point0/robot/") for n in names)
    assert any(n.endswith("/site_paths") for n in names)
    # the R tensor has the matrix's shape
    batch = entities["/eval/R"][0]
    assert "epoch" not in batch.schema.names  # R lives on the after_task timeline only
    value = batch.column("Tensor:data")[0].as_py()[0]
    assert value["shape"] == [3, 2] and value["names"] == ["after", "task"]
    grid = entities["/eval/grid/pendulum@0/tensor"][0].column("Tensor:data")[0].as_py()[0]
    assert grid["shape"] == [8]  # the pendulum's test starts are not a regular grid


def test_figures_are_real_images(recorded_run):
    from PIL import Image

    figs = sorted((recorded_run.path / "figures").glob("*.png"))
    assert {f.name for f in figs} >= {"matrix.png", "curves.png", "grid-after-pendulum_1-pendulum_0.png"}
    for f in figs:
        img = np.asarray(Image.open(f).convert("L"), dtype=float)
        assert img.shape[0] > 200 and img.shape[1] > 200
        assert img.std() > 5  # not a blank canvas


def _publish(args: tuple[str, str]) -> int:
    run_dir, board = args
    return lb.publish([Path(run_dir)], Path(board))


@pytest.mark.slow
def test_concurrent_publishers_keep_every_row(recorded_run, tmp_path: Path):
    dirs = []
    for k in range(8):  # 8 distinct runs: copies of one with different seeds in their metrics
        d = tmp_path / f"run{k}"
        shutil.copytree(recorded_run.path, d, ignore=shutil.ignore_patterns("recording.rrd", "figures"))
        for name in ("metrics.json", "config.json"):
            m = json.loads((d / name).read_text())
            m["seed"] = 100 + k
            (d / name).write_text(json.dumps(m))
        integrity.write_manifest(d)  # a consistent run of another seed, sealed as a finished run is
        dirs.append(str(d))
    board = tmp_path / "board.csv"
    with mp.get_context("spawn").Pool(8) as pool:
        added = pool.map(_publish, [(d, str(board)) for d in dirs])
    assert sum(added) == 8
    frame = lb.read(board)
    assert sorted(frame["seed"]) == list(range(100, 108))
    assert lb.publish([Path(dirs[0])], board) == 0  # de-duplicated by run id and config hash
    assert len(lb.read(board)) == 8


def test_wrong_schema_is_refused(tmp_path: Path, recorded_run):
    bad = tmp_path / "bad.csv"
    bad.write_text("sequence,method,score\npeg,x,1\n")
    with pytest.raises(ClbenchError, match="schema"):
        lb.read(bad)
    with pytest.raises(ClbenchError, match="schema"):
        lb.publish([recorded_run.path], bad)
    assert bad.read_text() == "sequence,method,score\npeg,x,1\n"


@pytest.fixture(scope="module")
def board(recorded_run, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A leaderboard of 5 seeds whose successes are 0.2 .. 1.0 (copies of one run whose
    metrics.json is edited, taken as it is: what publish checks is tests/test_trust_on_read.py's)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(integrity, "verify_finished", _metrics_as_they_are)
        return _board(recorded_run, tmp_path_factory)


def _metrics_as_they_are(path: Path) -> dict:
    return json.loads((Path(path) / "metrics.json").read_text())


def _board(recorded_run, tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp_path = tmp_path_factory.mktemp("board")
    board = tmp_path / "boards"
    dirs = []
    for k, success in enumerate([0.2, 0.4, 0.6, 0.8, 1.0]):
        d = tmp_path / f"r{k}"
        shutil.copytree(recorded_run.path, d, ignore=shutil.ignore_patterns("recording.rrd", "checkpoints"))
        m = json.loads((d / "metrics.json").read_text())
        m.update(seed=k, average_success=success, final_success_per_task=[success, success])
        (d / "metrics.json").write_text(json.dumps(m))
        dirs.append(d)
    lb.publish(dirs, board / lb.leaderboard_name(SEQ.split(",")))
    return board


@pytest.mark.slow
def test_show_and_render_aggregate_across_seeds(board: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no library warning reaches the user
        agg = lb.aggregate(lb.read(board / lb.leaderboard_name(SEQ.split(","))))
    assert agg.loc[0, "seeds"] == 5
    assert agg.loc[0, "average_success"] == pytest.approx(0.6)
    assert agg.loc[0, "average_success_lo"] < 0.6 < agg.loc[0, "average_success_hi"]
    assert agg.loc[0, "iqm"] == pytest.approx(0.6)  # IQM of a symmetric set
    again = lb.aggregate(lb.read(board / lb.leaderboard_name(SEQ.split(","))))
    pd.testing.assert_frame_equal(agg, again)  # fixed random state
    md, page = lb.render(board)
    assert "finetune" in md.read_text() and (board / "figures").is_dir()
    assert "<table" in page.read_text()


def test_the_board_carries_the_interval_of_the_average(board: Path, recorded_run):
    """Each row has its episodes and the interval of its average success; shown, the episodes of
    all seeds add up and the episode interval is that of the mean over seeds."""
    frame = lb.read(board / lb.leaderboard_name(SEQ.split(",")))
    metrics = json.loads((recorded_run.path / "metrics.json").read_text())
    n = metrics["episodes_per_task"]
    assert n == [8, 8] and list(frame["episodes"]) == [16] * 5  # 2 tasks x eval_limit 8
    successes = [0.2, 0.4, 0.6, 0.8, 1.0]
    for success, lo, hi in zip(successes, frame["average_success_ci95_lo"], frame["average_success_ci95_hi"]):
        assert (lo, hi) == pytest.approx(lb.metrics.average_success_interval([success, success], n), abs=1e-9)
    agg = lb.aggregate(frame)
    lo, hi = lb.metrics.average_success_interval([s for s in successes for _ in n], n * 5)  # every seed's tasks at once
    assert agg.loc[0, "episodes"] == 80 and agg.loc[0, "episode_ci95_lo"] == pytest.approx(lo, abs=1e-8)
    assert agg.loc[0, "episode_ci95_hi"] == pytest.approx(hi, abs=1e-8) and lo < 0.6 < hi
    table = lb.render_markdown(frame)
    assert "| episode 95 % CI | episodes |" in table.splitlines()[0] and f"| [{lo:.3f}, {hi:.3f}] | 80 |" in table


def test_a_schema_2_board_reads_with_the_episode_columns_as_na(board: Path, tmp_path: Path):
    frame = lb.read(board / lb.leaderboard_name(SEQ.split(",")))
    old = frame.drop(columns=["episodes", "average_success_ci95_lo", "average_success_ci95_hi"]).assign(schema=2)
    path = tmp_path / "old.csv"
    old.to_csv(path, index=False)
    back = lb.read(path)
    assert (back["episodes"] == lb.NOT_AVAILABLE).all()
    assert "| n/a | n/a |" in lb.render_markdown(back)


def test_a_schema_5_board_shows_its_pooled_interval_as_na(board: Path, tmp_path: Path):
    """Schema 5's Wilson interval of all episodes pooled is another number than the average's
    interval: it is not read as one."""
    frame = lb.read(board / lb.leaderboard_name(SEQ.split(",")))
    old = frame.rename(columns={"average_success_ci95_lo": "average_success_wilson_lo",
                                "average_success_ci95_hi": "average_success_wilson_hi"}).assign(schema=5)
    path = tmp_path / "v5.csv"
    old.to_csv(path, index=False)
    back = lb.read(path)
    assert list(back.columns) == list(lb.COLUMNS) and (back["average_success_ci95_lo"] == lb.NOT_AVAILABLE).all()
    assert list(back["episodes"]) == [16] * 5 and "| n/a | 80 |" in lb.render_markdown(back)


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.slow
@pytest.mark.integration
def test_html_page_loads_in_headless_chromium(board: Path, tmp_path: Path):
    browser = _chromium()
    assert browser, "chromium is installed by scripts/test.sh; run the suite through it"
    _, page = lb.render(board)
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp_path / 'profile'}"]
    dom = subprocess.run([browser, *flags, "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120)
    assert "<table" in dom.stdout and "finetune" in dom.stdout
    assert all(f"<th>{t}</th>" in dom.stdout for t in SEQ.split(","))  # the per-task columns
    shot = tmp_path / "shot.png"
    subprocess.run([browser, *flags, f"--screenshot={shot}", "--window-size=1000,900", page.as_uri()], capture_output=True, timeout=120)
    from PIL import Image

    img = np.asarray(Image.open(shot).convert("RGB"), dtype=float)
    # the bar chart's blue and the table's text are on the page, not a blank or broken image
    blue = np.mean((img[..., 2] > 150) & (img[..., 0] < 80))
    dark = np.mean(img.mean(axis=2) < 100)
    assert blue > 0.002 and dark > 0.002


MEASURE = """<script>window.addEventListener('load', function () {
  var out = {images: [], tables: []};
  document.querySelectorAll('img').forEach(function (i) { out.images.push([i.clientWidth, i.naturalWidth]); });
  document.querySelectorAll('table').forEach(function (t) { out.tables.push(t.scrollWidth); });
  var pre = document.createElement('pre'); pre.id = 'measure'; pre.textContent = JSON.stringify(out);
  document.body.appendChild(pre);
});</script>"""


@pytest.mark.slow
@pytest.mark.integration
def test_the_committed_boards_render_within_10_s_readable_at_1400_px(tmp_path: Path):
    """Every figure at no less than its native width and every table within a 1400 px window, in
    headless Chromium; ``render`` of every committed board within 10 s."""
    import re
    import time

    browser = _chromium()
    assert browser, "chromium is installed by scripts/test.sh; run the suite through it"
    boards = tmp_path / "boards"
    shutil.copytree(Path(__file__).resolve().parents[1] / "leaderboards", boards)
    t0 = time.perf_counter()
    _, page = lb.render(boards)
    assert time.perf_counter() - t0 < 10.0
    measured = page.with_name("measured.html")
    measured.write_text(page.read_text().replace("</body>", MEASURE + "</body>"))
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--window-size=1400,1000", "--virtual-time-budget=5000",
             f"--user-data-dir={tmp_path / 'profile'}"]
    dom = subprocess.run([browser, *flags, "--dump-dom", measured.as_uri()], capture_output=True, text=True, timeout=120).stdout
    found = json.loads(re.search(r'<pre id="measure">(.*?)</pre>', dom).group(1).replace("&quot;", '"'))
    assert len(found["images"]) == len(list(boards.glob("*.csv"))) and len(found["tables"]) == len(found["images"])
    assert all(shown >= natural > 0 for shown, natural in found["images"]), found
    assert all(width <= 1400 for width in found["tables"]), found


def test_one_seed_shows_no_ci_and_boards_are_named_by_their_sequence(board: Path, tmp_path: Path):
    one = lb.read(board / lb.leaderboard_name(SEQ.split(","))).iloc[:1]
    agg = lb.aggregate(one)
    assert agg.loc[0, "seeds"] == 1 and pd.isna(agg.loc[0, "average_success_lo"]) and pd.isna(agg.loc[0, "iqm_hi"])
    assert "[CI n/a: 1 seed]" in lb.render_markdown(one)
    assert lb.leaderboard_name(["peg@0", "peg@1", "peg@2", "peg@3"]) == "peg4.csv"
    assert lb.leaderboard_name(["pendulum@0", "pendulum@1", "pendulum@2", "pendulum@3"]) == "pendulum.csv"
    assert lb.leaderboard_name(["peg", "door"]) == "peg-door.csv"  # no sequence of that name
    assert not [p.name for p in board.iterdir() if p.suffix == ".lock"]  # publishing left no lock file behind


def test_a_row_splits_its_wall_time_into_teacher_learning_and_evaluation(finished_run):
    row = lb.row_from_run(finished_run.path)
    phases = json.loads((finished_run.path / "timing.json").read_text())["phases"]
    assert {p["phase"] for p in phases} == {"teacher", "learn", "eval"}
    assert row["teacher_time_s"] >= 0 and row["learn_time_s"] > 0 and row["eval_time_s"] > 0
    assert row["wall_time_s"] == pytest.approx(row["learn_time_s"] + row["eval_time_s"], abs=2e-3)  # teacher data excluded


def test_configurations_of_one_method_are_labelled_by_their_settings_and_tasks_get_columns(recorded_run, tmp_path: Path,
                                                                                         monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setattr(integrity, "verify_finished", _metrics_as_they_are)  # edited copies stand for other configs
    board = tmp_path / "board.csv"
    dirs = []
    for k, (extra, config_hash) in enumerate([([], None), (["ewc_lambda=5"], "feedfacefe")]):
        d = tmp_path / f"r{k}"
        shutil.copytree(recorded_run.path, d, ignore=shutil.ignore_patterns("recording.rrd", "checkpoints"))
        config = json.loads((d / "config.json").read_text())
        config["overrides"] = [*config["overrides"], *extra]
        (d / "config.json").write_text(json.dumps(config))
        if config_hash:
            m = json.loads((d / "metrics.json").read_text())
            m["config_hash"] = config_hash
            (d / "metrics.json").write_text(json.dumps(m))
        dirs.append(d)
    lb.publish(dirs, board)
    frame = lb.read(board)
    labels = sorted(lb.aggregate(frame)["label"])
    assert len(labels) == 2 and labels[0] != labels[1] and any("ewc_lambda=5" in label for label in labels)
    assert not any("protocol." in label for label in labels)  # how results are taken is not a variant
    header = lb.render_markdown(frame).splitlines()[0]
    assert all(f" {t} |" in header for t in SEQ.split(","))


def test_figures_name_their_axes_mark_the_training_conditions_and_are_not_blank(finished_run):
    from PIL import Image

    from clbench import figures
    from clbench.registry import make_task

    tasks = [make_task(t) for t in SEQ.split(",")]
    grid = pd.read_csv(finished_run.path / "grids.csv", keep_default_na=False, na_values=[""])
    fig = figures.grid_figure(grid, tasks[-1].name, tasks[0].name, tasks[0].condition_labels,
                              [dict(c.params) for c in tasks[0].train_conditions()])
    ax = fig.axes[0]
    assert ax.get_xlabel() == "start angle (rad, 0 upright)" and ax.get_ylabel() == "start velocity (rad/s)"
    assert tasks[0].name in ax.get_title() and "success" in ax.get_title()
    marked = [c for c in ax.collections if c.get_label() == "training condition"]
    assert len(marked) == 1 and len(marked[0].get_offsets()) == len(tasks[0].train_conditions())
    legend = ax.get_legend()
    assert legend is not None and legend.get_bbox_to_anchor().x0 >= ax.get_window_extent().x1 - 1  # beside the axes

    matrix = pd.read_csv(finished_run.path / "matrix.csv")
    names = list(matrix.columns[1:])
    fig = figures.matrix_figure(matrix[names].to_numpy(float), names)
    assert len(fig.axes[0].texts) == matrix[names].size and fig.axes[0].get_ylabel() == "after learning task i"

    written = figures.write_figures(finished_run.path, tasks)
    assert {p.name for p in written} >= {"matrix.png", "curves.png"}
    for path in written:
        img = np.asarray(Image.open(path).convert("L"), dtype=float)
        assert img.shape[0] > 200 and img.shape[1] > 300 and img.std() > 10  # drawn, not blank
