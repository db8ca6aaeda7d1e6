"""``--set`` overrides validated against configuration dataclasses.

Keys are namespaced by what they configure: a bare key (``epochs``) belongs to the method,
``task.KEY`` to the tasks, ``teacher.KEY`` to the teachers and ``protocol.KEY`` to the loop.
``KEY@TASK=VALUE`` restricts a value to one task of the sequence (``epochs@door=150``).  Values
are parsed by the field's type and checked against the field's ``min`` / ``max`` / ``gt``
metadata (each element of a tuple; ``min_len`` and ``max_len`` bound its length), so a typo or a
nonsensical value is caught before anything is written.  No list key is unbounded: a tuple
without ``max_len`` has at most ``DEFAULT_MAX_LEN`` (16) entries, and since every layer size is
at most 4096 a tuple of ints is also held to ``max_weights`` (default 2**26, 256 MB of float32)
summed products of neighbouring entries, so ``hidden`` cannot ask for absurd memory.  A field
that is itself a config dataclass (the teacher's ``mdgps`` settings) is reached with a dotted
key: ``teacher.mdgps.kl_step=0.5``.
One set of settings used by several configs is declared once and shared with
``shared_field`` (the MDGPS settings of the teachers and the GPS methods).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from clbench.errors import ClbenchError, did_you_mean

NAMESPACES = ("task", "teacher", "protocol")
DEFAULT_MAX_LEN = 16  # entries of a tuple field that sets no max_len
DEFAULT_MAX_WEIGHTS = 2**26  # sum of a * b over neighbouring entries of an int tuple without max_weights


@dataclass(frozen=True)
class ProtocolConfig:
    """Settings of the evaluation loop itself (``--set protocol.KEY=``)."""

    probe_rollouts: int = field(default=5, metadata={"min": 1, "max": 1000, "help": "zero-action probe rollouts per evaluated task"})
    probe_steps: int = field(default=10, metadata={"min": 1, "max": 10_000, "help": "steps of each probe rollout"})
    eval_limit: int = field(default=0, metadata={"min": 0, "max": 10_000, "help": "evaluate only the first N conditions (0 = all)"})
    eval_set: str = field(
        default="test",
        metadata={"choices": ("test", "validation"), "help": "evaluate on the test sets, or on the validation conditions (hyper-parameter selection)"},
    )
    curve_every: int = field(
        default=0,
        metadata={"min": 0, "max": 10_000_000, "help": "every N progress units of a task's learning (epochs for the teacher-data learners), "
                                    "record each learned task's success on the evaluation set as curves (0 = off)"},
    )
    teachers: str = field(
        default="shipped",
        metadata={"choices": ("shipped", "regenerated"),
                  "help": "teacher data: the package's shipped dataset where it matches, or this machine's (cached or generated)"},
    )


@dataclass(frozen=True)
class Override:
    namespace: str  # "method", "task", "teacher", "protocol"
    key: str
    task: str | None  # restricted to one task, or None for all
    raw: str


def parse_overrides(items: Iterable[str]) -> list[Override]:
    out = []
    for item in items:
        if "=" not in item:
            raise ClbenchError(f"--set {item!r} is not KEY=VALUE")
        lhs, raw = item.split("=", 1)
        lhs = lhs.strip()
        if not lhs:
            raise ClbenchError(f"--set {item!r} has an empty key")
        key, _, task = lhs.partition("@")
        namespace = "method"
        if "." in key:
            namespace, _, key = key.partition(".")
            if namespace not in NAMESPACES:
                raise ClbenchError(
                    f"--set {item!r}: unknown namespace {namespace!r} (use KEY, task.KEY, teacher.KEY or protocol.KEY)"
                )
        if not key or (task == "" and "@" in lhs):
            raise ClbenchError(f"--set {item!r} is malformed")
        out.append(Override(namespace, key, task or None, raw.strip()))
    return out


_PROTOCOL_KEYS = frozenset(f.name for f in dataclasses.fields(ProtocolConfig))


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def shared_field(cls: type, name: str, *, default: Any = dataclasses.MISSING, help: str | None = None) -> Any:
    """A dataclass field declared like ``cls``'s field ``name`` (its default, bounds, choices and
    help), optionally with another default or help text: how a config embeds settings that are
    defined once elsewhere without repeating their metadata."""
    source = {f.name: f for f in dataclasses.fields(cls)}[name]
    metadata = dict(source.metadata)
    if help is not None:
        metadata["help"] = help
    value = source.default if default is dataclasses.MISSING else default
    if value is dataclasses.MISSING:
        return field(default_factory=source.default_factory, metadata=metadata)
    return field(default=value, metadata=metadata)


def shared_values(config: Any, cls: type) -> dict[str, Any]:
    """The values of ``config``'s fields that ``cls`` declares too (for ``cls(**values)``)."""
    names = {f.name for f in dataclasses.fields(config)}
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(cls) if f.name in names}


