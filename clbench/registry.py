"""Registries of tasks, sequences and methods: decorators inside clbench, entry points outside.

Built-in modules register themselves with the decorators when they are imported; which modules
those are is read from the package's source (``builtin_modules``), so the list cannot go stale,
and a built-in module that fails to import is an error, never skipped.  Their names,
descriptions and sequences are also kept in ``builtins.json`` (``write_index``; a test holds it
to the live registry), so listing the registries and checking a name cost no import of torch
or mujoco: a built-in module is imported when one of its entries is used.
Outside packages declare entry points in the groups ``clbench.methods``, ``clbench.tasks`` and
``clbench.sequences``; an entry point is loaded only when it is listed or used, and one that
fails to load is reported as ``broken: <reason>`` by ``clbench list`` instead of taking the
whole listing down.  Using a broken or unknown entry is a ``ClbenchError``.
A plugin can neither replace nor disable a built-in: its entry of a built-in's name is ignored
(``clashes()`` gives the warning to show), so ``finetune`` always means clbench's own.  Two
plugins that claim one name leave no way to pick, so using that name is an error.
"""

from __future__ import annotations

import ast
import importlib
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, Generic, TypeVar

from clbench.errors import ClbenchError, did_you_mean

T = TypeVar("T")

_PACKAGE = Path(__file__).resolve().parent
INDEX = _PACKAGE / "builtins.json"
_REGISTRARS = frozenset({"register_method", "register_task", "register_sequence"})


