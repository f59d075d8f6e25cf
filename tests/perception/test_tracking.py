import numpy as np
import pytest

from perception.models.tracking import Tracker


def boxes_at(centres):
    boxes = np.zeros((len(centres), 7))
    boxes[:, 3:6] = (4.0, 1.8, 1.5)
    boxes[:, :2] = centres
    return boxes


def test_constant_velocity_tracks_converge_on_each_objects_velocity_whatever_the_box_order():
    rng = np.random.default_rng(0)
    tracker = Tracker()
    velocity = np.array([[10.0, 0.0], [0.0, -3.0]])
    for t in range(12):
        centres = np.array([[0.0, 5.0], [20.0, 0.0]]) + velocity * 0.1 * t + rng.normal(0, 0.1, (2, 2))
        order = [1, 0] if t % 2 else [0, 1]
        got = tracker.update(0.1 * t, boxes_at(centres[order]), [0, 0])
        if t == 0:
            np.testing.assert_array_equal(got, 0.0)  # a new track has no velocity yet
    np.testing.assert_allclose(got, velocity[order], atol=0.8)


def test_classes_never_share_a_track_and_an_unmatched_track_ends_after_its_misses():
    tracker = Tracker(max_misses=1)
    tracker.update(0.0, boxes_at([[0.0, 0.0]]), [0])
    # The same place, another class: a new track, no velocity.
    np.testing.assert_array_equal(tracker.update(0.1, boxes_at([[1.0, 0.0]]), [1]), 0.0)
    tracker.update(0.2, boxes_at(np.zeros((0, 2))), [])
    tracker.update(0.3, boxes_at(np.zeros((0, 2))), [])  # the vehicle track missed twice: gone
    np.testing.assert_array_equal(tracker.update(0.4, boxes_at([[0.0, 0.0]]), [0]), 0.0)


def test_a_detection_beyond_the_gate_starts_a_track_of_its_own():
    tracker = Tracker(gate=2.0)
    tracker.update(0.0, boxes_at([[0.0, 0.0]]), [0])
    np.testing.assert_array_equal(tracker.update(0.1, boxes_at([[3.0, 0.0]]), [0]), 0.0)
    assert tracker.update(0.2, boxes_at([[4.0, 0.0]]), [0])[0, 0] > 5.0  # the second track, 10 m/s


def test_bad_input_is_refused_by_name():
    tracker = Tracker()
    with pytest.raises(ValueError, match="labels"):
        tracker.update(0.0, boxes_at([[0.0, 0.0]]), [0, 0])
    tracker.update(1.0, boxes_at([[0.0, 0.0]]), [0])
    with pytest.raises(ValueError, match="timestamp"):
        tracker.update(1.0, boxes_at([[0.0, 0.0]]), [0])
    with pytest.raises(ValueError, match="min_hits"):
        Tracker(min_hits=0)
    tracker.reset()
    tracker.update(0.0, boxes_at([[0.0, 0.0]]), [0])  # after a reset time starts again
