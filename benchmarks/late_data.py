"""What late, misplaced partner data are worth, and what compensating them buys (docs/results.md, "Late data").

Two tables on the same pre-rolled episodes (the learned default detector, intersection, 4 CAVs, DSRC 27 Mbit/s, a
budget per receiver without a memory):

1. Per channel preset: the ego alone, a partner's boxes as OpenCOOD's late fusion merges them (by score, where
   they were captured), compensated (moved by their tracks' velocity x age), merged own-first, aligned onto
   the receiver's detections (pose correction; with the two before, the default), and Where2comm's maps
   without compensation, with object-motion and with feature-flow compensation.
2. Vehicle AP@0.7 against the data's age (0, 100, 200, 300 ms, V2X-ViT's localisation error), with and without
   compensation.

    python benchmarks/late_data.py --episodes 5 --frames 30 --seed 9400
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

# This folder holds perception.py, which would hide the perception package: keep it off the path.
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from coopenv.backends import DEFAULT_DETECTOR, make_backend  # noqa: E402
from coopenv.baselines import make_policy  # noqa: E402
from coopenv.conditions import Conditions, Latency  # noqa: E402
from coopenv.coop_perception import CoopPerceptionEnv  # noqa: E402
from coopenv.episode_cache import EpisodeCache  # noqa: E402
from policies.compare import evaluate  # noqa: E402

# (row name, policy, box_compensation, late_merge, box_alignment, map_compensation)
METHODS = [
    ("ego alone", "none", True, "own-first", True, "none"),
    ("boxes, by score, as captured (OpenCOOD late)", "boxes", False, "score", False, "none"),
    ("boxes, by score, compensated", "boxes", True, "score", False, "none"),
    ("boxes, by score, compensated, aligned", "boxes", True, "score", True, "none"),
    ("boxes, own-first, compensated", "boxes", True, "own-first", False, "none"),
    ("boxes, own-first, compensated, aligned (default)", "boxes", True, "own-first", True, "none"),
    ("where2comm maps", "where2comm", True, "own-first", True, "none"),
    ("where2comm maps, object-motion", "where2comm", True, "own-first", True, "object-motion"),
    ("where2comm maps, feature-flow", "where2comm", True, "own-first", True, "feature-flow"),
]
PRESET_NAMES = ("ideal", "v2x-vit", "v2x-vit-real", "at-least-delay", "harsh")
AGES_MS = (0, 100, 200, 300)


def aged(age_ms: float) -> Conditions:
    """V2X-ViT's localisation error with every partner's data exactly ``age_ms`` old (whole frames at 10 Hz)."""
    return Conditions(f"age-{age_ms:g}", (0.2, 0.2),
                      Latency((age_ms, age_ms), 0.0, transmission=False, staleness="whole-frames"))


def run(episodes: int, frames: int, seed: int, detector: str, budget: str) -> None:
    backend = make_backend(detector)
    cache = EpisodeCache(episodes)

    def score(conditions, policy, box_compensation, late_merge, box_alignment, map_compensation):
        # A budget per receiver and no memory, as these tables were measured: what late data cost a receiver,
        # apart from what the shared medium's queues and a memory do.
        env = CoopPerceptionEnv(detector=backend, cache=cache, budget=budget, conditions=conditions,
                                box_compensation=box_compensation, late_merge=late_merge,
                                box_alignment=box_alignment, map_compensation=map_compensation, max_cycles=frames,
                                shared_channel=False, memory=0)
        return evaluate(make_policy(policy), policy, episodes, seed, budget, env=env)

    start = time.time()
    print(f"{detector}, {budget}, {episodes} episodes x {frames} frames from seed {seed}; "
          "vehicle AP@0.5 / AP@0.7, mean reward\n")
    print("| method | " + " | ".join(PRESET_NAMES) + " |")
    print("| --- |" + " ---: |" * len(PRESET_NAMES))
    for name, *method in METHODS:
        cells = []
        for preset in PRESET_NAMES:
            r = score(preset, *method)
            cells.append(f"{r.ap_vehicle_50:.1f} / {r.ap_vehicle_70:.1f}, {r.mean_reward:+.3f}")
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
    print("\nvehicle AP@0.7 against the data's age (0.2 m / 0.2 deg localisation error)\n")
    print("| method | " + " | ".join(f"{a} ms" for a in AGES_MS) + " |")
    print("| --- |" + " ---: |" * len(AGES_MS))
    for name, *method in METHODS[1:]:
        cells = [f"{score(aged(a), *method).ap_vehicle_70:.1f}" for a in AGES_MS]
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
    print(f"\n{time.time() - start:.0f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--seed", type=int, default=9400)
    parser.add_argument("--detector", default=DEFAULT_DETECTOR)
    parser.add_argument("--budget", default="dsrc-27")
    args = parser.parse_args()
    torch.set_num_threads(1)
    run(args.episodes, args.frames, args.seed, args.detector, args.budget)


if __name__ == "__main__":
    main()
