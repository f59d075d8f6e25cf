"""What every frame source provides (see :mod:`coopenv.sources.registry` for how one is chosen).

A source serves episodes of :class:`~perception.datasets.scene.Frame`\\ s, one frame at a time:

- ``reset(seed=None) -> Frame`` starts an episode and returns its first frame. ``seed`` makes the episode
  reproducible (the same seed gives the same frames, bit for bit); ``None`` moves on to the source's next
  episode.
- ``step() -> Frame`` returns the next frame of the episode. It raises ``RuntimeError`` before the first
  ``reset`` and once the episode has ended.
- ``remaining`` is the number of frames left after the current one (0 before the first reset), or ``None``
  when the episode has no fixed end.

The CAV ids of the frames of one episode can only shrink (a CAV that leaves a replayed scene is gone).

A source whose episodes have names (a recording) is an :class:`EpisodicSource`: it also lists them in
``episodes`` and takes ``reset(seed, episode=name_or_index)`` to serve one of them.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from perception.datasets.scene import Frame

__all__ = ["FrameSource", "EpisodicSource"]


@runtime_checkable
class FrameSource(Protocol):
    """A source of frames, episode by episode (see the module's description)."""

    def reset(self, seed: int | None = None) -> Frame: ...

    def step(self) -> Frame: ...

    @property
    def remaining(self) -> int | None: ...


@runtime_checkable
class EpisodicSource(FrameSource, Protocol):
    """A :class:`FrameSource` with named episodes, any of which ``reset`` can serve."""

    @property
    def episodes(self) -> list[str]: ...

    def reset(self, seed: int | None = None, *, episode: str | int | None = None) -> Frame: ...
