"""Shipped detector weights: ``CooperativeDetector.from_pretrained("lite-sada")`` and the like.

The checkpoints live in ``perception/weights/`` as package data, with ``manifest.json`` giving each
name's file, sha256 checksum, model, and the AP it scores on a small fixed slice of coop-synth (the
``coopenv export`` arguments that regenerate the slice are stored too, so that tests can check that every
shipped detector still reproduces it). Weights are stored in float16 and restored to float32 on load; the
recorded AP is that of the restored detector. Every load verifies the checksum first.

    python -m perception.pretrained pack --checkpoint runs/train/sada/best.pt --name lite-sada --slice DIR
    python -m perception.pretrained pack --checkpoint runs/train/none/best.pt --name lite-late --fusion late
    python -m perception.pretrained verify
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import sys
from collections.abc import Sequence
from importlib import resources
from pathlib import Path

import torch

from perception.io import atomic_write

__all__ = ["pretrained_names", "load_pretrained", "pretrained_info", "sha256", "verify_file", "pack", "PRETRAINED_DIR",
           "ChecksumError"]

PRETRAINED_DIR = Path(str(resources.files("perception"))) / "weights"
MANIFEST = "manifest.json"
MANIFEST_FORMAT = "coopenv-pretrained/1"


class ChecksumError(ValueError):
    """A shipped checkpoint's bytes do not match the checksum its manifest records."""


def _manifest(directory: Path = PRETRAINED_DIR) -> dict:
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
    return sorted(_manifest()["models"])


def pretrained_info(name: str) -> dict:
    """The manifest entry of a shipped detector (file, checksum, model, recorded AP)."""
    models = _manifest()["models"]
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


def load_pretrained(name: str, device: str | None = None):
    """The shipped detector ``name`` in eval mode, float32, its checksum verified."""
    from perception.detector import CooperativeDetector

    info = pretrained_info(name)
    if Path(info["file"]).name != info["file"]:
        raise ValueError(f"{PRETRAINED_DIR / MANIFEST}: file {info['file']!r} of {name!r} is not a plain file name")
    path = verify_file(PRETRAINED_DIR / info["file"], info["sha256"])
    return CooperativeDetector.load(path, device=device).eval()


def _half(state: dict) -> dict:
    return {k: v.half() if v.is_floating_point() else v for k, v in state.items()}


def pack(checkpoint: str | os.PathLike, name: str, fusion: str | None = None, slice_dir: str | None = None,
         slice_export: Sequence[str] | None = None, slice_frames: tuple[int, int] | None = None,
         directory: Path = PRETRAINED_DIR, notes: dict | None = None) -> dict:
    """Store ``checkpoint`` as the shipped detector ``name`` (float16), optionally under another single-vehicle
    ``fusion`` mode (``late`` from a ``none`` network: the same weights), with its AP on the frames
    ``slice_frames`` (start, stop) of ``slice_dir``, whose ``coopenv export`` arguments ``slice_export`` are
    recorded; updates the manifest. Returns the entry."""
    from perception.detector import CooperativeDetector
    from perception.evaluate import evaluate
    from perception.samples import open_frames
    from perception.structures import SINGLE_VEHICLE_MODES

    source = CooperativeDetector.load(checkpoint)
    if fusion is not None and fusion != source.fusion_name:
        if {fusion, source.fusion_name} - set(SINGLE_VEHICLE_MODES[:2]):
            raise ValueError(f"only none and late share weights; cannot ship a {source.fusion_name!r} network "
                             f"as {fusion!r}")
        renamed = CooperativeDetector(source.config, fusion, **source.fusion_options)
        renamed.load_state_dict(source.state_dict())
        source = renamed
    payload = {**source.describe(), "state_dict": _half(source.state_dict()), "extra": {"name": name}}
    directory.mkdir(parents=True, exist_ok=True)
    target = directory / f"{name}.pt"
    atomic_write(target, lambda handle: torch.save(payload, handle))
    restored = CooperativeDetector.load(target).eval()
    entry = {"file": target.name, "sha256": sha256(target), "bytes": target.stat().st_size,
             "fusion": restored.fusion_name, "fusion_options": dict(restored.fusion_options),
             "preset": restored.config.name, "parameters": restored.num_parameters(), **(notes or {})}
    manifest = _manifest(directory)
    if slice_dir is not None:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            result = evaluate(restored, open_frames(slice_dir, slice_frames), by_cavs=False, progress=False)
        finally:
            torch.set_num_threads(threads)
        entry["slice_ap"] = result["ap"]
        if slice_export is not None:
            manifest["slice"] = {"export": list(slice_export), "frames": list(slice_frames or (None, None))}
    manifest["models"][name] = entry
    text = (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode()
    atomic_write(directory / MANIFEST, lambda handle: handle.write(text))
    return entry


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m perception.pretrained", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    pack_parser = commands.add_parser("pack", help="ship a checkpoint (float16) under a name")
    pack_parser.add_argument("--checkpoint", required=True)
    pack_parser.add_argument("--name", required=True, help="e.g. lite-sada")
    pack_parser.add_argument("--fusion", help="ship a none network as late (same weights)")
    pack_parser.add_argument("--slice", help="folder of the fixed slice to record the AP on")
    pack_parser.add_argument("--slice-export", help="the coopenv export arguments of the slice, as one string")
    pack_parser.add_argument("--slice-frames", help="START:STOP, the frames of the slice that are scored")
    pack_parser.add_argument("--notes", type=json.loads, help="JSON object stored with the entry")
    commands.add_parser("verify", help="check every shipped checkpoint against its checksum")
    args = parser.parse_args(argv)
    if args.command == "pack":
        window = None
        if args.slice_frames:
            start, _, stop = args.slice_frames.partition(":")
            window = (int(start), int(stop))
        entry = pack(args.checkpoint, args.name, args.fusion, args.slice,
                     shlex.split(args.slice_export) if args.slice_export else None, window, notes=args.notes)
        print(json.dumps(entry, indent=2))
    else:
        total = 0
        for name in pretrained_names():
            info = pretrained_info(name)
            verify_file(PRETRAINED_DIR / info["file"], info["sha256"])
            total += info["bytes"]
            print(f"{name}: ok ({info['bytes'] / 1e6:.2f} MB)")
        print(f"{len(pretrained_names())} shipped detectors, {total / 1e6:.2f} MB in all")
    return 0


if __name__ == "__main__":
    sys.exit(main())
