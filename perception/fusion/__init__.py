"""Fusion models, chosen by name.

Every model maps the receiver-aligned feature maps of up to ``max_cav`` vehicles to one map:

    forward(features (B, n, C, H, W), mask (B, n, H, W) bool, priors (B, n, 3) | None) -> (B, C, H, W)

Slot 0 is the receiver (ego). ``mask`` marks the cells a vehicle actually sent and that landed inside the
receiver's grid; padded slots are all False with zero features, and must never change the output.
``priors`` carries per vehicle (speed m/s, time delay s, infrastructure flag), which V2X-ViT encodes.
Models are registered with :func:`register` and built with :func:`build_fusion`.
"""

from __future__ import annotations

from collections.abc import Callable

from torch import nn

__all__ = ["register", "build_fusion", "fusion_names", "FUSION_MODELS"]

FUSION_MODELS: dict[str, type[nn.Module]] = {}


def register(name: str) -> Callable[[type[nn.Module]], type[nn.Module]]:
    """Class decorator: make a fusion model available to :func:`build_fusion` under ``name``."""

    def add(cls: type[nn.Module]) -> type[nn.Module]:
        if name in FUSION_MODELS:
            raise ValueError(f"fusion model {name!r} is registered twice")
        FUSION_MODELS[name] = cls
        return cls

    return add


def fusion_names() -> list[str]:
    """Names of the registered fusion models."""
    _load_all()
    return sorted(FUSION_MODELS)


def build_fusion(name: str, channels: int, max_cav: int, **options) -> nn.Module:
    """Build the fusion model ``name`` for ``channels``-channel maps of up to ``max_cav`` vehicles."""
    _load_all()
    if name not in FUSION_MODELS:
        raise ValueError(f"unknown fusion model {name!r}; known: {', '.join(sorted(FUSION_MODELS))}")
    return FUSION_MODELS[name](channels=channels, max_cav=max_cav, **options)


def _load_all() -> None:
    """Import the modules that register models (kept lazy so that importing one model stays cheap)."""
    import importlib
    import pkgutil

    for module in pkgutil.iter_modules(__path__):
        if not module.name.startswith("_"):
            importlib.import_module(f"{__name__}.{module.name}")
