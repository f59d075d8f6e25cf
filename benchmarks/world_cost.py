"""What the default world costs a learned step, side by side with the world before it (docs/environment.md,
"The world"): `lite-sada-gate` on the 64 m square at highway-env's own intersection traffic against the default
(`lite-wide-sada-gate` on the 89.6 m square, the denser traffic), under the same random requests.

    python benchmarks/world_cost.py [--episodes 4] [--frames 20] [--seed 9300]

Per episode (the first of each world is a warm-up and not counted): the pre-roll per frame (traffic, LiDAR and
every vehicle's encoding, as a cache rolls them at reset) and the step per agent-step (fusion, merge, quality,
reward) with the fusion memo off; medians, one torch thread, the two worlds alternating.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

# This folder holds perception.py, which would hide the perception package: keep it off the path.
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from coopenv.backends import DEFAULT_DETECTOR, make_backend  # noqa: E402
from coopenv.coop_perception import CoopPerceptionEnv  # noqa: E402
from coopenv.episode_cache import EpisodeCache  # noqa: E402

HIGHWAY_ENV_TRAFFIC = {"env_config": {"initial_vehicle_count": 10, "spawn_probability": 0.6}}
# (detector, source options, environment settings): the world before had no map compensation, and a budget per
# receiver without a memory.
WORLDS = {"before (lite-sada-gate, 64 m, highway-env's traffic)": ("lite-sada-gate", HIGHWAY_ENV_TRAFFIC,
                                                                   {"map_compensation": "none",
                                                                    "shared_channel": False, "memory": 0}),
          f"default ({DEFAULT_DETECTOR}, its feature flow)": (DEFAULT_DETECTOR, None, {})}


def timed_episode(backend, source_options, settings: dict, frames: int, seed: int) -> tuple[float, float]:
    """(pre-roll seconds per frame, step seconds per agent-step) of one pre-rolled episode of random requests."""
    env = CoopPerceptionEnv(detector=backend, budget="dsrc-27", max_cycles=frames, source_options=source_options,
                            cache=EpisodeCache(1), fusion_memo=0, **settings)
    start = time.perf_counter()
    env.reset(seed=seed)
    pre_roll = (time.perf_counter() - start) / frames
    rng = np.random.default_rng(seed)
    steps, start = 0, time.perf_counter()
    while env.agents:
        actions = {a: rng.integers(0, env.action_space(a).nvec) for a in env.agents}
        steps += len(actions)
        env.step(actions)
    return pre_roll, (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4, help="episodes per world, the first a warm-up")
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--seed", type=int, default=9300)
    args = parser.parse_args()
    torch.set_num_threads(1)
    backends = {name: (make_backend(detector), options, settings)
                for name, (detector, options, settings) in WORLDS.items()}
    times = {name: [] for name in WORLDS}
    for episode in range(args.episodes):
        for name, (backend, options, settings) in backends.items():
            measured = timed_episode(backend, options, settings, args.frames, args.seed + episode)
            if episode:
                times[name].append(measured)
    rows = {name: (statistics.median(t[0] for t in v), statistics.median(t[1] for t in v)) for name, v in times.items()}
    (before, default) = rows.values()
    per_agent_step = [pre / 4 + step for pre, step in (before, default)]  # 4 CAVs share a frame's pre-roll
    print("| world | pre-roll, ms a frame | step, ms an agent-step | both, ms an agent-step |")
    print("| --- | ---: | ---: | ---: |")
    for (name, (pre, step)), both in zip(rows.items(), per_agent_step, strict=True):
        print(f"| {name} | {1000 * pre:.1f} | {1000 * step:.1f} | {1000 * both:.1f} |")
    print(f"| ratio | {default[0] / before[0]:.2f}x | {default[1] / before[1]:.2f}x | "
          f"{per_agent_step[1] / per_agent_step[0]:.2f}x |")


if __name__ == "__main__":
    main()
