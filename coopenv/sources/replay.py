"""Recorded frames served like live traffic: OPV2V folders, CODD snippets and ``coopenv export`` output.

:class:`ReplaySource` follows :class:`~coopenv.sources.base.EpisodicSource`. Its episodes are the dataset's
scenarios (OPV2V, the complete ones of exports) or snippets (CODD); ``reset(seed)`` picks one with a generator
seeded by ``seed`` (or the one asked for) and serves its frames in order. A CAV missing from a frame is gone for
the rest of the episode, even if the recording has it again later, so the CAV ids of an episode only shrink.

This module registers the ``replay`` source kind (:mod:`coopenv.sources.registry`): every scene with a
``data_dir``.
"""

from __future__ import annotations

import os

import numpy as np

from coopenv.sources.registry import FALLBACK, SceneRequest, register_source
from perception.datasets.recordings import open_recording
from perception.datasets.scene import Frame, Objects

__all__ = ["ReplaySource", "open_replay"]


def keep_cavs(frame: Frame, cav_ids) -> Frame:
    """``frame`` with only the CAVs in ``cav_ids`` (and their columns of ``num_points``); objects stay."""
    columns = [i for i, cav_id in enumerate(frame.cavs) if cav_id in cav_ids]
    if len(columns) == len(frame.cavs):
        return frame
    objects = frame.objects
    return Frame(frame.timestamp, {cav_id: cav for cav_id, cav in frame.cavs.items() if cav_id in cav_ids},
                 Objects(objects.boxes, objects.classes, objects.ids, objects.num_points[:, columns]))


class ReplaySource:
    """Frames of a recording (any that :func:`perception.datasets.recordings.open_recording` recognises), one
    episode at a time.

    ``episode`` (a name or an index into :attr:`episodes`) fixes the episode every ``reset`` serves;
    otherwise each ``reset(seed)`` draws one, reproducibly for a seed.
    """

    def __init__(self, path: str | os.PathLike, *, episode: str | int | None = None, seed: int | None = None):
        self.kind, self._reader, self._episodes = open_recording(path)
        self._fixed = None if episode is None else self._resolve(episode)
        self._rng = np.random.default_rng(seed)
        self._episode: str | None = None
        self._index = 0
        self._cavs: set[str] = set()

    @property
    def episodes(self) -> list[str]:
        return list(self._episodes)

    @property
    def episode(self) -> str | None:
        """The episode being served (None before the first reset)."""
        return self._episode

    @property
    def remaining(self) -> int:
        """Frames left after the current one (0 before the first reset)."""
        if self._episode is None:
            return 0
        return self._reader.episode_length(self._episode) - 1 - self._index

    def reset(self, seed: int | None = None, *, episode: str | int | None = None) -> Frame:
        """Start an episode (``episode`` if given, else the fixed one, else drawn) and return its first frame."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        if episode is not None:
            self._episode = self._resolve(episode)
        elif self._fixed is not None:
            self._episode = self._fixed
        else:
            self._episode = self._episodes[int(self._rng.integers(len(self._episodes)))]
        self._index = 0
        frame = self._reader.frame(self._episode, 0)
        self._cavs = set(frame.cavs)
        return frame

    def step(self) -> Frame:
        """The next frame of the episode; ``RuntimeError`` before a reset or past the end."""
        if self._episode is None:
            raise RuntimeError("ReplaySource.step() before reset()")
        if self.remaining <= 0:
            raise RuntimeError(f"episode {self._episode!r} has no frame after frame {self._index}; call reset()")
        self._index += 1
        frame = keep_cavs(self._reader.frame(self._episode, self._index), self._cavs)
        self._cavs = set(frame.cavs)
        return frame

    def _resolve(self, episode: str | int) -> str:
        if isinstance(episode, int | np.integer) and not isinstance(episode, bool):
            if not 0 <= episode < len(self._episodes):
                raise ValueError(f"episode index {episode} out of range for {len(self._episodes)} episodes")
            return self._episodes[int(episode)]
        if episode not in self._episodes:
            raise ValueError(f"no episode {episode!r}; episodes are {self._episodes}")
        return str(episode)


@register_source("replay", claims=lambda request: request.data_dir is not None, priority=FALLBACK)
def open_replay(request: SceneRequest):
    """The recording in ``request.data_dir``; its agents are the CAV ids of the first frame of every episode,
    in the order they are first met. A recording takes no ``source_options``."""
    if request.options:
        raise ValueError(f"source_options {sorted(request.options)} are not options of a recording; it takes none")
    data_dir = request.data_dir
    probe = ReplaySource(data_dir)
    agents: list[str] = []
    for episode in probe.episodes:
        for cav_id in probe.reset(episode=episode).cavs:
            if cav_id not in agents:
                agents.append(cav_id)
    return (lambda: ReplaySource(data_dir)), agents
