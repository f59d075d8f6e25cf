"""The detector's fusion modes by kind: the single-vehicle ones, which fuse no feature maps, and every other
name, an intermediate-fusion model of :mod:`perception.models.fusion`. Loads no torch, so that plots and command
lines can tell them apart without loading the models."""

from __future__ import annotations

__all__ = ["SINGLE_VEHICLE_MODES", "EGO_ONLY_MODES", "is_intermediate"]

# The modes whose network sees one cloud: "none" (the ego's own), "late" (the same network; partners' boxes are
# merged after it), "early" (the partners' clouds merged into the ego's before it).
SINGLE_VEHICLE_MODES = ("none", "late", "early")
# The single-vehicle modes whose network sees the ego's cloud alone: one network (the same weights), trained on
# the ego alone.
EGO_ONLY_MODES = ("none", "late")


def is_intermediate(fusion: str) -> bool:
    """Whether the fusion name ``fusion`` is an intermediate-fusion model (it fuses partners' feature maps)."""
    return fusion not in SINGLE_VEHICLE_MODES
