import dataclasses

import numpy as np
import pytest
import torch

from perception.models.config import load_preset
from perception.models.head import AnchorGrid, AnchorHead, BoxCoder, assign_targets, decode_detections
from perception.training.loss import box_regression_loss, detection_loss, focal_loss

CONFIG = dataclasses.replace(load_preset("lite"), point_range=(-6.4, -6.4, -3.0, 6.4, 6.4, 1.0))  # 16 x 16 cells


def test_anchor_grid_layout():
    anchors = AnchorGrid(CONFIG)
    assert len(anchors) == 16 * 16 * 4 and anchors.per_cell == 4
    boxes = anchors.boxes.reshape(16, 16, 4, 7)
    np.testing.assert_allclose(boxes[0, 0, 0, :2], [-6.0, -6.0])  # the first cell's centre (0.8 m cells)
    np.testing.assert_allclose(boxes[2, 5, 0, :2], [-6.4 + 5.5 * 0.8, -6.4 + 2.5 * 0.8])
    np.testing.assert_allclose(boxes[0, 0, :, 6], [0, np.pi / 2, 0, np.pi / 2])
    np.testing.assert_allclose(boxes[0, 0, 2, 3:6], [0.6, 0.6, 1.7])
    assert anchors.labels[:4].tolist() == [0, 0, 1, 1]


def test_box_coder_round_trip():
    rng = np.random.default_rng(0)
    anchors = torch.from_numpy(AnchorGrid(CONFIG).boxes[:50]).float()
    boxes = anchors.clone()
    boxes[:, :3] += torch.from_numpy(rng.normal(0, 0.5, (50, 3))).float()
    boxes[:, 3:6] *= torch.from_numpy(rng.uniform(0.7, 1.4, (50, 3))).float()
    boxes[:, 6] += torch.from_numpy(rng.normal(0, 0.3, 50)).float()
    torch.testing.assert_close(BoxCoder.decode(BoxCoder.encode(boxes, anchors), anchors), boxes,
                               atol=1e-5, rtol=1e-5)


def test_assignment_positive_negative_ignored():
    anchors = AnchorGrid(CONFIG)
    grid = torch.from_numpy(anchors.boxes).float()
    car = grid[anchors.labels == 0][40].clone()  # exactly on a vehicle anchor (yaw 0)
    walker = torch.tensor([1.37, -2.71, -0.95, 0.6, 0.6, 1.7, 0.0])  # between pedestrian anchors
    labels, deltas = assign_targets(anchors, torch.stack([car, walker]), torch.tensor([0, 1]))
    on_car = int(torch.nonzero((grid == car).all(1)).flatten()[0])
    assert labels[on_car] == 1
    torch.testing.assert_close(deltas[on_car], torch.zeros(7), atol=1e-6, rtol=0)
    # The pedestrian gets its best anchor even though no IoU reaches the threshold.
    pedestrians = torch.nonzero((labels == 1) & (torch.from_numpy(anchors.labels) == 1)).flatten()
    assert len(pedestrians) >= 1
    best = grid[pedestrians[0]]
    assert (best[:2] - walker[:2]).abs().max() <= 0.4 + 1e-6
    # A vehicle anchor turned 90 degrees on the car overlaps partly: ignored or negative, never positive.
    turned = on_car + 1
    assert labels[turned] in (-1, 0)
    # Far anchors are negative; pedestrian anchors ignore the car.
    assert labels[0] == 0 and (labels >= -1).all()
    assert ((labels == 1) & (torch.from_numpy(anchors.labels) == 1)).sum() == len(pedestrians)


def test_ignore_band():
    anchors = AnchorGrid(CONFIG)
    grid = torch.from_numpy(anchors.boxes).float()
    car = grid[anchors.labels == 0][40].clone()
    car[0] += 0.6  # IoU with its anchor: (3.9 - 0.6) / (3.9 + 0.6) = 0.73 -> still positive
    shifted = car.clone()
    shifted[0] += 0.6  # now 2.7 / 5.1 = 0.53: between 0.45 and 0.6 for the same anchor
    a = int(torch.nonzero((grid == grid[anchors.labels == 0][40]).all(1)).flatten()[0])
    labels, _ = assign_targets(anchors, car[None], torch.tensor([0]))
    assert labels[a] == 1
    labels, _ = assign_targets(anchors, shifted[None], torch.tensor([0]))
    assert labels[a] in (-1, 1)  # ignored, unless it is the box's best anchor
    assert (labels == -1).sum() > 0


def test_decoding_recovers_boxes_and_applies_nms():
    anchors = AnchorGrid(CONFIG)
    grid = torch.from_numpy(anchors.boxes).float()
    logits = torch.full((len(anchors),), -10.0)
    residuals = torch.zeros(len(anchors), 7)
    target = torch.tensor([2.0, 1.0, -1.0, 4.2, 1.8, 1.5, 0.2])
    for index, score in ((100, 5.0), (101, 4.0)):  # two anchors of one cell point at the same box
        residuals[index] = BoxCoder.encode(target[None], grid[index][None])[0]
        logits[index] = score
    detections = decode_detections(logits, residuals, anchors, CONFIG)
    assert len(detections) == 1 and detections.labels.tolist() == [0]
    np.testing.assert_allclose(detections.boxes[0], target.numpy(), atol=1e-5)
    assert detections.scores[0] == pytest.approx(torch.sigmoid(torch.tensor(5.0)).item())


def test_head_layout_matches_anchors():
    head = AnchorHead(8, 4)
    cls, reg = head(torch.zeros(2, 8, 3, 5))
    logits, residuals = AnchorHead.flatten(cls, reg)
    assert logits.shape == (2, 3 * 5 * 4) and residuals.shape == (2, 3 * 5 * 4, 7)
    assert torch.sigmoid(logits).max() < 0.02  # the focal prior


def test_focal_loss_ignores_and_is_small_when_right():
    targets = torch.tensor([1, 0, 0, -1])
    right = torch.tensor([8.0, -8.0, -8.0, 100.0])
    wrong = torch.tensor([-8.0, 8.0, 8.0, 100.0])
    assert focal_loss(right, targets) < 1e-4 < focal_loss(wrong, targets)
    assert focal_loss(right, torch.tensor([1, 0, 0, 0])) > focal_loss(right, targets)


def test_regression_loss_treats_opposite_headings_alike():
    target = torch.tensor([[0.1, 0.2, 0.0, 0.0, 0.0, 0.0, 0.5]])
    flipped = target.clone()
    flipped[0, 6] += np.pi
    assert box_regression_loss(flipped, target) < 1e-6
    assert box_regression_loss(target + 0.3, target) > 0.1


def test_detection_loss_normalises_by_positives():
    logits = torch.zeros(1, 4)
    residuals = torch.zeros(1, 4, 7)
    labels = torch.tensor([[1, 1, 0, -1]])
    deltas = torch.zeros(1, 4, 7)
    deltas[0, 0, 0] = 1.0
    out = detection_loss(logits, residuals, labels, deltas)
    assert out["reg"] == pytest.approx((1.0 - 0.5 / 9) / 2)
    assert out["loss"] == pytest.approx(out["cls"] + 2 * out["reg"])
