"""A recording that cannot be written (full disk, failed write, failed rename) ends the run with
one line and exit 2, in bounded time, leaving no ``recording.rrd`` and no temporary file, and
``--resume`` with the space back finishes the run as an unbroken one would have."""

from __future__ import annotations

import errno
import io
import os
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from clbench import recording
from clbench.cli import main

ARGS = ["run", "--method", "finetune", "--seq", "pendulum@0", "--set", "epochs=2", "--set", "protocol.eval_limit=3", "--quiet"]
RUN = Path("pendulum_0") / "finetune"  # the run dir is RUN / seed0-<hash> under --out
LIMIT = 120.0  # seconds one CLI call may take before it counts as hung


def _full() -> OSError:
    return OSError(errno.ENOSPC, "No space left on device")


def _bounded(argv: list[str]) -> int:
    """``main(argv)`` in a daemon thread: a hang fails the test instead of blocking it."""
    outcome: dict[str, Any] = {}

    def target() -> None:
        try:
            outcome["code"] = main(argv)
        except BaseException as exc:  # a traceback, reported below
            outcome["exc"] = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(LIMIT)
    assert not thread.is_alive(), f"clbench {' '.join(argv[:2])} still running after {LIMIT:g} s"
    assert "exc" not in outcome, f"raised {outcome.get('exc')!r} instead of exiting"
    return int(outcome["code"])


def _run_dir(out: Path) -> Path:
    (path,) = (out / RUN).iterdir()
    return path


def _leftovers(run_dir: Path) -> list[str]:
    return sorted(p.name for p in run_dir.rglob("*") if "recording" in p.name)


def _assert_one_line_failure(code: int, capfd: pytest.CaptureFixture[str], run_dir: Path) -> str:
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("clbench: error:"), err
    assert "Traceback" not in err
    assert _leftovers(run_dir) == []
    return lines[0]


def _entity_paths(rrd: Path) -> list[str]:
    import rerun as rr

    reader = rr.chunk.RrdReader(rrd)
    reader.store()  # the footer (chunk manifest) is there: the file is complete
    return sorted({chunk.entity_path for chunk in reader.stream().to_chunks()})


