"""The kinds of frame source, and which one serves a scene.

Each kind registers itself in the module that defines it, with :func:`register_source`: a name, which scenes
it claims, and an opener that turns a :class:`SceneRequest` into a factory of fresh sources and the CAV ids
they can hold. :func:`open_source` asks the kinds, highest ``priority`` first, and opens the scene with the
one that claims it. Every module of this package is imported before the first choice, so adding a kind is
one new module that calls :func:`register_source`.

The built-in kinds are fallbacks (priority :data:`FALLBACK`): ``replay`` (:mod:`coopenv.sources.replay`)
claims every scene with a ``data_dir``, ``highway`` (:mod:`coopenv.sources.highway`) every scene without one.
A new kind with the default priority that claims a scene is chosen over them.
"""

from __future__ import annotations

import importlib
import os
import pkgutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from coopenv.sources.base import FrameSource
from perception.utils.validation import integer

if TYPE_CHECKING:
    from coopenv.lidar import LidarSimulator

__all__ = ["FALLBACK", "SceneRequest", "SourceKind", "register_source", "unregister_source", "source_kinds",
           "open_source"]

FALLBACK = -100
_NOT_SOURCES = frozenset({"base", "registry"})

Opened = tuple[Callable[[], FrameSource], list[str]]


@dataclass(frozen=True)
class SceneRequest:
    """What a scene is asked for: a live ``scenario`` with ``n_cavs`` LiDAR vehicles (``lidar``: a preset name
    or a :class:`~coopenv.lidar.LidarSimulator`), or the recording in ``data_dir``; episodes of at most
    ``max_cycles`` frames; ``options``: keywords that only the kind serving the scene knows (each kind refuses
    those it does not know)."""

    scenario: str = "intersection"
    n_cavs: int = 4
    data_dir: str | os.PathLike | None = None
    lidar: str | LidarSimulator = "32"
    max_cycles: int = 100
    options: Mapping[str, object] = field(default_factory=dict)


@dataclass(frozen=True)
class SourceKind:
    """A registered kind of source: ``claims(request)`` says whether it serves a scene, ``open(request)``
    returns ``(factory, agents)`` for it; kinds with a higher ``priority`` are asked first."""

    name: str
    open: Callable[[SceneRequest], Opened]
    claims: Callable[[SceneRequest], bool]
    priority: int = 0


_KINDS: dict[str, SourceKind] = {}
_discovered = False


def register_source(name: str, *, claims: Callable[[SceneRequest], bool], priority: int = 0):
    """Decorator: register ``open(request) -> (factory, agents)`` as the source kind ``name`` for the scenes
    ``claims(request)`` accepts. A name can be registered once (re-running the same module replaces it)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"name must be a non-empty string, got {name!r}")
    if not callable(claims):
        raise ValueError(f"claims must be callable, got {type(claims).__name__}")
    priority = integer(priority, "priority", minimum=None)

    def register(opener: Callable[[SceneRequest], Opened]) -> Callable[[SceneRequest], Opened]:
        known = _KINDS.get(name)
        if known is not None and (known.open.__module__, known.open.__qualname__) != (opener.__module__,
                                                                                      opener.__qualname__):
            raise ValueError(f"a source kind {name!r} is already registered (by {known.open.__module__})")
        _KINDS[name] = SourceKind(name, opener, claims, priority)
        return opener

    return register


def unregister_source(name: str) -> None:
    """Remove the source kind ``name`` (``KeyError`` if there is none)."""
    if name not in _KINDS:
        raise KeyError(f"no source kind {name!r}; kinds are {sorted(_KINDS)}")
    del _KINDS[name]


def source_kinds() -> dict[str, SourceKind]:
    """Every registered kind by name, in the order they are asked (highest priority first)."""
    _discover()
    return {kind.name: kind for kind in sorted(_KINDS.values(), key=lambda kind: -kind.priority)}


def open_source(*, scenario: str = "intersection", n_cavs: int = 4, data_dir: str | os.PathLike | None = None,
                lidar: str | LidarSimulator = "32", max_cycles: int = 100,
                options: Mapping[str, object] | None = None) -> Opened:
    """``(factory, agents)`` for a scene: ``factory()`` builds a fresh :class:`~coopenv.sources.base.FrameSource`
    of it, ``agents`` lists the CAV ids its frames can hold. With ``data_dir``, a recording (its CAV ids
    across all episodes); otherwise live ``scenario`` traffic with ``cav0 .. cav{n_cavs - 1}``, at most
    ``max_cycles`` frames an episode; ``options`` go to the kind that serves it. The kind that serves it is the
    highest-priority one that claims it;
    ``ValueError`` when none or several of the same priority do."""
    request = SceneRequest(scenario=scenario, n_cavs=n_cavs, data_dir=data_dir, lidar=lidar, max_cycles=max_cycles,
                           options=dict(options or {}))
    claimed = [kind for kind in source_kinds().values() if kind.claims(request)]
    if not claimed:
        raise ValueError(f"no source kind serves scenario={scenario!r} with data_dir={data_dir!r}; "
                         f"kinds are {sorted(_KINDS)}")
    rivals = [kind.name for kind in claimed if kind.priority == claimed[0].priority]
    if len(rivals) > 1:
        raise ValueError(f"source kinds {rivals} all claim scenario={scenario!r} with data_dir={data_dir!r}; "
                         f"give one a higher priority")
    return claimed[0].open(request)


def _discover() -> None:
    """Import every module of this package once, so that each source kind has registered itself."""
    global _discovered
    if _discovered:
        return
    package = __name__.rpartition(".")[0]
    for module in pkgutil.iter_modules([str(Path(__file__).parent)]):
        if not module.name.startswith("_") and module.name not in _NOT_SOURCES:
            importlib.import_module(f"{package}.{module.name}")
    _discovered = True
