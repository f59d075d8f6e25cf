"""Pose correction from shared objects (perception.models.alignment) and its use in the late merge."""

import numpy as np
import pytest

from perception.models.alignment import aligned, correction_from_pairs, fit_correction, match_centres
from perception.models.head import Detections
from perception.utils.geometry import transform_boxes_trusted


def _pose_error(shift, degrees, origin):
    """The (4, 4) motion a reported pose's error puts on a partner's boxes: a turn about its position, a shift."""
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    motion = np.eye(4)
    motion[:2, :2] = [[c, -s], [s, c]]
    motion[:2, 3] = origin - motion[:2, :2] @ origin + np.asarray(shift)
    return motion


def _scene(seed=0, count=12, detection_std=0.05):
    rng = np.random.default_rng(seed)
    truth = np.zeros((count, 7))
    truth[:, :2] = rng.uniform(-40, 40, (count, 2))
    truth[:, 3:6] = [3.9, 1.6, 1.5]
    own = truth.copy()
    own[:, :2] += rng.normal(0, detection_std, (count, 2))
    theirs = truth.copy()
    theirs[:, :2] += rng.normal(0, detection_std, (count, 2))
    scores, labels = np.full(count, 0.9), np.zeros(count, np.int64)
    return Detections(own, scores, labels), Detections(theirs, scores, labels)


def test_the_correction_undoes_a_reported_poses_error_from_the_objects_both_see():
    own, theirs = _scene()
    origin = np.array([15.0, -5.0])
    error = _pose_error([0.3, -0.25], 0.3, origin)
    placed = Detections(transform_boxes_trusted(theirs.boxes, error), theirs.scores, theirs.labels)
    correction = fit_correction(own, placed, origin, prior=(0.2, 0.2))
    residual = correction @ error
    assert np.hypot(*residual[:2, 3]) < 0.05
    assert abs(np.degrees(np.arctan2(residual[1, 0], residual[0, 0]))) < 0.05
    moved = aligned(own, placed, origin, (0.2, 0.2))
    before = np.hypot(*(placed.boxes[:, :2] - own.boxes[:, :2]).T).mean()
    after = np.hypot(*(moved.boxes[:, :2] - own.boxes[:, :2]).T).mean()
    assert after < before / 4


def test_a_zero_prior_or_no_shared_object_leaves_the_boxes_where_they_were_placed():
    own, theirs = _scene()
    placed = Detections(theirs.boxes + [0.3, 0, 0, 0, 0, 0, 0], theirs.scores, theirs.labels)
    assert np.array_equal(fit_correction(own, placed, np.zeros(2), prior=(0.0, 0.0)), np.eye(4))
    far = Detections(theirs.boxes + [100.0, 0, 0, 0, 0, 0, 0], theirs.scores, theirs.labels)
    assert np.array_equal(fit_correction(own, far, np.zeros(2), prior=(0.2, 0.2)), np.eye(4))
    assert aligned(own, far, np.zeros(2), (0.2, 0.2)) is far


def test_the_prior_keeps_a_one_object_correction_small():
    source, target = np.array([[10.0, 0.0]]), np.array([[10.4, 0.0]])
    loose = correction_from_pairs(source, target, np.ones(1), np.zeros(2), (1.0, 0.0), detection_std=0.1)
    tight = correction_from_pairs(source, target, np.ones(1), np.zeros(2), (0.1, 0.0), detection_std=0.1)
    assert 0.35 < loose[0, 3] < 0.4 and 0.15 < tight[0, 3] < 0.25  # shrunk towards no error
    assert np.allclose(tight[:2, :2], np.eye(2))  # a zero heading deviation: no turn


def test_matching_is_one_to_one_per_class_within_the_distance():
    boxes = np.zeros((3, 7))
    boxes[:, 0] = [0.0, 5.0, 10.0]
    own = Detections(boxes, np.ones(3), np.array([0, 0, 1]))
    theirs_boxes = boxes + [0.5, 0, 0, 0, 0, 0, 0]
    theirs = Detections(theirs_boxes, np.ones(3), np.array([0, 1, 1]))
    i, j = match_centres(own, theirs)
    assert sorted(zip(i.tolist(), j.tolist(), strict=True)) == [(0, 0), (2, 2)]  # 5.0's partner box is another class


