"""Fusion models, chosen by name: one module per model, each registering a
:class:`~perception.models.fusion.base.FusionModel` subclass (the interface and the forward contract are documented
there) with :func:`~perception.models.fusion.registry.register`; :func:`build_fusion` builds one by name.

This package only re-exports, for users; the models import from the defining modules.
"""

from __future__ import annotations

from perception.models.fusion.base import FusionModel
from perception.models.fusion.registry import FUSION_MODELS, build_fusion, fusion_class, fusion_names, register

__all__ = ["FusionModel", "register", "build_fusion", "fusion_class", "fusion_names", "FUSION_MODELS"]
