import math

import numpy as np
import pytest
import torch

from perception.evaluation.metrics import (
    APEvaluator,
    FrameQuality,
    format_ap_table,
    frame_quality,
    greedy_match,
    voc_ap,
)
from tests.perception import shapely_reference as ref


def car(x, y=0.0, yaw=0.0):
    return [x, y, 0.0, 4.0, 2.0, 1.5, yaw]


def test_hand_computed_frame():
    gt = np.array([car(0), car(10)])
    pred = np.array([car(0.2), car(10, 3), car(10.5, 0, 0.1)])
    evaluator = APEvaluator(iou_thresholds=(0.5,))
    evaluator.add(pred, [0.9, 0.8, 0.3], gt)
    # Ranked: TP, FP, TP -> recall 0.5, 0.5, 1; precision 1, 0.5, 2/3.
    assert evaluator.result() == {0: {0.5: pytest.approx(0.5 * 1 + 0.5 * 2 / 3)}}


def test_global_and_frame_sort_differ_as_by_hand():
    frames = [(np.array([car(20)]), [0.5], np.array([car(0)])),  # a false positive at 0.5
              (np.array([car(0)]), [0.9], np.array([car(0)]))]  # a true positive at 0.9
    results = {}
    for sort in ("global", "frame"):
        evaluator = APEvaluator(iou_thresholds=(0.5,), sort=sort)
        for f in frames:
            evaluator.add(*f)
        results[sort] = evaluator.result()[0][0.5]
    assert results["global"] == pytest.approx(0.5)  # TP then FP: recall 0.5 at precision 1
    assert results["frame"] == pytest.approx(0.25)  # FP then TP: recall 0.5 at precision 0.5


def test_a_detection_takes_the_best_remaining_box():
    # The first detection overlaps both boxes but best the second; the second detection then only
    # has the first box left.
    gt = np.array([car(0), car(1.0)])
    pred = np.array([car(0.8), car(0.3)])
    evaluator = APEvaluator(iou_thresholds=(0.5,))
    evaluator.add(pred, [0.9, 0.8], gt)
    assert evaluator.result()[0][0.5] == pytest.approx(1.0)
    assert frame_quality(pred, gt, 0.5, pred_scores=[0.9, 0.8]) == FrameQuality(tp=2, fp=0, fn=0)


def random_frames(rng, n_frames, labels=False):
    frames = []
    for _ in range(n_frames):
        n_gt = rng.integers(0, 8)
        gt = np.zeros((n_gt, 7))
        gt[:, :2] = rng.uniform(-30, 30, (n_gt, 2))
        gt[:, 3:6] = [4.0, 2.0, 1.5]
        gt[:, 6] = rng.uniform(-np.pi, np.pi, n_gt)
        found = gt[rng.uniform(size=n_gt) < 0.8]
        hits = found + rng.normal(0, 1, found.shape) * [0.25, 0.25, 0, 0.15, 0.05, 0, 0.05]
        hits[:, 3:6] = np.abs(hits[:, 3:6])
        n_false = rng.integers(0, 4)
        false = np.zeros((n_false, 7))
        false[:, :2] = rng.uniform(-30, 30, (n_false, 2))
        false[:, 3:6] = [4.0, 2.0, 1.5]
        pred = np.concatenate([hits, false, hits[:1] + [0.3, 0, 0, 0, 0, 0, 0]])  # and a duplicate
        scores = np.round(rng.uniform(0, 1, len(pred)), 2)  # rounded: ties happen
        if labels:
            frames.append((pred, scores, gt, rng.integers(0, 2, len(pred)), rng.integers(0, 2, n_gt)))
        else:
            frames.append((pred, scores, gt))
    return frames


@pytest.mark.parametrize("sort", ["global", "frame"])
def test_ap_matches_an_independent_implementation(sort):
    rng = np.random.default_rng(0)
    frames = random_frames(rng, 60)
    evaluator = APEvaluator(iou_thresholds=(0.3, 0.5, 0.7), sort=sort)
    for f in frames:
        evaluator.add(*f)
    result = evaluator.result()
    assert len(evaluator) == 60
    for threshold in (0.3, 0.5, 0.7):
        expected = ref.average_precision(frames, threshold, sort)
        assert result[0][threshold] == pytest.approx(expected, abs=1e-12)
    assert 0.2 < result[0][0.7] < result[0][0.5] < result[0][0.3] < 1.0


