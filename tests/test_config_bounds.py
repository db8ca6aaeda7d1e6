"""Every numeric config value has finite, meaningful bounds, and ``--set`` enforces them."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import types
import typing
from pathlib import Path
from typing import Any

import pytest

from clbench import config as cfg
from clbench import teachers
from clbench.errors import ClbenchError
from clbench.registry import METHODS, TASKS, make_task

# identifiers, not quantities: any non-negative value is meaningful
UNBOUNDED = frozenset({"seed"})
SANE = 1e7


def _numeric(typ: Any) -> tuple[type, bool] | None:
    """(scalar type, is a tuple) of an int / float / tuple-of-numbers field type (None allowed), else None."""
    if typing.get_origin(typ) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        return _numeric(args[0]) if len(args) == 1 else None
    if typing.get_origin(typ) is tuple:
        inner = _numeric(typing.get_args(typ)[0])
        return (inner[0], True) if inner and not inner[1] else None
    if typ in (int, float):
        return typ, False
    return None


def _fields(cls: type) -> list[tuple[dataclasses.Field, type, bool]]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        kind = _numeric(hints[f.name])
        if kind is not None and f.name not in UNBOUNDED:
            out.append((f, *kind))
    return out


def _raw(value: float, scalar: type) -> str:
    if scalar is int:
        assert float(value).is_integer(), f"int bound {value!r} is not an integer"
        return str(int(value))
    return repr(float(value))


def _rejected(cls: type, key: str, raw: str, where: str = "test") -> str:
    with pytest.raises(ClbenchError) as exc_info:
        cfg.coerce(cls, key, raw, where)
    message = str(exc_info.value)
    assert "\n" not in message and repr(key) in message, message
    return message


def _beyond(bound: float, scalar: type, direction: int) -> float:
    """Just beyond an int bound (bound +- 1), clearly beyond a float one."""
    return bound + direction * (1 if scalar is int else 1.0 + abs(bound))


def _check_bounds(config: Any) -> None:
    """Finite bounds on every numeric field of ``config``'s class, its values inside, both ends
    enforced; the same for each nested settings group, reached with a dotted key."""
    cls = type(config)
    for f in dataclasses.fields(cls):
        inner = getattr(config, f.name)
        if dataclasses.is_dataclass(inner):
            _check_bounds(inner)
            first, scalar, _ = _fields(type(inner))[0]
            hi = first.metadata["max"]
            assert cfg.coerce(cls, f"{f.name}.{first.name}", _raw(hi, scalar), "test") == hi
            assert f"{f.name}" in _rejected(cls, f"{f.name}.{first.name}", _raw(_beyond(hi, scalar, 1), scalar))
    numeric = _fields(cls)
    assert numeric, f"{cls.__name__} has no numeric field"
    for f, scalar, is_tuple in numeric:
        meta, where = f.metadata, f"{cls.__name__}.{f.name}"
        lows = [meta[k] for k in ("min", "gt") if k in meta]
        assert len(lows) == 1 and math.isfinite(lows[0]), f"{where}: no finite lower bound (min or gt)"
        assert "max" in meta and math.isfinite(meta["max"]), f"{where}: no finite max"
        lo, hi = lows[0], meta["max"]
        assert lo < hi, f"{where}: empty range"
        assert max(abs(lo), abs(hi)) <= SANE, f"{where}: a bound beyond {SANE:g} is no bound"
        cfg.check_value("test", f.name, getattr(config, f.name), meta)
        cfg.check_value("test", f.name, f.default, meta)

        accepted = [hi, lo if "min" in meta else (lo + 1 if scalar is int else math.nextafter(lo, math.inf))]
        refused = [_beyond(hi, scalar, 1), _beyond(lo, scalar, -1)] + ([lo] if "gt" in meta else [])
        for value in accepted:
            got = cfg.coerce(cls, f.name, _raw(value, scalar), "test")
            assert got == ((value,) if is_tuple else value), where
        for value in refused:
            _rejected(cls, f.name, _raw(value, scalar))
        if is_tuple:
            assert meta.get("min_len", 0) >= 1, f"{where}: layer sizes need min_len 1"
            assert "at least" in _rejected(cls, f.name, "")
            good, bad = _raw(hi, scalar), _raw(refused[1], scalar)
            assert cfg.coerce(cls, f.name, f"{good},{good}", "test") == (hi, hi)
            assert "each element" in _rejected(cls, f.name, f"{good},{bad}")


def _method(name: str) -> Any:
    return METHODS.get(name)  # metaworld and robosuite are real dependencies: a missing one fails here


def _task(name: str) -> Any:
    return make_task(name)


TEACHER_TASKS = [e.name for e in TASKS.entries() if e.broken or "teacher_data" in e.value.provides]


@pytest.mark.parametrize("name", METHODS.names())
def test_method_config_bounds(name: str) -> None:
    method = _method(name)
    _check_bounds(method.Config())
    for task, values in method.task_defaults.items():
        config = dataclasses.replace(method.Config(), **values)
        for f in dataclasses.fields(config):
            cfg.check_value(f"method {name} ({task})", f.name, getattr(config, f.name), f.metadata)


@pytest.mark.parametrize("name", TASKS.names())
def test_task_config_bounds(name: str) -> None:
    _check_bounds(_task(name).config)


@pytest.mark.parametrize("name", TEACHER_TASKS)
def test_teacher_config_bounds(name: str) -> None:
    _check_bounds(teachers.config_for(_task(name)))


def test_protocol_config_bounds() -> None:
    _check_bounds(cfg.ProtocolConfig())


def test_tuple_bounds_hold_for_each_element() -> None:
    learner = METHODS.get("finetune").Config
    where = "method finetune"
    assert cfg.coerce(learner, "hidden", "64,32", where) == (64, 32)
    assert _rejected(learner, "hidden", "64,0", where) == "method finetune key 'hidden' must be >= 1 (each element), got 64,0"
    assert "must be <= 4096 (each element), got 64,5000" in _rejected(learner, "hidden", "64,5000", where)
    assert "must have at least 1 element(s), got ''" in _rejected(learner, "hidden", "", where)
    with pytest.raises(ClbenchError, match=r"must be >= 1 \(each element\), got \(8, -1\)"):
        cfg.validate(learner(hidden=(8, -1)), where)


CLI_CASES = [
    ("hidden=0", "method finetune key 'hidden' must be >= 1 (each element), got 0"),
    ("hidden=-3", "method finetune key 'hidden' must be >= 1 (each element), got -3"),
    ("epochs=1000000000000", "method finetune key 'epochs' must be <= 100000, got 1000000000000"),
]


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.parametrize("setting,expect", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_cli_out_of_bounds_one_line_exit_2_nothing_written(tmp_path: Path, setting: str, expect: str) -> None:
    out = tmp_path / "out"
    out.mkdir()
    argv = ["run", "--method", "finetune", "--seq", "pendulum@0", "--set", setting, "--out", str(out)]
    done = subprocess.run([sys.executable, "-m", "clbench", *argv], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert done.returncode == 2, done.stderr
    lines = [ln for ln in done.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, done.stderr
    assert "Traceback" not in done.stderr and expect in lines[0], lines[0]
    assert list(out.iterdir()) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
