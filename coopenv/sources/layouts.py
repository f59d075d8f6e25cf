"""Static occluders added to highway-env's road layouts: buildings at the corners of crossings, street
furniture, trees, noise barriers. The LiDAR hits them, but they are not :class:`~perception.datasets.scene.Objects`.

Boxes are ``(x, y, z, l, w, h, yaw)`` in the internal frame, each with a kind naming its reflectivity
(:data:`coopenv.sources.frame_assembly.REFLECTIVITY`). The layouts keep clear of the lanes: tests check every
box against every lane of its scenario. Each layout is drawn from a generator, so a seed fixes it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Statics", "intersection_layout", "roundabout_layout", "highway_layout", "merge_layout"]


@dataclass
class Statics:
    boxes: list = field(default_factory=list)
    kinds: list = field(default_factory=list)

    def add(self, x, y, length, width, height, yaw=0.0, kind="furniture", bottom=0.0):
        self.boxes.append([x, y, bottom + height / 2, length, width, height, yaw])
        self.kinds.append(kind)

    def tree(self, x, y, rng):
        crown = rng.uniform(2.0, 2.6)
        self.add(x, y, 0.35, 0.35, 2.6, kind="vegetation")
        self.add(x, y, crown, crown, rng.uniform(2.0, 3.5), rng.uniform(0, np.pi / 2), "vegetation", bottom=2.6)

    def furniture_along(self, start, end, rng, spacing=(8.0, 22.0), trees=0.4):
        """Street furniture and trees on the line from ``start`` to ``end``, oriented along it."""
        start, end = np.asarray(start, float), np.asarray(end, float)
        length = np.linalg.norm(end - start)
        direction = (end - start) / length
        yaw = float(np.arctan2(direction[1], direction[0]))
        s = rng.uniform(0, spacing[0])
        while s < length:
            x, y = start + s * direction
            if rng.random() < trees:
                self.tree(x, y, rng)
            else:   # kiosk, bus shelter, hedge, utility cabinet
                size = [(2.0, 1.4, 2.5), (4.0, 1.4, 2.6), (5.0, 1.0, 1.3), (1.0, 0.6, 1.4)][rng.integers(4)]
                self.add(x, y, *size, yaw=yaw)
            s += rng.uniform(*spacing)

    def blocks(self, corner, far, rng, gap=4.0, heights=(8.0, 30.0)):
        """One or two buildings in each quadrant of a crossing, from ``corner`` to at most ``far`` metres
        out along both axes."""
        for sx in (-1, 1):
            for sy in (-1, 1):
                x0, y0 = corner, corner
                x1, y1 = rng.uniform(0.6 * far, far), rng.uniform(0.6 * far, far)
                if rng.random() < 0.5:      # split along x into two buildings
                    cut = rng.uniform(x0 + 0.3 * (x1 - x0), x0 + 0.7 * (x1 - x0))
                    spans = [(x0, cut - gap / 2), (cut + gap / 2, x1)]
                else:
                    spans = [(x0, x1)]
                for a, b in spans:
                    self.add(sx * (a + b) / 2, sy * (y0 + y1) / 2, b - a, y1 - y0, rng.uniform(*heights),
                             kind="building")


def intersection_layout(rng) -> Statics:
    statics = Statics()
    statics.blocks(corner=11.0, far=55.0, rng=rng)
    for sx in (-1, 1):
        for sy in (-1, 1):
            statics.furniture_along((sx * 9.6, sy * 17.0), (sx * 9.6, sy * 100.0), rng)
            statics.furniture_along((sx * 17.0, sy * 9.6), (sx * 100.0, sy * 9.6), rng)
    return statics


def roundabout_layout(rng) -> Statics:
    statics = Statics()
    statics.add(0.0, 0.0, 22.0, 22.0, 1.5, yaw=np.pi / 4, kind="vegetation")      # planted central island
    statics.add(0.0, 0.0, 3.0, 3.0, rng.uniform(5.0, 9.0), kind="building")        # a monument on it
    statics.blocks(corner=32.0, far=80.0, rng=rng)
    for sign in (-1, 1):
        for side in (-1, 1):
            statics.furniture_along((side * 7.0, sign * 46.0), (side * 7.0, sign * 165.0), rng)
            statics.furniture_along((sign * 46.0, side * 7.0), (sign * 165.0, side * 7.0), rng)
    return statics


def highway_layout(rng, length: float, lanes: int) -> Statics:
    statics = Statics()
    outer = -(lanes - 1) * 4.0 - 2.0        # the far edge of the road (internal y)
    for y in (5.5, outer - 3.5):
        x = rng.uniform(0, 20)
        while x < length:
            if rng.random() < 0.25:        # a noise barrier segment
                barrier = rng.uniform(20, 60)
                statics.add(x + barrier / 2, y, barrier, 0.4, 3.5, kind="building")
                x += barrier
            else:
                statics.tree(x, y, rng)
            x += rng.uniform(15, 40)
    return statics


def merge_layout(rng) -> Statics:
    statics = Statics()
    # A noise barrier between the main road and the on-ramp hides merging traffic (a classic blind spot).
    cut = rng.uniform(50, 90)
    statics.add(cut / 2, -10.25, cut - 2, 0.4, 3.5, kind="building")
    statics.add((cut + 145) / 2, -10.25, 145 - cut - 2, 0.4, 3.5, kind="building")
    statics.furniture_along((0.0, 5.5), (600.0, 5.5), rng, spacing=(15.0, 40.0), trees=0.7)
    statics.furniture_along((0.0, -20.0), (150.0, -20.0), rng, spacing=(15.0, 40.0), trees=0.7)
    return statics
