"""Each CAV's tracks of its own detections over an episode: what lets a late box be moved to the receiver's time.

Every CAV runs a :class:`perception.models.tracking.Tracker` on its own detections in the world frame (with its own,
exact pose: a vehicle's localisation drifts slowly and is smooth over a few frames, unlike the error of one
report). With its boxes a CAV sends each box's velocity (in its sensor frame of that capture) and the capture
time; a receiver that gets them ``age`` seconds later moves each box by velocity x age before merging
(:meth:`coopenv.backends.Delivery.moved`), the time-compensated late fusion of DAIR-V2X.
"""

from __future__ import annotations

import numpy as np

from perception.datasets.scene import Frame
from perception.models.head import Detections
from perception.models.tracking import Tracker
from perception.utils.geometry import transform_boxes

__all__ = ["OwnTracks"]


class OwnTracks:
    """The trackers of every CAV of one episode, fed frame by frame in order (:meth:`update`)."""

    def __init__(self, **tracker_options):
        self._options = tracker_options
        self._trackers: dict[str, Tracker] = {}

    def reset(self) -> None:
        """A new episode: no CAV has tracks yet."""
        self._trackers = {}

    def update(self, frame: Frame, ego_detections: list[Detections]) -> list[np.ndarray]:
        """Feed each CAV of ``frame`` (in its order) its own detections; return each one's box velocities (K, 2)
        in m/s, in that CAV's sensor frame (read-only)."""
        out = []
        for (cav_id, cav), detections in zip(frame.cavs.items(), ego_detections, strict=True):
            tracker = self._trackers.get(cav_id)
            if tracker is None:
                tracker = self._trackers[cav_id] = Tracker(**self._options)
            world = transform_boxes(np.asarray(detections.boxes, np.float64).reshape(-1, 7), cav.pose)
            velocity_world = tracker.update(frame.timestamp, world, detections.labels)
            velocity = velocity_world @ cav.pose[:2, :2]  # R^T v: world axes into the sensor's
            velocity.flags.writeable = False
            out.append(velocity)
        return out
