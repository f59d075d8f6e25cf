"""The highway-env scenarios a live source can drive: highway-env's environment, the IDM driver class its
traffic uses (:mod:`coopenv.sources.drivers`), the static layout added to it (:mod:`coopenv.sources.layouts`)
and, where it has one, its sidewalk network and default number of pedestrians
(:mod:`coopenv.sources.pedestrians`)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from coopenv.sources.drivers import HighwayDriver, IntersectionDriver, MergeDriver, RoundaboutDriver
from coopenv.sources.layouts import Statics, highway_layout, intersection_layout, merge_layout, roundabout_layout
from coopenv.sources.pedestrians import Sidewalks, intersection_sidewalks

__all__ = ["Scenario", "SCENARIOS"]


@dataclass(frozen=True)
class Scenario:
    """A highway-env scenario (``env_id``), the IDM subclass that drives its traffic, the static layout added
    to it (built from the env and a generator), its sidewalk network if it has one, how many pedestrians
    walk there by default, and its default ``traffic``: highway-env settings a source's ``env_config``
    overrides."""

    env_id: str
    driver: type
    layout: Callable[[object, np.random.Generator], Statics]
    sidewalks: Callable[[], Sidewalks] | None = None
    pedestrians: int = 0
    traffic: Mapping = field(default_factory=lambda: MappingProxyType({}))


def _highway_env_layout(env, rng) -> Statics:
    length = float(env.road.network.get_lane(("0", "1", 0)).length)
    return highway_layout(rng, length, env.config["lanes_count"])


SCENARIOS: dict[str, Scenario] = {
    # Twice highway-env's initial traffic, arriving more often (its defaults: 10 and 0.6): in the default world
    # the ego alone then misses what partners see (docs/environment.md, "The world").
    "intersection": Scenario("intersection-v0", IntersectionDriver, lambda env, rng: intersection_layout(rng),
                             intersection_sidewalks, pedestrians=12,
                             traffic=MappingProxyType({"initial_vehicle_count": 20, "spawn_probability": 0.9})),
    "highway": Scenario("highway-v0", HighwayDriver, _highway_env_layout),
    "roundabout": Scenario("roundabout-v0", RoundaboutDriver, lambda env, rng: roundabout_layout(rng)),
    "merge": Scenario("merge-v0", MergeDriver, lambda env, rng: merge_layout(rng)),
}