def test_the_late_merge_aligns_a_partners_boxes_before_merging():
    from perception.models.config import load_preset
    from perception.models.merging import LateMerge, merge_boxes

    config = load_preset("lite")
    own, theirs = _scene(count=8)
    own = Detections(own.boxes * [0.7, 0.7, 1, 1, 1, 1, 1], own.scores, own.labels)  # within lite's 64 m
    theirs = Detections(theirs.boxes * [0.7, 0.7, 1, 1, 1, 1, 1], theirs.scores, theirs.labels)
    missed = np.array([[20.0, 20.0, 0.0, 3.9, 1.6, 1.5, 0.0]])
    partner = Detections(np.concatenate([theirs.boxes, missed]), np.full(9, 0.9), np.zeros(9, np.int64))
    error = _pose_error([0.4, 0.0], 0.0, np.zeros(2))
    plain = merge_boxes(config, own, [(partner, error)], LateMerge(own_first=True))
    fixed = merge_boxes(config, own, [(partner, error)], LateMerge(own_first=True, alignment_prior=(0.2, 0.2)))
    nearest = lambda d: d.boxes[np.argmin(np.hypot(*(d.boxes[:, :2] - missed[0, :2]).T))]  # noqa: E731
    assert abs(nearest(plain)[0] - 20.4) < 1e-6
    assert abs(nearest(fixed)[0] - 20.0) < 0.1


def test_the_oracle_aligns_by_the_objects_both_found():
    from coopenv.oracle import _aligned

    own, theirs = _scene(count=6)
    ids = np.arange(6)
    placed = Detections(theirs.boxes + [0.3, -0.2, 0, 0, 0, 0, 0], theirs.scores, theirs.labels)
    moved, objects = _aligned((own, ids), (placed, ids), np.zeros(2), (0.2, 0.0))
    assert np.array_equal(objects, ids)
    assert np.abs(moved.boxes[:, :2] - own.boxes[:, :2]).mean() < 0.1
    alone = (placed, ids + 100)  # no object in common
    assert _aligned((own, ids), alone, np.zeros(2), (0.2, 0.0)) is alone


@pytest.mark.parametrize("alignment, prior", [(True, (0.2, 0.2)), (False, None)])
def test_the_environment_aligns_under_the_conditions_pose_accuracy(alignment, prior):
    from coopenv.conditions import make_conditions
    from coopenv.config import DetectorChoice

    merge = DetectorChoice(detector="oracle", box_alignment=alignment).merge(make_conditions("v2x-vit"))
    assert merge.own_first and merge.alignment_prior == prior
    with pytest.raises(ValueError, match="box_alignment"):
        DetectorChoice(detector="oracle", box_alignment="yes")


def test_a_map_that_carries_its_senders_boxes_is_placed_where_they_align():
    from types import SimpleNamespace

    from coopenv.backends import Delivery, LearnedBackend
    from perception.models.detector import CooperativeDetector

    backend = LearnedBackend(CooperativeDetector("lite", "sada"))
    own, theirs = _scene(count=10)
    own = Detections(own.boxes * [0.6, 0.6, 1, 1, 1, 1, 1], own.scores, own.labels)  # inside lite's 64 m
    truth = np.eye(4)
    truth[:2, 3] = [10.0, 0.0]  # world_from_sender; the receiver sits at the world's origin
    in_sender = Detections(transform_boxes_trusted(own.boxes, np.linalg.inv(truth)), own.scores, own.labels)
    reported = _pose_error([0.3, -0.2], 0.2, truth[:2, 3]) @ truth
    now = SimpleNamespace(poses=np.eye(4)[None], ego_detections=[own])
    then = SimpleNamespace(ego_detections=[None, in_sender])
    delivery = Delivery("sparse", then, 1, reported, fraction=0.1, velocities=np.zeros((10, 2)))
    corrected = backend._pose_aligned(now, 0, delivery, (0.2, 0.2))
    assert np.hypot(*(corrected.pose - truth)[:2, 3]) < 0.02 < 0.3 < np.hypot(*(reported - truth)[:2, 3])
    assert abs(corrected.pose[1, 0]) < np.radians(0.05) < abs(reported[1, 0])
    assert backend._pose_aligned(now, 0, delivery, (0.0, 0.0)) is delivery
