"""Maps in world axes (``align_to_world``): an aligned detector is a sensor-frame detector fed each cloud
turned by its heading, its poses turned with it and its answers turned back; between aligned maps a
partner's warp is a translation."""

import dataclasses

import numpy as np
import pytest
import torch

from perception.datasets.synthetic import synthetic_cloud
from perception.models.config import BackboneConfig, load_preset
from perception.models.detector import CooperativeDetector
from perception.models.orientation import (
    from_map_frame,
    into_map_frames,
    lattice_offsets,
    map_frames,
    map_from_sensor,
    maps_relative,
    to_map_frame,
)
from perception.models.structures import Request, Sample
from perception.utils.geometry import invert_pose, pose_matrix, relative, transform_boxes

ALIGNED = dataclasses.replace(
    load_preset("lite"), point_range=(-12.8, -12.8, -3.0, 12.8, 12.8, 1.0), pfn_channels=16,
    backbone=BackboneConfig((1, 1, 1), (2, 2, 2), (16, 32, 32), (1, 2, 4), (16, 16, 16)), shrink_channels=32,
    compression_ratio=4, max_cav=3, align_to_world=True, score_threshold=0.005)  # untrained: low scores
PLAIN = dataclasses.replace(ALIGNED, align_to_world=False, map_lattice=0.0)
# A receiver heading north-east, a partner at a quarter turn to it, one nearly opposite.
POSES = np.stack([pose_matrix(0, 0, 1.8, yaw=0.7), pose_matrix(4, -3, 1.8, yaw=0.7 + np.pi / 2),
                  pose_matrix(-5, 6, 1.8, yaw=-2.6)])


def _scene(rng):
    cars = np.array([[x, y, 0.78, 4.0, 1.6, 1.56, rng.uniform(-np.pi, np.pi)]
                     for x, y in ((7.0, 2.0), (-3.0, -8.0), (2.0, 9.0))])
    clouds = [synthetic_cloud(rng, cars, invert_pose(p), per_box=100, ground=600, radius=14) for p in POSES]
    # Nothing near any sensor: each detector drops a footprint box in its own frame, which the turn moves.
    kept = []
    for cloud, pose in zip(clouds, POSES, strict=True):
        world = cloud[:, :2] @ pose[:2, :2].T + pose[:2, 3]
        far = np.hypot(*(world[:, None, :] - POSES[None, :, :2, 3]).transpose(2, 0, 1)).min(1) > 4
        kept.append(cloud[far])
    return cars, kept


def _turned(clouds, poses, config=ALIGNED):
    """The clouds moved into their map frames, and the poses moved with them (every heading becomes 0, every
    sensor sits on the lattice)."""
    frames = map_frames(config, poses)
    clouds = [np.concatenate([c[:, :3] @ f[:3, :3].T + f[:3, 3], c[:, 3:]], axis=1).astype(np.float32)
              for c, f in zip(clouds, frames, strict=True)]
    return clouds, poses @ np.linalg.inv(frames)


def _pair(fusion: str):
    torch.manual_seed(0)
    aligned = CooperativeDetector(ALIGNED, fusion).eval()
    plain = CooperativeDetector(PLAIN, fusion).eval()
    plain.load_state_dict(aligned.state_dict())
    return aligned, plain


def test_warps_between_aligned_maps_are_translations():
    moved = maps_relative(POSES, map_frames(ALIGNED, POSES), [0, 0, 1], [1, 2, 2])
    np.testing.assert_allclose(moved[:, :3, :3], np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-12)
    unaligned = maps_relative(POSES, None, [0], [1])
    assert abs(np.arctan2(unaligned[0, 1, 0], unaligned[0, 0, 0]) - np.pi / 2) < 1e-9


def test_boxes_go_to_the_map_frame_and_back():
    boxes = np.array([[3.0, -1.0, 0.5, 4.0, 1.6, 1.5, 0.3], [-7.0, 2.0, 0.4, 0.6, 0.6, 1.7, -2.9]])
    frame = map_from_sensor(0.7, [[0.25, -0.1]])[0]
    there = to_map_frame(boxes, frame)
    np.testing.assert_allclose(there[0, :2], [3 * np.cos(0.7) + np.sin(0.7) + 0.25,
                                              3 * np.sin(0.7) - np.cos(0.7) - 0.1])
    np.testing.assert_allclose(from_map_frame(there, frame), boxes, atol=1e-12)
    assert to_map_frame(boxes, None) is boxes


@pytest.mark.parametrize("fusion", ["max", "early"])
def test_an_aligned_detector_is_a_plain_one_on_turned_clouds(fusion):
    """Same weights: the aligned detector's detections (in the receiver's sensor frame) are the plain
    detector's on the turned clouds and poses, turned back by the receiver's heading."""
    aligned, plain = _pair(fusion)
    _, clouds = _scene(np.random.default_rng(0))
    kind = "points" if fusion == "early" else "full"
    request = [Request(0, {1: kind, 2: kind})]
    ours = aligned.detect_batch(aligned.encode(clouds, POSES), request)[0]
    theirs = plain.detect_batch(plain.encode(*_turned(clouds, POSES)), request)[0]
    expected = from_map_frame(theirs.boxes, map_frames(ALIGNED, POSES)[0])
    # Each keeps the boxes inside its own grid square and off its own footprint (in its own frame): compare
    # in the ring both keep whatever the turn.
    mine, their = ((3.5 < np.hypot(*boxes[:, :2].T)) & (np.hypot(*boxes[:, :2].T) < 11)
                   for boxes in (ours.boxes, expected))
    assert mine.sum() == their.sum() > 5
    a, b = ours.boxes[mine], expected[their]
    nearest = np.argmin(np.abs(a[:, None, :] - b[None, :, :]).max(-1), axis=1)  # box by box, any order
    assert len(set(nearest)) == len(a)
    np.testing.assert_allclose(a, b[nearest], atol=1e-2)  # float32 turns: a point may change pillar
    np.testing.assert_allclose(ours.scores[mine], theirs.scores[their][nearest], atol=1e-3)


