"""Every error a user can cause: one line on stderr, exit 2, nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest

from clbench.cli import main

BASE = ["run", "--method", "finetune", "--seq", "pendulum@0", "--quiet"]


def _fails(capsys, argv: list[str], expect: str) -> str:
    with pytest.raises(SystemExit) as exc_info:
        code = main(argv)
        raise SystemExit(code)
    assert exc_info.value.code == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert expect in lines[0], lines[0]
    return lines[0]


CASES = [
    (["run", "--method", "fintune", "--seq", "pendulum"], "did you mean 'finetune'"),
    (["run", "--method", "finetune", "--seq", "pendulm"], "unknown task or sequence 'pendulm'"),
    (["run", "--method", "finetune", "--seq", ""], "--seq is empty"),
    (["run", "--method", "finetune", "--seq", "pendulum@0,,pendulum@1"], "malformed --seq"),
    (["run", "--method", "finetune", "--seq", "pendulum@0,pendulum@0"], "twice"),
    (["run", "--method", "finetune", "--seq", "pendulum,pendulum@1"], "twice"),
    (BASE + ["--set", "epoch=3"], "unknown method finetune key 'epoch' (did you mean 'epochs'?)"),
    (BASE + ["--set", "epochs=three"], "wants int"),
    (BASE + ["--set", "curve_every=5"], "it is a protocol key: protocol.curve_every"),
    (BASE + ["--set", "epochs=0"], "must be >= 1"),
    (BASE + ["--set", "lr=0"], "must be > 0.0"),
    (BASE + ["--set", "lr=-1e-3"], "must be > 0.0"),
    (BASE + ["--set", "batch_size=0"], "must be >= 1"),
    (BASE + ["--set", "epochs"], "is not KEY=VALUE"),
    (BASE + ["--set", "foo.epochs=3"], "unknown namespace 'foo'"),
    (BASE + ["--set", "epochs@door=3"], "not a task of this sequence"),
    (BASE + ["--set", "task.torque_limt=2"], "did you mean 'torque_limit'"),
    (BASE + ["--set", "task.torque_limit=-2"], "must be > 0.0"),
    (BASE + ["--set", "protocol.probe_steps=0"], "must be >= 1"),
    (BASE + ["--seed", "1.5"], "seed must be a non-negative integer"),
    (BASE + ["--seed", "-3"], "seed must be a non-negative integer"),
    (["run", "--seq", "pendulum"], "the following arguments are required: --method"),
    (["frobnicate"], "invalid choice"),
]


@pytest.mark.parametrize("argv,expect", CASES, ids=[" ".join(c[0][1:])[:60] for c in CASES])
def test_bad_input_one_line_exit_2_nothing_written(capsys, tmp_path: Path, argv, expect):
    out = tmp_path / "out"
    full = argv + (["--out", str(out)] if argv and argv[0] == "run" and "--method" in argv else [])
    _fails(capsys, full, expect)
    assert not out.exists()


def test_unwritable_out(capsys, tmp_path: Path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        import os

        if os.access(locked, os.W_OK):  # root ignores permission bits: use a file as the parent
            target = tmp_path / "a_file"
            target.write_text("x")
            _fails(capsys, BASE + ["--out", str(target / "sub")], "is not a directory")
        else:
            _fails(capsys, BASE + ["--out", str(locked / "sub")], "not writable")
    finally:
        locked.chmod(0o700)


def test_existing_foreign_directory_is_refused(capsys, tmp_path: Path):
    from clbench.protocol import RunRequest, resolve

    run = resolve(RunRequest(method="finetune", seq="pendulum@0", out=tmp_path))
    run.path.mkdir(parents=True)
    (run.path / "notes.txt").write_text("mine")
    _fails(capsys, BASE + ["--out", str(tmp_path)], "is not a clbench run directory")
    assert sorted(p.name for p in run.path.iterdir()) == ["notes.txt"]
