"""The ``oracle`` backend: a visibility detector for fast tests and quick RL.

It finds an object when the LiDAR points a receiver holds on it reach a per-class threshold: its own,
plus those of every partner that sent its full map, plus those of partners that sent sparse maps whose
selected cells cover the object (a partner's sparse message carries the cells of its own most confident
detections). Boxes are the true boxes with seeded noise that shrinks with the points behind them; a
partner's boxes (late fusion) are merged by object, keeping the most confident detection. Each vehicle
also raises a few seeded false alarms of low score, which reach a receiver that asks for its boxes.
Everything is a pure function of the frame, the requests and a frame key, so cached and live runs agree.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from perception.geometry import invert_pose, transform_boxes, wrap_angle
from perception.head import Detections
from perception.scene import Frame
from perception.structures import Request

__all__ = ["OracleDetector", "OracleFrame"]


@dataclass
class OracleFrame:
    """Per-frame evidence: every object's box in every vehicle's frame (n, M, 7), which objects each vehicle
    may report (in its range, not itself) (n, M), the points each vehicle has on each object (n, M), seeded
    noise draws, which objects each vehicle finds alone, each vehicle's false alarms, and the vehicles'
    relative transforms ``receiver_from_sender`` (n, n, 4, 4)."""

    boxes: np.ndarray
    reportable: np.ndarray
    points: np.ndarray
    classes: np.ndarray
    noise: np.ndarray  # (n, M, 4) standard normal draws: x, y, yaw, log-size
    solo_found: np.ndarray  # (n, M) bool
    false_alarms: list[Detections]
    relative: np.ndarray


class OracleDetector:
    """``min_points`` per class (vehicle, pedestrian) make an object detectable; the centre error is
    ``position_noise / sqrt(points)`` metres (the defaults leave a vehicle seen by 15 points often below IoU
    0.7 and one seen by 60 mostly above, so that partners' points help both finding and placing);
    ``false_alarms`` per vehicle and frame on average. ``extent``
    (x_min, y_min, x_max, y_max) is each vehicle's detection range; ``cell_area`` and ``sparse_cells``
    size a sparse message as the learned detector's feature map would."""

    def __init__(self, extent: tuple[float, float, float, float], cell_area: float, sparse_cells: int,
                 min_points: tuple[int, int] = (15, 8), position_noise: float = 1.5, yaw_noise: float = 0.15,
                 size_noise: float = 0.1, false_alarms: float = 0.3, seed: int = 0):
        self.extent = tuple(float(v) for v in extent)
        self.cell_area = float(cell_area)
        self.sparse_cells = int(sparse_cells)
        self.min_points = np.asarray(min_points, dtype=np.int64)
        self.position_noise, self.yaw_noise, self.size_noise = position_noise, yaw_noise, size_noise
        self.false_alarm_rate = false_alarms
        self.seed = seed

    def prepare(self, frame: Frame, key: int) -> OracleFrame:
        """The frame's evidence; ``key`` (e.g. the frame's index in its episode, with the episode seed)
        seeds the noise."""
        cavs = list(frame.cavs.values())
        objects = frame.objects
        poses = np.stack([c.pose for c in cavs]).reshape(-1, 4, 4)
        boxes = transform_boxes(objects.boxes, invert_pose(poses)).reshape(len(cavs), len(objects), 7)
        x0, y0, x1, y1 = self.extent
        inside = (boxes[..., 0] >= x0) & (boxes[..., 0] <= x1) & (boxes[..., 1] >= y0) & (boxes[..., 1] <= y1)
        own = np.array([c.object_id if c.object_id is not None else -1 for c in cavs])[:, None] == objects.ids
        reportable = inside & ~own
        points = objects.num_points.T.astype(np.int64).reshape(len(cavs), len(objects))
        rng = np.random.default_rng([self.seed, key])
        noise = rng.standard_normal((len(cavs), len(objects), 4))
        found = reportable & (points >= self.min_points[objects.classes][None, :])
        alarms = [self._false_alarms(rng) for _ in cavs]
        relative = invert_pose(poses)[:, None] @ poses[None, :]
        return OracleFrame(boxes, reportable, points, objects.classes, noise, found, alarms, relative)

    def _false_alarms(self, rng: np.random.Generator) -> Detections:
        x0, y0, x1, y1 = self.extent
        count = rng.poisson(self.false_alarm_rate)
        labels = (rng.uniform(size=count) < 0.3).astype(np.int64)
        boxes = np.zeros((count, 7))
        boxes[:, 0], boxes[:, 1] = rng.uniform(x0, x1, count), rng.uniform(y0, y1, count)
        boxes[:, 2] = np.where(labels == 0, -1.0, -0.95)
        boxes[:, 3:6] = np.where(labels[:, None] == 0, [[3.9, 1.6, 1.56]], [[0.6, 0.6, 1.7]])
        boxes[:, 6] = rng.uniform(-np.pi, np.pi, count)
        return Detections(boxes, rng.uniform(0.2, 0.45, count), labels)

    def _found(self, evidence: OracleFrame, vehicle: int, points: np.ndarray, found: np.ndarray
               ) -> tuple[Detections, np.ndarray]:
        """Noisy boxes of the found objects in ``vehicle``'s frame, scored by the points behind them, and the
        objects they belong to."""
        index = np.flatnonzero(found)
        support = np.maximum(points[index], 1).astype(float)
        boxes = evidence.boxes[vehicle, index].copy()
        z = evidence.noise[vehicle, index]
        sigma = self.position_noise / np.sqrt(support)
        boxes[:, 0] += sigma * z[:, 0]
        boxes[:, 1] += sigma * z[:, 1]
        boxes[:, 6] = wrap_angle(boxes[:, 6] + self.yaw_noise / np.sqrt(support) * z[:, 2])
        boxes[:, 3:6] *= np.exp(self.size_noise / np.sqrt(support) * z[:, 3])[:, None]
        scores = np.clip(1.0 - np.exp(-support / 10.0), 0.2, 0.99)
        return Detections(boxes, scores, evidence.classes[index]), index

    def _solo(self, evidence: OracleFrame, vehicle: int) -> tuple[Detections, np.ndarray]:
        """A vehicle's own detections in its frame and their objects (-1 - k for its k-th false alarm)."""
        found, index = self._found(evidence, vehicle, evidence.points[vehicle], evidence.solo_found[vehicle])
        alarm = evidence.false_alarms[vehicle]
        return _concat([found, alarm]), np.concatenate([index, -1 - np.arange(len(alarm))])

    def solo(self, evidence: OracleFrame) -> list[Detections]:
        """Each vehicle's own detections, in its own frame."""
        return [self._solo(evidence, k)[0] for k in range(len(evidence.boxes))]

    def _sparse_cover(self, evidence: OracleFrame, sender: int) -> np.ndarray:
        """(M,) objects a sender's sparse message covers: its own detections, most confident first, until
        their cells fill the message."""
        found = np.flatnonzero(evidence.solo_found[sender])
        order = found[np.argsort(-evidence.points[sender, found], kind="stable")]
        footprint = np.ceil(evidence.boxes[sender, order, 3] * evidence.boxes[sender, order, 4] / self.cell_area)
        covered = np.zeros(evidence.points.shape[1], dtype=bool)
        covered[order[np.cumsum(footprint) <= self.sparse_cells]] = True
        return covered

    def detect(self, evidence: OracleFrame, requests: Sequence[Request]) -> list[Detections]:
        """Each request's detections in its receiver's frame."""
        x0, y0, x1, y1 = self.extent
        out = []
        for request in requests:
            i = request.receiver
            points = evidence.points[i].copy()
            for partner, kind in request.partners.items():
                if kind == "full":
                    points += evidence.points[partner]
                elif kind == "sparse":
                    points += evidence.points[partner] * self._sparse_cover(evidence, partner)
            found = evidence.reportable[i] & (points >= self.min_points[evidence.classes])
            fused, index = self._found(evidence, i, points, found)
            alarm = evidence.false_alarms[i]
            parts = [(fused, index), (alarm, np.full(len(alarm), -1 - 1000 * (i + 1)) - np.arange(len(alarm)))]
            for partner, kind in request.partners.items():
                if kind == "boxes":  # late fusion: the partner's boxes moved into the receiver's frame
                    theirs, objects = self._solo(evidence, partner)
                    moved = transform_boxes(theirs.boxes, evidence.relative[i, partner])
                    inside = (moved[:, 0] >= x0) & (moved[:, 0] <= x1) & (moved[:, 1] >= y0) & (moved[:, 1] <= y1)
                    # Not the receiver's own vehicle, which its partners see.
                    inside &= np.where(objects >= 0, evidence.reportable[i, np.maximum(objects, 0)], True)
                    objects = np.where(objects < 0, objects - 1000 * (partner + 1), objects)
                    parts.append((Detections(moved[inside], theirs.scores[inside], theirs.labels[inside]),
                                  objects[inside]))
            out.append(_merge_by_object(parts))
        return out


def _merge_by_object(parts: list[tuple[Detections, np.ndarray]]) -> Detections:
    """One detection per object (the most confident among the parts); false alarms (negative ids) as they are."""
    boxes = np.concatenate([d.boxes for d, _ in parts]).reshape(-1, 7)
    scores = np.concatenate([d.scores for d, _ in parts])
    labels = np.concatenate([d.labels for d, _ in parts]).astype(np.int64)
    objects = np.concatenate([index for _, index in parts]).astype(np.int64)
    order = np.lexsort((-scores, objects))
    first = np.ones(len(order), dtype=bool)
    first[1:] = objects[order][1:] != objects[order][:-1]
    keep = np.sort(order[first])
    return Detections(boxes[keep], scores[keep], labels[keep])


def _concat(parts: list[Detections]) -> Detections:
    return Detections(np.concatenate([d.boxes for d in parts]).reshape(-1, 7),
                      np.concatenate([d.scores for d in parts]),
                      np.concatenate([d.labels for d in parts]).astype(np.int64))