def test_an_aligned_detector_trains_on_the_turned_ground_truth():
    aligned, plain = _pair("sada")
    cars, clouds = _scene(np.random.default_rng(1))
    labels = np.zeros(len(cars), dtype=np.int64)
    gt = transform_boxes(cars, invert_pose(POSES[0]))
    ours = aligned.loss([Sample(clouds, POSES, gt, labels)])
    turned_clouds, turned_poses = _turned(clouds, POSES)
    theirs = plain.loss([Sample(turned_clouds, turned_poses, to_map_frame(gt, map_frames(ALIGNED, POSES)[0]),
                                labels)])
    for key in ("loss", "cls", "reg"):
        assert torch.allclose(ours[key], theirs[key], rtol=1e-4, atol=1e-5), key


def test_the_own_footprint_is_removed_in_the_sensor_frame_before_the_turn():
    """The footprint is a box of the sensor frame: a point on it goes, a point that the quarter turn brings
    into the same box coordinates stays, and the encoder itself removes nothing more."""
    cloud = torch.tensor([[2.5, 0.0, -1.0, 0.5], [0.0, -2.5, -1.0, 0.5], [8.0, 3.0, -1.0, 0.5]])
    kept = into_map_frames(ALIGNED, [cloud], map_from_sensor([np.pi / 2]))[0]
    np.testing.assert_allclose(kept[:, :2].numpy(), [[2.5, 0.0], [-3.0, 8.0]], atol=1e-6)
    assert CooperativeDetector(ALIGNED, "none").encoder.own_vehicle is None
    assert into_map_frames(PLAIN, [cloud], None)[0] is cloud


def test_the_lattice_centres_every_map_on_a_world_cell():
    lattice = ALIGNED.map_lattice
    assert lattice == 0.8  # lite's output cell: 0.4 m pillars, stride 2
    offsets = lattice_offsets(POSES, lattice)
    assert np.all(np.abs(offsets) <= lattice / 2 + 1e-12)
    centres = POSES[:, :2, 3] - offsets
    np.testing.assert_allclose(centres / lattice, np.round(centres / lattice), atol=1e-9)
    moved = maps_relative(POSES, map_frames(ALIGNED, POSES), [0, 0, 1], [1, 2, 2])
    cells = moved[:, :2, 3] / lattice
    np.testing.assert_allclose(cells, np.round(cells), atol=1e-9)  # whole cells between exact poses
    np.testing.assert_allclose(moved[:, :3, :3], np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-12)
    assert map_frames(PLAIN, POSES) is None
    np.testing.assert_array_equal(lattice_offsets(POSES, 0.0), 0.0)


def test_a_lattice_warp_copies_a_partners_cells_exactly():
    """Between maps on the lattice the warp is a whole-cell shift: every cell a copy, no interpolation."""
    from perception.models.warp import bev_affine, warp

    transform = maps_relative(POSES, map_frames(ALIGNED, POSES), [0], [1])
    x0, y0, _, x1, y1, _ = ALIGNED.point_range
    features = torch.rand(1, 3, *ALIGNED.feature_size, dtype=torch.float64)
    warped, inside = warp(features, bev_affine(transform, (x0, y0, x1, y1)))
    dx, dy = np.round(transform[0, :2, 3] / ALIGNED.map_lattice).astype(int)  # sender cell = receiver - shift
    h, w = ALIGNED.feature_size
    rows, cols = np.nonzero(inside[0].numpy())
    assert len(rows) > 0
    np.testing.assert_array_equal(warped[0][:, rows, cols].numpy(), features[0][:, rows - dy, cols - dx].numpy())
    assert np.all((rows - dy >= 0) & (rows - dy < h) & (cols - dx >= 0) & (cols - dx < w))


def test_group_poses_keep_every_sensors_offset_from_the_lattice():
    from perception.datasets.samples import group_poses

    far = POSES.copy()
    far[:, :2, 3] += [1234.37, -987.65]  # a world origin far away
    centred = group_poses(far, ALIGNED.map_lattice)
    np.testing.assert_allclose(lattice_offsets(centred, 0.8), lattice_offsets(far, 0.8), atol=1e-9)
    assert np.all(np.abs(centred[0, :2, 3]) <= 0.4 + 1e-9)
    np.testing.assert_allclose(relative(centred[0], centred[1]), relative(far[0], far[1]), atol=1e-9)
    np.testing.assert_allclose(group_poses(far)[0, :3, 3], 0.0)


def test_a_lattice_needs_maps_in_world_axes():
    with pytest.raises(ValueError, match="map_lattice needs align_to_world"):
        dataclasses.replace(PLAIN, map_lattice=0.8)
    with pytest.raises(ValueError, match="map_lattice"):
        dataclasses.replace(ALIGNED, map_lattice=-1.0)
