"""Pedestrians for highway-env scenes: walkers on a sidewalk network who cross its crosswalks when no vehicle
is near, and while crossing are obstacles highway-env's drivers brake for. Positions are in the internal frame
(highway-env's y is mirrored: ``y -> -y``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.vehicle.objects import Obstacle

__all__ = ["PEDESTRIAN_SIZE", "Sidewalks", "intersection_sidewalks", "Pedestrians"]

PEDESTRIAN_SIZE = (0.6, 0.6, 1.7)


@dataclass(frozen=True)
class Sidewalks:
    """A walking network: node positions (internal frame), undirected edges, and which edges are crosswalks."""

    nodes: np.ndarray
    edges: list[tuple[int, int]]
    crosswalks: frozenset

    def neighbours(self, node: int) -> list[int]:
        return [b if a == node else a for a, b in self.edges if node in (a, b)]

    def is_crosswalk(self, a: int, b: int) -> bool:
        return (min(a, b), max(a, b)) in self.crosswalks


def intersection_sidewalks() -> Sidewalks:
    """Sidewalks 6.5 m off the road axes (the lanes span 4 m each side), crosswalks 13.5 m from the centre,
    just outside the junction, joined around each corner."""
    nodes, edges, crossings = [], [], set()
    index = {}
    for sx in (-1, 1):
        for sy in (-1, 1):
            for name, xy in (("far_v", (6.5 * sx, 95.0 * sy)), ("cross_v", (6.5 * sx, 13.5 * sy)),
                             ("corner", (7.5 * sx, 7.5 * sy)), ("cross_h", (13.5 * sx, 6.5 * sy)),
                             ("far_h", (95.0 * sx, 6.5 * sy))):
                index[name, sx, sy] = len(nodes)
                nodes.append(xy)
            chain = [index[n, sx, sy] for n in ("far_v", "cross_v", "corner", "cross_h", "far_h")]
            edges += list(zip(chain[:-1], chain[1:], strict=True))
    for s in (-1, 1):
        for pair in ((index["cross_v", -1, s], index["cross_v", 1, s]),
                     (index["cross_h", s, -1], index["cross_h", s, 1])):
            edges.append(pair)
            crossings.add((min(pair), max(pair)))
    return Sidewalks(np.array(nodes, dtype=float), edges, frozenset(crossings))


class Pedestrians:
    """Walkers on a :class:`Sidewalks` network: along sidewalks at their own pace, turning at random at
    junctions and at the ends; a crosswalk is entered only when no vehicle is on it or due within
    ``gap`` seconds, and while on it the walker is an obstacle in highway-env's road."""

    CROSSWALK_HALF_WIDTH = 1.5
    ROAD_HALF_WIDTH = 5.0

    def __init__(self, network: Sidewalks, count: int, rng: np.random.Generator, road, gap: float = 4.0):
        self.network, self.road, self.rng, self.gap = network, road, rng, gap
        sidewalk_edges = [e for e in network.edges if not network.is_crosswalk(*e)]
        chosen = rng.integers(len(sidewalk_edges), size=count)
        self.source = np.empty(count, dtype=int)
        self.target = np.empty(count, dtype=int)
        self.position = np.empty((count, 2))
        for i, edge in enumerate(chosen):
            a, b = sidewalk_edges[edge] if rng.random() < 0.5 else sidewalk_edges[edge][::-1]
            self.source[i], self.target[i] = a, b
            self.position[i] = network.nodes[a] + rng.uniform(0, 1) * (network.nodes[b] - network.nodes[a])
        self.speed = rng.uniform(1.1, 1.6, count)
        self.waiting = np.zeros(count, dtype=bool)
        self.obstacles: dict[int, Obstacle] = {}

    @property
    def heading(self) -> np.ndarray:
        delta = self.network.nodes[self.target] - self.network.nodes[self.source]
        return np.arctan2(delta[:, 1], delta[:, 0])

    def boxes(self) -> np.ndarray:
        length, width, height = PEDESTRIAN_SIZE
        n = len(self.position)
        return np.column_stack([self.position, np.full(n, height / 2), np.full(n, length), np.full(n, width),
                                np.full(n, height), self.heading])

    def step(self, dt: float, vehicle_xy: np.ndarray, vehicle_velocity: np.ndarray) -> None:
        for i in range(len(self.position)):
            if self.waiting[i]:
                if not self._clear(self.source[i], self.target[i], vehicle_xy, vehicle_velocity):
                    continue
                self.waiting[i] = False
                self._enter_road(i)
            self._walk(i, self.speed[i] * dt, vehicle_xy, vehicle_velocity)
            if i in self.obstacles:
                self.obstacles[i].position = np.array([self.position[i, 0], -self.position[i, 1]])

    def _walk(self, i: int, distance: float, vehicle_xy, vehicle_velocity) -> None:
        nodes = self.network.nodes
        while distance > 0:
            to_target = nodes[self.target[i]] - self.position[i]
            remaining = float(np.hypot(*to_target))
            if distance < remaining:
                self.position[i] += to_target * (distance / remaining)
                return
            self.position[i] = nodes[self.target[i]]
            distance -= remaining
            if i in self.obstacles:
                self.road.objects.remove(self.obstacles.pop(i))
            options = self.network.neighbours(self.target[i])
            forward = [n for n in options if n != self.source[i]] or options
            self.source[i], self.target[i] = self.target[i], forward[self.rng.integers(len(forward))]
            if self.network.is_crosswalk(self.source[i], self.target[i]):
                if not self._clear(self.source[i], self.target[i], vehicle_xy, vehicle_velocity):
                    self.waiting[i] = True
                    return
                self._enter_road(i)

    def _enter_road(self, i: int) -> None:
        obstacle = Obstacle(self.road, [self.position[i, 0], -self.position[i, 1]])
        obstacle.check_collisions = False
        self.road.objects.append(obstacle)
        self.obstacles[i] = obstacle

    def _clear(self, a: int, b: int, vehicle_xy: np.ndarray, vehicle_velocity: np.ndarray) -> bool:
        """No vehicle on the crosswalk from node ``a`` to ``b``, and none due there within ``gap`` seconds."""
        if len(vehicle_xy) == 0:
            return True
        start, end = self.network.nodes[a], self.network.nodes[b]
        across = (end - start) / np.linalg.norm(end - start)
        along = np.array([-across[1], across[0]])        # the road's direction at the crosswalk
        offset = vehicle_xy - (start + end) / 2
        u, w = offset @ across, offset @ along
        closing = -(vehicle_velocity @ along) * np.sign(w)
        on_road = np.abs(u) <= self.ROAD_HALF_WIDTH
        on_crossing = np.abs(w) <= self.CROSSWALK_HALF_WIDTH + 4.0
        due = (closing > 0.1) & ((np.abs(w) - 4.0) / np.maximum(closing, 0.1) < self.gap) & (np.abs(w) < 60)
        return not np.any(on_road & (on_crossing | due))
