"""Speed and memory of the environment (intersection, 4 CAVs, 32-channel LiDAR), each row beside a do-nothing
PettingZoo environment with the same agents and spaces, measured in the same run.

    python benchmarks/env.py [--steps 2000] [--memory-steps 10000] [--threads 1]

Rows (agent-steps per second: steps times live agents; the whole loop is timed, as an RL rollout runs it:
``reset``, choosing the actions -- random requests, or the policy's -- and ``step``):
- the do-nothing environment (each action checked against its space, fresh zero observations, zero rewards,
  empty infos, truncated after ``--frames`` steps: the issue's baseline, "the same agents, spaces and action
  checks"): the baseline of every ratio, the median of its runs at the start and at the end;
- the oracle backend from pre-rolled episodes (``cache``), random requests: its first ``--steps`` (where each
  frame's links and what each delivery adds are worked out the first time they are asked for, and kept with the
  frame), then the median of the next ``--repeats`` runs of ``--steps``, the pool revisited as RL revisits it
  (PPO's 100,000 steps on 8 scenes of 60 frames ask for each frame about 200 times) -- the row the target is on;
- the learned default detector (``coopenv.backends.DEFAULT_DETECTOR``) from a pre-rolled episode, random requests;
- the same learned backend replaying a deterministic map-requesting policy (``where2comm``) over the same
  pre-rolled episode twice: the first pass fuses (an empty fusion memo), the second repeats every request,
  which the fusion memo serves;
- live traffic (highway-env + LiDAR every step) with the oracle, beside highway-env's own ``intersection-v0``
  step at the same 10 Hz simulation rate with 4 controlled vehicles (which builds Kinematics observations, a
  reward and infos) and beside that step's simulation alone (what our source does before its LiDAR);
then the resident memory over many steps. Targets: oracle pre-rolled >= 0.1x the do-nothing
environment, learned pre-rolled with random requests >= 0.0025x, learned replaying where2comm >= 0.02x.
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
from pettingzoo import ParallelEnv

# This folder holds perception.py, which would hide the perception package: keep it off the path.
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import coopenv  # noqa: E402
from coopenv.backends import DEFAULT_DETECTOR  # noqa: E402
from coopenv.baselines import make_policy  # noqa: E402

TARGETS = {"oracle": 0.1, "learned": 0.0025, "replay": 0.02}


class DoNothing(ParallelEnv):
    """The agents and spaces of ``like``, and nothing else: every step checks each live agent's action against
    its action space (as any environment must) and returns fresh zero observations."""

    metadata = {"name": "do_nothing_v0"}
    render_mode = None

    def __init__(self, like, max_cycles: int):
        self.possible_agents = list(like.possible_agents)
        self.partners = like.partners
        self._observation_spaces = {a: like.observation_space(a) for a in self.possible_agents}
        self._action_spaces = {a: like.action_space(a) for a in self.possible_agents}
        self._zero = np.zeros(like.observation_space(self.possible_agents[0]).shape, dtype=np.float32)
        self.max_cycles = max_cycles
        self.agents: list[str] = []
        self._t = 0

    def observation_space(self, agent):
        return self._observation_spaces[agent]

    def action_space(self, agent):
        return self._action_spaces[agent]

    def reset(self, seed=None, options=None):
        self.agents = list(self.possible_agents)
        self._t = 0
        return {a: self._zero.copy() for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions):
        for agent in self.agents:
            if not self._action_spaces[agent].contains(np.asarray(actions[agent])):
                raise ValueError(f"action of {agent!r} is not in its action space: {actions[agent]!r}")
        self._t += 1
        truncated = self._t >= self.max_cycles
        observations = {a: self._zero.copy() for a in self.agents}
        rewards = {a: 0.0 for a in self.agents}
        terminations = {a: False for a in self.agents}
        truncations = {a: truncated for a in self.agents}
        infos = {a: {} for a in self.agents}
        if truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos


def highway_env_step_time(frames: int, simulation_only: bool = False) -> float:
    """highway-env's own step (or its simulation alone), as benchmarks/scenes.py measures it."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("scenes_benchmark", Path(__file__).with_name("scenes.py"))
    scenes = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(scenes)
    return scenes.highway_env_step_time(frames, simulation_only)


def resident_mb() -> float:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def run(env, steps: int, seeds: list[int], rng: np.random.Generator, policy=None) -> tuple[float, int]:
    """Seconds and agent-steps for ``steps`` environment steps, resetting over ``seeds`` in turn; random
    requests (uniform over each agent's action space, as ``action_space.sample()`` draws them: every level
    equally likely, full maps included), or ``policy``'s."""
    agent_steps, elapsed, done, episode = 0, 0.0, 0, 0
    while done < steps:
        start = time.perf_counter()
        observations, _ = env.reset(seed=seeds[episode % len(seeds)])
        while env.agents and done < steps:
            if policy is None:
                actions = {a: rng.integers(0, env.action_space(a).nvec) for a in env.agents}
            else:
                actions = {a: policy.act(observations[a]) for a in env.agents}
            agent_steps += len(env.agents)
            observations, *_ = env.step(actions)
            done += 1
        elapsed += time.perf_counter() - start
        episode += 1
    return elapsed, agent_steps


