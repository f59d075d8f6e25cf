import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.utils import geometry as g

coordinate = st.floats(-500, 500, allow_nan=False)
angle = st.floats(-np.pi, np.pi, allow_nan=False)
pitch = st.floats(-1.5, 1.5, allow_nan=False)
poses = st.builds(lambda *v: g.pose_matrix(*v), coordinate, coordinate, coordinate, angle, pitch, angle)
degrees = st.floats(-180, 180, allow_nan=False)
carla_poses = st.builds(lambda x, y, z, r, yw, p: np.array([x, y, z, r, yw, p]),
                        coordinate, coordinate, coordinate, degrees, degrees, st.floats(-85, 85))

S = np.diag([1.0, -1.0, 1.0, 1.0])


@settings(max_examples=200, deadline=None)
@given(poses)
def test_pose_is_rigid_and_decomposes_back(pose):
    rotation = pose[:3, :3]
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(g.pose_matrix(*g.pose_to_xyzrpy(pose)), pose, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(poses, poses, poses)
def test_relative_poses_compose(a, b, c):
    np.testing.assert_allclose(g.relative(a, b) @ g.relative(b, c), g.relative(a, c), atol=1e-8)
    np.testing.assert_allclose(g.relative(a, a), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(g.invert_pose(g.invert_pose(a)), a, atol=1e-9)
    np.testing.assert_allclose(g.invert_pose(a) @ a, np.eye(4), atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(poses, poses)
def test_points_round_trip_between_frames(a, b):
    rng = np.random.default_rng(0)
    points = rng.normal(0, 30, (50, 4)).astype(np.float32)
    in_a = g.transform_points(points, g.relative(a, b))
    assert in_a.dtype == np.float32
    np.testing.assert_allclose(in_a[:, 3], points[:, 3])
    back = g.transform_points(in_a, g.relative(b, a))
    np.testing.assert_allclose(back, points, atol=2e-3)
    # Same as going through the world frame by hand.
    world = points[:, :3].astype(np.float64) @ b[:3, :3].T + b[:3, 3]
    expected = (world - a[:3, 3]) @ a[:3, :3]
    np.testing.assert_allclose(in_a[:, :3], expected, rtol=1e-5, atol=2e-3)


@settings(max_examples=100, deadline=None)
@given(coordinate, coordinate, angle, coordinate, coordinate, angle)
def test_boxes_move_with_their_corners(x, y, yaw, tx, ty, turn):
    from perception.utils.boxes import box_corners

    boxes = np.array([[x, y, 1.0, 4.0, 2.0, 1.5, yaw], [0.0, 3.0, -1.0, 0.6, 0.6, 1.7, 0.3]])
    transform = g.pose_matrix(tx, ty, 0.5, 0.0, 0.0, turn)
    moved = g.transform_boxes(boxes, transform)
    assert np.all(moved[:, 6] >= -np.pi) and np.all(moved[:, 6] < np.pi)
    corners = box_corners(boxes).reshape(-1, 3)
    expected = g.transform_points(corners, transform).reshape(2, 8, 3)
    actual = box_corners(moved)
    np.testing.assert_allclose(actual, expected, atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(carla_poses)
def test_carla_pose_round_trip(carla):
    pose = g.pose_from_carla(carla)
    assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
    back = g.pose_to_carla(pose)
    np.testing.assert_allclose(g.carla_matrix(back), g.carla_matrix(carla), atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(carla_poses)
def test_carla_conversion_agrees_with_mirroring_points(carla):
    """A left-handed point moved to the world by CARLA's matrix is, mirrored, the mirrored point moved by
    the internal pose."""
    points_lh = np.random.default_rng(1).normal(0, 20, (20, 4))
    matrix = g.carla_matrix(carla)  # CARLA's own Transform.get_matrix(), left-handed
    world_lh = points_lh[:, :3] @ matrix[:3, :3].T + matrix[:3, 3]
    world_rh = g.transform_points(g.points_from_left_handed(points_lh), g.pose_from_carla(carla))
    np.testing.assert_allclose(g.points_to_left_handed(world_rh)[:, :3], world_lh, atol=1e-8)


def test_carla_angles_mean_what_carla_says():
    # CARLA yaw +90 degrees turns the nose to the right: -y in the internal frame.
    np.testing.assert_allclose(g.pose_from_carla([0, 0, 0, 0, 90, 0])[:3, 0], [0, -1, 0], atol=1e-12)
    # CARLA pitch +30 degrees raises the nose.
    forward = g.pose_from_carla([0, 0, 0, 0, 0, 30])[:3, 0]
    np.testing.assert_allclose(forward, [np.cos(np.radians(30)), 0, np.sin(np.radians(30))], atol=1e-12)
    # CARLA roll +20 degrees drops the right side: the internal y (left) axis goes up.
    left = g.pose_from_carla([0, 0, 0, 20, 0, 0])[:3, 1]
    assert left[2] > 0
    # Position: y is mirrored.
    np.testing.assert_allclose(g.pose_from_carla([1, 2, 3, 0, 0, 0])[:3, 3], [1, -2, 3])
    # The same pose through the internal angles: y, yaw and pitch negate, roll stays.
    np.testing.assert_allclose(
        g.pose_from_carla([4, 5, 6, 10, 20, 30]),
        g.pose_matrix(4, -5, 6, np.radians(10), np.radians(-30), np.radians(-20)), atol=1e-12)


def test_left_handed_boxes_and_points():
    box = np.array([[10.0, 5.0, 1.0, 4.0, 2.0, 1.5, np.radians(30)]])
    internal = g.boxes_from_left_handed(box)
    np.testing.assert_allclose(internal, [[10.0, -5.0, 1.0, 4.0, 2.0, 1.5, np.radians(-30)]])
    np.testing.assert_allclose(g.boxes_to_left_handed(internal), box)
    points = np.array([[1.0, 2.0, 3.0, 0.5]], dtype=np.float32)
    flipped = g.points_from_left_handed(points)
    assert flipped.dtype == np.float32 and points[0, 1] == 2.0  # a copy
    np.testing.assert_array_equal(flipped, [[1.0, -2.0, 3.0, 0.5]])


def test_batched_poses():
    pose = g.pose_matrix(np.arange(3.0), 0, 0, 0, 0, np.array([0.0, 0.5, 1.0]))
    assert pose.shape == (3, 4, 4)
    np.testing.assert_allclose(g.pose_to_xyzrpy(pose)[:, 5], [0.0, 0.5, 1.0])
    np.testing.assert_allclose(g.invert_pose(pose) @ pose, np.broadcast_to(np.eye(4), (3, 4, 4)), atol=1e-12)


def test_gimbal_lock_decomposes_to_the_same_matrix():
    pose = g.pose_matrix(1, 2, 3, 0.3, np.pi / 2, 0.7)
    np.testing.assert_allclose(g.pose_matrix(*g.pose_to_xyzrpy(pose)), pose, atol=1e-9)


@pytest.mark.parametrize("call, name", [
    (lambda: g.invert_pose(np.eye(3)), "pose"),
    (lambda: g.invert_pose(np.full((4, 4), np.nan)), "pose"),
    (lambda: g.invert_pose(np.diag([2.0, 1.0, 1.0, 1.0])), "pose"),
    (lambda: g.relative(np.eye(4), np.eye(5)), "world_from_b"),
    (lambda: g.transform_points(np.zeros((5, 2)), np.eye(4)), "points"),
    (lambda: g.transform_points(np.array([[np.inf, 0, 0]]), np.eye(4)), "points"),
    (lambda: g.transform_boxes(np.zeros((2, 6)), np.eye(4)), "boxes"),
    (lambda: g.pose_from_carla([1, 2, 3]), "carla_pose"),
    (lambda: g.pose_matrix(yaw=np.nan), "yaw"),
])
def test_bad_input_names_the_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call()


def test_empty_inputs():
    assert g.transform_points(np.zeros((0, 4), np.float32), np.eye(4)).shape == (0, 4)
    assert g.transform_boxes(np.zeros((0, 7)), np.eye(4)).shape == (0, 7)
    assert g.boxes_from_left_handed(np.zeros((0, 7))).shape == (0, 7)


def test_boxes_into_many_frames_at_once():
    boxes = np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.3], [-3.0, 0.0, 0.8, 0.6, 0.6, 1.7, -2.0]])
    transforms = g.pose_matrix(np.array([0.0, 5.0, -2.0]), np.array([1.0, 0.0, 3.0]), 0.0, 0.0, 0.0,
                               np.array([0.0, 1.0, -2.5]))
    many = g.transform_boxes(boxes, transforms)
    assert many.shape == (3, 2, 7)
    for k in range(3):
        np.testing.assert_allclose(many[k], g.transform_boxes(boxes, transforms[k]))
