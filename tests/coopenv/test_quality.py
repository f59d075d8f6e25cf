import numpy as np
import pytest

from coopenv.quality import qualities, step_qualities
from perception.evaluation.metrics import FrameQuality, frame_qualities
from perception.models.head import Detections
from tests.perception import shapely_reference as ref
from tests.perception.test_metrics import random_frames


def car(x):
    return [x, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]


def test_qualities():
    gt = (np.array([car(0), car(10)]), np.array([0, 0]))
    found_one = Detections(np.array([car(0.1)]), np.array([0.9]), np.array([0]))
    both = Detections(np.array([car(0.1), car(10), car(30)]), np.array([0.9, 0.8, 0.3]), np.array([0, 0, 0]))
    assert qualities([found_one, both], [gt, gt], "recall").tolist() == [0.5, 1.0]
    assert qualities([found_one, both], [gt, gt], "precision").tolist() == [1.0, pytest.approx(2 / 3)]
    assert qualities([found_one], [gt], "f1")[0] == pytest.approx(2 / 3)
    assert qualities([both], [gt], "ap")[0] == pytest.approx(1.0)
    empty = (np.zeros((0, 7)), np.zeros(0, np.int64))
    assert qualities([Detections.empty(), both], [empty, empty], "ap").tolist() == [1.0, 0.0]
    with pytest.raises(ValueError, match="quality"):
        qualities([both], [gt], "mAP")


def test_a_score_threshold_keeps_low_score_boxes_out_of_f1_but_not_out_of_ap():
    gt = (np.array([car(0), car(10)]), np.array([0, 0]))
    both = Detections(np.array([car(0.1), car(10), car(30)]), np.array([0.9, 0.8, 0.3]), np.array([0, 0, 0]))
    assert qualities([both], [gt], "precision", score_threshold=0.5)[0] == 1.0
    assert qualities([both], [gt], "precision", score_threshold=0.0)[0] == pytest.approx(2 / 3)
    assert qualities([both], [gt], "recall", score_threshold=0.85)[0] == 0.5
    assert qualities([both], [gt], "ap", score_threshold=0.85)[0] == pytest.approx(1.0)


@pytest.mark.parametrize("iou_threshold, score_threshold", [(0.5, 0.0), (0.7, 0.5), (0.3, 0.3)])
def test_the_reward_matches_as_ap_does_and_as_the_reference_does(iou_threshold, score_threshold):
    """The step's quality, AP's per-frame counts and an independent one-detection-at-a-time matcher (shapely
    IoU, class by class) count the same true positives on random frames with ties and duplicates."""
    rng = np.random.default_rng(3)
    frames = random_frames(rng, 40, labels=True)
    detections = [Detections(p, s, pl) for p, s, _, pl, _ in frames]
    truth = [(g, gl) for _, _, g, _, gl in frames]
    expected = []
    for p, s, g, pl, gl in frames:
        kept = s >= score_threshold
        tp = sum(sum(ref.match_frame(p[kept & (pl == c)], s[kept & (pl == c)], g[gl == c], iou_threshold)[1])
                 for c in (0, 1))
        expected.append(FrameQuality(tp=tp, fp=int(kept.sum()) - tp, fn=len(gl) - tp))
    assert sum(q.tp for q in expected) > 10
    assert frame_qualities([(p[s >= score_threshold], s[s >= score_threshold], g, pl[s >= score_threshold], gl)
                            for p, s, g, pl, gl in frames], iou_threshold) == expected
    for measure in ("f1", "recall", "precision"):
        wanted = np.array([getattr(q, measure) for q in expected])
        np.testing.assert_array_equal(step_qualities(detections, truth, measure, iou_threshold, score_threshold),
                                      wanted)
        np.testing.assert_array_equal(qualities(detections, truth, measure, iou_threshold, score_threshold), wanted)
