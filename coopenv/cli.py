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
    export_parser = commands.add_parser("export", help="record highway-env episodes as OPV2V folders (resumable)")
    export_parser.add_argument("--scenario", default="intersection", help="highway-env scenario (default intersection)")
    export_parser.add_argument("--episodes", type=int, default=1, help="episodes to record (default 1)")
    export_parser.add_argument("--frames", type=int, default=100, help="frames per episode, 10 Hz (default 100)")
    export_parser.add_argument("--out", required=True, help="output folder; re-run the same command to resume")
    export_parser.add_argument("--seed", type=int, default=0, help="seed of the first episode; episode k uses seed + k")
    export_parser.add_argument("--cavs", type=int, default=4, help="vehicles carrying a LiDAR (default 4)")
    export_parser.add_argument("--lidar", type=int, default=32, choices=(16, 32, 64), help="LiDAR channels preset")
    export_parser.add_argument("--encoding", default="binary_compressed",
                               help="PCD encoding: binary_compressed (default), binary or ascii")
    args = parser.parse_args(argv)

    if args.command == "demo":
        if args.frames < 1:
            parser.error("--frames must be at least 1")
        start = time.perf_counter()
        print(demo(args.frames, args.seed))
        print(f"\n({time.perf_counter() - start:.1f} s)")
    elif args.command == "export":
        if args.episodes < 1 or args.frames < 1 or args.cavs < 1:
            parser.error("--episodes, --frames and --cavs must be at least 1")
        return run_export(args)
    return 0


def run_export(args: argparse.Namespace) -> int:
    """``coopenv export``: highway-env traffic with simulated LiDARs, written as OPV2V folders."""
    from coopenv.export import ExportError, episode_name, export
    from coopenv.lidar import PRESETS, LidarSimulator
    from coopenv.sources.highway import SCENARIOS, HighwaySource

    if args.scenario not in SCENARIOS:
        raise SystemExit(f"coopenv export: --scenario must be one of {', '.join(sorted(SCENARIOS))}")

    def make_source():
        return HighwaySource(scenario=args.scenario, n_cavs=args.cavs, seed=args.seed, episode_frames=args.frames,
                             lidar=LidarSimulator.preset(str(args.lidar)))

    start = time.perf_counter()
    preset = {"source": "coopenv.sources.highway.HighwaySource", "cavs": args.cavs, "frame_rate": 10,
              "lidar": {"preset": str(args.lidar), **PRESETS[str(args.lidar)]}}
    try:
        manifest = export(make_source, args.out, scenario=args.scenario, episodes=args.episodes, frames=args.frames,
                          seed=args.seed, preset=preset, encoding=args.encoding)
    except ExportError as error:
        raise SystemExit(f"coopenv export: {error}") from error
    names = {episode_name(args.scenario, args.seed + k) for k in range(args.episodes)}
    frames = sum(episode["frames"] for episode in manifest["episodes"] if episode["name"] in names)
    print(f"{args.episodes} episode(s), {frames} frames in {args.out} ({time.perf_counter() - start:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
