"""The fusion models by name: :func:`register` (a class decorator), :func:`build_fusion`, :func:`fusion_names`.

Every module of :mod:`perception.models.fusion` whose name does not start with ``_`` is imported (lazily, on the
first look-up) so that its models register themselves.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from pathlib import Path

from perception.models.fusion.base import FusionModel

__all__ = ["register", "build_fusion", "fusion_names", "fusion_class", "FUSION_MODELS"]

FUSION_MODELS: dict[str, type[FusionModel]] = {}
_PACKAGE = __name__.rpartition(".")[0]


def register(name: str) -> Callable[[type[FusionModel]], type[FusionModel]]:
    """Class decorator: make a :class:`FusionModel` subclass available to :func:`build_fusion` under ``name``."""

    def add(cls: type[FusionModel]) -> type[FusionModel]:
        if not (isinstance(cls, type) and issubclass(cls, FusionModel)):
            raise TypeError(f"fusion model {name!r} must subclass perception.models.fusion.base.FusionModel, "
                            f"got {cls!r}")
        if name in FUSION_MODELS:
            raise ValueError(f"fusion model {name!r} is registered twice")
        FUSION_MODELS[name] = cls
        return cls

    return add


def fusion_names() -> list[str]:
    """Names of the registered fusion models."""
    _load_all()
    return sorted(FUSION_MODELS)


def fusion_class(name: str) -> type[FusionModel]:
    """The registered class of the fusion model ``name``."""
    _load_all()
    if name not in FUSION_MODELS:
        raise ValueError(f"unknown fusion model {name!r}; known: {', '.join(sorted(FUSION_MODELS))}")
    return FUSION_MODELS[name]


def build_fusion(name: str, channels: int, max_cav: int, ego_gate: bool = False, **options) -> FusionModel:
    """Build the fusion model ``name`` for ``channels``-channel maps of up to ``max_cav`` vehicles; with
    ``ego_gate``, it carries an :class:`~perception.models.fusion._ego_gate.EgoGate` (``model.ego_gate``) that the
    detector applies to its output."""
    cls = fusion_class(name)
    if not isinstance(ego_gate, bool):
        raise ValueError(f"ego_gate must be true or false, got {ego_gate!r}")
    if ego_gate and cls.fuses_stages:
        raise ValueError(f"ego_gate gates one fused map; {name!r} fuses every backbone stage")
    model = cls(channels=channels, max_cav=max_cav, **options)
    if ego_gate:
        from perception.models.fusion._ego_gate import EgoGate

        model.ego_gate = EgoGate(channels)
    return model


def _load_all() -> None:
    """Import the modules that register models (kept lazy so that importing one model stays cheap)."""
    for module in pkgutil.iter_modules([str(Path(__file__).parent)]):
        if not module.name.startswith("_"):
            importlib.import_module(f"{_PACKAGE}.{module.name}")
