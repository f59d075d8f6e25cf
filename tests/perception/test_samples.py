import dataclasses
import json

import numpy as np
import pytest
import torch

from perception.datasets.common import DatasetError, count_points_in_boxes
from perception.datasets.opv2v import write_frame
from perception.datasets.samples import (
    Augmentation,
    CachedStageDataset,
    CooperativeDataset,
    SceneLayout,
    StageCache,
    build_sample,
    fixed_group,
    group_ground_truth,
    open_frames,
    random_group,
)
from perception.datasets.scene import CAV, Frame, Objects
from perception.datasets.synthetic import synthetic_cloud
from perception.models.config import BackboneConfig, load_preset
from perception.models.detector import CooperativeDetector
from perception.models.orientation import headings, into_map_frames, lattice_offsets, map_frames
from perception.utils.boxes import box_corners
from perception.utils.geometry import invert_pose, pose_matrix, relative, transform_boxes, transform_points

TINY = dataclasses.replace(
    load_preset("lite"), name="tiny", point_range=(-12.8, -12.8, -3.0, 12.8, 12.8, 1.0), pfn_channels=16,
    backbone=BackboneConfig((1, 1, 1), (2, 2, 2), (16, 32, 32), (1, 2, 4), (16, 16, 16)), shrink_channels=32,
    compression_ratio=0, max_cav=3, communication_range=30.0)


def synthetic_frame(rng, n_cavs=3, n_cars=6, n_peds=2, spread=9.0, timestamp=0.0, cav_poses=None) -> Frame:
    """A frame of cars (the first ``n_cavs`` carry LiDARs) and pedestrians with synthetic clouds (box surfaces
    and ground, no occlusion) and the per-CAV point counts."""
    cars = np.array([[rng.uniform(-spread, spread), rng.uniform(-spread, spread), 0.78, 4.2, 1.8, 1.56,
                      rng.uniform(-np.pi, np.pi)] for _ in range(n_cars)])
    peds = np.array([[rng.uniform(-spread, spread), rng.uniform(-spread, spread), 0.85, 0.6, 0.6, 1.7, 0.0]
                     for _ in range(n_peds)]).reshape(-1, 7)
    boxes = np.concatenate([cars, peds])
    classes = np.array([0] * n_cars + [1] * n_peds)
    ids = np.arange(len(boxes)) + 10
    if cav_poses is None:
        cav_poses = [pose_matrix(*cars[k, :2], 1.9, yaw=cars[k, 6]) for k in range(n_cavs)]
    cavs, num_points = {}, np.zeros((len(boxes), len(cav_poses)), np.int64)
    for k, pose in enumerate(cav_poses):
        others = np.flatnonzero(np.arange(len(boxes)) != k)
        cloud = synthetic_cloud(rng, boxes[others], invert_pose(pose), per_box=60, ground=300, radius=14)
        num_points[:, k] = count_points_in_boxes(cloud, transform_boxes(boxes, invert_pose(pose)))
        num_points[k, k] = 0
        cavs[f"cav{k}"] = CAV(f"cav{k}", pose, cloud, speed=3.0, object_id=int(ids[k]) if k < n_cars else None)
    return Frame(timestamp, cavs, Objects(boxes, classes, ids, num_points))


def write_recording(root, frames, episode="scene_a"):
    for frame in frames:
        write_frame(frame, root / episode)
    return root


def test_augmentation_keeps_the_group_consistent():
    """A partner's points moved into the ego frame after augmentation equal T applied to them before; the
    boxes' corners move with T; poses stay proper rigid transforms."""
    rng = np.random.default_rng(0)
    frame = synthetic_frame(rng)
    sample = build_sample(frame, [0, 1, 2], TINY)
    for theta, mirrored, scale in [(0.3, False, 1.0), (-0.7, True, 1.04), (0.0, True, 0.95)]:
        clouds, poses, boxes = Augmentation.apply(sample.clouds, sample.poses, sample.gt_boxes, theta, mirrored, scale)
        transform = Augmentation.matrix(theta, mirrored, scale)
        for k in (1, 2):
            before = transform_points(sample.clouds[k][:, :3].astype(np.float64), sample.poses[k]) @ transform[:3, :3].T
            after = transform_points(clouds[k][:, :3].astype(np.float64), poses[k])
            np.testing.assert_allclose(after, before, atol=1e-3)
        np.testing.assert_allclose(poses[0][:3, 3], transform[:3, :3] @ sample.poses[0][:3, 3], atol=1e-12)
        moved_corners = box_corners(sample.gt_boxes) @ transform[:3, :3].T
        corners = box_corners(boxes)
        # A mirror reverses the corner order (left and right swap); compare as sets of points per box.
        for a, b in zip(corners, moved_corners, strict=True):
            distance = np.linalg.norm(a[:, None] - b[None], axis=-1)
            assert distance.min(axis=1).max() < 1e-6


