"""The keywords of clbench's Gymnasium ids, checked like ``--set`` values.

``gymnasium.make(ID, **keywords)`` hands the keywords to a task module's entry point; each entry
point checks them here before it builds a simulator, so an unknown name, a value of the wrong
type, an index out of range or half of an (x, y) pair is one ``GymKeywordError`` naming the
keyword and what it allows, never a default used in silence or a bare IndexError.  A string is
read as ``--set`` reads it; any other value must already have the keyword's type (an int is a
float, a bool is not an int).  Task-config keywords go through ``clbench.config``'s own
validation (``parse_overrides`` / ``apply`` for strings, ``check_value`` for the rest), so they
obey the same ``min`` / ``max`` / ``gt`` / ``choices`` metadata as ``--set task.KEY=VALUE``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import types
import typing
from collections.abc import Iterable
from typing import Any

from clbench import config as cfg
from clbench.errors import ClbenchError, did_you_mean

#: largest variation seed of the Meta-World and robosuite ids (training seeds start at 0)
MAX_VARIATION = 2**31 - 1
#: base offsets (m) beyond this are no placement of the peg or door tasks
MAX_OFFSET = 1.0


class GymKeywordError(ClbenchError, ValueError):
    """A keyword of a clbench Gymnasium id that is unknown or has a value it does not allow.

    A ValueError because that is what Gymnasium users catch around ``gymnasium.make``; a
    ClbenchError so the CLI prints it as one line.
    """


def value(gym_id: str, key: str, given: Any, typ: Any, **meta: Any) -> Any:
    """``given`` as a ``typ`` within ``meta``'s bounds (``config.check_value``'s metadata)."""
    if isinstance(given, str) and not _admits_str(typ):
        try:
            got = cfg.parse_value(typ, given)
        except (ValueError, TypeError):
            raise _wants(gym_id, key, typ, given) from None
        shown: str | None = given
    else:
        try:
            got = _conform(typ, given)
        except (ValueError, TypeError):
            raise _wants(gym_id, key, typ, given) from None
        shown = None
    try:
        cfg.check_value(gym_id, key, got, meta, shown)
    except ClbenchError as exc:
        raise GymKeywordError(str(exc)) from None
    return got


def index(gym_id: str, key: str, given: Any, n: int, of: str) -> int:
    """An int index into ``n`` things (``of`` names them, for the message)."""
    try:
        return value(gym_id, key, given, int, min=0, max=n - 1)
    except GymKeywordError as exc:
        raise GymKeywordError(f"{exc} (indices of {of}: 0..{n - 1})") from None


def choice(gym_id: str, key: str, given: Any, choices: Iterable[str]) -> str:
    """A string among ``choices``."""
    return value(gym_id, key, given, str, choices=tuple(choices))


def flag(gym_id: str, key: str, given: Any) -> bool:
    """A bool (not 0 or 1)."""
    return value(gym_id, key, given, bool)


def variation(gym_id: str, given: Any) -> int:
    """A variation seed of a seeded-variation env (Meta-World, robosuite)."""
    return value(gym_id, "variation", given, int, min=0, max=MAX_VARIATION)


def offset(gym_id: str, x: Any, y: Any) -> tuple[float, float] | None:
    """The base offset (x, y) in metres, or None when neither is given; one without the other
    would silently keep the default of the other."""
    if (x is None) != (y is None):
        (given, shown), missing = (("x", x), "y") if y is None else (("y", y), "x")
        raise GymKeywordError(f"{gym_id} keys 'x' and 'y' go together: {given}={shown!r} without {missing}; "
                              f"give both (floats in [-{MAX_OFFSET}, {MAX_OFFSET}] m) or neither")
    if x is None:
        return None
    bounds = {"min": -MAX_OFFSET, "max": MAX_OFFSET}
    return value(gym_id, "x", x, float, **bounds), value(gym_id, "y", y, float, **bounds)


def unknown(gym_id: str, names: Iterable[str], allowed: Iterable[str]) -> None:
    """Raise for the first of ``names`` that is not ``allowed``."""
    allowed = list(allowed)
    for name in names:
        if name not in allowed:
            raise GymKeywordError(f"unknown {gym_id} key {name!r}{did_you_mean(str(name), allowed)}; "
                                  f"known: {', '.join(allowed)}")


def task_config(gym_id: str, cls: type, keywords: dict[str, Any], own: Iterable[str], base: Any = None) -> Any:
    """``base`` (default ``cls()``) with the task-config ``keywords`` applied, each validated as
    ``--set task.KEY=VALUE`` validates it; ``own`` are the entry point's other keywords (for the
    message about an unknown one)."""
    if base is None:
        base = cls()
    elif not isinstance(base, cls):
        raise GymKeywordError(f"{gym_id} key 'config' wants a {cls.__name__}, got {type(base).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown(gym_id, keywords, [*own, *fields])
    hints = typing.get_type_hints(cls)
    texts = [f"task.{key}={given}" for key, given in keywords.items() if isinstance(given, str)]
    objects = {key: value(gym_id, key, given, hints[key], **fields[key].metadata)
               for key, given in keywords.items() if not isinstance(given, str)}
    try:
        return cfg.with_values(cfg.apply(base, cfg.parse_overrides(texts), "task", None, gym_id), objects)
    except GymKeywordError:
        raise
    except ClbenchError as exc:
        raise GymKeywordError(str(exc)) from None


def _admits_str(typ: Any) -> bool:
    return typ is str or str in typing.get_args(typ)


def _wants(gym_id: str, key: str, typ: Any, given: Any) -> GymKeywordError:
    return GymKeywordError(f"{gym_id} key {key!r} wants {getattr(typ, '__name__', str(typ))}, got {given!r}")


def _conform(typ: Any, given: Any) -> Any:
    """``given`` as a ``typ`` without reading it (TypeError or ValueError if it is none)."""
    origin = typing.get_origin(typ)
    if origin is typing.Union or origin is types.UnionType:
        args = typing.get_args(typ)
        if given is None and type(None) in args:
            return None
        for arg in (a for a in args if a is not type(None)):
            try:
                return _conform(arg, given)
            except (ValueError, TypeError):
                continue
        raise TypeError(typ)
    if typ is bool:
        if isinstance(given, bool):
            return given
    elif typ is int:
        if isinstance(given, numbers.Integral) and not isinstance(given, bool):
            return int(given)
    elif typ is float:
        if isinstance(given, numbers.Real) and not isinstance(given, bool):
            if not math.isfinite(float(given)):
                raise ValueError(given)
            return float(given)
    elif typ is str:
        if isinstance(given, str):
            return given
    elif origin is tuple:
        if isinstance(given, (tuple, list)):
            return tuple(_conform(typing.get_args(typ)[0], element) for element in given)
    else:
        raise TypeError(f"unsupported keyword type {typ}")
    raise TypeError(typ)
