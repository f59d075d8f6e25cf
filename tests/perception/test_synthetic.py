import numpy as np
import pytest

from perception.datasets.synthetic import DetectorProfile, evaluate_profile, simulate_detections, synthetic_scene
from perception.utils.boxes import bev_iou


def test_scene_has_no_overlapping_boxes():
    boxes, labels = synthetic_scene(np.random.default_rng(0))
    iou = bev_iou(boxes, boxes)
    np.fill_diagonal(iou, 0)
    assert iou.max() == 0 and set(labels.tolist()) == {0, 1}


def test_perfect_detector_scores_full_ap_and_noise_lowers_it():
    perfect = DetectorProfile("perfect", recall=(1.0, 1.0), position_noise=0.0, size_noise=0.0,
                              yaw_noise=0.0, false_alarms=0.0)
    ap = evaluate_profile(perfect, frames=10)
    assert ap[0][0.7] == pytest.approx(1.0) and ap[1][0.1] == pytest.approx(1.0)
    noisy = evaluate_profile(DetectorProfile("noisy", position_noise=0.4), frames=10)
    assert noisy[0][0.7] < noisy[0][0.5] < 1.0


def test_detections_have_consistent_shapes():
    rng = np.random.default_rng(1)
    gt, labels = synthetic_scene(rng)
    boxes, scores, pred_labels = simulate_detections(rng, gt, labels, DetectorProfile("x"))
    assert boxes.shape == (len(scores), 7) and pred_labels.shape == scores.shape
    assert np.all((scores > 0) & (scores < 1))


@pytest.mark.parametrize("kwargs", [{"recall": (1.5, 0.5)}, {"position_noise": -1.0}])
def test_bad_profiles(kwargs):
    with pytest.raises(ValueError):
        DetectorProfile("bad", **kwargs)