@pytest.fixture(scope="module")
def unbroken(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The run dir of the same run, never interrupted."""
    out = tmp_path_factory.mktemp("unbroken")
    assert main([*ARGS, "--out", str(out)]) == 0
    return _run_dir(out)


def _assert_resume_matches(out: Path, unbroken: Path) -> None:
    assert _bounded([*ARGS, "--out", str(out), "--resume"]) == 0
    run_dir = _run_dir(out)
    assert (run_dir / "metrics.json").read_bytes() == (unbroken / "metrics.json").read_bytes()
    assert _entity_paths(run_dir / "recording.rrd") == _entity_paths(unbroken / "recording.rrd")
    assert _leftovers(run_dir) == ["recording.rrd"]


# -- simulated failures of the recording's own file, everything else written as usual ------------
def _is_recording_fd(fd: int) -> bool:
    try:
        return "recording.rrd" in os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
        return False


class _FillsUp(io.RawIOBase):
    """A file that takes ``room`` bytes, then fails every write with ENOSPC."""

    def __init__(self, fh: Any, room: int) -> None:
        self.fh, self.room = fh, room

    def writable(self) -> bool:
        return True

    def write(self, data: Any) -> int:
        data = bytes(data)
        if len(data) > self.room:
            self.fh.write(data[: self.room])
            self.room = 0
            self.fh.flush()
            raise _full()
        self.room -= len(data)
        return self.fh.write(data)

    def fileno(self) -> int:
        return self.fh.fileno()

    def close(self) -> None:
        self.fh.close()
        super().close()


def _patch_create(mp: pytest.MonkeyPatch) -> None:
    real = tempfile.mkstemp

    def mkstemp(*args: Any, **kwargs: Any) -> Any:
        if "recording.rrd" in str(kwargs.get("prefix", "")):
            raise _full()
        return real(*args, **kwargs)

    mp.setattr(tempfile, "mkstemp", mkstemp)


def _patch_write(mp: pytest.MonkeyPatch, room: int) -> None:
    real = os.fdopen

    def fdopen(fd: int, *args: Any, **kwargs: Any) -> Any:
        fh = real(fd, *args, **kwargs)
        return _FillsUp(fh, room) if _is_recording_fd(fd) else fh

    mp.setattr(os, "fdopen", fdopen)


def _patch_fsync(mp: pytest.MonkeyPatch) -> None:
    real = os.fsync

    def fsync(fd: int) -> None:
        if _is_recording_fd(fd):
            raise _full()
        real(fd)

    mp.setattr(os, "fsync", fsync)


def _patch_rename(mp: pytest.MonkeyPatch) -> None:
    real = os.replace

    def replace(src: Any, dst: Any, *args: Any, **kwargs: Any) -> None:
        if Path(dst).name == "recording.rrd":
            raise _full()
        real(src, dst, *args, **kwargs)

    mp.setattr(os, "replace", replace)


def _patch_encode(mp: pytest.MonkeyPatch) -> None:
    """Rerun's flush gives up once: its timeout expires with the recording not taken."""
    import math

    import rerun as rr

    real = rr.BinaryStream.read
    calls: list[dict[str, Any]] = []

    def read(self: Any, **kwargs: Any) -> bytes:
        assert math.isfinite(kwargs.get("flush_timeout_sec", math.inf)), "read the recording without a timeout"
        calls.append(kwargs)
        if len(calls) == 1:
            raise RuntimeError("flush timed out")
        return real(self, **kwargs)

    mp.setattr(rr.BinaryStream, "read", read)


POINTS: dict[str, Callable[[pytest.MonkeyPatch], None]] = {
    "no room for the file": _patch_create,
    "full at the first write": lambda mp: _patch_write(mp, 0),
    "full in the middle": lambda mp: _patch_write(mp, 20_000),
    "full at the fsync": _patch_fsync,
    "full at the rename": _patch_rename,
    "rerun times out": _patch_encode,
}


def _fail_at(point: str, out: Path, capfd: pytest.CaptureFixture[str]) -> str:
    with pytest.MonkeyPatch.context() as mp:
        POINTS[point](mp)
        code = _bounded([*ARGS, "--out", str(out)])
    line = _assert_one_line_failure(code, capfd, _run_dir(out))
    assert "recording" in line and "--resume" in line
    if point != "rerun times out":
        assert "No space left on device" in line
    return line


@pytest.mark.parametrize("point", list(POINTS))
def test_a_recording_that_cannot_be_written_is_one_line(point: str, tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    _fail_at(point, tmp_path / "out", capfd)


def test_resume_after_a_failed_recording_matches_an_unbroken_run(
    unbroken: Path, tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    _fail_at("full in the middle", out, capfd)
    _assert_resume_matches(out, unbroken)


# -- a real, tiny file system, filled up just before the recording is written ---------------------
@pytest.fixture
def small_fs(tmp_path: Path) -> Iterator[Path]:
    """A 4 MiB tmpfs (root only; skipped where it cannot be mounted)."""
    mount = tmp_path / "fs"
    mount.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mount)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def _fill(mount: Path, leave: int) -> Path:
    """Fill ``mount`` until only about ``leave`` bytes are free; the filler file."""
    filler = mount / "filler"
    st = os.statvfs(mount)
    want = max(st.f_bavail * st.f_frsize - leave, 0)
    with open(filler, "wb") as fh:
        try:
            while want > 0:
                want -= fh.write(b"\0" * min(want, 1 << 16))
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
    return filler


@pytest.mark.parametrize("leave", [0, 40_000], ids=["full", "room-for-part"])
def test_a_full_tmpfs_is_one_line(
    leave: int, small_fs: Path, unbroken: Path, capfd: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    out = small_fs / "out"
    real = recording.write_recording
    fillers: list[Path] = []

    def fill_then_write(*args: Any, **kwargs: Any) -> Path:
        fillers.append(_fill(small_fs, leave))
        return real(*args, **kwargs)

    monkeypatch.setattr(recording, "write_recording", fill_then_write)
    code = _bounded([*ARGS, "--out", str(out)])
    assert fillers, "the run did not reach the recording"
    line = _assert_one_line_failure(code, capfd, _run_dir(out))
    assert "No space left on device" in line

    if leave:  # once is enough for the resume, which needs the space back
        monkeypatch.setattr(recording, "write_recording", real)
        fillers[0].unlink()
        _assert_resume_matches(out, unbroken)
