"""Synthetic scenes and detections with known error rates, for exercising evaluators and rewards.

A :class:`DetectorProfile` says how a simulated detector errs: the chance of finding each object, the
spread of its box errors, and how many false alarms it raises. Scores are higher for better boxes, so AP
behaves as it does for a real detector: it falls with the IoU threshold and with the noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.evaluation.metrics import APEvaluator

__all__ = ["DetectorProfile", "synthetic_scene", "simulate_detections", "evaluate_profile", "surface_points",
           "synthetic_cloud"]

VEHICLE_SIZE = (3.9, 1.6, 1.56)
PEDESTRIAN_SIZE = (0.6, 0.6, 1.7)


@dataclass(frozen=True)
class DetectorProfile:
    """How a simulated detector errs, per class (index 0 vehicles, 1 pedestrians)."""

    name: str
    recall: tuple[float, float] = (0.8, 0.5)
    position_noise: float = 0.2  # metres, standard deviation of the centre error
    size_noise: float = 0.05  # relative standard deviation of l, w, h
    yaw_noise: float = 0.05  # radians
    false_alarms: float = 2.0  # mean number per frame

    def __post_init__(self):
        if not all(0.0 <= r <= 1.0 for r in self.recall) or len(self.recall) != 2:
            raise ValueError(f"recall must be two probabilities, got {self.recall}")
        for field in ("position_noise", "size_noise", "yaw_noise", "false_alarms"):
            if not getattr(self, field) >= 0:
                raise ValueError(f"{field} must be >= 0, got {getattr(self, field)}")


def synthetic_scene(rng: np.random.Generator, n_vehicles: int = 20, n_pedestrians: int = 6,
                    extent: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth of one frame: vehicles on a grid of lanes and pedestrians beside them, without
    overlaps. Returns boxes (M, 7) and labels (M,)."""
    lanes = np.arange(-extent + 5, extent - 5, 3.5)
    slots = np.arange(-extent + 5, extent - 5, 6.0)
    choice = rng.choice(len(lanes) * len(slots), size=min(n_vehicles, len(lanes) * len(slots)), replace=False)
    vehicles = np.zeros((len(choice), 7))
    vehicles[:, 0] = slots[choice % len(slots)] + rng.uniform(-1, 1, len(choice))
    vehicles[:, 1] = lanes[choice // len(slots)]
    vehicles[:, 2] = VEHICLE_SIZE[2] / 2
    vehicles[:, 3:6] = VEHICLE_SIZE * rng.uniform(0.9, 1.2, (len(choice), 1))
    vehicles[:, 6] = rng.choice([0.0, np.pi], len(choice)) + rng.normal(0, 0.05, len(choice))
    pedestrians = np.zeros((n_pedestrians, 7))
    pedestrians[:, 0] = rng.uniform(-extent, extent, n_pedestrians)
    pedestrians[:, 1] = rng.choice([-1, 1], n_pedestrians) * (extent - 2.0)
    pedestrians[:, 2] = PEDESTRIAN_SIZE[2] / 2
    pedestrians[:, 3:6] = PEDESTRIAN_SIZE
    pedestrians[:, 6] = rng.uniform(-np.pi, np.pi, n_pedestrians)
    boxes = np.concatenate([vehicles, pedestrians])
    labels = np.concatenate([np.zeros(len(vehicles), np.int64), np.ones(n_pedestrians, np.int64)])
    return boxes, labels


def simulate_detections(rng: np.random.Generator, gt_boxes: np.ndarray, gt_labels: np.ndarray,
                        profile: DetectorProfile, extent: float = 50.0
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Detections of one frame under ``profile``: boxes (D, 7), scores (D,), labels (D,)."""
    found = rng.uniform(size=len(gt_labels)) < np.asarray(profile.recall)[gt_labels]
    boxes, labels = gt_boxes[found].copy(), gt_labels[found]
    n = len(boxes)
    shift = rng.normal(0, profile.position_noise, (n, 2))
    boxes[:, :2] += shift
    boxes[:, 3:6] *= np.exp(rng.normal(0, profile.size_noise, (n, 3)))
    boxes[:, 6] += rng.normal(0, profile.yaw_noise, n)
    # Better boxes score higher; a little randomness keeps the ranking imperfect.
    error = np.linalg.norm(shift, axis=1) / max(profile.position_noise, 1e-6)
    scores = 1 / (1 + np.exp(-(2.5 - error + rng.normal(0, 0.7, n))))

    n_false = rng.poisson(profile.false_alarms)
    false_labels = (rng.uniform(size=n_false) < 0.3).astype(np.int64)
    false = np.zeros((n_false, 7))
    false[:, :2] = rng.uniform(-extent, extent, (n_false, 2))
    false[:, 3:6] = np.where(false_labels[:, None] == 0, VEHICLE_SIZE, PEDESTRIAN_SIZE)
    false[:, 6] = rng.uniform(-np.pi, np.pi, n_false)
    false_scores = 1 / (1 + np.exp(-rng.normal(-0.5, 1.0, n_false)))
    return (np.concatenate([boxes, false]), np.concatenate([scores, false_scores]),
            np.concatenate([labels, false_labels]))


def evaluate_profile(profile: DetectorProfile, frames: int = 200, seed: int = 0, sort: str = "global"
                     ) -> dict[int, dict[float, float]]:
    """AP of a simulated detector over ``frames`` synthetic frames: vehicles at IoU 0.3 / 0.5 / 0.7 and
    pedestrians at 0.1, as the AdaFusion paper reports them."""
    rng = np.random.default_rng(seed)
    evaluator = APEvaluator(iou_thresholds={0: (0.3, 0.5, 0.7), 1: (0.1,)}, sort=sort)
    for _ in range(frames):
        gt_boxes, gt_labels = synthetic_scene(rng)
        boxes, scores, labels = simulate_detections(rng, gt_boxes, gt_labels, profile)
        evaluator.add(boxes, scores, gt_boxes, pred_labels=labels, gt_labels=gt_labels)
    return evaluator.result()


def surface_points(rng: np.random.Generator, boxes: np.ndarray, per_box: int = 200) -> np.ndarray:
    """(M * per_box, 3) points spread over the four sides and the top of each (M, 7) box, in its frame."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    if len(boxes) == 0:
        return np.zeros((0, 3))
    m = len(boxes)
    face = rng.integers(0, 5, (m, per_box))  # 0..3 sides, 4 top
    u, v = rng.uniform(-0.5, 0.5, (2, m, per_box))
    length, width, height = boxes[:, None, 3], boxes[:, None, 4], boxes[:, None, 5]
    local = np.zeros((m, per_box, 3))
    side_x = np.where(face == 0, 0.5, np.where(face == 1, -0.5, u))
    side_y = np.where(face == 2, 0.5, np.where(face == 3, -0.5, v))
    local[..., 0] = np.where(face == 4, u, side_x) * length
    local[..., 1] = np.where(face == 4, v, np.where(face < 2, u, side_y)) * width
    local[..., 2] = np.where(face == 4, 0.5, rng.uniform(-0.5, 0.5, (m, per_box))) * height
    cos, sin = np.cos(boxes[:, None, 6]), np.sin(boxes[:, None, 6])
    world = np.stack([local[..., 0] * cos - local[..., 1] * sin + boxes[:, None, 0],
                      local[..., 0] * sin + local[..., 1] * cos + boxes[:, None, 1],
                      local[..., 2] + boxes[:, None, 2]], axis=-1)
    return world.reshape(-1, 3)


def synthetic_cloud(rng: np.random.Generator, boxes: np.ndarray, sensor_from_world: np.ndarray,
                    per_box: int = 200, ground: int = 2000, radius: float = 40.0) -> np.ndarray:
    """A LiDAR-like (N, 4) float32 cloud in a sensor's frame: points on every box's surface plus a ground
    plane at z = 0 within ``radius`` of the sensor (no occlusion), with random intensities."""
    from perception.utils.geometry import invert_pose, transform_points

    centre = invert_pose(sensor_from_world)[:3, 3]
    r, angle = radius * np.sqrt(rng.uniform(0, 1, ground)), rng.uniform(-np.pi, np.pi, ground)
    floor = np.column_stack([centre[0] + r * np.cos(angle), centre[1] + r * np.sin(angle), np.zeros(ground)])
    world = np.concatenate([surface_points(rng, boxes, per_box), floor])
    points = np.column_stack([world, rng.uniform(0, 1, len(world))])
    return transform_points(points, sensor_from_world).astype(np.float32)
