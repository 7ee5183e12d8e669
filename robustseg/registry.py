"""Registries of named components, with lazily discovered entry-point plugins.

One generic :class:`Registry` class is instantiated per kind of component:

========================  ============================  ================================
registry                  entry-point group             what ``create`` returns
========================  ============================  ================================
:data:`MODELS`            ``robustseg.models``          a ``SegModel``
:data:`DATASETS`          ``robustseg.datasets``        a ``SegDataset`` split
:data:`ATTACKS`           ``robustseg.attacks``         an attack (``attack(model, x, y)``)
:data:`DEFENSES`          ``robustseg.defenses``        a defense (``defense.loss(...)``)
:data:`DISTANCES`         ``robustseg.distances``       a feature distance ``d(a, b)``
:data:`CORRUPTIONS`       ``robustseg.corruptions``     a corruption (``c(x, severity)``)
========================  ============================  ================================

Built-in entries register with the :meth:`Registry.register` decorator when their module is
imported; the registry imports its built-in modules at first use, so ``import robustseg``
stays cheap. Third-party entries are entry points in the group of their kind, for example
in a plugin's ``pyproject.toml``::

    [project.entry-points."robustseg.defenses"]
    trades = "robustseg_trades:TradesDefense"

They are discovered at the first use of the registry and loaded one by one, in isolation:
a plugin that fails to import is recorded (see :meth:`Registry.plugins`) and never breaks
listing, other entries or the CLI. ``ROBUSTSEG_NO_PLUGINS=1`` turns plugin discovery off;
``ROBUSTSEG_DISABLE_PLUGINS=trades,robustseg.attacks:foo`` disables single entry points.

Example:
    >>> from robustseg import ATTACKS
    >>> "pgd" in ATTACKS
    True
    >>> ATTACKS.list("*pgd")
    ['advlib:pdpgd', 'apgd', 'cospgd', 'pgd', 'segpgd']
"""

from __future__ import annotations

import builtins
import dataclasses
import difflib
import importlib
import inspect
import logging
import os
import re
import threading
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from fnmatch import fnmatchcase
from importlib import metadata
from typing import Any, Generic, Literal, TypeVar, Union, overload

from robustseg.errors import ConfigError, DuplicateNameError, UnknownNameError
from robustseg.validation import parse_bool

__all__ = [
    "ATTACKS",
    "CORRUPTIONS",
    "DATASETS",
    "DEFENSES",
    "DISTANCES",
    "MODELS",
    "REGISTRIES",
    "SPEC_ATTRIBUTE",
    "PluginStatus",
    "Registry",
    "RegistryEntry",
    "check_arguments",
    "keeps_created_spec",
    "plugins_disabled",
]

logger = logging.getLogger(__name__)

T = TypeVar("T", bound=Callable[..., Any])

NO_PLUGINS_ENV = "ROBUSTSEG_NO_PLUGINS"
DISABLE_PLUGINS_ENV = "ROBUSTSEG_DISABLE_PLUGINS"
BUILTIN_SOURCE = "robustseg"
#: The attribute :meth:`Registry.create` sets on a created model: ``{"name", "args"}``.
SPEC_ATTRIBUTE = "_robustseg_spec"
_KEEPS_SPEC = "_robustseg_keeps_spec"


def keeps_created_spec(factory: T) -> T:
    """Mark a model factory whose result already carries the spec that rebuilds it.

    :meth:`Registry.create` records ``{"name", "args"}`` on what a factory returns. A factory
    that rebuilds a model from what a file records (the ``checkpoint`` entry) returns a model
    whose own spec rebuilds it without that file; marked with this decorator, that spec is
    kept, so the model saved again loads without the original file.
    """
    setattr(factory, _KEEPS_SPEC, True)
    return factory


def plugins_disabled() -> bool:
    """Whether plugin autoload is turned off by ``ROBUSTSEG_NO_PLUGINS``."""
    return os.environ.get(NO_PLUGINS_ENV, "").strip().lower() not in ("", "0", "false", "no")


def _disabled_entry_points() -> set[str]:
    raw = os.environ.get(DISABLE_PLUGINS_ENV, "")
    return {item.strip() for item in raw.split(",") if item.strip()}


def _natural_key(name: str) -> list[Any]:
    # "b10" sorts after "b2", as in timm's list_models.
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def _qualname(obj: Any) -> str:
    return str(getattr(obj, "__qualname__", obj))


def _first_doc_line(obj: Any) -> str:
    doc = inspect.getdoc(obj) or ""
    for line in doc.splitlines():
        if line.strip():
            return line.strip()
    return ""


