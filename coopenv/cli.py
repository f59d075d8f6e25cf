"""The scene commands of the ``coopenv`` command line (the command itself is :mod:`policies.cli`, which adds
the demo, training and evaluation): ``export`` records live scenes as OPV2V folders, ``coop-synth``
regenerates the benchmark the shipped detectors were trained on. This module only parses: the bodies are
:func:`coopenv.export.export_scenes` and :func:`coopenv.coop_synth.generate`."""

from __future__ import annotations

import argparse
import json

__all__ = ["add_commands", "run", "run_export", "export_arguments"]


def add_commands(commands) -> None:
    """Add ``export`` and ``coop-synth`` to an argparse subparsers object."""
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
    export_parser.add_argument("--frame-rate", type=int, default=10, help="frames per second (default 10)")
    export_parser.add_argument("--substeps", type=int, default=1,
                               help="simulation steps per frame (default 1); e.g. --frame-rate 2 --substeps 5 "
                                    "keeps highway-env at 10 Hz and records every fifth step")
    export_parser.add_argument("--pedestrians", type=int, help="pedestrians (default: the scenario's)")
    export_parser.add_argument("--env-config", type=json.loads, default=None,
                               help='JSON merged into highway-env\'s config, e.g. \'{"vehicles_density": 2}\'')
    synth_parser = commands.add_parser("coop-synth", help="generate the coop-synth benchmark (resumable)")
    synth_parser.add_argument("--out", required=True, help="benchmark folder; re-run the same command to resume")
    synth_parser.add_argument("--splits", nargs="*", help="splits to generate (default all)")
    for command in (export_parser, synth_parser):
        command.add_argument("--ray", action="store_true",
                             help="episodes as Ray tasks, in parallel (needs coopenv[ray]); the same files")
        command.add_argument("--address", default=None,
                             help="with --ray: a running Ray cluster (HOST:PORT of `ray start --head`; default: "
                                  "Ray on this machine); --out must then be on a file system every node sees")


def run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """Run ``export`` or ``coop-synth`` from parsed arguments."""
    if args.address is not None and not args.ray:
        parser.error("--address is the Ray cluster to run on: it needs --ray")
    if args.command == "export":
        if args.episodes < 1 or args.frames < 1 or args.cavs < 1 or args.frame_rate < 1 or args.substeps < 1:
            parser.error("--episodes, --frames, --cavs, --frame-rate and --substeps must be at least 1")
        if args.env_config is not None and not isinstance(args.env_config, dict):
            parser.error("--env-config must be a JSON object")
        return run_export(args)
    if args.command == "coop-synth":
        from coopenv.coop_synth import SPLITS, generate

        unknown = sorted(set(args.splits or ()) - set(SPLITS))
        if unknown:
            parser.error(f"unknown splits {unknown}; coop-synth has {', '.join(SPLITS)}")
        generate(args.out, args.splits, ray=args.ray, address=args.address)
        return 0
    parser.error(f"unknown command {args.command!r}")
    return 2


def export_arguments(args: argparse.Namespace) -> dict:
    """The keyword arguments of :func:`coopenv.export.export_scenes` that parsed ``export`` arguments ask for."""
    return dict(out=args.out, scenario=args.scenario, episodes=args.episodes, frames=args.frames, seed=args.seed,
                cavs=args.cavs, lidar=args.lidar, encoding=args.encoding, frame_rate=args.frame_rate,
                substeps=args.substeps, pedestrians=args.pedestrians, env_config=args.env_config)


def run_export(args: argparse.Namespace) -> int:
    """``coopenv export``: highway-env traffic with simulated LiDARs, written as OPV2V folders."""
    from coopenv.cluster import RayMissing
    from coopenv.export import ExportError, export_scenes
    from coopenv.sources.scenarios import SCENARIOS

    if args.scenario not in SCENARIOS:
        raise SystemExit(f"coopenv export: --scenario must be one of {', '.join(sorted(SCENARIOS))}")
    try:
        export_scenes(**export_arguments(args), ray=args.ray, address=args.address)
    except (ExportError, RayMissing) as error:
        raise SystemExit(f"coopenv export: {error}") from error
    return 0
