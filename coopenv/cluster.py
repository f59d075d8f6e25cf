"""Ray for the commands that scale out (``coopenv export --ray``, ``coopenv train-policy --engine rllib``): started on
this machine, or joined on a running cluster (``address``, as ``ray start --head`` prints it). Ray is optional:
without it, an error names the extra that installs it.

    with ray_session(None) as ray:      # ray.init() here; ray.shutdown() after
        ray.get([task.remote(k) for k in range(4)])
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType

__all__ = ["RayMissing", "require_ray", "ray_session"]


class RayMissing(ImportError):
    """Ray (or RLlib) is not installed; the message says which extra installs it."""


def require_ray(what: str, extra: str = "ray", module: str = "ray") -> ModuleType:
    """``module`` (``ray`` or one of its parts, e.g. ``ray.rllib``), or ``RayMissing`` saying that ``what`` needs
    ``pip install 'coopenv[extra]'``."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise RayMissing(f"{what} needs {module}: pip install 'coopenv[{extra}]'") from None


@contextmanager
def ray_session(address: str | None, what: str = "Ray", extra: str = "ray") -> Iterator[ModuleType]:
    """Ray connected for the block: to the cluster at ``address``, or started on this machine (None). A session
    already open (an outer command's, a test's) is used as it is and left open."""
    ray = require_ray(what, extra)
    if ray.is_initialized():
        yield ray
        return
    ray.init(address=address)
    try:
        yield ray
    finally:
        ray.shutdown()