@dataclass(frozen=True)
class RegistryEntry:
    """One registered component.

    Attributes:
        name: the name it is created by.
        obj: the class or factory function.
        description: one line describing it.
        source: ``"robustseg"`` for built-ins, otherwise the distribution that provides it.
        version: the version of that distribution, when known.
    """

    name: str
    obj: Callable[..., Any]
    description: str
    source: str = BUILTIN_SOURCE
    version: str | None = None


@dataclass(frozen=True)
class PluginStatus:
    """What became of one discovered entry point.

    Attributes:
        group: the entry-point group, e.g. ``robustseg.defenses``.
        name: the entry point's name (the name the component is registered under).
        value: the ``module:attribute`` it points to.
        distribution: the installed distribution that declares it.
        version: that distribution's version.
        status: ``"loaded"``, ``"broken"``, ``"pending"`` (not loaded yet) or ``"disabled"``.
        error: for broken ones, ``ExceptionType: message``.
        traceback: for broken ones, the full traceback.
    """

    group: str
    name: str
    value: str
    distribution: str
    version: str
    status: Literal["loaded", "broken", "pending", "disabled"]
    error: str = ""
    traceback: str = ""


class Registry(Generic[T]):
    """A name -> component registry with lazy entry-point plugins.

    Args:
        kind: plural name of the kind, e.g. ``"attacks"``; the entry-point group is
            ``robustseg.<kind>``.
        singular: singular name used in messages, e.g. ``"attack"``.
        builtins: modules imported at first use; importing them registers the built-ins.
        record_spec: :meth:`create` records ``{"name", "args"}`` on what it returns (as
            ``_robustseg_spec``), so the object can be created again from it.

    Example:
        >>> reg = Registry("widgets", singular="widget")
        >>> @reg.register("square", description="A square widget.")
        ... def make_square(side: int = 1) -> int:
        ...     return side * side
        >>> reg.create("square", side=3)
        9
        >>> reg.get("sqare")
        Traceback (most recent call last):
        ...
        robustseg.errors.UnknownNameError: Unknown widget 'sqare'. Did you mean 'square'?
    """

    def __init__(
        self,
        kind: str,
        *,
        singular: str,
        builtins: Sequence[str] = (),
        record_spec: bool = False,
    ) -> None:
        self.kind = kind
        self._record_spec = record_spec
        self.singular = singular
        self.group = f"robustseg.{kind}"
        self._builtin_modules = tuple(builtins)
        self._entries: dict[str, RegistryEntry] = {}
        self._plugins: dict[str, PluginStatus] = {}
        self._entry_points: dict[str, metadata.EntryPoint] = {}
        self._builtins_loaded = False
        self._discovered = False
        self._lock = threading.RLock()

    # ------------------------------------------------------------------ registration
    @overload
    def register(
        self, name: str | None = ..., *, description: str | None = ..., override: bool = ...
    ) -> Callable[[T], T]: ...

    @overload
    def register(
        self, name: str | None = ..., *, obj: T, description: str | None = ..., override: bool = ...
    ) -> T: ...

    def register(
        self,
        name: str | None = None,
        *,
        description: str | None = None,
        override: bool = False,
        obj: T | None = None,
    ) -> Callable[[T], T] | T:
        """Register a class or factory, as a decorator or directly with ``obj=``.

        Args:
            name: the name to register under; defaults to the object's ``__name__`` in
                lower case.
            description: one line; defaults to the first line of the docstring.
            override: replace an existing entry of the same name instead of failing.
            obj: register this object directly instead of returning a decorator.

        Returns:
            The decorator, or ``obj`` itself when given.

        Raises:
            DuplicateNameError: the name is taken and ``override`` is false.
            ConfigError: the name is empty or the object is not callable.
        """

        def decorator(target: T) -> T:
            self._add(
                RegistryEntry(
                    name=name if name is not None else getattr(target, "__name__", "").lower(),
                    obj=target,
                    description=description or _first_doc_line(target),
                ),
                override=override,
            )
            return target

        if obj is not None:
            return decorator(obj)
        return decorator

    def _add(self, entry: RegistryEntry, *, override: bool) -> None:
        if not entry.name or not isinstance(entry.name, str):
            raise ConfigError(f"Expected a non-empty {self.singular} name, but got {entry.name!r}")
        if not callable(entry.obj):
            raise ConfigError(
                f"Expected {self.singular} '{entry.name}' to be a class or function, "
                f"but got {type(entry.obj).__name__}"
            )
        with self._lock:
            existing = self._entries.get(entry.name)
            if existing is not None and not override and existing.obj is not entry.obj:
                raise DuplicateNameError(
                    f"{self.singular.capitalize()} '{entry.name}' is already registered "
                    f"(by {existing.source}: {_qualname(existing.obj)})",
                    hint="pass override=True to replace it",
                )
            self._entries[entry.name] = entry

    def unregister(self, name: str) -> None:
        """Remove an entry (mainly for tests; prefer :meth:`scope`)."""
        with self._lock:
            self._ensure_builtins()
            if name not in self._entries:
                raise self._unknown(name)
            del self._entries[name]

    @contextmanager
    def scope(self) -> Iterator[Registry[T]]:
        """Context in which registrations are undone on exit.

        Example:
            >>> from robustseg import DISTANCES
            >>> with DISTANCES.scope():
            ...     _ = DISTANCES.register("zero", obj=lambda a, b: 0.0)
            ...     "zero" in DISTANCES
            True
            >>> "zero" in DISTANCES
            False
        """
        with self._lock:
            self._ensure_builtins()
            saved = dict(self._entries)
        try:
            yield self
        finally:
            with self._lock:
                self._entries = saved

    # ------------------------------------------------------------------ loading
    def _once(self, flag: str, action: Callable[[], None]) -> None:
        """Run ``action`` the first time only (``flag`` names the attribute recording it)."""
        if getattr(self, flag):
            return
        with self._lock:
            if getattr(self, flag):
                return
            setattr(self, flag, True)
            action()

    def _ensure_builtins(self) -> None:
        self._once("_builtins_loaded", self._import_builtins)

    def _import_builtins(self) -> None:
        for module in self._builtin_modules:
            importlib.import_module(module)

    def _discover(self) -> None:
        self._once("_discovered", self._read_entry_points)

    def _read_entry_points(self) -> None:
        # With autoload off every entry point is recorded as disabled (never imported),
        # so `robustseg plugins` still shows what is installed and would otherwise run.
        all_off = plugins_disabled()
        disabled = _disabled_entry_points()
        for ep in metadata.entry_points(group=self.group):
            dist = getattr(ep, "dist", None)
            status = PluginStatus(
                group=self.group,
                name=ep.name,
                value=ep.value,
                distribution=dist.name if dist is not None else "?",
                version=dist.version if dist is not None else "?",
                status="pending",
            )
            if all_off or ep.name in disabled or f"{self.group}:{ep.name}" in disabled:
                self._plugins[ep.name] = dataclasses.replace(status, status="disabled")
                continue
            if ep.name in self._plugins:
                # Two distributions declare the same name: keep the first, report the second.
                first = self._plugins[ep.name]
                key = f"{ep.name}@{status.distribution}"
                self._plugins[key] = dataclasses.replace(
                    status,
                    status="broken",
                    error=f"DuplicateNameError: '{ep.name}' is also declared by "
                    f"{first.distribution}",
                )
                continue
            self._plugins[ep.name] = status
            self._entry_points[ep.name] = ep

    def _load_plugin(self, name: str) -> None:
        ep = self._entry_points.pop(name, None)
        if ep is None:
            return
        status = self._plugins[name]
        try:
            obj = ep.load()
            if name in self._entries:
                raise DuplicateNameError(
                    f"'{name}' is already registered by {self._entries[name].source}"
                )
            self._add(
                RegistryEntry(
                    name=name,
                    obj=obj,
                    description=_first_doc_line(obj),
                    source=status.distribution,
                    version=status.version,
                ),
                override=False,
            )
            self._plugins[name] = dataclasses.replace(status, status="loaded")
        except Exception as exc:  # a broken plugin must never break the registry
            self._plugins[name] = dataclasses.replace(
                status,
                status="broken",
                error=f"{type(exc).__name__}: {exc}",
                traceback=traceback.format_exc(),
            )
            logger.warning(
                "robustseg plugin %s:%s from %s %s is broken and was skipped: %s: %s",
                self.group,
                name,
                status.distribution,
                status.version,
                type(exc).__name__,
                exc,
            )

    def _load_all(self) -> None:
        self._ensure_builtins()
        self._discover()
        with self._lock:
            for name in list(self._entry_points):
                self._load_plugin(name)

    # ------------------------------------------------------------------ lookup
    def entry(self, name: str) -> RegistryEntry:
        """The :class:`RegistryEntry` of ``name``.

        Raises:
            UnknownNameError: no such entry (the message suggests the closest names), or the
                plugin providing it is broken (the message gives its error).
        """
        if not isinstance(name, str):
            raise ConfigError(f"Expected a {self.singular} name (str), but got {name!r}")
        self._ensure_builtins()
        with self._lock:
            if name in self._entries:
                return self._entries[name]
            self._discover()
            self._load_plugin(name)
            if name in self._entries:
                return self._entries[name]
            plugin = self._plugins.get(name)
        if plugin is not None and plugin.status in ("broken", "disabled"):
            what = "is broken" if plugin.status == "broken" else "is disabled"
            detail = f": {plugin.error}" if plugin.error else ""
            raise UnknownNameError(
                f"{self.singular.capitalize()} '{name}' from plugin {plugin.distribution} "
                f"{plugin.version} {what}{detail}",
                hint="run `robustseg plugins` for details",
            )
        raise self._unknown(name)

    def get(self, name: str) -> T:
        """The class or factory registered as ``name``."""
        return self.entry(name).obj  # type: ignore[return-value]

    def create(self, name: str, /, **kwargs: Any) -> Any:
        """Instantiate ``name`` with keyword arguments, checked against its signature.

        Arguments annotated ``bool`` (or ``bool | None``) are parsed strictly with
        :func:`robustseg.validation.parse_bool`, so ``"false"`` or ``"no"`` from a TOML file
        or the command line mean False and ``"nope"`` is an error, never silently True.
        A registry made with ``record_spec=True`` (:data:`MODELS`) records the creation on
        the returned object as ``_robustseg_spec = {"name": name, "args": {...}}`` (the
        parsed arguments), which is what a checkpoint needs to build the model again.

        Raises:
            UnknownNameError: unknown name.
            ConfigError: an argument it does not accept (the message lists those it does),
                or a boolean argument that is not a boolean.
        """
        factory = self.get(name)
        parsed = check_arguments(factory, kwargs, what=f"{self.singular} '{name}'")
        created = factory(**parsed)
        keeps = getattr(factory, _KEEPS_SPEC, False) and hasattr(created, SPEC_ATTRIBUTE)
        if self._record_spec and not keeps:
            try:
                setattr(created, SPEC_ATTRIBUTE, {"name": name, "args": dict(parsed)})
            except (AttributeError, TypeError):  # objects without a __dict__ (e.g. slots)
                logger.debug("cannot record the spec of %s '%s'", self.singular, name)
        return created

    def list(self, pattern: str | Sequence[str] = "*") -> builtins.list[str]:
        """Names matching an fnmatch pattern (or any of several), in natural order.

        Loads discovered plugins; broken ones are left out (see :meth:`plugins`).
        """
        self._load_all()
        patterns = [pattern] if isinstance(pattern, str) else list(pattern)
        with self._lock:
            names = [n for n in self._entries if any(fnmatchcase(n, p) for p in patterns)]
        return sorted(names, key=_natural_key)

    def entries(self, pattern: str | Sequence[str] = "*") -> builtins.list[RegistryEntry]:
        """Entries whose names match ``pattern``, in natural order."""
        return [self._entries[name] for name in self.list(pattern)]

    def plugins(self) -> builtins.list[PluginStatus]:
        """Every discovered entry point of this kind, loaded first, with its status."""
        self._load_all()
        with self._lock:
            return sorted(self._plugins.values(), key=lambda p: _natural_key(p.name))

    def describe(self, name: str) -> str:
        """The one-line description of ``name``."""
        return self.entry(name).description

    def __contains__(self, name: object) -> bool:
        if not isinstance(name, str):
            return False
        try:
            self.entry(name)
        except UnknownNameError:
            return False
        return True

    def __iter__(self) -> Iterator[str]:
        return iter(self.list())

    def __len__(self) -> int:
        return len(self.list())

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, group={self.group!r})"

    def _unknown(self, name: str) -> UnknownNameError:
        with self._lock:
            names = list(self._entries)
        lowered = {n.lower(): n for n in names}
        close = difflib.get_close_matches(name.lower(), list(lowered), n=3, cutoff=0.6)
        suggestion = [lowered[c] for c in close]
        if suggestion:
            quoted = " or ".join(f"'{s}'" for s in suggestion)
            return UnknownNameError(f"Unknown {self.singular} '{name}'. Did you mean {quoted}?")
        return UnknownNameError(
            f"Unknown {self.singular} '{name}'",
            hint=f"available: {', '.join(sorted(names, key=_natural_key)) or '(none)'}",
        )