def test_augmentation_draws_within_its_ranges():
    rng = np.random.default_rng(1)
    draws = [Augmentation().draw(rng) for _ in range(400)]
    theta, mirrored, scale = map(np.array, zip(*draws, strict=True))
    assert np.abs(theta).max() <= np.pi / 4 and 0.35 < mirrored.mean() < 0.65
    assert scale.min() >= 0.95 and scale.max() <= 1.05
    with pytest.raises(ValueError, match="augmentation"):
        Augmentation(scale=(1.1, 0.9))


def test_fixed_group_is_nearest_first_within_range():
    poses = [pose_matrix(x, 0, 1.9) for x in (0, 50, 10, 80, 25, 5)]
    layout = SceneLayout(np.stack(poses), np.full(6, -1), np.zeros((0, 7)), np.zeros(0, np.int64),
                         np.zeros(0, np.int64), np.zeros((0, 6), np.int64))
    assert fixed_group(layout, max_cav=7, communication_range=70) == [0, 5, 2, 4, 1]
    assert fixed_group(layout, max_cav=3, communication_range=70) == [0, 5, 2]
    assert fixed_group(layout, max_cav=5, communication_range=70, ego=3) == [3, 1, 4, 2]  # x = 5 is 75 m away
    with pytest.raises(ValueError, match="ego"):
        fixed_group(layout, 3, 70, ego=6)


def test_random_group_draws_distinct_cavs_in_range():
    poses = [pose_matrix(x, 0, 1.9) for x in (0, 50, 10, 80, 25, 5, 300)]
    layout = SceneLayout(np.stack(poses), np.full(7, -1), np.zeros((0, 7)), np.zeros(0, np.int64),
                         np.zeros(0, np.int64), np.zeros((0, 7), np.int64))
    rng = np.random.default_rng(2)
    sizes, egos = [], set()
    for _ in range(300):
        group = random_group(layout, max_cav=4, communication_range=70, rng=rng)
        assert len(set(group)) == len(group) <= 4
        x = layout.poses[group, 0, 3]
        assert np.all(np.abs(x - x[0]) <= 70)
        sizes.append(len(group))
        egos.add(group[0])
    assert set(sizes) == {1, 2, 3, 4} and egos == set(range(7))


def test_ground_truth_by_visibility():
    """Ego visibility keeps what the ego has points on; group visibility adds what partners see; the ego's own
    box is never a target."""
    rng = np.random.default_rng(3)
    frame = synthetic_frame(rng)
    layout = SceneLayout.from_frame(frame)
    own = frame.objects.num_points
    ego_boxes, _ = group_ground_truth(layout, [0, 1], "ego")
    group_boxes, _ = group_ground_truth(layout, [0, 1], "group")
    assert len(ego_boxes) == int(np.sum(own[1:, 0] > 0))
    assert len(group_boxes) == int(np.sum((own[1:, 0] + own[1:, 1]) > 0))
    world = transform_boxes(group_boxes, layout.poses[0])
    assert not np.any(np.all(np.isclose(world[:, :2], frame.objects.boxes[0, :2]), axis=1))
    with pytest.raises(ValueError, match="visibility"):
        group_ground_truth(layout, [0], "all")


def test_dataset_samples_repeat_per_seed_epoch_and_index(tmp_path):
    rng = np.random.default_rng(4)
    frames = open_frames(write_recording(tmp_path, [synthetic_frame(rng, timestamp=t / 2) for t in range(3)]))
    dataset = CooperativeDataset(frames, TINY, train=True, augmentation=Augmentation(), seed=5)
    first = [dataset[i] for i in range(3)]
    again = [dataset[i] for i in range(3)]
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a.poses, b.poses)
        np.testing.assert_array_equal(a.clouds[0], b.clouds[0])
    dataset.set_epoch(1)
    assert any(not np.array_equal(a.clouds[0], dataset[i].clouds[0]) for i, a in enumerate(first))
    fixed = CooperativeDataset(frames, TINY, train=False)[0]
    assert np.all(np.abs(fixed.poses[0][:3, 3]) <= TINY.map_lattice / 2 + 1e-9)  # centred on the ego's cell
    assert len(fixed.clouds) == len(fixed_group(SceneLayout.from_frame(frames[0]), 3, 30.0))


