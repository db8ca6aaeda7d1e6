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


def _tuple_fields(cls: type, prefix: str = "") -> list[tuple[str, dataclasses.Field]]:
    """(dotted key, field) of every tuple field of a config class and of its nested groups."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            out += _tuple_fields(hints[f.name], f"{prefix}{f.name}.")
        elif typing.get_origin(hints[f.name]) is tuple:
            out.append((prefix + f.name, f))
    return out


def test_every_list_key_has_a_length_bound() -> None:
    configs = [_method(name).Config for name in METHODS.names()] + [type(teachers.config_for(_task("pendulum@0")))]
    found = [(cls, key, f) for cls in configs for key, f in _tuple_fields(cls)]
    assert {key for _, key, _ in found} >= {"hidden", "net", "encoder", "head", "policy_hidden", "mdgps.policy_hidden"}
    for cls, key, f in found:
        most = f.metadata.get("max_len", cfg.DEFAULT_MAX_LEN)
        assert 1 <= most <= cfg.DEFAULT_MAX_LEN, f"{cls.__name__}.{key}"
        small = str(f.metadata["min"])
        assert len(cfg.coerce(cls, key, ",".join([small] * most), "test")) == most
        message = _rejected(cls, key, ",".join([small] * (most + 1)))
        assert message.endswith(f"has {most + 1} entries; at most {most} allowed"), message


def test_max_len_metadata_is_honoured_and_the_default_is_sixteen() -> None:
    assert cfg.DEFAULT_MAX_LEN == 16
    with pytest.raises(ClbenchError, match=r"^w key 'sizes' has 3 entries; at most 2 allowed$"):
        cfg.check_value("w", "sizes", (1, 2, 3), {"max_len": 2})
    cfg.check_value("w", "sizes", (1, 2), {"max_len": 2})
    cfg.check_value("w", "sizes", (1,) * 16, {})
    with pytest.raises(ClbenchError, match="has 17 entries; at most 16 allowed"):
        cfg.check_value("w", "sizes", (1,) * 17, {})
    learner = METHODS.get("finetune").Config
    with pytest.raises(ClbenchError, match="has 17 entries; at most 16 allowed"):
        cfg.validate(learner(hidden=(8,) * 17), "method finetune")


def test_layer_sizes_cannot_ask_for_absurd_memory() -> None:
    learner = METHODS.get("finetune").Config
    assert cfg.coerce(learner, "hidden", ",".join(["4096"] * 5), "m") == (4096,) * 5  # 2**26 weights: the limit
    message = _rejected(learner, "hidden", ",".join(["4096"] * 6), "m")
    assert f"asks for {5 * 4096 * 4096} weights between neighbouring layers; at most {2**26} allowed" in message
    assert cfg.coerce(learner, "hidden", ",".join(["1024"] * 16), "m") == (1024,) * 16  # 15 * 2**20 weights
    cfg.check_value("m", "hidden", (4096,) * 6, {"max_weights": 6 * 2**24})


def test_cli_too_many_layers_one_line_exit_2_nothing_written(capsys, tmp_path: Path, monkeypatch) -> None:
    import torch

    from clbench.cli import main

    def no_network(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("a layer was built before the layer sizes were checked")

    monkeypatch.setattr(torch.nn.Linear, "__init__", no_network)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    argv = ["run", "--method", "finetune", "--seq", "pendulum@0", "--set", "hidden=" + ",".join(["4096"] * 64), "--out", str(out)]
    with pytest.raises(SystemExit) as exc_info:
        raise SystemExit(main(argv))
    assert exc_info.value.code == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert lines == ["clbench: error: method finetune key 'hidden' has 64 entries; at most 16 allowed"], lines
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("method,task", [("finetune", None), ("pgpl", "door"), ("smt_gps", "pendulum@0")])
def test_keys_lists_every_key_with_a_default_that_set_accepts(capsys, method: str, task: str | None):
    """``clbench keys``: every listed KEY=DEFAULT parses back through ``--set`` to that default."""
    import dataclasses

    from clbench import config as cfg
    from clbench import teachers
    from clbench.cli import main
    from clbench.registry import METHODS, TASKS, make_task

    assert main(["keys", method, *(["--task", task] if task else [])]) == 0
    lines = [ln.strip() for ln in capsys.readouterr().out.splitlines() if ln.startswith("  ")]
    classes = {"": METHODS.get(method).Config()}
    if task:
        classes.update({"task.": TASKS.get(task).Config(), "teacher.": teachers.config_for(make_task(task)),
                        "protocol.": cfg.ProtocolConfig()})
    listed = {}
    for line in lines:
        assignment, _, rest = line.partition("  [")
        key, _, default = assignment.partition("=")
        assert rest.count(";") >= 1, line  # type; bounds
        listed[key] = default
    for prefix, config in classes.items():
        names = [k.key for k in cfg.describe(config, prefix)]
        assert set(names) <= set(listed), set(names) - set(listed)
        for name in names:
            value = cfg.coerce(type(config), name[len(prefix):], listed[name], "test")
            want = config
            for part in name[len(prefix):].split("."):
                want = getattr(want, part)
            assert value == want or (dataclasses.is_dataclass(want) is False and str(value) == str(want)), name
