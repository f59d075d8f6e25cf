"""Latency in training and evaluation: the frame a late message carries (the environment's rule), a stage
cache's delayed partners, and evaluation's delayed clouds."""

import numpy as np
import pytest
import torch

from perception.datasets.common import DatasetError
from perception.datasets.latency import delay_pair, delayed_frame
from perception.datasets.samples import CachedStageDataset, StageCache, fixed_group, group_poses, open_frames
from perception.datasets.scene import Frame
from perception.evaluation.evaluate import _delayed_members
from perception.models.detector import CooperativeDetector
from perception.training.train import TrainSettings
from perception.utils.geometry import pose_matrix
from tests.perception.test_samples import TINY, synthetic_frame, write_recording

STAMPS = [0.0, 0.1, 0.2, 0.3]


@pytest.mark.parametrize(("delay", "first", "absent", "expected"), [
    (0.0, 0, (), 3),       # no latency: the current frame
    (0.05, 0, (), 2),      # less than a frame: the previous one
    (0.1, 0, (), 2),       # exactly a frame (within the rounding guard)
    (0.13, 0, (), 1),      # more than a frame: two back
    (1.0, 0, (), 0),       # older than the episode: its first frame
    (1.0, 2, (), 2),       # ... or the oldest frame still held
    (0.13, 0, (1,), 0),    # the sender was not there then: the latest earlier frame that has it
    (0.05, 0, (2, 1, 0), 3),  # never there before: its current data
])
def test_delayed_frame_is_the_latest_frame_old_enough(delay, first, absent, expected):
    assert delayed_frame(STAMPS.__getitem__, first, 3, delay, lambda j: j not in absent) == expected


@pytest.mark.parametrize("bad", [(5, 1), (-1, 2), (float("nan"), 1), (1,), "ab"])
def test_delay_pair_names_the_argument(bad):
    with pytest.raises(ValueError, match="delay_ms"):
        delay_pair(bad)


def _moving_episode(tmp_path, n=3):
    """``n`` frames 0.1 s apart whose three CAVs drive 2 m along x per frame (the same ids throughout)."""
    frames = []
    for t in range(n):
        rng = np.random.default_rng(11)  # the same scene, moved
        poses = [pose_matrix(-6 + 2 * t, 0, 1.9), pose_matrix(4 + 2 * t, 3, 1.9), pose_matrix(0 + 2 * t, -5, 1.9)]
        frames.append(synthetic_frame(rng, timestamp=t / 10, cav_poses=poses))
    return open_frames(write_recording(tmp_path / "rec", frames))


def test_a_delayed_cached_partner_is_its_map_and_pose_of_the_frame_it_was_sent_in(tmp_path):
    frames = _moving_episode(tmp_path)
    torch.manual_seed(0)
    cache = StageCache.build(tmp_path / "cache", frames, CooperativeDetector(TINY, "none").eval(), tag={"t": 1},
                             progress=False)
    assert cache.has_timing and [cache.episode_start(i) for i in range(3)] == [0, 0, 0]
    exact = CachedStageDataset(cache, TINY, train=False)
    late = CachedStageDataset(cache, TINY, train=False, delay_ms=(120, 120))  # two frames back at 10 Hz
    for index in (2, 1, 0):  # frame 2 -> 0; frame 1 -> 0 (the episode's first); 0 -> 0 (its current data)
        now, then = exact[index], late[index]
        np.testing.assert_array_equal(then.stages[0][0], now.stages[0][0])  # the ego's own map is current
        np.testing.assert_array_equal(then.gt_boxes, now.gt_boxes)  # and so is its ground truth
        group = fixed_group(cache.layout(index), TINY.max_cav, TINY.communication_range)
        assert len(group) == 3
        world = np.stack([c.pose for c in frames[index].cavs.values()])[group]
        world[1:] = np.stack([c.pose for c in frames[0].cavs.values()])[group[1:]]
        np.testing.assert_allclose(then.poses, group_poses(world, TINY.map_lattice), atol=1e-9)
        for stage_late, stage_old in zip(then.stages, cache.maps(0, group), strict=True):
            np.testing.assert_array_equal(stage_late[1:], stage_old[1:])
    assert not np.allclose(late[2].poses, exact[2].poses)  # the test would see a delay that did nothing
    shifted = CachedStageDataset(cache, TINY, train=True, seed=3, delay_ms=(10, 130))
    plain = CachedStageDataset(cache, TINY, train=True, seed=3)
    for index in range(3):  # its own random stream: the same groups and ground truth drawn
        np.testing.assert_array_equal(shifted[index].gt_boxes, plain[index].gt_boxes)
        assert len(shifted[index].poses) == len(plain[index].poses)


def test_a_cache_without_timestamps_and_live_training_refuse_a_delay(tmp_path):
    frames = _moving_episode(tmp_path, n=2)
    cache = StageCache.build(tmp_path / "cache", frames, CooperativeDetector(TINY, "none").eval(), tag={"t": 1},
                             progress=False)
    layout = dict(np.load(cache.folder / "layout.npz"))
    del layout["timestamps"], layout["episode_starts"]
    np.savez(cache.folder / "layout.npz", **layout)
    with pytest.raises(DatasetError, match="no timestamps"):
        CachedStageDataset(StageCache(cache.folder), TINY, delay_ms=(10, 130))
    CachedStageDataset(StageCache(cache.folder), TINY)  # without a delay it still serves
    with pytest.raises(ValueError, match="delay_ms .* needs cache"):
        TrainSettings(data="d", out="o", fusion="max", delay_ms=[10, 130])


def test_evaluation_delays_each_partner_cloud_and_pose_not_the_ego(tmp_path):
    frames = _moving_episode(tmp_path)
    clouds, poses = _delayed_members(frames, 2, frames[2], [0, 2, 1], (110, 110), seed=0)
    now, before = frames[2].cavs, frames[0].cavs
    ids = list(now)
    np.testing.assert_array_equal(clouds[0], now[ids[0]].points)
    np.testing.assert_array_equal(poses[0], now[ids[0]].pose)
    for got_cloud, got_pose, k in zip(clouds[1:], poses[1:], (2, 1), strict=True):
        np.testing.assert_array_equal(got_cloud, before[ids[k]].points)
        np.testing.assert_array_equal(got_pose, before[ids[k]].pose)
    clouds, _ = _delayed_members(frames, 2, frames[2], [0, 1], (50, 50), seed=0)
    np.testing.assert_array_equal(clouds[1], frames[1].cavs[ids[1]].points)


def test_cav_identity_follows_ids_not_columns(tmp_path):
    """A partner found by its id in the earlier frame, even when the CAVs are listed in another order there."""
    rng = np.random.default_rng(2)
    first = synthetic_frame(rng, timestamp=0.0)
    second = synthetic_frame(np.random.default_rng(3), timestamp=0.1)
    reordered = Frame(0.0, {k: first.cavs[k] for k in reversed(list(first.cavs))}, first.objects)
    frames = open_frames(write_recording(tmp_path / "rec", [reordered, second]))
    clouds, poses = _delayed_members(frames, 1, frames[1], [0, 1], (100, 100), seed=0)
    cav = list(frames[1].cavs)[1]
    np.testing.assert_array_equal(clouds[1], frames[0].cavs[cav].points)
    np.testing.assert_array_equal(poses[1], frames[0].cavs[cav].pose)
