"""Ship a trained checkpoint as a named detector of ``perception/weights/`` (see :mod:`perception.models.pretrained`):
float16 weights, the manifest entry with its sha256, and its AP on the fixed slice of coop-synth.

    python -m perception.training.pack --checkpoint runs/train/sada/best.pt --name lite-sada --slice DIR
    python -m perception.training.pack --checkpoint runs/train/none/best.pt --name lite-late --fusion late
    python -m perception.training.pack --rescore --slice DIR --slice-export "export ..." --slice-frames 4:16
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

import torch

from perception.datasets.samples import open_frames
from perception.evaluation.evaluate import evaluate
from perception.models.checkpoint import write_checkpoint
from perception.models.detector import CooperativeDetector
from perception.models.modes import EGO_ONLY_MODES
from perception.models.pretrained import PRETRAINED_DIR, read_manifest, sha256, write_manifest

__all__ = ["pack", "slice_ap", "rescore", "main"]


def _half(state: dict) -> dict:
    return {k: v.half() if v.is_floating_point() else v for k, v in state.items()}


def pack(checkpoint: str | os.PathLike, name: str, fusion: str | None = None, slice_dir: str | None = None,
         slice_export: Sequence[str] | None = None, slice_frames: tuple[int, int] | None = None,
         directory: Path = PRETRAINED_DIR, notes: dict | None = None) -> dict:
    """Store ``checkpoint`` as the shipped detector ``name`` (float16), optionally under another single-vehicle
    ``fusion`` mode (``late`` from a ``none`` network: the same weights), with its AP on the frames
    ``slice_frames`` (start, stop) of ``slice_dir``, whose ``coopenv export`` arguments ``slice_export`` are
    recorded; updates the manifest. Returns the entry."""
    source = CooperativeDetector.load(checkpoint)
    if fusion is not None and fusion != source.fusion_name:
        if {fusion, source.fusion_name} - set(EGO_ONLY_MODES):
            raise ValueError(f"only none and late share weights; cannot ship a {source.fusion_name!r} network "
                             f"as {fusion!r}")
        renamed = CooperativeDetector(source.config, fusion, **source.fusion_options)
        renamed.load_state_dict(source.state_dict())
        source = renamed
    payload = {**source.describe(), "state_dict": _half(source.state_dict()), "extra": {"name": name}}
    directory.mkdir(parents=True, exist_ok=True)
    target = directory / f"{name}.pt"
    write_checkpoint(target, payload)
    restored = CooperativeDetector.load(target).eval()
    entry = {"file": target.name, "sha256": sha256(target), "bytes": target.stat().st_size,
             "fusion": restored.fusion_name, "fusion_options": dict(restored.fusion_options),
             "preset": restored.config.name, "parameters": restored.num_parameters(), **(notes or {})}
    manifest = read_manifest(directory)
    if slice_dir is not None:
        entry["slice_ap"] = slice_ap(restored, slice_dir, slice_frames)
        if slice_export is not None:
            manifest["slice"] = {"export": list(slice_export), "frames": list(slice_frames or (None, None))}
    manifest["models"][name] = entry
    write_manifest(manifest, directory)
    return entry


def slice_ap(detector: CooperativeDetector, slice_dir: str | os.PathLike,
             slice_frames: tuple[int, int] | None = None) -> dict:
    """``detector``'s AP on the frames ``slice_frames`` of ``slice_dir``, on one thread (as the test reproduces
    it)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return evaluate(detector.eval(), open_frames(slice_dir, slice_frames), by_cavs=False, progress=False)["ap"]
    finally:
        torch.set_num_threads(threads)


def rescore(slice_dir: str | os.PathLike, slice_export: Sequence[str], slice_frames: tuple[int, int] | None,
            directory: Path = PRETRAINED_DIR) -> dict:
    """Record every shipped detector's AP on a new fixed slice (its weights untouched) and the slice's export
    arguments and window; the manifest is written once, after all of them. Returns {name: slice AP}."""
    manifest = read_manifest(directory)
    scores = {name: slice_ap(CooperativeDetector.load(directory / entry["file"]), slice_dir, slice_frames)
              for name, entry in manifest["models"].items()}
    for name, ap in scores.items():
        manifest["models"][name]["slice_ap"] = ap
    manifest["slice"] = {"export": list(slice_export), "frames": list(slice_frames or (None, None))}
    write_manifest(manifest, directory)
    return scores


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m perception.training.pack", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", help="the checkpoint to ship (with --name)")
    parser.add_argument("--name", help="e.g. lite-sada")
    parser.add_argument("--rescore", action="store_true",
                        help="record every shipped detector's AP on a new --slice (with --slice-export and "
                        "--slice-frames), weights untouched")
    parser.add_argument("--fusion", help="ship a none network as late (same weights)")
    parser.add_argument("--slice", help="folder of the fixed slice to record the AP on")
    parser.add_argument("--slice-export", help="the coopenv export arguments of the slice, as one string")
    parser.add_argument("--slice-frames", help="START:STOP, the frames of the slice that are scored")
    parser.add_argument("--notes", type=json.loads, help="JSON object stored with the entry")
    args = parser.parse_args(argv)
    window = None
    if args.slice_frames:
        start, _, stop = args.slice_frames.partition(":")
        window = (int(start), int(stop))
    if args.rescore:
        if not (args.slice and args.slice_export) or args.checkpoint or args.name:
            parser.error("--rescore takes --slice and --slice-export (and --slice-frames), not --checkpoint or --name")
        print(json.dumps(rescore(args.slice, shlex.split(args.slice_export), window), indent=2))
        return 0
    if not (args.checkpoint and args.name):
        parser.error("give --checkpoint and --name (or --rescore)")
    entry = pack(args.checkpoint, args.name, args.fusion, args.slice,
                 shlex.split(args.slice_export) if args.slice_export else None, window, notes=args.notes)
    print(json.dumps(entry, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
