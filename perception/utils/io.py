"""Files written whole or not at all: a reader (or a resumed export, or a resumed training run) sees the
complete file or none of it, never half of one. And YAML read within bounds: every YAML file the project reads
(detector presets, OPV2V frames) goes through :func:`read_yaml`, which refuses one over :data:`MAX_YAML_BYTES`
bytes, or whose nodes (aliases expanded) exceed :data:`MAX_YAML_NODES` or nest deeper than
:data:`MAX_YAML_DEPTH`, before any Python object is built, so that a few anchors and aliases cannot expand
into millions of values."""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import IO

import yaml

__all__ = ["TEMP_SUFFIX", "atomic_write", "remove_temporaries", "read_yaml", "MAX_YAML_BYTES", "MAX_YAML_NODES",
           "MAX_YAML_DEPTH"]

TEMP_SUFFIX = ".tmp"
# The C build of PyYAML's SafeLoader when present (same safe subset of YAML, ~10x faster).
_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
# An OPV2V yaml is a few kB with a few thousand nodes and a nesting depth of 4; a preset, a few dozen nodes.
MAX_YAML_BYTES = 16 << 20
MAX_YAML_NODES = 1_000_000
MAX_YAML_DEPTH = 32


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


def read_yaml(path: str | os.PathLike, error: type[ValueError] = ValueError) -> dict:
    """A yaml file that must hold a mapping, parsed with the safe loader; its size and its node graph (aliases
    expanded) are checked before any Python object is built. Every refusal is an ``error`` naming the file."""
    try:
        with open(path, "rb") as handle:
            size = os.fstat(handle.fileno()).st_size
            if size > MAX_YAML_BYTES:
                raise error(f"{path}: a yaml file of {size} bytes, more than the {MAX_YAML_BYTES} allowed")
            loader = _SAFE_LOADER(handle)
            try:
                node = loader.get_single_node()
                if node is not None:
                    _check_yaml_size(node, path, error)
                content = None if node is None else loader.construct_document(node)
            finally:
                loader.dispose()
    except FileNotFoundError:
        raise error(f"missing yaml file {path}") from None
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as failure:
        raise error(f"{path}: unreadable yaml ({type(failure).__name__}: {failure})") from failure
    if not isinstance(content, dict):
        raise error(f"{path}: expected a mapping at the top level, got {type(content).__name__}")
    return content


def _check_yaml_size(root: yaml.Node, path, error: type[ValueError]) -> None:
    """Refuse a composed yaml graph that expands (every alias as a copy of its anchor) to more than
    :data:`MAX_YAML_NODES` nodes, nests deeper than :data:`MAX_YAML_DEPTH` or refers to itself; each shared
    node is counted once, so the check takes time in the size of the file, not of the expansion."""
    expanded: dict[int, int] = {}
    active: set[int] = set()

    def size(node: yaml.Node, depth: int) -> int:
        if isinstance(node, yaml.ScalarNode):
            return 1
        if id(node) in expanded:
            return expanded[id(node)]
        if id(node) in active:
            raise error(f"{path}: a yaml alias refers to a node that contains it")
        if depth > MAX_YAML_DEPTH:
            raise error(f"{path}: yaml nested deeper than {MAX_YAML_DEPTH} levels")
        active.add(id(node))
        children = node.value if isinstance(node, yaml.SequenceNode) else [n for pair in node.value for n in pair]
        total = 1
        for child in children:
            total += size(child, depth + 1)
            if total > MAX_YAML_NODES:
                raise error(f"{path}: the yaml expands (aliases included) to more than {MAX_YAML_NODES} nodes")
        active.discard(id(node))
        expanded[id(node)] = total
        return total

    size(root, 0)
