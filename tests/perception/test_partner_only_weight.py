"""``--partner-only-weight``: the focal and regression terms of the anchors assigned to objects only
partners see count W times; W = 1 is the unweighted loss exactly."""

import dataclasses

import numpy as np
import pytest
import torch

from perception.datasets.samples import CachedStageDataset, StageCache, fixed_group, group_partner_only, open_frames
from perception.datasets.scene import Objects
from perception.evaluation.evaluate import partner_only_mask
from perception.models.detector import CooperativeDetector
from perception.models.head import AnchorGrid, assign_targets, assign_weighted_targets
from perception.training.loss import box_regression_loss, detection_loss, focal_loss
from perception.training.train import TrainSettings, loss_from_stages
from tests.perception.test_samples import TINY, synthetic_frame, write_recording

CONFIG = dataclasses.replace(TINY, compression_ratio=2)
# Two cars far apart in the tiny preset's range, so that no anchor overlaps both; the second is partner-only.
BOXES = torch.tensor([[-6.0, -6.0, 0.78, 4.2, 1.8, 1.56, 0.0], [6.0, 5.0, 0.78, 4.2, 1.8, 1.56, 1.2]])
LABELS = torch.tensor([0, 0])


def _hidden_from_ego(frame, box: int):
    """``frame`` with the ego (CAV 0) given no LiDAR point on object ``box`` (a partner keeps its points)."""
    counts = frame.objects.num_points.copy()
    counts[box, 0] = 0
    counts[box, 1] = max(counts[box, 1], 5)
    o = frame.objects
    return dataclasses.replace(frame, objects=Objects(o.boxes, o.classes, o.ids, counts))


@pytest.fixture(scope="module")
def cached(tmp_path_factory):
    """A stage cache of three synthetic frames, each with one car only the ego's partners see."""
    root = tmp_path_factory.mktemp("recording")
    rng = np.random.default_rng(5)
    write_recording(root, [_hidden_from_ego(synthetic_frame(rng, timestamp=t / 2), 4) for t in range(3)])
    torch.manual_seed(0)
    detector = CooperativeDetector(CONFIG, "sada").eval()
    cache = StageCache.build(root.parent / f"{root.name}-cache", open_frames(root), detector, tag={}, progress=False)
    return detector, cache


def test_weighted_assignment_matches_and_carries_the_box_weight():
    anchors = AnchorGrid(CONFIG)
    labels, deltas = assign_targets(anchors, BOXES, LABELS)
    w_labels, w_deltas, weights = assign_weighted_targets(anchors, BOXES, LABELS, torch.tensor([1.0, 5.0]))
    assert torch.equal(w_labels, labels) and torch.equal(w_deltas, deltas)
    second = assign_targets(anchors, BOXES[1:], LABELS[1:])[0] == 1  # the partner-only box's own positives
    assert second.any()
    assert torch.all(weights[second] == 5.0) and torch.all(weights[~second] == 1.0)
    with pytest.raises(ValueError, match="entries"):
        assign_weighted_targets(anchors, BOXES, LABELS, torch.ones(3))


def test_weight_one_is_the_unweighted_loss_and_w_scales_the_partner_only_anchors():
    anchors = AnchorGrid(CONFIG)
    torch.manual_seed(1)
    logits, residuals = torch.randn(1, len(anchors)), 0.3 * torch.randn(1, len(anchors), 7)
    labels, deltas = (x[None] for x in assign_targets(anchors, BOXES, LABELS))
    plain = detection_loss(logits, residuals, labels, deltas)
    ones = detection_loss(logits, residuals, labels, deltas, anchor_weights=torch.ones_like(logits))
    for key in ("loss", "cls", "reg"):
        torch.testing.assert_close(ones[key], plain[key], rtol=1e-6, atol=0)

    w = 4.0
    _, _, weights = assign_weighted_targets(anchors, BOXES, LABELS, torch.tensor([1.0, w]))
    weighted = detection_loss(logits, residuals, labels, deltas, anchor_weights=weights[None])
    # The partner-only box's anchors, and their unweighted share of the loss, computed on their own.
    mine = (assign_targets(anchors, BOXES[1:], LABELS[1:])[0] == 1)[None]
    n = (labels == 1).sum().float()
    cls_share = focal_loss(logits[mine], labels[mine]) / n
    reg_share = box_regression_loss(residuals[mine], deltas[mine]) / n
    assert cls_share > 0 and reg_share > 0
    torch.testing.assert_close(weighted["cls"], plain["cls"] + (w - 1) * cls_share, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(weighted["reg"], plain["reg"] + (w - 1) * reg_share, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(weighted["loss"], plain["loss"] + (w - 1) * (cls_share + 2 * reg_share),
                               rtol=1e-5, atol=1e-7)


def test_cached_samples_flag_what_only_partners_see(cached):
    _, cache = cached
    dataset = CachedStageDataset(cache, CONFIG, train=False, visibility="group")
    flagged = 0
    for index in range(len(dataset)):
        layout = cache.layout(index)
        group = fixed_group(layout, CONFIG.max_cav, CONFIG.communication_range)
        expected = partner_only_mask(layout, group, CONFIG)  # the evaluation's definition
        np.testing.assert_array_equal(dataset[index].gt_partner_only, expected)
        flagged += int(expected.sum())
    assert flagged >= 3
    layout = cache.layout(0)
    assert not group_partner_only(layout, [0, 1, 2], "ego").any()


def test_stage_cache_loss_weight_one_is_unchanged_and_w_adds_w_minus_one_shares(cached):
    detector, cache = cached
    dataset = CachedStageDataset(cache, CONFIG, train=False, visibility="group")
    batch = [dataset[i] for i in range(len(dataset))]
    assert all(s.gt_partner_only.any() for s in batch)
    default = loss_from_stages(detector, batch)
    one = loss_from_stages(detector, batch, partner_only_weight=1.0)
    for key in ("loss", "cls", "reg"):
        assert torch.equal(one[key], default[key])
    # The weighted path with every box at weight 1 computes the detector's own loss.
    encoding_loss = loss_from_stages(detector, [dataclasses.replace(s, gt_partner_only=np.zeros_like(
        s.gt_partner_only)) for s in batch], partner_only_weight=3.0)
    for key in ("loss", "cls", "reg"):
        torch.testing.assert_close(encoding_loss[key], default[key], rtol=1e-5, atol=1e-7)
    # Linear in W, and raised: loss(W) = loss(1) + (W - 1) share, share > 0.
    two, five = (loss_from_stages(detector, batch, partner_only_weight=w) for w in (2.0, 5.0))
    share = two["loss"] - default["loss"]
    assert share > 0
    torch.testing.assert_close(five["loss"], default["loss"] + 4 * share, rtol=1e-4, atol=1e-6)


def test_settings_refuse_a_weight_without_the_stage_cache(tmp_path):
    with pytest.raises(ValueError, match="cache"):
        TrainSettings(data="x", out=str(tmp_path), partner_only_weight=4.0)
    with pytest.raises(ValueError, match="positive"):
        TrainSettings(data="x", out=str(tmp_path), partner_only_weight=0.0)
    assert TrainSettings(data="x", out=str(tmp_path)).partner_only_weight == 1.0
