"""An episode as a video, so that a person can watch who asked whom for what:
``coopenv render-episode --policy where2comm --out episode.mp4`` (or ``.gif``).

Every frame is the environment's ``rgb_array`` render after a step (:mod:`coopenv.render`): the LiDAR, the ground
truth, each agent's detections, each link coloured by the level sent (dashed where it was lost or late) and the
step's mean reward. Written with imageio: MP4 through its ffmpeg plugin (imageio-ffmpeg), GIF through Pillow.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from perception.utils.io import atomic_write
from policies.compare import policy_actions

__all__ = ["VIDEO_SUFFIXES", "episode_frames", "write_video"]

VIDEO_SUFFIXES = (".mp4", ".gif")


def episode_frames(env, policy, seed: int) -> list[np.ndarray]:
    """The (H, W, 3) uint8 pictures of one episode of ``env`` (made with ``render_mode="rgb_array"``) from
    ``seed``, one after each step, with ``policy`` (``act(observation)``, ``(observation, action_space) ->
    action`` or ``act_all(env, observations)``) choosing every agent's request."""
    if getattr(env, "render_mode", None) != "rgb_array":
        raise ValueError("episode_frames needs an environment made with render_mode='rgb_array'")
    observations, _ = env.reset(seed=seed)
    frames = []
    while env.agents:
        observations, *_ = env.step(policy_actions(policy, env, observations))
        frames.append(env.render())
    return frames


def write_video(frames: list[np.ndarray], out: str | os.PathLike, fps: float = 10.0) -> Path:
    """Write ``frames`` to ``out`` (.mp4 or .gif) at ``fps`` frames a second, all at once: a bad path or a failed
    encoder leaves no half-written file."""
    out = Path(out)
    if out.suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(f"out must end in {' or '.join(VIDEO_SUFFIXES)}, got {str(out)!r}")
    if not frames:
        raise ValueError("write_video needs at least one frame")
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    import imageio.v3 as iio

    if out.suffix.lower() == ".gif":
        data = iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0)
    else:
        data = iio.imwrite("<bytes>", np.stack(frames), extension=".mp4", plugin="FFMPEG", fps=fps,
                           macro_block_size=1)
    atomic_write(out, lambda handle: handle.write(data))
    return out
