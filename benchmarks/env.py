"""Speed and memory of the environment (intersection, 4 CAVs, 32-channel LiDAR, random requests).

    python benchmarks/env.py [--steps 2000] [--memory-steps 10000]

Rows: the oracle backend from pre-rolled episodes (``cache``), the shipped learned lite S-AdaFusion from
pre-rolled episodes, and live traffic (highway-env + LiDAR every step) with the oracle, beside highway-env's
own ``intersection-v0`` step at the same 10 Hz simulation rate with 4 controlled vehicles, measured in the
same run; then the resident memory over many steps. Agent-steps are steps times live agents.
"""

from __future__ import annotations

import argparse
import gc
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

# This folder holds perception.py, which would hide the perception package: keep it off the path.
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import coopenv  # noqa: E402


def highway_env_step_time(frames: int) -> float:
    """highway-env's own step, as benchmarks/scenes.py measures it."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("scenes_benchmark", Path(__file__).with_name("scenes.py"))
    scenes = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(scenes)
    return scenes.highway_env_step_time(frames)


def resident_mb() -> float:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def run(env, steps: int, seeds: list[int], rng: np.random.Generator) -> tuple[float, int]:
    """Seconds and agent-steps for ``steps`` environment steps, resetting over ``seeds`` in turn."""
    agent_steps, elapsed, done, episode = 0, 0.0, 0, 0
    while done < steps:
        start = time.perf_counter()
        env.reset(seed=seeds[episode % len(seeds)])
        while env.agents and done < steps:
            actions = {a: rng.integers(0, 4, env.partners) for a in env.agents}
            agent_steps += len(env.agents)
            env.step(actions)
            done += 1
        elapsed += time.perf_counter() - start
        episode += 1
    return elapsed, agent_steps


def timed_rows(args) -> list[str]:
    rng = np.random.default_rng(0)
    rows = []
    seeds = list(range(args.episodes))
    oracle = coopenv.parallel_env(detector="oracle", cache=len(seeds), max_cycles=args.frames)
    for s in seeds:
        oracle.reset(seed=s)  # pre-roll (not timed)
    times = [run(oracle, args.steps, seeds, rng) for _ in range(args.repeats)]
    rate = statistics.median(a / t for t, a in times)
    rows.append(f"| oracle, pre-rolled | {rate:,.0f} agent-steps/s | target 2,000 | {rate / 2000:.2f}x target |")

    learned = coopenv.parallel_env(detector="lite-sada", cache=1, max_cycles=args.frames)
    learned.reset(seed=0)
    steps = max(args.steps // 20, 20)
    times = [run(learned, steps, [0], rng) for _ in range(args.repeats)]
    rate = statistics.median(a / t for t, a in times)
    rows.append(f"| learned, shipped lite-sada, pre-rolled | {rate:,.1f} agent-steps/s "
                f"| target 100 | {rate / 100:.2f}x target |")

    live = coopenv.parallel_env(detector="oracle", max_cycles=args.frames)
    frames = max(args.steps // 10, 50)
    times = [run(live, frames, [0, 1], rng) for _ in range(args.repeats)]
    per_step = statistics.median(t / (a / 4) for t, a in times)
    base = highway_env_step_time(frames)
    rows.append(f"| live traffic + LiDAR, oracle | {1e3 * per_step:.1f} ms/step | highway-env intersection-v0 step: "
                f"{1e3 * base:.1f} ms | {per_step / base:.2f}x (target <= 1.5x) |")
    return rows


def memory_row(steps: int) -> str:
    rng = np.random.default_rng(1)
    env = coopenv.parallel_env(detector="oracle", cache=4, max_cycles=100)
    run(env, 500, [0, 1, 2, 3], rng)  # warm: every cached episode rolled
    gc.collect()
    start = resident_mb()
    samples = []
    for _ in range(10):
        run(env, steps // 10, [0, 1, 2, 3], rng)
        gc.collect()
        samples.append(resident_mb())
    return (f"| memory over {steps:,} steps (oracle, 4 cached episodes) | {start:.0f} MB -> {samples[-1]:.0f} MB "
            f"| samples every {steps // 10:,}: {', '.join(f'{m:.0f}' for m in samples)} MB "
            f"| growth {samples[-1] - start:+.1f} MB |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000, help="environment steps per timed run")
    parser.add_argument("--frames", type=int, default=100, help="frames per episode")
    parser.add_argument("--episodes", type=int, default=4, help="pre-rolled episodes the oracle run cycles")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--memory-steps", type=int, default=10000)
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_grad_enabled(False)
    load = os.getloadavg()[0]
    print(f"Environment benchmark ({os.cpu_count()} CPUs, load {load:.2f}, torch {torch.get_num_threads()} threads, "
          f"medians of {args.repeats}):\n")
    print("| what | ours | baseline / target | ratio |")
    print("| --- | --- | --- | --- |")
    for row in timed_rows(args):
        print(row, flush=True)
    if args.memory_steps:
        print(memory_row(args.memory_steps))


if __name__ == "__main__":
    main()