def _bool_annotation(annotation: Any) -> tuple[bool, bool]:
    """``(is a boolean, may be None)`` for a parameter annotated ``bool`` or ``bool | None``.

    Annotations may be strings (``from __future__ import annotations``).
    """
    if isinstance(annotation, str):
        annotation = annotation.strip().strip("'\"")  # also a quoted annotation
        text = annotation.replace("Optional[", "").replace("Union[", "").replace("]", "")
        names = {part.strip() for part in re.split(r"[|,]", text)}
        if annotation.startswith("Optional["):
            names.add("None")
    elif annotation is bool:
        names = {"bool"}
    elif getattr(annotation, "__origin__", None) in (Union, None):  # X | Y, Optional[X]
        args = getattr(annotation, "__args__", None) or ()
        names = {"None" if a is type(None) else "bool" if a is bool else "?" for a in args}
    else:
        names = set()
    return names - {"None"} == {"bool"}, "None" in names


def _parse_bools(
    params: Iterable[inspect.Parameter], kwargs: dict[str, Any], what: str
) -> dict[str, Any]:
    parsed = dict(kwargs)
    for param in params:
        if param.name not in parsed:
            continue
        is_bool, optional = _bool_annotation(param.annotation)
        if param.annotation is inspect.Parameter.empty:  # unannotated: a bool default says so
            is_bool, optional = isinstance(param.default, bool), False
        if not is_bool or (optional and parsed[param.name] is None):
            continue
        try:
            parsed[param.name] = parse_bool(param.name, parsed[param.name])
        except ConfigError as exc:
            raise ConfigError(f"Invalid argument for {what}: {exc.message}") from None
    return parsed


