"""Episodes as video (policies.video)."""

import numpy as np
import pytest

import coopenv
from coopenv.lidar import LidarSimulator
from policies.video import episode_frames, write_video


def test_a_gif_holds_every_frame_in_order(tmp_path):
    import imageio.v3 as iio

    frames = [np.full((32, 48, 3), 40 * k, np.uint8) for k in range(5)]
    path = write_video(frames, tmp_path / "f.gif", fps=5)
    back = list(iio.imiter(path))
    assert len(back) == 5 and back[0].shape[:2] == (32, 48)
    assert [int(b[..., :3].mean()) for b in back] == [40 * k for k in range(5)]


def test_bad_videos_are_refused_and_nothing_is_written(tmp_path):
    frame = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="out must end in"):
        write_video([frame], tmp_path / "f.avi")
    with pytest.raises(ValueError, match="at least one frame"):
        write_video([], tmp_path / "f.gif")
    with pytest.raises(ValueError, match="fps"):
        write_video([frame], tmp_path / "f.gif", fps=0)
    assert not list(tmp_path.iterdir())


def test_episode_frames_needs_an_rgb_array_environment():
    env = coopenv.parallel_env(detector="oracle", lidar=LidarSimulator(8, 256), max_cycles=2)
    with pytest.raises(ValueError, match="rgb_array"):
        episode_frames(env, lambda observation, space: space.sample(), seed=0)
