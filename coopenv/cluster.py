"""Ray for the commands that scale out (``coopenv export --ray``, ``coopenv train-policy --engine rllib``): started on
this machine, or joined on a running cluster (``address``, as ``ray start --head`` prints it). Ray is optional:
without it, an error names the extra that installs it.

    with ray_session(None) as ray:      # ray.init() here; ray.shutdown() after
        ray.get([task.remote(k) for k in range(4)])
"""

from __future__ import annotations

import importlib
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType

__all__ = ["RayMissing", "RayAddressError", "CONNECT_TIMEOUT", "require_ray", "check_address", "ray_session"]

CONNECT_TIMEOUT = 3.0  # seconds the probe of a cluster's address waits; ray.init itself waits minutes
_CLIENT_SCHEME = "ray://"
_NAMED = ("auto", "local")  # addresses ray.init resolves itself: the local cluster's, a new local one


class RayMissing(ImportError):
    """Ray (or RLlib) is not installed; the message says which extra installs it."""


class RayAddressError(ValueError):
    """A Ray cluster address is not HOST:PORT, or nothing answers there; the message names the address."""


def require_ray(what: str, extra: str = "ray", module: str = "ray") -> ModuleType:
    """``module`` (``ray`` or one of its parts, e.g. ``ray.rllib``), or ``RayMissing`` saying that ``what`` needs
    ``pip install 'coopenv[extra]'``."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise RayMissing(f"{what} needs {module}: pip install 'coopenv[{extra}]'") from None


def check_address(address: str | None, timeout: float = CONNECT_TIMEOUT) -> None:
    """Check that ``address`` (``HOST:PORT`` or ``ray://HOST:PORT``; None, ``auto`` and ``local`` pass as they are)
    parses and that something accepts a TCP connection there within ``timeout`` seconds, because ``ray.init``
    waits minutes on an address nobody answers at. ``RayAddressError`` naming the address otherwise."""
    if address is None or address in _NAMED:
        return
    if not isinstance(address, str):
        raise RayAddressError(f"Ray address {address!r} must be a string HOST:PORT")
    host, _, port = address.removeprefix(_CLIENT_SCHEME).rpartition(":")
    host = host.removeprefix("[").removesuffix("]")  # [::1]:6379
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise RayAddressError(f"Ray address {address!r} is not HOST:PORT (as `ray start --head` prints it, e.g. "
                              "10.0.0.5:6379, or ray://HOST:PORT for Ray Client)")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as error:
        raise RayAddressError(f"no Ray cluster answers at address {address!r} within {timeout:g} s "
                              f"({type(error).__name__}: {error}); is `ray start --head` running there?") from None


@contextmanager
def ray_session(address: str | None, what: str = "Ray", extra: str = "ray") -> Iterator[ModuleType]:
    """Ray connected for the block: to the cluster at ``address``, or started on this machine (None). A session
    already open (an outer command's, a test's) is used as it is and left open. The address is checked first
    (:func:`check_address`), so that a wrong one fails in seconds rather than minutes."""
    ray = require_ray(what, extra)
    if ray.is_initialized():
        yield ray
        return
    check_address(address)
    ray.init(address=address)
    try:
        yield ray
    finally:
        ray.shutdown()