def builtin_modules() -> list[str]:
    """The modules of ``clbench.tasks`` and ``clbench.methods`` that call a register function
    (a decorator or a call), found by parsing their source without importing them."""
    found = []
    for package in ("tasks", "methods"):
        for path in sorted((_PACKAGE / package).glob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
            if any(isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in _REGISTRARS
                   for node in ast.walk(tree)):
                found.append(f"clbench.{package}.{path.stem}")
    return found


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
        self._clashes: dict[str, list[str]] = {}  # name -> the plugins that claim it beside its entry

    # -- registration ------------------------------------------------------------------
    def add(self, name: str, value: T, description: str, source: str = "clbench", **options: Any) -> None:
        old = self._entries.get(name)
        if old is not None and old.source == source == "clbench":
            by = options.get("_registered_by", "")
            if _is_builtin(old) and not _is_builtin_module(by) and old.options.get("_module") != by:
                self._note_clash(name, f"module {by}")  # a plugin's module using the decorators on a built-in's name
                return
            if "_module" not in old.options:
                raise ValueError(f"{self.kind} {name!r} registered twice")
        self._entries[name] = Entry(name, value, description, source, options)

    def add_indexed(self, name: str, module: str, description: str, value: Any = None) -> None:
        """A built-in entry known from the index, loaded by importing ``module`` when used
        (over an entry of that name a plugin's module registered with the decorators)."""
        old = self._entries.get(name)
        if old is not None and old.options.get("_registered_by") == module:
            return
        if old is not None:
            self._note_clash(name, f"module {old.options.get('_registered_by') or old.source}")
        self._entries[name] = Entry(name, value, description, "clbench", {"_module": module})

    def _note_clash(self, name: str, plugin: str) -> None:
        claims = self._clashes.setdefault(name, [])
        if plugin not in claims:
            claims.append(plugin)

    # -- lookup -------------------------------------------------------------------------
    def _scan(self) -> None:
        _load_index()
        if self._plugins_scanned:
            return
        self._plugins_scanned = True
        for ep in entry_points(group=self.group):
            dist = getattr(ep.dist, "name", None) or ep.value
            entry = self._entries.get(ep.name)
            if entry is None:
                self._entries[ep.name] = Entry(ep.name, None, "", f"plugin {dist}", {"_ep": ep})
            elif entry.source != f"plugin {dist}":
                self._note_clash(ep.name, dist)

    def clashes(self) -> list[str]:
        """One warning line per name that plugins claim beside an entry already registered:
        the plugin's entry is ignored next to a built-in, the name refused between plugins."""
        self._scan()
        return [self._clash_message(n) for n in sorted(self._clashes)]

    def _clash_message(self, name: str) -> str:
        entry, claims = self._entries[name], self._clashes[name]
        plugins = " and ".join(f"plugin {p}" for p in claims)
        authors = "the plugin's author should rename its" if len(claims) == 1 else "the plugins' authors should rename their"
        if _is_builtin(entry):
            return (f"{self.kind} {name!r} of {plugins} {'is' if len(claims) == 1 else 'are'} ignored: clbench has a "
                    f"built-in {self.kind} of that name, which is used; {authors} entry point")
        return (f"{self.kind} {name!r} is claimed by {_label(entry)} and {plugins}, so the name is refused: "
                f"the plugins' authors should rename their entry points")

    def _refused(self, name: str) -> bool:
        """Whether ``name`` is claimed by several plugins and no built-in, so none can be picked."""
        return name in self._clashes and not _is_builtin(self._entries[name])

    def provenance(self, name: str) -> dict[str, str]:
        """The plugin distribution behind ``name`` and its version ({} for clbench's own)."""
        entry = self.get_entry(name)
        ep = entry.options.get("_ep")
        dist = getattr(ep, "dist", None) if ep is not None else None
        if dist is None:
            return {}
        return {str(dist.name): str(dist.version)}

    def _resolve(self, entry: Entry[T]) -> Entry[T]:
        module = entry.options.get("_module")
        if module is not None:
            importlib.import_module(module)  # registers the real entry over the indexed one
            real = self._entries[entry.name]
            if "_module" in real.options:
                raise ClbenchError(f"built-in {self.kind} {entry.name!r} is not registered by {module}: "
                                   "regenerate clbench/builtins.json (scripts/registry_index.py)")
            return real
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

    def listing(self) -> list[Entry[T]]:
        """Every entry with its description, built-ins from the index (nothing imported)."""
        self._scan()
        return [e if "_module" in e.options else self._resolve(e) for e in (self._entries[n] for n in sorted(self._entries))]

    def require(self, name: str) -> None:
        """A ClbenchError unless ``name`` is registered once (nothing imported)."""
        self._scan()
        if name not in self._entries:
            raise ClbenchError(f"unknown {self.kind} {name!r}{did_you_mean(name, self._entries)}")
        if self._refused(name):
            raise ClbenchError(self._clash_message(name))

    def get_entry(self, name: str) -> Entry[T]:
        self._scan()
        self.require(name)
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


def _is_builtin_module(module: str) -> bool:
    return module.startswith(("clbench.tasks.", "clbench.methods."))


def _is_builtin(entry: Entry[Any]) -> bool:
    """Whether ``entry`` is clbench's own: from the index, or registered by a built-in module."""
    return entry.source == "clbench" and ("_module" in entry.options or _is_builtin_module(entry.options.get("_registered_by", "")))


def _label(entry: Entry[Any]) -> str:
    """Who provided ``entry``, as a clash names it."""
    if entry.source != "clbench" or _is_builtin(entry):
        return entry.source
    return f"plugin module {entry.options.get('_registered_by', '?')}"


def _first_line(text: str) -> str:
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    return lines[0] if lines else ""


_index_loaded = False


def _load_index() -> None:
    """Enter the index's built-in entries (once); a missing or damaged index is an error."""
    global _index_loaded
    if _index_loaded:
        return
    _index_loaded = True
    try:
        index = json.loads(INDEX.read_text())
        for kind, registry in (("methods", METHODS), ("tasks", TASKS), ("sequences", SEQUENCES)):
            for name, item in index[kind].items():
                registry.add_indexed(name, item["module"], item["description"], item.get("tasks"))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ClbenchError(f"the built-in registry index {INDEX} is damaged ({exc}); reinstall clbench") from None


def load_builtins() -> list[str]:
    """Import every built-in module (they register themselves); their names."""
    modules = builtin_modules()
    for module in modules:
        importlib.import_module(module)
    return modules


def build_index() -> dict[str, dict[str, dict[str, Any]]]:
    """The built-in entries as ``builtins.json`` holds them, from the imported modules."""
    modules = set(load_builtins())
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for kind, registry in (("methods", METHODS), ("tasks", TASKS), ("sequences", SEQUENCES)):
        out[kind] = {}
        for name in sorted(registry._entries):
            entry = registry._entries[name]
            if entry.source != "clbench":
                continue
            if "_module" in entry.options:
                raise ClbenchError(f"built-in {kind[:-1]} {name!r} is indexed but no built-in module registers it")
            if entry.options["_registered_by"] not in modules:  # a plugin that uses the decorators
                continue
            item: dict[str, Any] = {"module": entry.options["_registered_by"], "description": entry.description}
            if kind == "sequences":
                item["tasks"] = list(entry.value)
            out[kind][name] = item
    return out


def write_index() -> Path:
    from clbench.atomic import write_json

    write_json(INDEX, build_index())
    return INDEX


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
        METHODS.add(name, cls, description or _first_line(cls.__doc__ or ""), _registered_by=cls.__module__)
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
        TASKS.add(name, task_cls, description or _first_line(task_cls.__doc__ or ""), _registered_by=task_cls.__module__, **options)
        return task_cls

    return deco if cls is None else deco(cls)


def register_sequence(name: str, tasks: list[str], *, description: str) -> None:
    _check_sequence(name, tasks)
    SEQUENCES.add(name, list(tasks), description, _registered_by=sys._getframe(1).f_globals.get("__name__", ""))


def plugins_behind(method: str, tasks: list[str]) -> dict[str, str]:
    """Distribution -> version of every plugin that provides the method or one of the tasks."""
    out = dict(METHODS.provenance(method))
    for task in tasks:
        out.update(TASKS.provenance(task))
    return dict(sorted(out.items()))


def make_task(name: str, config: Any = None) -> Any:
    """Instantiate the registered task ``name`` (with its config, or the default)."""
    entry = TASKS.get_entry(name)
    options = {k: v for k, v in entry.options.items() if not k.startswith("_")}
    return entry.value(name=name, config=config, **options)


def expand_sequence(spec: str, load: bool = True) -> list[str]:
    """A sequence name or a comma list of task/sequence names -> the list of task names
    (``load=False``: the names checked against the index, no task module imported)."""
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
    for t in tasks if load else ():
        TASKS.get_entry(t)
    return tasks
