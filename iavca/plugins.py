"""The plugin manager: built-ins registered explicitly, third parties by entry points.

:func:`create_plugin_manager` builds a fresh :class:`pluggy.PluginManager` each time (there
is no global one); :func:`formats` collects the :class:`~iavca.hookspecs.FormatSpec` records
of every plugin into a :class:`Registry`.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from importlib import metadata
from types import MappingProxyType
from typing import Any, Generic, TypeVar

import pluggy

from . import hookspecs
from .errors import PluginError, UnknownNameError
from .hookspecs import DeformerSpec, FormatSpec

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "iavca"
T = TypeVar("T")


class PluginManager(pluggy.PluginManager):
    """A pluggy manager that remembers where each plugin came from (for error messages)."""

    def __init__(self) -> None:
        super().__init__(hookspecs.PROJECT)
        self.sources: dict[int, str] = {}

    def source_of(self, plugin: object) -> str:
        """A human description of where ``plugin`` came from."""
        return self.sources.get(id(plugin)) or f"plugin {self.get_name(plugin)!r}"


def create_plugin_manager(*, entry_points: bool = True, plugins: Iterable[object] = ()) -> PluginManager:
    """A plugin manager with iavca's built-in plugins, ``plugins`` and (optionally) every
    plugin of the ``iavca`` entry-point group. A plugin that fails to load is logged and skipped."""
    from .io import builtin

    pm = PluginManager()
    pm.add_hookspecs(hookspecs)
    pm.register(builtin, name="iavca.io.builtin")
    for plugin in plugins:
        pm.register(plugin, name=getattr(plugin, "__name__", None))
    if entry_points:
        for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
            source = _describe(ep)
            try:
                plugin = ep.load()
                pm.register(plugin, name=ep.name)
            except Exception as exc:  # noqa: BLE001 - a broken plugin must not take iavca down
                log.warning("skipping plugin %s: %s: %s", source, type(exc).__name__, exc)
                continue
            pm.sources[id(plugin)] = source
    return pm


def _describe(ep: metadata.EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    where = f" from {dist.name} {dist.version}" if dist is not None else ""
    return f"entry point {ep.name!r} ({ep.value}){where}"


@dataclass(frozen=True)
class Registered(Generic[T]):
    spec: T
    source: str


@dataclass(frozen=True)
class Registry(Generic[T]):
    """Named records of one kind (formats, deformers, ...), each with the plugin it came from."""

    kind: str
    entries: Mapping[str, Registered[T]]

    def get(self, name: str) -> T:
        """The record called ``name``; :class:`UnknownNameError` lists the valid names."""
        try:
            return self.entries[name].spec
        except KeyError:
            raise UnknownNameError(self.kind, name, self.entries) from None

    def names(self) -> list[str]:
        return sorted(self.entries)

    def __iter__(self) -> Iterator[T]:
        return (self.entries[n].spec for n in self.names())

    def __len__(self) -> int:
        return len(self.entries)


def collect(pm: PluginManager, hook: str, kind: str, **kwargs: Any) -> Registry:
    """Call ``hook`` on each plugin separately and gather the records by ``name``.

    A plugin whose hook raises is logged and skipped; two records with one name raise
    :class:`PluginError` naming both plugins.
    """
    entries: dict[str, Registered] = {}
    caller = getattr(pm.hook, hook)
    for impl in caller.get_hookimpls():  # registration order
        source = pm.source_of(impl.plugin)
        try:
            records = list(impl.function(**{a: kwargs[a] for a in impl.argnames if a in kwargs}) or ())
        except Exception as exc:  # noqa: BLE001
            log.warning("skipping %s: its hook %s raised %s: %s", source, hook, type(exc).__name__, exc)
            continue
        for record in records:
            name = getattr(record, "name", None)
            if not isinstance(name, str) or not name:
                log.warning("skipping a %s record without a name from %s: %r", kind, source, record)
                continue
            if name in entries:
                raise PluginError(f"two plugins register the {kind} {name!r}: {entries[name].source} and {source}")
            entries[name] = Registered(record, source)
    return Registry(kind, MappingProxyType(entries))


def formats(pm: PluginManager | None = None) -> Registry[FormatSpec]:
    """Every registered model file format."""
    return collect(pm or create_plugin_manager(), "iavca_formats", "format")


def deformers(pm: PluginManager | None = None) -> Registry[DeformerSpec]:
    """Every registered deformer."""
    return collect(pm or create_plugin_manager(), "iavca_deformers", "deformer")


def create_deformer(name: str, pm: PluginManager | None = None, **hyperparameters: Any):
    """A new, unfitted deformer ``name`` with the given hyperparameters."""
    return deformers(pm).get(name).factory(**hyperparameters)