def test_open_frames_reads_export_folders_and_skips_unfinished_episodes(tmp_path):
    rng = np.random.default_rng(5)
    for name, complete in (("a", True), ("b", False)):
        export = tmp_path / "split" / f"part_{name}"
        write_recording(export, [synthetic_frame(rng, timestamp=t / 2) for t in range(2)], episode=f"ep_{name}")
        manifest = {"episodes": [{"name": f"ep_{name}", "seed": 0, "complete": complete}]}
        (export / "manifest.json").write_text(json.dumps(manifest))
    frames = open_frames(tmp_path / "split")
    assert frames.episodes == ["part_a/ep_a"] and len(frames) == 2
    assert len(open_frames(tmp_path / "split" / "part_a", frames=(1, None))) == 1
    with pytest.raises(FileNotFoundError):
        open_frames(tmp_path / "nothing")
    (tmp_path / "split" / "part_a" / "manifest.json").write_text("{not json")
    with pytest.raises(DatasetError, match="manifest"):
        open_frames(tmp_path / "split" / "part_a")


def test_stage_cache_holds_the_backbone_maps_and_the_same_groups(tmp_path):
    rng = np.random.default_rng(6)
    frames = open_frames(write_recording(tmp_path / "rec", [synthetic_frame(rng, timestamp=t / 2) for t in range(2)]))
    torch.manual_seed(0)
    detector = CooperativeDetector(TINY, "none").eval()
    cache = StageCache.build(tmp_path / "cache", frames, detector, tag={"test": 1}, progress=False)
    assert len(cache) == 2 and not list(tmp_path.glob(".cache*"))
    frame = frames[1]
    assert TINY.align_to_world and TINY.map_lattice  # each map cached in its map frame, as the detector encodes it
    world = np.stack([c.pose for c in frame.cavs.values()])
    clouds = into_map_frames(TINY, [torch.from_numpy(np.array(c.points)) for c in frame.cavs.values()],
                             map_frames(TINY, world))
    with torch.no_grad():
        expected = detector.backbone.stages(detector.encoder(clouds))
    for stored, exact in zip(cache.maps(1, [0, 1, 2]), expected, strict=True):
        np.testing.assert_allclose(stored.astype(np.float32), exact.numpy(), rtol=2e-3, atol=2e-3)
    cached = CachedStageDataset(cache, TINY, train=False)[1]
    raw = CooperativeDataset(frames, TINY, train=False)[1]
    np.testing.assert_allclose(cached.poses, raw.poses, atol=1e-9)
    np.testing.assert_allclose(cached.map_frames, map_frames(TINY, raw.poses), atol=1e-9)
    group = fixed_group(SceneLayout.from_frame(frame), TINY.max_cav, TINY.communication_range)
    np.testing.assert_allclose(lattice_offsets(raw.poses, TINY.map_lattice),  # the offsets the cache encoded at
                               lattice_offsets(world[group], TINY.map_lattice), atol=1e-9)
    np.testing.assert_allclose(cached.gt_boxes, raw.gt_boxes, atol=1e-9)
    np.testing.assert_array_equal(cached.gt_labels, raw.gt_labels)
    assert StageCache.build(tmp_path / "cache", frames, detector, tag={"test": 1}).manifest["frames"] == 2
    with pytest.raises(DatasetError, match="other frames or another backbone"):
        StageCache.build(tmp_path / "cache", frames, detector, tag={"test": 2})


def test_build_sample_rejects_bad_groups():
    frame = synthetic_frame(np.random.default_rng(7))
    for group in ([], [0, 0], [0, 5]):
        with pytest.raises(ValueError, match="group"):
            build_sample(frame, group, TINY)
    with pytest.raises(ValueError, match="rng"):
        build_sample(frame, [0], TINY, augmentation=Augmentation())


def test_sample_poses_are_centred_on_the_ego_in_world_axes():
    """The relative poses are the world's, the ego sits at the origin, and each member keeps its world heading
    (which an ``align_to_world`` preset turns its map by)."""
    frame = synthetic_frame(np.random.default_rng(8))
    sample = build_sample(frame, [1, 0], TINY)
    poses = [cav.pose for cav in frame.cavs.values()]
    np.testing.assert_allclose(relative(sample.poses[0], sample.poses[1]), relative(poses[1], poses[0]), atol=1e-12)
    assert np.all(np.abs(sample.poses[0][:2, 3]) <= TINY.map_lattice / 2 + 1e-12)  # a whole number of cells off
    assert abs(sample.poses[0][2, 3]) < 1e-12
    np.testing.assert_allclose(headings(sample.poses), headings(np.stack([poses[1], poses[0]])), atol=1e-12)
