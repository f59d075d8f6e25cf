"""The highway-env scenarios a live source can drive: highway-env's environment, the IDM driver class its
traffic uses (:mod:`coopenv.sources.drivers`), the static layout added to it (:mod:`coopenv.sources.layouts`)
and, where it has one, its sidewalk network and default number of pedestrians
(:mod:`coopenv.sources.pedestrians`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from coopenv.sources.drivers import HighwayDriver, IntersectionDriver, MergeDriver, RoundaboutDriver
from coopenv.sources.layouts import Statics, highway_layout, intersection_layout, merge_layout, roundabout_layout
from coopenv.sources.pedestrians import Sidewalks, intersection_sidewalks

__all__ = ["Scenario", "SCENARIOS"]


@dataclass(frozen=True)
class Scenario:
    """A highway-env scenario (``env_id``), the IDM subclass that drives its traffic, the static layout added
    to it (built from the env and a generator), its sidewalk network if it has one, and how many pedestrians
    walk there by default."""

    env_id: str
    driver: type
    layout: Callable[[object, np.random.Generator], Statics]
    sidewalks: Callable[[], Sidewalks] | None = None
    pedestrians: int = 0


def _highway_env_layout(env, rng) -> Statics:
    length = float(env.road.network.get_lane(("0", "1", 0)).length)
    return highway_layout(rng, length, env.config["lanes_count"])


SCENARIOS: dict[str, Scenario] = {
    "intersection": Scenario("intersection-v0", IntersectionDriver, lambda env, rng: intersection_layout(rng),
                             intersection_sidewalks, pedestrians=12),
    "highway": Scenario("highway-v0", HighwayDriver, _highway_env_layout),
    "roundabout": Scenario("roundabout-v0", RoundaboutDriver, lambda env, rng: roundabout_layout(rng)),
    "merge": Scenario("merge-v0", MergeDriver, lambda env, rng: merge_layout(rng)),
}
