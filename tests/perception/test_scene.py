import numpy as np
import pytest

from perception.datasets.scene import CAV, Frame, Objects
from perception.utils.geometry import pose_matrix


def make_frame():
    cavs = {
        "1": CAV("1", pose_matrix(0, 0, 1.8), np.zeros((5, 4), np.float32), speed=10.0, object_id=100),
        "2": CAV("2", pose_matrix(20, 0, 1.8, yaw=np.pi), np.ones((3, 4), np.float32), object_id=101),
    }
    objects = Objects(
        boxes=np.array([[0, 0, 0.8, 4, 2, 1.6, 0], [20, 0, 0.8, 4, 2, 1.6, np.pi], [10, 3, 0.8, 4, 2, 1.6, 0],
                        [10, -3, 0.8, 0.6, 0.6, 1.7, 0], [200, 0, 0.8, 4, 2, 1.6, 0]]),
        classes=[0, 0, 0, 1, 0], ids=[100, 101, 102, 103, 104],
        num_points=[[0, 40], [50, 0], [10, 0], [0, 0], [3, 0]])
    return Frame(0.1, cavs, objects)


def test_ground_truth_for_a_receiver():
    frame = make_frame()
    boxes, classes, ids = frame.ground_truth("1")
    # Not itself, not the invisible pedestrian, not the one 200 m away.
    assert ids.tolist() == [101, 102]
    np.testing.assert_allclose(boxes[:, :3], [[20, 0, -1.0], [10, 3, -1.0]], atol=1e-12)
    boxes2, _, ids2 = frame.ground_truth("2")
    assert ids2.tolist() == [100, 102]
    np.testing.assert_allclose(boxes2[1, :2], [10, -3], atol=1e-12)  # seen from the one facing back
    assert classes.tolist() == [0, 0]
    with pytest.raises(KeyError, match="no CAV '3'"):
        frame.ground_truth("3")


def test_arrays_are_canonical_and_read_only():
    frame = make_frame()
    cav = frame.cavs["1"]
    assert cav.points.dtype == np.float32 and cav.pose.dtype == np.float64
    assert frame.objects.ids.dtype == np.int64 and frame.objects.visible.tolist() == [1, 1, 1, 0, 1]
    with pytest.raises(ValueError):
        cav.points[0, 0] = 1.0
    assert len(Frame(0.0, {}).objects) == 0


@pytest.mark.parametrize("build, name", [
    (lambda: CAV("a", np.eye(3), np.zeros((0, 4))), "pose"),
    (lambda: CAV("a", np.eye(4), np.zeros((5, 3))), "points"),
    (lambda: CAV("a", np.eye(4), np.full((1, 4), np.nan)), "points"),
    (lambda: CAV("", np.eye(4), np.zeros((0, 4))), "id"),
    (lambda: Objects(np.zeros((2, 7)), [0], [1, 2], np.zeros((2, 1))), "classes"),
    (lambda: Objects(np.zeros((2, 7)), [0, 0], [1, 1], np.zeros((2, 1))), "ids"),
    (lambda: Objects(np.zeros((1, 7)), [0.5], [1], np.zeros((1, 1))), "classes"),
    (lambda: Objects(-np.ones((1, 7)), [0], [1], np.zeros((1, 1))), "negative"),
    (lambda: Frame(0.0, {"a": CAV("b", np.eye(4), np.zeros((0, 4)))}), "cavs"),
    (lambda: Frame(0.0, {"a": CAV("a", np.eye(4), np.zeros((0, 4)))},
                   Objects(np.zeros((1, 7)), [0], [1], np.zeros((1, 2)))), "num_points"),
    (lambda: Frame(float("nan"), {}), "timestamp"),
])
def test_bad_fields_are_named(build, name):
    with pytest.raises(ValueError, match=name):
        build()


def test_ground_truths_of_all_cavs_at_once():
    frame = make_frame()
    together = frame.ground_truths()
    for cav_id, (boxes, classes, ids) in zip(frame.cavs, together, strict=True):
        one = frame.ground_truth(cav_id)
        np.testing.assert_allclose(boxes, one[0])
        assert classes.tolist() == one[1].tolist() and ids.tolist() == one[2].tolist()
