"""The IDM driver class of each highway-env scenario, importable by path (``class_path``), as highway-env's
``other_vehicles_type`` setting wants.

intersection-v0 overwrites ``DISTANCE_WANTED``, ``COMFORT_ACC_MAX`` and ``COMFORT_ACC_MIN`` on the class it
is given. Each scenario drives its own subclass, and every subclass starts from highway-env's defaults held
on :class:`ScenarioDriver`, so one scenario's settings never reach another built later in the same process,
nor highway-env's :class:`~highway_env.vehicle.behavior.IDMVehicle`.
"""

from __future__ import annotations

from highway_env.vehicle.behavior import IDMVehicle

__all__ = ["ScenarioDriver", "IntersectionDriver", "HighwayDriver", "RoundaboutDriver", "MergeDriver", "class_path"]


class ScenarioDriver(IDMVehicle):
    """IDM with its own copy of the settings a scenario may overwrite (highway-env's defaults)."""

    DISTANCE_WANTED = IDMVehicle.DISTANCE_WANTED
    COMFORT_ACC_MAX = IDMVehicle.COMFORT_ACC_MAX
    COMFORT_ACC_MIN = IDMVehicle.COMFORT_ACC_MIN


class IntersectionDriver(ScenarioDriver):
    """Drives intersection-v0 (which sets a shorter jam distance and harder acceleration on this class)."""


class HighwayDriver(ScenarioDriver):
    """Drives highway-v0."""


class RoundaboutDriver(ScenarioDriver):
    """Drives roundabout-v0."""


class MergeDriver(ScenarioDriver):
    """Drives merge-v0."""


def class_path(cls: type) -> str:
    """``module.Class``, the dotted path highway-env imports a vehicle class by."""
    return f"{cls.__module__}.{cls.__qualname__}"
