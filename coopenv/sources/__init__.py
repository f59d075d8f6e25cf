"""Where frames come from: live highway-env traffic with a simulated LiDAR, or recorded datasets.

- :mod:`coopenv.sources.base`: the interface every source follows (:class:`FrameSource`: ``reset(seed)``,
  ``step()``, ``remaining``; :class:`EpisodicSource` adds ``episodes`` and ``reset(seed, episode=...)``).
- :mod:`coopenv.sources.registry`: the kinds of source, each registered by its own module, and
  :func:`~coopenv.sources.registry.open_source`, which picks the kind for a scene.
- :mod:`coopenv.sources.highway` (live traffic; its road layouts, pedestrians, scenario table and LiDAR frame
  assembly in :mod:`~coopenv.sources.layouts`, :mod:`~coopenv.sources.pedestrians`,
  :mod:`~coopenv.sources.scenarios`, :mod:`~coopenv.sources.drivers` and
  :mod:`~coopenv.sources.frame_assembly`) and :mod:`coopenv.sources.replay` (recordings).

This package only re-exports; the modules inside it import from the module that defines a name.
"""

from coopenv.sources.base import EpisodicSource, FrameSource
from coopenv.sources.registry import open_source, register_source

__all__ = ["FrameSource", "EpisodicSource", "open_source", "register_source"]