def _nested(cls: type, key: str) -> tuple[type, str, str] | None:
    """(nested config class, field, rest) for a dotted key into a config-dataclass field."""
    head, dot, rest = key.partition(".")
    if not dot:
        return None
    fields = {f.name: f for f in dataclasses.fields(cls)}
    typ = _hints(cls).get(head) if head in fields else None
    if typ is None or not dataclasses.is_dataclass(typ):
        return None
    return typ, head, rest


def coerce(cls: type, key: str, raw: str, where: str, prefix: str = "") -> Any:
    """Parse ``raw`` as the type of field ``key`` of dataclass ``cls`` and check its range
    (``prefix``: the dotted path of a nested settings group, for the messages)."""
    nested = _nested(cls, key)
    if nested is not None:
        return coerce(nested[0], nested[2], raw, where, f"{prefix}{nested[1]}.")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if key not in fields:
        elsewhere = " (it is a protocol key: protocol." + key + ")" if key in _PROTOCOL_KEYS and cls is not ProtocolConfig else ""
        known = sorted(prefix + name for name in fields)
        raise ClbenchError(f"unknown {where} key {prefix + key!r}{elsewhere or did_you_mean(prefix + key, known)}; "
                           f"known: {', '.join(known) or 'none'}")
    typ = _hints(cls)[key]
    if dataclasses.is_dataclass(typ):
        known = ", ".join(f"{prefix}{key}.{f.name}" for f in dataclasses.fields(typ))
        raise ClbenchError(f"{where} key {prefix + key!r} is a group of settings: set one of them ({known})")
    try:
        value = _parse(typ, raw)
    except (ValueError, TypeError):
        raise ClbenchError(f"{where} key {prefix + key!r} wants {_type_name(typ)}, got {raw!r}") from None
    check_value(where, prefix + key, value, fields[key].metadata, raw)
    return value


def check_value(where: str, key: str, value: Any, meta: Any, raw: str | None = None) -> None:
    """Raise a ClbenchError if ``value`` breaks the field metadata's min / max / gt / choices /
    min_len / max_len / max_weights.

    The numeric bounds of a tuple field hold for each of its elements; its length and, for ints,
    the weights between neighbouring layers are bounded by default (module doc).
    """
    shown = raw if raw is not None else repr(value)
    if isinstance(value, tuple):
        if len(value) < meta.get("min_len", 0):
            raise ClbenchError(f"{where} key {key!r} must have at least {meta['min_len']} element(s), got {shown or repr(shown)}")
        most = meta.get("max_len", DEFAULT_MAX_LEN)
        if len(value) > most:
            raise ClbenchError(f"{where} key {key!r} has {len(value)} entries; at most {most} allowed")
        for element in value:
            _check_number(where, key, element, meta, shown, " (each element)")
        if all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            weights, limit = sum(a * b for a, b in zip(value, value[1:])), meta.get("max_weights", DEFAULT_MAX_WEIGHTS)
            if weights > limit:
                raise ClbenchError(f"{where} key {key!r} asks for {weights} weights between neighbouring layers; "
                                   f"at most {limit} allowed, got {shown}")
    else:
        _check_number(where, key, value, meta, shown, "")
    if "choices" in meta and value not in meta["choices"]:
        raise ClbenchError(f"{where} key {key!r} must be one of {', '.join(map(str, meta['choices']))}, got {shown}")


def _check_number(where: str, key: str, value: Any, meta: Any, shown: str, each: str) -> None:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if "min" in meta and value < meta["min"]:
            raise ClbenchError(f"{where} key {key!r} must be >= {meta['min']}{each}, got {shown}")
        if "max" in meta and value > meta["max"]:
            raise ClbenchError(f"{where} key {key!r} must be <= {meta['max']}{each}, got {shown}")
        if "gt" in meta and not value > meta["gt"]:
            raise ClbenchError(f"{where} key {key!r} must be > {meta['gt']}{each}, got {shown}")


