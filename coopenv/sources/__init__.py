"""Where frames come from: live highway-env traffic with a simulated LiDAR, or recorded datasets.

Every source follows :class:`FrameSource`: ``reset(seed)`` starts an episode and returns its first
:class:`~perception.scene.Frame`; ``step()`` returns the next one; ``remaining`` says how many frames are
left (``None`` when the episode has no fixed end). Stepping past the end raises ``RuntimeError``. The CAV ids
of a frame can only shrink within an episode (a CAV that leaves a replayed scene is gone).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from perception.scene import Frame

__all__ = ["FrameSource"]


@runtime_checkable
class FrameSource(Protocol):
    def reset(self, seed: int | None = None) -> Frame: ...

    def step(self) -> Frame: ...

    @property
    def remaining(self) -> int | None: ...
