"""The ``coopenv`` command line."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

from perception.synthetic import DetectorProfile, evaluate_profile

DEMO_PROFILES = (
    DetectorProfile("occluded view", recall=(0.55, 0.25), position_noise=0.35, false_alarms=3.0),
    DetectorProfile("clear view", recall=(0.8, 0.5), position_noise=0.2, false_alarms=2.0),
    DetectorProfile("shared views", recall=(0.95, 0.8), position_noise=0.1, false_alarms=1.0),
)


def demo(frames: int, seed: int) -> str:
    """AP of simulated detectors of three quality levels on synthetic frames: the evaluation the
    environment will reward on, until the environment itself exists."""
    header = ("| detector | recall veh / ped | centre noise (m) | AP@0.3 veh | AP@0.5 veh | AP@0.7 veh "
              "| AP@0.7 veh, frame order | AP@0.1 ped |")
    lines = [f"Synthetic detections on {frames} frames (seed {seed}), AP in percent:", "", header,
             "|" + " --- |" * 8]
    for profile in DEMO_PROFILES:
        ap = evaluate_profile(profile, frames=frames, seed=seed)
        ap_frame = evaluate_profile(profile, frames=frames, seed=seed, sort="frame")
        lines.append(
            f"| {profile.name} | {profile.recall[0]:.2f} / {profile.recall[1]:.2f} "
            f"| {profile.position_noise} "
            f"| {100 * ap[0][0.3]:.1f} | {100 * ap[0][0.5]:.1f} | {100 * ap[0][0.7]:.1f} "
            f"| {100 * ap_frame[0][0.7]:.1f} | {100 * ap[1][0.1]:.1f} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="coopenv", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    demo_parser = commands.add_parser("demo", help="evaluate simulated detectors on synthetic frames")
    demo_parser.add_argument("--frames", type=int, default=300, help="frames per detector (default 300)")
    demo_parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    args = parser.parse_args(argv)

    if args.command == "demo":
        if args.frames < 1:
            parser.error("--frames must be at least 1")
        start = time.perf_counter()
        print(demo(args.frames, args.seed))
        print(f"\n({time.perf_counter() - start:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
