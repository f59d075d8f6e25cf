"""A vehicle's tracker of its own detections: a constant-velocity Kalman filter per track (filterpy) and Hungarian
assignment (scipy), in the world frame, as the time-compensated late fusion of DAIR-V2X needs it: each box sent
with the velocity of its track, so that a receiver can move it by velocity x age before merging.

    tracker = Tracker()
    velocities = tracker.update(timestamp, boxes_in_world, labels)   # (K, 2) m/s, one per box

A track starts at a detection that matches none; its velocity counts once it has been updated ``min_hits`` times
(before that a box reports zero velocity: it stays where it was seen). A track missed for more than ``max_misses``
frames ends. Association is per class, on the distance between a track's predicted centre and a detection's,
within ``gate`` metres.
"""

from __future__ import annotations

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment

from perception.utils.validation import integer, non_negative_number

__all__ = ["Tracker"]


class Tracker:
    """Tracks of one sensor's detections over its frames (world frame, x-y): ``gate`` metres for association,
    ``position_std`` metres of measurement noise, ``acceleration_std`` m/s^2 of process noise."""

    def __init__(self, gate: float = 2.5, position_std: float = 0.2, acceleration_std: float = 3.0,
                 min_hits: int = 2, max_misses: int = 2):
        self.gate = non_negative_number(gate, "gate")
        self.position_std = non_negative_number(position_std, "position_std")
        self.acceleration_std = non_negative_number(acceleration_std, "acceleration_std")
        self.min_hits = integer(min_hits, "min_hits", 1)
        self.max_misses = integer(max_misses, "max_misses", 0)
        self._tracks: list[_Track] = []
        self._time: float | None = None

    def reset(self) -> None:
        """Forget every track (a new episode)."""
        self._tracks = []
        self._time = None

    def update(self, timestamp: float, boxes: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """Take the frame's detections (``boxes`` (K, 7) in the world frame, ``labels`` (K,)) at ``timestamp``
        seconds and return each one's velocity (K, 2) in m/s (x, y of the world frame; zero for a box whose
        track is too young)."""
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
        labels = np.asarray(labels).reshape(-1)
        if len(labels) != len(boxes):
            raise ValueError(f"labels has {len(labels)} entries for {len(boxes)} boxes")
        timestamp = float(timestamp)
        if self._time is not None and not timestamp > self._time:
            raise ValueError(f"timestamp {timestamp} does not follow the last update's ({self._time})")
        dt = 0.0 if self._time is None else timestamp - self._time
        self._time = timestamp
        for track in self._tracks:
            track.predict(dt, self.acceleration_std)
        assigned = self._assign(boxes[:, :2], labels)
        velocities = np.zeros((len(boxes), 2))
        matched = set()
        for row, t in assigned:
            track = self._tracks[t]
            track.correct(boxes[row, :2])
            matched.add(t)
            if track.hits >= self.min_hits:
                velocities[row] = track.velocity
        for t, track in enumerate(self._tracks):
            if t not in matched:
                track.misses += 1
        self._tracks = [track for t, track in enumerate(self._tracks)
                        if t in matched or track.misses <= self.max_misses]
        taken = {row for row, _ in assigned}
        for row in range(len(boxes)):
            if row not in taken:
                self._tracks.append(_Track(boxes[row, :2], int(labels[row]), self.position_std))
        return velocities

    def _assign(self, centres: np.ndarray, labels: np.ndarray) -> list[tuple[int, int]]:
        """(detection row, track index) pairs of one class each, closest first by Hungarian assignment, within
        the gate."""
        if not self._tracks or not len(centres):
            return []
        predicted = np.array([track.position for track in self._tracks])
        distance = np.linalg.norm(centres[:, None, :] - predicted[None, :, :], axis=-1)
        track_labels = np.array([track.label for track in self._tracks])
        cost = np.where((labels[:, None] == track_labels[None, :]) & (distance <= self.gate), distance, np.inf)
        finite = np.isfinite(cost)
        if not finite.any():
            return []
        rows, cols = linear_sum_assignment(np.where(finite, cost, 1e6))
        return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if finite[r, c]]


class _Track:
    """One track: a constant-velocity Kalman filter on (x, y, vx, vy) fed (x, y)."""

    def __init__(self, centre: np.ndarray, label: int, position_std: float):
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.x = np.array([[centre[0]], [centre[1]], [0.0], [0.0]])
        kf.H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
        kf.R = np.eye(2) * max(position_std, 1e-3) ** 2
        kf.P = np.diag([max(position_std, 1e-3) ** 2] * 2 + [15.0 ** 2] * 2)  # speeds up to ~15 m/s unknown
        self.kf = kf
        self.label = label
        self.hits = 1
        self.misses = 0

    def predict(self, dt: float, acceleration_std: float) -> None:
        if dt <= 0:
            return
        self.kf.F = np.array([[1.0, 0.0, dt, 0.0], [0.0, 1.0, 0.0, dt], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
        # Piecewise white acceleration per axis, state ordered (x, y, vx, vy).
        self.kf.Q = Q_discrete_white_noise(2, dt=dt, var=acceleration_std ** 2, block_size=2, order_by_dim=False)
        self.kf.predict()

    def correct(self, centre: np.ndarray) -> None:
        self.kf.update(np.asarray(centre, dtype=np.float64).reshape(2, 1))
        self.hits += 1
        self.misses = 0

    @property
    def position(self) -> np.ndarray:
        return self.kf.x[:2, 0]

    @property
    def velocity(self) -> np.ndarray:
        return self.kf.x[2:, 0].copy()