@pytest.mark.parametrize("sort", ["global", "frame"])
def test_per_class_thresholds(sort):
    rng = np.random.default_rng(1)
    frames = random_frames(rng, 40, labels=True)
    evaluator = APEvaluator(iou_thresholds={0: (0.5, 0.7), 1: (0.1,)}, sort=sort)
    for pred, scores, gt, pred_labels, gt_labels in frames:
        evaluator.add(pred, scores, gt, pred_labels=pred_labels, gt_labels=gt_labels)
    result = evaluator.result()
    assert set(result) == {0, 1} and set(result[0]) == {0.5, 0.7} and set(result[1]) == {0.1}
    for label, threshold in ((0, 0.5), (0, 0.7), (1, 0.1)):
        per_class = [(p[pl == label], s[pl == label], g[gl == label]) for p, s, g, pl, gl in frames]
        assert result[label][threshold] == pytest.approx(ref.average_precision(per_class, threshold, sort))


def test_empty_frames_and_missing_classes():
    evaluator = APEvaluator(iou_thresholds={0: (0.5,), 1: (0.1,)})
    evaluator.add(np.array([car(0)]), [0.9], np.array([car(0)]))
    before = evaluator.result()
    evaluator.add(np.zeros((0, 7)), np.zeros(0), np.zeros((0, 7)))  # contributes nothing
    assert evaluator.result()[0] == before[0]
    assert math.isnan(before[1][0.1])  # pedestrians never had ground truth
    evaluator.add(np.zeros((0, 7)), np.zeros(0), np.array([car(5)]))  # a missed box lowers recall
    assert evaluator.result()[0][0.5] == pytest.approx(0.5)
    assert APEvaluator().result() == {0: {0.3: pytest.approx(math.nan, nan_ok=True),
                                          0.5: pytest.approx(math.nan, nan_ok=True),
                                          0.7: pytest.approx(math.nan, nan_ok=True)}}
    no_detections = APEvaluator(iou_thresholds=(0.5,))
    no_detections.add(np.zeros((0, 7)), [], np.array([car(0)]))
    assert no_detections.result()[0][0.5] == 0.0


def test_labels_seen_only_in_detections_report_nan():
    evaluator = APEvaluator(iou_thresholds=(0.5,))
    evaluator.add(np.array([car(0), car(9)]), [0.9, 0.5], np.array([car(0)]), pred_labels=[0, 1],
                  gt_labels=[0])
    result = evaluator.result()
    assert result[0][0.5] == 1.0 and math.isnan(result[1][0.5])


def test_accepts_torch_tensors_and_resets():
    evaluator = APEvaluator(iou_thresholds=(0.5,))
    evaluator.add(torch.tensor([car(0)]), torch.tensor([0.8]), torch.tensor([car(0)]))
    assert evaluator.result()[0][0.5] == 1.0
    evaluator.reset()
    assert len(evaluator) == 0


def test_greedy_match_rows_are_independent_and_stay_in_their_frame_and_class():
    rng = np.random.default_rng(2)
    frames = random_frames(rng, 50, labels=True)
    pred, scores, gt, pred_labels, gt_labels = (np.concatenate(column) for column in zip(*frames, strict=True))
    counts, gt_counts = np.array([len(f[1]) for f in frames]), np.array([len(f[2]) for f in frames])
    thresholds = np.stack([np.full(len(scores), 0.3), np.where(pred_labels == 0, 0.5, np.inf),
                           np.where(scores >= 0.5, 0.7, np.inf)])
    matches = greedy_match(pred, scores, pred_labels, counts, gt, gt_labels, gt_counts, thresholds)
    assert matches.shape == thresholds.shape and (matches >= 0).sum() > 20
    for t in range(3):
        np.testing.assert_array_equal(matches[t], greedy_match(pred, scores, pred_labels, counts, gt, gt_labels,
                                                               gt_counts, thresholds[t:t + 1])[0])
        hit = matches[t] >= 0
        assert not hit[np.isinf(thresholds[t])].any()  # inf keeps a detection out
        assert len(np.unique(matches[t, hit])) == hit.sum()  # a box is taken once
        assert (gt_labels[matches[t, hit]] == pred_labels[hit]).all()
        frame_of = np.repeat(np.arange(len(frames)), counts)
        np.testing.assert_array_equal(np.searchsorted(np.cumsum(gt_counts), matches[t, hit], side="right"),
                                      frame_of[hit])