def check_arguments(
    factory: Callable[..., Any], kwargs: dict[str, Any], *, what: str
) -> dict[str, Any]:
    """Check ``kwargs`` against ``factory``'s signature before calling it.

    Args:
        factory: the class or function the arguments are for.
        kwargs: the keyword arguments, as given (for example parsed from TOML or the CLI).
        what: how messages name the component, e.g. ``"dataset 'folder'"``.

    Returns:
        The arguments to call ``factory`` with: ``kwargs`` with every argument annotated
        ``bool`` (or ``bool | None``), or unannotated with a bool default, parsed strictly
        (true/false, 1/0, yes/no, on/off).

    Raises:
        ConfigError: an unknown or missing argument, naming it and listing the accepted ones;
            a boolean argument whose value is not a boolean, naming the component, the
            argument and the value.
    """
    try:
        signature = inspect.signature(factory)
    except (TypeError, ValueError):
        return dict(kwargs)
    params = list(signature.parameters.values())
    parsed = _parse_bools(params, kwargs, what)
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return parsed
    accepted = [
        p.name
        for p in params
        if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    ]
    unknown = [k for k in kwargs if k not in accepted]
    if unknown:
        key = unknown[0]
        close = difflib.get_close_matches(key, accepted, n=1)
        more = f" Did you mean `{close[0]}`?" if close else ""
        raise ConfigError(
            f"Unknown argument `{key}` for {what}.{more}",
            hint=f"accepted arguments: {', '.join(accepted) or '(none)'}",
        )
    try:
        signature.bind(**parsed)
    except TypeError as exc:
        raise ConfigError(f"Invalid arguments for {what}: {exc}") from None
    return parsed


MODELS: Registry[Callable[..., Any]] = Registry(
    "models", singular="model", builtins=("robustseg.models",), record_spec=True
)
DATASETS: Registry[Callable[..., Any]] = Registry(
    "datasets", singular="dataset", builtins=("robustseg.datasets",)
)
ATTACKS: Registry[Callable[..., Any]] = Registry(
    "attacks", singular="attack", builtins=("robustseg.attacks",)
)
DEFENSES: Registry[Callable[..., Any]] = Registry(
    "defenses", singular="defense", builtins=("robustseg.defenses",)
)
DISTANCES: Registry[Callable[..., Any]] = Registry(
    "distances", singular="distance", builtins=("robustseg.defenses.distances",)
)
CORRUPTIONS: Registry[Callable[..., Any]] = Registry(
    "corruptions",
    singular="corruption",
    builtins=("robustseg.corruptions.common", "robustseg.corruptions.robot"),
)

#: Every registry by its kind name, as used by ``robustseg list KIND``.
REGISTRIES: dict[str, Registry[Callable[..., Any]]] = {
    reg.kind: reg for reg in (MODELS, DATASETS, ATTACKS, DEFENSES, DISTANCES, CORRUPTIONS)
}