def validate(config: Any, where: str) -> None:
    """Check every field of a config dataclass instance against its metadata (nested ones too)."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            validate(value, f"{where} {f.name}")
        else:
            check_value(where, f.name, value, f.metadata)


def _type_name(typ: Any) -> str:
    return getattr(typ, "__name__", str(typ))


def parse_value(typ: Any, raw: str) -> Any:
    """``raw`` read as a value of type ``typ`` the way ``--set`` reads it (ValueError or
    TypeError if it is not one), for keywords checked like ``--set`` values outside a config."""
    return _parse(typ, raw)


def _parse(typ: Any, raw: str) -> Any:
    origin = typing.get_origin(typ)
    if typ is bool:
        low = raw.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ValueError(raw)
    if typ is int:
        return int(raw, 10)
    if typ is float:
        value = float(raw)
        if not math.isfinite(value):
            raise ValueError(raw)
        return value
    if typ is str:
        return raw
    if origin is tuple:
        (inner, *rest) = typing.get_args(typ)
        parts = [p for p in raw.replace(" ", "").split(",") if p]
        return tuple(_parse(inner, p) for p in parts)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if raw.lower() == "none" and len(args) < len(typing.get_args(typ)):
            return None
        return _parse(args[0], raw)
    raise TypeError(f"unsupported config type {typ}")


def apply(config: Any, overrides: list[Override], namespace: str, task: str | None, where: str) -> Any:
    """``config`` with the overrides of ``namespace`` that apply to ``task``.

    Global values are applied before per-task ones, so ``epochs=5 epochs@door=9`` gives the
    door 9 whatever the order on the command line.
    """
    changes: dict[str, Any] = {}
    for scope in (None, task):
        for ov in overrides:
            if ov.namespace == namespace and ov.task == scope and (scope is None or task is not None):
                changes[ov.key] = coerce(type(config), ov.key, ov.raw, where)
    return with_values(config, changes)


def with_values(config: Any, values: dict[str, Any]) -> Any:
    """``config`` with already-parsed values, dotted keys reaching into nested configs."""
    flat = {k: v for k, v in values.items() if "." not in k}
    groups: dict[str, dict[str, Any]] = {}
    for key, value in values.items():
        if "." in key:
            head, _, rest = key.partition(".")
            groups.setdefault(head, {})[rest] = value
    for head, inner in groups.items():
        flat[head] = with_values(getattr(config, head), inner)
    return dataclasses.replace(config, **flat) if flat else config


def check_scopes(overrides: list[Override], tasks: list[str]) -> None:
    for ov in overrides:
        if ov.task is not None and ov.task not in tasks:
            raise ClbenchError(
                f"--set {ov.key}@{ov.task}: {ov.task!r} is not a task of this sequence{did_you_mean(ov.task, tasks)}"
            )


def to_jsonable(config: Any) -> dict[str, Any]:
    """A config as JSON values (tuples as lists, nested configs as dicts)."""
    def plain(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return list(value) if isinstance(value, tuple) else value

    return plain(dataclasses.asdict(config))


@dataclass(frozen=True)
class KeyInfo:
    """One settable key of a config dataclass, as ``clbench keys`` lists it."""

    key: str
    type: str
    default: Any
    bounds: str
    help: str


def _bounds(meta: Any, is_tuple: bool) -> str:
    """A field's metadata bounds in words (``>= 1``, ``in (0, 1]``, ``one of a, b``, ``<= 16 entries``)."""
    parts = []
    if "choices" in meta:
        parts.append("one of " + ", ".join(map(str, meta["choices"])))
    if "gt" in meta:
        parts.append(f"> {meta['gt']:g}")
    if "min" in meta:
        parts.append(f">= {meta['min']:g}")
    if "max" in meta:
        parts.append(f"<= {meta['max']:g}")
    if is_tuple:
        parts.append(f"{meta.get('min_len', 0)}-{meta.get('max_len', DEFAULT_MAX_LEN)} entries")
    return ", ".join(parts) or "any"


def describe(config: Any, prefix: str = "") -> list[KeyInfo]:
    """Every key of a config dataclass (nested settings as dotted keys) with its type, default,
    bounds and help, in declaration order; given an instance, its values are the defaults shown
    (a task's teacher with the task's own settings)."""
    cls = config if isinstance(config, type) else type(config)
    out = []
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        typ = hints[f.name]
        if not isinstance(config, type):
            default = getattr(config, f.name)
        else:
            default = f.default if f.default is not dataclasses.MISSING else (
                f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        if dataclasses.is_dataclass(typ):
            out += describe(default if not isinstance(config, type) else typ, f"{prefix}{f.name}.")
            continue
        is_tuple = typing.get_origin(typ) is tuple
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        out.append(KeyInfo(prefix + f.name, _type_name(typing.get_args(typ)[0]) + " list" if is_tuple else _type_name(typ),
                           shown, _bounds(f.metadata, is_tuple), str(f.metadata.get("help", ""))))
    return out