def test_voc_ap_by_hand():
    assert voc_ap(np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3])) == pytest.approx(5 / 6)
    assert voc_ap(np.array([]), np.array([])) == 0.0


def test_frame_quality_rates():
    gt = np.array([car(0), car(10), car(20)])
    pred = np.array([car(0.1), car(10.2), car(40)])
    quality = frame_quality(pred, gt, iou_threshold=0.5)
    assert (quality.tp, quality.fp, quality.fn) == (2, 1, 1)
    assert quality.precision == pytest.approx(2 / 3) and quality.recall == pytest.approx(2 / 3)
    assert quality.f1 == pytest.approx(2 / 3)
    empty = frame_quality(np.zeros((0, 7)), np.zeros((0, 7)))
    assert (empty.precision, empty.recall, empty.f1) == (1.0, 1.0, 1.0)
    missed = frame_quality(np.zeros((0, 7)), gt)
    assert (missed.precision, missed.recall, missed.f1) == (1.0, 0.0, 0.0)
    # Classes only match their own class.
    mixed = frame_quality(pred, gt, 0.5, pred_labels=[1, 0, 0], gt_labels=[0, 0, 0])
    assert (mixed.tp, mixed.fp, mixed.fn) == (1, 2, 2)


def test_format_table():
    text = format_ap_table({0: {0.5: 0.5}, 1: {0.1: math.nan}}, title="AP")
    assert "| vehicle | 0.5 | 50.00 |" in text and "pedestrian" in text and "no ground truth" in text


@pytest.mark.parametrize("call, name", [
    (lambda e: e.add(np.zeros((2, 7)), [0.5], np.zeros((0, 7))), "pred_scores"),
    (lambda e: e.add(np.zeros((1, 7)), [np.nan], np.zeros((0, 7))), "pred_scores"),
    (lambda e: e.add(np.zeros((1, 6)), [0.5], np.zeros((0, 7))), "pred_boxes"),
    (lambda e: e.add(np.zeros((1, 7)), [0.5], np.full((1, 7), np.inf)), "gt_boxes"),
    (lambda e: e.add(np.zeros((1, 7)), [0.5], np.zeros((1, 7)), gt_labels=[0.5]), "gt_labels"),
    (lambda e: e.add(np.zeros((1, 7)), [0.5], np.zeros((1, 7)), pred_labels=[0, 1]), "pred_labels"),
])
def test_bad_input_names_the_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call(APEvaluator())


@pytest.mark.parametrize("kwargs, name", [
    ({"sort": "score"}, "sort"),
    ({"iou_thresholds": (0.5, 1.5)}, "iou_thresholds"),
    ({"iou_thresholds": ()}, "iou_thresholds"),
    ({"iou_thresholds": {}}, "iou_thresholds"),
])
def test_bad_settings(kwargs, name):
    with pytest.raises(ValueError, match=name):
        APEvaluator(**kwargs)


def test_frame_qualities_batch_equals_one_at_a_time():
    from perception.evaluation.metrics import frame_qualities

    rng = np.random.default_rng(5)
    frames = [(p, s, g, pl, gl) for p, s, g, pl, gl in random_frames(rng, 30, labels=True)]
    frames.append((np.zeros((0, 7)), None, np.zeros((0, 7)), None, None))
    batched = frame_qualities(frames, 0.5)
    assert batched == [frame_quality(p, g, 0.5, s, pl, gl) for p, s, g, pl, gl in frames]
    assert sum(q.tp for q in batched) > 10
