"""Evaluation conventions: which CAV of a frame is the receiver (the ego), which CAVs form its group, which objects
it is scored on, which of its detections count, and in what order AP accumulates. Two sets, chosen by name.

``"coopenv"`` (the default) is this project's. ``"opencood"`` reproduces the evaluation of OpenCOOD
(``opencood/tools/inference.py`` with its intermediate- and early-fusion datasets and ``opencood/utils/eval_utils.py``),
the codebase whose numbers the OPV2V, V2X-ViT and AdaFusion papers report. They differ in these ways:

1. The ego's own box. coopenv never scores a receiver on its own vehicle. OpenCOOD removes nothing: the ground truth
   is the union of what the group's CAVs list in their files, so the ego's box counts whenever a partner lists it.
   No CAV lists itself; OPV2V's recordings list no CAV at all, while ``coopenv export`` lists every vehicle a CAV
   has LiDAR points on, partners included.
2. The range. coopenv keeps the objects whose centre lies inside the detector preset's x, y range. OpenCOOD keeps a
   box only when all 8 of its corners lie inside :data:`OPENCOOD_RANGE` (x in [-140, 140], y in [-40, 40] and z in
   [-3, 1] metres in the ego's LiDAR frame, bounds included), whatever the detector's range, and drops a detection
   with a corner outside that x, y window (its detectors do so after NMS).
3. The ego and its group. coopenv: the frame's first CAV (in OPV2V folders the lowest id as a number, roadside
   units last) and its nearest CAVs within the preset's communication range, ``max_cav`` vehicles in all. OpenCOOD:
   the CAV names (folder names: a vehicle's object id) sorted as text, a negative (roadside) first name moved to the
   end; the first is the ego, only the first ``max_cav`` take part, and of those the ones within
   :data:`OPENCOOD_COMMUNICATION_RANGE` (70 m, bounds included) of the ego form the group.
4. Which objects count. coopenv: an object with at least one LiDAR point from a member of the group. OpenCOOD counts
   no points; it takes every object a group member's file lists, and OPV2V's recorder lists the vehicles that CAV's
   LiDAR hits, so a listed object is one with a point from that CAV: the same rule, on OpenCOOD's group and without
   removing the ego's box.
5. AP. Matching and interpolation are the same (:mod:`perception.evaluation.metrics` follows ``eval_utils``). coopenv's
   evaluation ranks every detection by score (``sort="global"``); OpenCOOD's default concatenates frames in dataset
   order, each in score order (``sort="frame"``). OpenCOOD scores one class, vehicles; here pedestrians are scored
   apart under the same rules.

Left as they are: OpenCOOD computes corners and IoUs in float32, so a pair whose IoU lies within about 1e-7 of a
threshold, or a corner that close to the range's edge, may fall the other way; it sorts scores with an unstable
sort, so detections of equal score may take boxes in another order; a run without ground truth makes it divide by
zero where :class:`~perception.evaluation.metrics.APEvaluator` reports NaN. Its late-fusion dataset also drops an
object a partner lists when the box leaves that partner's own range, which is not modelled here.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np

from perception.datasets.samples import SceneLayout, fixed_group, group_ground_truth, group_partner_only
from perception.datasets.scene import Frame
from perception.utils.boxes import box_corners
from perception.utils.geometry import invert_pose, transform_boxes

__all__ = ["CONVENTIONS", "OPENCOOD_RANGE", "OPENCOOD_COMMUNICATION_RANGE", "check_conventions", "ap_sort",
           "cav_names", "opencood_order", "evaluation_group", "evaluation_ground_truth", "kept_detections",
           "corners_inside"]

CONVENTIONS = ("coopenv", "opencood")
# x_min, y_min, z_min, x_max, y_max, z_max in metres, in the ego's LiDAR frame: OpenCOOD's evaluation range.
OPENCOOD_RANGE = (-140.0, -40.0, -3.0, 140.0, 40.0, 1.0)
OPENCOOD_COMMUNICATION_RANGE = 70.0
_INTEGER = re.compile(r"-?\d+")


def check_conventions(conventions: str) -> str:
    """``conventions`` itself when it names one of :data:`CONVENTIONS`; a ValueError naming the argument otherwise."""
    if conventions not in CONVENTIONS:
        raise ValueError(f"conventions must be one of {CONVENTIONS}, got {conventions!r}")
    return conventions


def ap_sort(conventions: str) -> str:
    """The :class:`~perception.evaluation.metrics.APEvaluator` ``sort`` the conventions accumulate AP with."""
    return "frame" if check_conventions(conventions) == "opencood" else "global"


def cav_names(frame: Frame) -> list[str]:
    """Each CAV's name as OpenCOOD sees it, in the frame's order: the folder name of OPV2V recordings and
    ``coopenv export`` output, which is the vehicle's object id where it has one, else the CAV id."""
    if not isinstance(frame, Frame):
        raise ValueError(f"frame must be a Frame, got {type(frame).__name__}")
    return [str(cav.object_id) if cav.object_id is not None else cav.id for cav in frame.cavs.values()]


def opencood_order(names: Sequence[str]) -> list[int]:
    """Indices into ``names`` in OpenCOOD's order: sorted as text, then a first name that is a negative integer
    (a roadside unit) moved to the end. The first index is OpenCOOD's ego."""
    if isinstance(names, str) or not all(isinstance(n, str) for n in names):
        raise ValueError(f"names must be a sequence of strings, got {names!r}")
    if len(set(names)) != len(names):
        raise ValueError(f"names must be unique, got {list(names)}")
    order = sorted(range(len(names)), key=lambda k: names[k])
    if order and _INTEGER.fullmatch(names[order[0]]) and int(names[order[0]]) < 0:
        order = order[1:] + order[:1]
    return order


