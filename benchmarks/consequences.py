"""Whether a request has consequences after its frame (docs/experiments.md, "The shared medium and a receiver's
memory"): in how many episodes does changing one agent's request at one frame, all else equal, change a reward
at a later frame? Per receiver and without a memory the answer is none (a contextual bandit).

    python benchmarks/consequences.py [--detector oracle] [--episodes 6] [--frames 10] [--seed 9900]

Random requests (seeded per episode), C-V2X 7.2, the default channel, live traffic; at frame ``--at`` the first
agent's request moves each slot's level up by two (modulo the levels).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

# This folder holds perception.py, which would hide the perception package: keep it off the path.
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from coopenv.backends import DEFAULT_DETECTOR, make_backend  # noqa: E402
from coopenv.coop_perception import CoopPerceptionEnv  # noqa: E402

SETTINGS = {"per receiver, no memory": {"shared_channel": False, "memory": 0},
            "shared medium, no memory": {"memory": 0}, "per receiver, memory=2": {"shared_channel": False, "memory": 2},
            "shared medium, memory=2 (the default)": {}}


def episode_rewards(backend, settings: dict, seed: int, frames: int, changed_at: int | None) -> list[dict]:
    """Every frame's rewards of one episode of random requests, the first agent's changed at ``changed_at``."""
    env = CoopPerceptionEnv(detector=backend, budget="cv2x-7.2", max_cycles=frames, **settings)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    rewards, t = [], 0
    while env.agents:
        actions = {a: rng.integers(0, env.levels.count, env.partners) for a in env.agents}
        if t == changed_at:
            first = env.agents[0]
            actions[first] = (actions[first] + 2) % env.levels.count
        rewards.append(env.step(actions)[1])
        t += 1
    return rewards


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--detector", default=DEFAULT_DETECTOR)
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--at", type=int, default=3, help="the frame whose request changes")
    parser.add_argument("--seed", type=int, default=9900)
    args = parser.parse_args()
    torch.set_num_threads(1)
    backend = make_backend(args.detector)
    print(f"{args.detector}: episodes (of {args.episodes}) in which a later reward changed\n")
    print("| setting | episodes |\n| --- | ---: |")
    for name, settings in SETTINGS.items():
        changed = 0
        for seed in range(args.seed, args.seed + args.episodes):
            plain = episode_rewards(backend, settings, seed, args.frames, None)
            other = episode_rewards(backend, settings, seed, args.frames, args.at)
            changed += any(a != b for a, b in zip(plain[args.at + 1:], other[args.at + 1:], strict=True))
        print(f"| {name} | {changed} / {args.episodes} |", flush=True)


if __name__ == "__main__":
    main()
