"""Files written whole or not at all: a reader (or a resumed export, or a resumed training run) sees the
complete file or none of it, never half of one."""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import IO

__all__ = ["TEMP_SUFFIX", "atomic_write", "remove_temporaries"]

TEMP_SUFFIX = ".tmp"


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> Path:
    """Write a file through ``write(binary_file)`` into a temp file of the same folder, then rename it
    over ``path``: a reader (or a resumed export) sees the whole file or none of it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}{TEMP_SUFFIX}")
    try:
        # os.open with mode 0o666 honours the umask, unlike tempfile's private 0o600 files.
        with os.fdopen(os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), "wb") as handle:
            write(handle)
        os.replace(temp, path)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    return path


def remove_temporaries(folder: str | os.PathLike) -> int:
    """Delete the temp files :func:`atomic_write` leaves behind when a process is killed mid-write, in
    ``folder`` and below; returns how many were removed."""
    removed = 0
    for temp in Path(folder).rglob(f".*{TEMP_SUFFIX}"):
        if temp.is_file():
            temp.unlink()
            removed += 1
    return removed
