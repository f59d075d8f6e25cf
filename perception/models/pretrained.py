"""Shipped detector weights: the manifest, the names, and the verified file of each
(``CooperativeDetector.from_pretrained("lite-sada")`` loads one; :mod:`perception.training.pack` ships one).

The checkpoints live in ``perception/weights/`` as package data, with ``manifest.json`` giving each
name's file, sha256 checksum, model, and the AP it scores on a small fixed slice of coop-synth (the
``coopenv export`` arguments that regenerate the slice are stored too, so that tests can check that every
shipped detector still reproduces it). Weights are stored in float16 and restored to float32 on load; the
recorded AP is that of the restored detector. Every load verifies the checksum first. This module knows
nothing of the detector.

    python -m perception.models.pretrained verify
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from collections.abc import Sequence
from importlib import resources
from pathlib import Path

from perception.utils.io import atomic_write

__all__ = ["pretrained_names", "pretrained_info", "pretrained_path", "sha256", "verify_file", "verify_all",
           "read_manifest", "write_manifest", "PRETRAINED_DIR", "MANIFEST", "ChecksumError"]

PRETRAINED_DIR = Path(str(resources.files("perception"))) / "weights"
MANIFEST = "manifest.json"
MANIFEST_FORMAT = "coopenv-pretrained/1"


class ChecksumError(ValueError):
    """A shipped checkpoint's bytes do not match the checksum its manifest records."""


def read_manifest(directory: Path = PRETRAINED_DIR) -> dict:
    """The manifest of the shipped detectors in ``directory`` (an empty one if there is none)."""
    path = directory / MANIFEST
    if not path.is_file():
        return {"format": MANIFEST_FORMAT, "models": {}}
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise ValueError(f"{path}: unreadable manifest of shipped detectors ({error})") from error
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
        raise ValueError(f"{path}: not a manifest of shipped detectors (format {MANIFEST_FORMAT!r} expected)")
    return manifest


def pretrained_names() -> list[str]:
    """Names of the shipped detectors, e.g. ``lite-sada``."""
    return sorted(read_manifest()["models"])


def pretrained_info(name: str) -> dict:
    """The manifest entry of a shipped detector (file, checksum, model, recorded AP)."""
    models = read_manifest()["models"]
    if name not in models:
        raise ValueError(f"no shipped detector {name!r}; shipped: {', '.join(sorted(models)) or 'none'}")
    return models[name]


def sha256(path: str | os.PathLike) -> str:
    """The hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def verify_file(path: str | os.PathLike, expected: str) -> Path:
    """``path``, after checking that its sha256 is ``expected``; :class:`ChecksumError` otherwise."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing shipped checkpoint {path}")
    actual = sha256(path)
    if actual != expected:
        raise ChecksumError(f"{path}: sha256 {actual} differs from the recorded {expected}; the file is corrupt or "
                            "was changed without updating the manifest")
    return path


def pretrained_path(name: str) -> Path:
    """The file of the shipped detector ``name``, its checksum verified (``ValueError`` for an unknown name,
    :class:`ChecksumError` for a changed file, ``FileNotFoundError`` for a missing one)."""
    info = pretrained_info(name)
    if Path(info["file"]).name != info["file"]:
        raise ValueError(f"{PRETRAINED_DIR / MANIFEST}: file {info['file']!r} of {name!r} is not a plain file name")
    return verify_file(PRETRAINED_DIR / info["file"], info["sha256"])


def write_manifest(manifest: dict, directory: Path = PRETRAINED_DIR) -> None:
    """Write ``manifest`` as ``directory``'s manifest, atomically."""
    text = (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode()
    atomic_write(directory / MANIFEST, lambda handle: handle.write(text))


def verify_all() -> int:
    """Check every shipped checkpoint against its checksum, printing one line each; returns the total bytes."""
    total = 0
    for name in pretrained_names():
        info = pretrained_info(name)
        verify_file(PRETRAINED_DIR / info["file"], info["sha256"])
        total += info["bytes"]
        print(f"{name}: ok ({info['bytes'] / 1e6:.2f} MB)")
    print(f"{len(pretrained_names())} shipped detectors, {total / 1e6:.2f} MB in all")
    return total


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m perception.models.pretrained",
                                     description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("verify", help="check every shipped checkpoint against its checksum")
    parser.parse_args(argv)
    verify_all()
    return 0


if __name__ == "__main__":
    sys.exit(main())
