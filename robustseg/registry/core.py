"""The :class:`Registry` class: a name -> component registry with lazy entry-point plugins.

Registration (a decorator or ``obj=``, duplicates refused unless overriding), scoped
registration for tests (:meth:`Registry.scope`), lookup with suggestions, creation with
checked arguments and listing in natural order. Discovery and isolated loading of
entry points live in :mod:`robustseg.registry.discovery`.
"""

from __future__ import annotations

import builtins
import importlib
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from fnmatch import fnmatchcase
from typing import TYPE_CHECKING, Any, Generic, TypeVar, overload

from robustseg.errors import ConfigError, DuplicateNameError, UnknownNameError
from robustseg.registry.arguments import check_arguments
from robustseg.registry.descriptions import description_of
from robustseg.registry.discovery import load_entry_point, read_entry_points
from robustseg.registry.entries import PluginStatus, RegistryEntry
from robustseg.registry.specs import record_spec
from robustseg.registry.suggestions import natural_key, unknown_name

if TYPE_CHECKING:
    from importlib import metadata

__all__ = ["Registry"]

T = TypeVar("T", bound=Callable[..., Any])


def _qualname(obj: Any) -> str:
    return str(getattr(obj, "__qualname__", obj))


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
            description: one sentence; defaults to the object's own ``description``
                attribute, else its docstring's first sentence
                (:func:`~robustseg.registry.descriptions.description_of`).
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
                    description=description or description_of(target),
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
        self._plugins, self._entry_points = read_entry_points(self.group)

    def _load_plugin(self, name: str) -> None:
        ep = self._entry_points.pop(name, None)
        if ep is None:
            return
        status = self._plugins[name]

        def add(obj: Any) -> None:
            if name in self._entries:
                raise DuplicateNameError(
                    f"'{name}' is already registered by {self._entries[name].source}"
                )
            entry = RegistryEntry(
                name=name,
                obj=obj,
                description=description_of(obj),
                source=status.distribution,
                version=status.version,
            )
            self._add(entry, override=False)

        self._plugins[name] = load_entry_point(ep, status, add)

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
        if self._record_spec:
            record_spec(created, factory, name, parsed)
        return created

    def list(self, pattern: str | Sequence[str] = "*") -> builtins.list[str]:
        """Names matching an fnmatch pattern (or any of several), in natural order.

        Loads discovered plugins; broken ones are left out (see :meth:`plugins`).
        """
        self._load_all()
        patterns = [pattern] if isinstance(pattern, str) else list(pattern)
        with self._lock:
            names = [n for n in self._entries if any(fnmatchcase(n, p) for p in patterns)]
        return sorted(names, key=natural_key)

    def entries(self, pattern: str | Sequence[str] = "*") -> builtins.list[RegistryEntry]:
        """Entries whose names match ``pattern``, in natural order."""
        return [self._entries[name] for name in self.list(pattern)]

    def plugins(self) -> builtins.list[PluginStatus]:
        """Every discovered entry point of this kind, loaded first, with its status."""
        self._load_all()
        with self._lock:
            return sorted(self._plugins.values(), key=lambda p: natural_key(p.name))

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
        return unknown_name(self.singular, name, names)