def evaluation_group(layout: SceneLayout, names: Sequence[str], max_cav: int, communication_range: float,
                     conventions: str = "coopenv") -> list[int]:
    """The CAVs (indices into ``layout``) a frame is scored with, the ego first and the others nearest first.
    coopenv: :func:`~perception.datasets.samples.fixed_group` of the first CAV with ``communication_range``.
    opencood: OpenCOOD's ego and, of the first ``max_cav`` names in its order, those within 70 m of it
    (``communication_range`` is not used). ``names``: :func:`cav_names` of the frame."""
    check_conventions(conventions)
    if isinstance(max_cav, bool) or not isinstance(max_cav, int | np.integer) or max_cav < 1:
        raise ValueError(f"max_cav must be an integer >= 1, got {max_cav!r}")
    if len(names) != len(layout):
        raise ValueError(f"names must name the layout's {len(layout)} CAVs, got {len(names)}")
    if not len(layout):
        raise ValueError("layout has no CAVs, so no ego")
    if conventions == "coopenv":
        return fixed_group(layout, int(max_cav), communication_range)
    taking_part = opencood_order(names)[:int(max_cav)]
    ego = taking_part[0]
    positions = layout.poses[:, :2, 3]
    distance = np.hypot(*(positions[taking_part] - positions[ego]).T)
    near = [k for k, d in zip(taking_part[1:], distance[1:], strict=True) if d <= OPENCOOD_COMMUNICATION_RANGE]
    near.sort(key=lambda k: float(np.hypot(*(positions[k] - positions[ego]))))
    return [ego, *near]


def corners_inside(boxes: np.ndarray, limits: Sequence[float], with_z: bool = True) -> np.ndarray:
    """(N,) bool: which (N, 7) boxes have all 8 corners inside ``limits`` (x_min, y_min, z_min, x_max, y_max,
    z_max; bounds included), or with ``with_z=False`` all corners inside its x, y window."""
    limits = np.asarray(limits, dtype=np.float64)
    if limits.shape != (6,) or not np.all(np.isfinite(limits)):
        raise ValueError(f"limits must be 6 finite numbers (x_min, y_min, z_min, x_max, y_max, z_max), got {limits}")
    boxes = np.array(boxes, dtype=np.float64).reshape(-1, 7)  # a copy: torch refuses read-only arrays
    if not len(boxes):
        return np.zeros(0, dtype=bool)
    axes = slice(0, 3) if with_z else slice(0, 2)
    corners = box_corners(boxes)[:, :, axes]
    low, high = limits[:3][axes], limits[3:][axes]
    return np.all((corners >= low) & (corners <= high), axis=(1, 2))


def evaluation_ground_truth(layout: SceneLayout, group: Sequence[int], extent: Sequence[float] | None,
                            conventions: str = "coopenv") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What ``group[0]`` is scored on, in its frame: boxes (K, 7), labels (K,) and (K,) whether the ego has no LiDAR
    point on the object (only its partners see it). coopenv: objects with a point from a member, not the ego's own
    vehicle, centre inside ``extent`` (x_min, y_min, x_max, y_max). opencood: objects some member lists (a point
    from it, the member's own vehicle aside), all corners inside :data:`OPENCOOD_RANGE` (``extent`` not used)."""
    check_conventions(conventions)
    group = [int(k) for k in group]
    if not group or not all(0 <= k < len(layout) for k in group):
        raise ValueError(f"group must hold indices of the layout's {len(layout)} CAVs, got {group}")
    if conventions == "coopenv":
        if extent is None or len(extent) != 4:
            raise ValueError(f"extent must be (x_min, y_min, x_max, y_max), got {extent!r}")
        x0, y0, x1, y1 = (float(v) for v in extent)
        boxes, labels = group_ground_truth(layout, group, "group")
        keep = (boxes[:, 0] >= x0) & (boxes[:, 0] <= x1) & (boxes[:, 1] >= y0) & (boxes[:, 1] <= y1)
        return boxes[keep], labels[keep], group_partner_only(layout, group, "group")[keep]
    listed = np.zeros(len(layout.ids), dtype=bool)
    for k in group:
        listed |= (layout.num_points[:, k] > 0) & (layout.ids != layout.cav_object_ids[k])
    rows = np.flatnonzero(listed)
    boxes = transform_boxes(layout.boxes[rows].reshape(-1, 7), invert_pose(layout.poses[group[0]]))
    keep = corners_inside(boxes, OPENCOOD_RANGE)
    rows = rows[keep]
    return boxes[keep], layout.classes[rows], layout.num_points[rows, group[0]] == 0


def kept_detections(boxes: np.ndarray, extent: Sequence[float] | None, conventions: str = "coopenv") -> np.ndarray:
    """(N,) bool: which of the ego's (N, 7) detections are scored. coopenv: centre inside ``extent`` (x_min, y_min,
    x_max, y_max). opencood: every corner inside :data:`OPENCOOD_RANGE`'s x, y window (``extent`` not used)."""
    check_conventions(conventions)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    if conventions == "opencood":
        return corners_inside(boxes, OPENCOOD_RANGE, with_z=False)
    if extent is None or len(extent) != 4:
        raise ValueError(f"extent must be (x_min, y_min, x_max, y_max), got {extent!r}")
    x0, y0, x1, y1 = (float(v) for v in extent)
    return (boxes[:, 0] >= x0) & (boxes[:, 0] <= x1) & (boxes[:, 1] >= y0) & (boxes[:, 1] <= y1)
