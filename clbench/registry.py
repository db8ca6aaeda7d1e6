"""Registries of tasks, sequences and methods: decorators inside clbench, entry points outside.

Built-in modules are imported on first use and register themselves with the decorators.
Outside packages declare entry points in the groups ``clbench.methods``, ``clbench.tasks`` and
``clbench.sequences``; an entry point is loaded only when it is listed or used, and one that
fails to load is reported as ``broken: <reason>`` by ``clbench list`` instead of taking the
whole listing down.  Using a broken or unknown entry is a ``ClbenchError``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any, Generic, TypeVar

from clbench.errors import ClbenchError, did_you_mean

T = TypeVar("T")

BUILTIN_MODULES = (
    "clbench.tasks.pendulum",
    "clbench.tasks.peg",
    "clbench.tasks.door",
    "clbench.tasks.sequences",
    "clbench.tasks.metaworld",
    "clbench.tasks.robosuite",
    "clbench.methods.finetune",
    "clbench.methods.pgpl",
    "clbench.methods.ewc",
    "clbench.methods.imm",
    "clbench.methods.ddpg",
    "clbench.methods.smt_gps", "clbench.methods.mdgps_batch",
)


@dataclass
class Entry(Generic[T]):
    name: str
    value: T | None
    description: str
    source: str  # "clbench" or the distribution / entry point that provided it
    options: dict[str, Any] = field(default_factory=dict)
    broken: str = ""


class Registry(Generic[T]):
    """Name -> registered object, filled by decorators and (lazily) by entry points."""

    def __init__(self, kind: str, group: str, check: Callable[[str, Any], None]) -> None:
        self.kind = kind
        self.group = group
        self._check = check
        self._entries: dict[str, Entry[T]] = {}
        self._plugins_scanned = False

    # -- registration ------------------------------------------------------------------
    def add(self, name: str, value: T, description: str, source: str = "clbench", **options: Any) -> None:
        if name in self._entries and self._entries[name].source == source == "clbench":
            raise ValueError(f"{self.kind} {name!r} registered twice")
        self._entries[name] = Entry(name, value, description, source, options)

    # -- lookup -------------------------------------------------------------------------
    def _scan(self) -> None:
        _load_builtins()
        if self._plugins_scanned:
            return
        self._plugins_scanned = True
        for ep in entry_points(group=self.group):
            if ep.name in self._entries:
                continue
            dist = getattr(ep.dist, "name", None) or ep.value
            self._entries[ep.name] = Entry(ep.name, None, "", f"plugin {dist}", {"_ep": ep})

    def _resolve(self, entry: Entry[T]) -> Entry[T]:
        ep = entry.options.get("_ep")
        if ep is None or entry.value is not None or entry.broken:
            return entry
        try:
            value = ep.load()
            self._check(entry.name, value)
        except Exception as exc:  # a plugin's failure must not crash clbench
            reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            entry.broken = f"{type(exc).__name__}: {reason}"
            return entry
        entry.value = value
        entry.description = _first_line(getattr(value, "description", None) or value.__doc__ or "")
        return entry

    def names(self) -> list[str]:
        self._scan()
        return sorted(self._entries)

    def entries(self) -> list[Entry[T]]:
        self._scan()
        return [self._resolve(self._entries[n]) for n in sorted(self._entries)]

    def get_entry(self, name: str) -> Entry[T]:
        self._scan()
        if name not in self._entries:
            raise ClbenchError(f"unknown {self.kind} {name!r}{did_you_mean(name, self._entries)}")
        entry = self._resolve(self._entries[name])
        if entry.broken:
            raise ClbenchError(f"{self.kind} {name!r} from {entry.source} is broken: {entry.broken}")
        return entry

    def get(self, name: str) -> T:
        value = self.get_entry(name).value
        assert value is not None
        return value

    def __contains__(self, name: str) -> bool:
        self._scan()
        return name in self._entries


def _first_line(text: str) -> str:
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    return lines[0] if lines else ""


_builtins_loaded = False


def _load_builtins() -> None:
    global _builtins_loaded
    if _builtins_loaded:
        return
    _builtins_loaded = True
    for module in BUILTIN_MODULES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:  # a real missing dependency, not an unwritten module
                raise


def _check_method(name: str, value: Any) -> None:
    from clbench.methods.base import Method

    if not (isinstance(value, type) and issubclass(value, Method)):
        raise TypeError(f"{value!r} is not a subclass of clbench.Method")


def _check_task(name: str, value: Any) -> None:
    from clbench.tasks.base import Task

    if not (isinstance(value, type) and issubclass(value, Task)):
        raise TypeError(f"{value!r} is not a subclass of clbench.Task")


def _check_sequence(name: str, value: Any) -> None:
    if not (isinstance(value, (list, tuple)) and value and all(isinstance(t, str) for t in value)):
        raise TypeError("a sequence must be a non-empty list of task names")


METHODS: Registry[Any] = Registry("method", "clbench.methods", _check_method)
TASKS: Registry[Any] = Registry("task", "clbench.tasks", _check_task)
SEQUENCES: Registry[Any] = Registry("sequence", "clbench.sequences", _check_sequence)


def register_method(name: str, *, description: str | None = None) -> Callable[[type], type]:
    """Class decorator: ``@register_method("finetune")`` on a ``Method`` subclass."""

    def deco(cls: type) -> type:
        _check_method(name, cls)
        METHODS.add(name, cls, description or _first_line(cls.__doc__ or ""))
        cls.name = name
        return cls

    return deco


def register_task(
    name: str, cls: type | None = None, *, description: str | None = None, **options: Any
) -> Any:
    """Register a ``Task`` subclass under ``name``; ``options`` go to its constructor.

    Usable as a decorator (``@register_task("peg")``) or a call (one class, several names:
    ``register_task("pendulum@0", PendulumTask, condition_index=0)``).
    """

    def deco(task_cls: type) -> type:
        _check_task(name, task_cls)
        TASKS.add(name, task_cls, description or _first_line(task_cls.__doc__ or ""), **options)
        return task_cls

    return deco if cls is None else deco(cls)


def register_sequence(name: str, tasks: list[str], *, description: str) -> None:
    _check_sequence(name, tasks)
    SEQUENCES.add(name, list(tasks), description)


def make_task(name: str, config: Any = None) -> Any:
    """Instantiate the registered task ``name`` (with its config, or the default)."""
    entry = TASKS.get_entry(name)
    options = {k: v for k, v in entry.options.items() if not k.startswith("_")}
    return entry.value(name=name, config=config, **options)


def expand_sequence(spec: str) -> list[str]:
    """A sequence name or a comma list of task/sequence names -> the list of task names."""
    if not isinstance(spec, str) or not spec.strip():
        raise ClbenchError("--seq is empty: give a sequence name or a comma list of tasks")
    parts = [p.strip() for p in spec.split(",")]
    if any(not p for p in parts):
        raise ClbenchError(f"malformed --seq {spec!r}: empty name between commas")
    tasks: list[str] = []
    for part in parts:
        if part in TASKS:
            tasks.append(part)
        elif part in SEQUENCES:
            tasks.extend(SEQUENCES.get(part))
        else:
            known = TASKS.names() + SEQUENCES.names()
            raise ClbenchError(f"unknown task or sequence {part!r}{did_you_mean(part, known)}")
    dup = sorted({t for t in tasks if tasks.count(t) > 1})
    if dup:
        raise ClbenchError(f"--seq {spec!r} names task {dup[0]!r} twice; each task is learned once")
    for t in tasks:
        TASKS.get_entry(t)
    return tasks