def rate(times: list[tuple[float, int]]) -> float:
    return statistics.median(a / t for t, a in times)


def row(what: str, ours: float, nothing: float, target: float | None = None, note: str = "") -> str:
    ratio = ours / nothing
    aim = f"target >= {target:g}x: {'met' if ratio >= target else 'not met'}" if target else ""
    return f"| {what} | {ours:,.1f} agent-steps/s | {ratio:.4f}x | {aim} | {note} |"


def timed_rows(args) -> list[str]:
    rng = np.random.default_rng(0)
    rows = []
    seeds = list(range(args.episodes))
    oracle = coopenv.parallel_env(detector="oracle", cache=len(seeds), max_cycles=args.frames)
    nothing_env = DoNothing(oracle, args.frames)
    nothing_times = [run(nothing_env, args.steps * 5, [0], rng) for _ in range(args.repeats)]

    for s in seeds:
        oracle.reset(seed=s)  # pre-roll (not timed)
    oracle_first = run(oracle, args.steps, seeds, rng)
    oracle_rate = rate([run(oracle, args.steps, seeds, rng) for _ in range(args.repeats)])

    learned = coopenv.parallel_env(detector=DEFAULT_DETECTOR, cache=1, max_cycles=args.frames)
    learned.reset(seed=0)  # pre-roll (not timed)
    steps = max(args.steps // 20, 20)
    learned_rate = rate([run(learned, steps, [0], rng) for _ in range(args.repeats)])

    # The same backend and pre-rolled episode, in a fresh environment (an empty fusion memo).
    replay = coopenv.parallel_env(detector=learned.backend, cache=learned._cache, max_cycles=args.frames)
    policy = make_policy("where2comm")
    first = run(replay, args.frames, [0], rng, policy)
    memo = getattr(replay, "fusion_memo", None)
    before = memo.stats() if memo is not None else None
    second = [run(replay, args.frames, [0], rng, policy) for _ in range(args.repeats)]
    after = memo.stats() if memo is not None else None

    live = coopenv.parallel_env(detector="oracle", max_cycles=args.frames)
    frames = max(args.steps // 10, 50)
    live_times = [run(live, frames, [0, 1], rng) for _ in range(args.repeats)]
    nothing_times += [run(nothing_env, args.steps * 5, [0], rng) for _ in range(args.repeats)]
    nothing = rate(nothing_times)

    rows.append(row("do-nothing PettingZoo env, same agents, spaces and action checks", nothing, nothing,
                    note="the baseline"))
    first_rate = oracle_first[1] / oracle_first[0]
    rows.append(row(f"oracle, pre-rolled, random requests, first {args.steps:,} steps", first_rate, nothing,
                    note=f"{len(seeds)} episodes of {args.frames} frames; works out what a frame is first asked for"))
    rows.append(row("oracle, pre-rolled, random requests, revisits", oracle_rate, nothing, TARGETS["oracle"],
                    f"the next {args.repeats} x {args.steps:,} steps"))
    rows.append(row(f"learned {DEFAULT_DETECTOR}, pre-rolled, random requests", learned_rate, nothing,
                    TARGETS["learned"]))
    hits = "" if before is None else (f"fusion memo: {after['hits'] - before['hits']:,} hits, "
                                      f"{after['misses'] - before['misses']:,} misses on the second passes")
    rows.append(row(f"learned {DEFAULT_DETECTOR}, pre-rolled, where2comm, first pass", first[1] / first[0], nothing,
                    note="fuses every request"))
    rows.append(row(f"learned {DEFAULT_DETECTOR}, pre-rolled, where2comm, second pass", rate(second), nothing,
                    TARGETS["replay"], hits))
    per_step = statistics.median(t / (a / 4) for t, a in live_times)
    base = highway_env_step_time(frames)
    simulation = highway_env_step_time(frames, simulation_only=True)
    rows.append(row("live traffic + LiDAR, oracle", rate(live_times), nothing,
                    note=f"{1e3 * per_step:.1f} ms/step; highway-env intersection-v0 env.step {1e3 * base:.1f} ms: "
                         f"{per_step / base:.2f}x (target <= 1.5x); its simulation alone {1e3 * simulation:.1f} ms"))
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
            f"| growth {samples[-1] - start:+.1f} MB | |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000, help="environment steps per timed run")
    parser.add_argument("--frames", type=int, default=100, help="frames per episode")
    parser.add_argument("--episodes", type=int, default=4, help="pre-rolled episodes the oracle run cycles")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--memory-steps", type=int, default=10000)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (one per environment, as in RL)")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_grad_enabled(False)
    torch.set_num_threads(args.threads)
    load = os.getloadavg()[0]
    print(f"Environment benchmark ({os.cpu_count()} CPUs, load {load:.2f}, torch {torch.get_num_threads()} threads, "
          f"medians of {args.repeats}):\n")
    print("| what | ours | ratio to do-nothing | target | notes |")
    print("| --- | --- | --- | --- | --- |")
    for line in timed_rows(args):
        print(line, flush=True)
    if args.memory_steps:
        print(memory_row(args.memory_steps))


if __name__ == "__main__":
    main()
