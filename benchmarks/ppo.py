"""Wall time of PPO training (SB3, parameter-shared, the shipped policy's settings) per 100,000 agent-steps, with
the oracle and with the learned default detector, beside the same PPO on a do-nothing environment with the same
agents and spaces (what SB3 itself costs), measured in the same run.

    python benchmarks/ppo.py                      # oracle 100,000 steps, learned 4,096 (then scaled)
    python benchmarks/ppo.py --learned-steps 100000
    python benchmarks/ppo.py --processes 2         # and the learned rows with the copies in 1 and in 2 processes

Settings: intersection, 4 CAVs, the v2x-vit channel, three copies of the environment (DSRC 3.6, C-V2X 7.2,
DSRC 27), a pool of ``--scenes`` pre-rolled scenes of ``--frames`` frames, PPO with ``n_steps`` 128, batch 256,
gamma 0 (``coopenv train-policy``'s settings for the shipped policy), one torch thread per process. Pre-rolling
the pool (traffic, LiDAR, per-frame detector work) is timed apart from learning. A run shorter than 100,000
steps is scaled linearly, which overstates a learned run's time: as the policy settles it repeats requests
the fusion memo serves (the hit rate is printed). With ``--processes N``, two more rows train the learned
detector's copies in one process and in N worker processes (``make_vec_env(processes=N)``); each worker pre-rolls
the scenes its copies visit, so in both of these rows the pre-roll is part of the learning time.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
import warnings
from pathlib import Path

import torch

sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from coopenv.backends import DEFAULT_DETECTOR  # noqa: E402
from coopenv.coop_perception import CoopPerceptionEnv  # noqa: E402
from policies.sb3 import PaddedAgents, SB3VecEnv, make_vec_env  # noqa: E402

BUDGETS = ("dsrc-3.6", "cv2x-7.2", "dsrc-27")
PPO_SETTINGS = {"n_steps": 128, "batch_size": 256, "gamma": 0.0, "learning_rate": 3e-4, "ent_coef": 0.01}
PER = 100_000


def _do_nothing_class():
    """benchmarks/env.py's do-nothing environment."""
    spec = importlib.util.spec_from_file_location("env_benchmark", Path(__file__).with_name("env.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.DoNothing


def do_nothing_vec_env(frames: int) -> SB3VecEnv:
    """Three do-nothing copies with the coopenv agents and spaces, vectorised as make_vec_env does."""
    import supersuit as ss
    from supersuit.vector import ConcatVecEnv

    like = CoopPerceptionEnv(detector="oracle")
    nothing = _do_nothing_class()
    vecs = [ss.pettingzoo_env_to_vec_env_v1(PaddedAgents(nothing(like, frames))) for _ in BUDGETS]
    return SB3VecEnv(ConcatVecEnv([lambda v=v: v for v in vecs]))


def env_vec_env(detector: str, frames: int, scenes: int) -> tuple[SB3VecEnv, float]:
    """The training environment copies and the seconds pre-rolling their pool of scenes took."""
    venv = cold_vec_env(detector, frames, scenes, processes=1)
    env = copies(venv)[0]  # one copy: the copies share the cache
    start = time.perf_counter()
    for seed in range(scenes):
        env.reset(seed=seed)
    return venv, time.perf_counter() - start


def cold_vec_env(detector: str, frames: int, scenes: int, processes: int) -> SB3VecEnv:
    """The training copies in ``processes`` processes, nothing pre-rolled."""
    config = {"detector": detector, "max_cycles": frames, "cache": scenes, "episode_seeds": scenes}
    return make_vec_env(len(BUDGETS), [{"budget": b} for b in BUDGETS], processes, **config)


def copies(venv: SB3VecEnv) -> list[CoopPerceptionEnv]:
    """The environment copies inside make_vec_env's vector env."""
    return [v.par_env.unwrapped for v in venv.venv.vec_envs]


def learn_seconds(venv: SB3VecEnv, steps: int) -> tuple[float, int]:
    """Seconds PPO took to learn for ``steps`` agent-steps, and the steps it ran (whole rollouts: SB3 rounds up
    to ``n_steps`` times the agent slots)."""
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", venv, seed=0, verbose=0, **PPO_SETTINGS)
    start = time.perf_counter()
    model.learn(total_timesteps=steps, progress_bar=False)
    return time.perf_counter() - start, model.num_timesteps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--oracle-steps", type=int, default=PER)
    parser.add_argument("--learned-steps", type=int, default=4096)
    parser.add_argument("--detector", default=DEFAULT_DETECTOR,
                        help=f"the learned detector (default {DEFAULT_DETECTOR})")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--processes", type=int, default=1,
                        help="also train the learned copies in 1 and in this many worker processes (pre-roll included)")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    print(f"PPO benchmark ({os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}, torch 1 thread):\n")
    print("| environment | steps run | pre-roll (s) | learning (s) | learning per 100,000 steps | ratio to do-nothing "
          "| notes |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    nothing, ran = learn_seconds(do_nothing_vec_env(args.frames), args.oracle_steps)
    base = nothing * PER / ran
    print(f"| do-nothing, same agents and spaces | {ran:,} | 0 | {nothing:.0f} | {base / 60:.1f} min "
          f"| 1.0x | SB3 PPO's own cost |", flush=True)
    for name, detector, steps in (("oracle", "oracle", args.oracle_steps),
                                  (args.detector, args.detector, args.learned_steps)):
        venv, preroll = env_vec_env(detector, args.frames, args.scenes)
        seconds, ran = learn_seconds(venv, steps)
        per = seconds * PER / ran
        memos = [env.fusion_memo for env in copies(venv)]
        hits, misses = sum(m.hits for m in memos), sum(m.misses for m in memos)
        note = f"fusion memo hits {hits / max(hits + misses, 1):.0%} of {hits + misses:,}" if memos[0].capacity else ""
        scaled = "" if ran >= PER else " (scaled)"
        print(f"| {name}, {args.scenes} scenes x {args.frames} frames | {ran:,} | {preroll:.0f} | {seconds:.0f} "
              f"| {per / 60:.1f} min{scaled} | {per / base:.1f}x | {note} |", flush=True)
        venv.close()
    if args.processes > 1:
        for processes in (1, args.processes):
            venv = cold_vec_env(args.detector, args.frames, args.scenes, processes)
            seconds, ran = learn_seconds(venv, args.learned_steps)
            venv.close()
            per = seconds * PER / ran
            scaled = "" if ran >= PER else " (scaled)"
            print(f"| {args.detector}, {args.scenes} scenes x {args.frames} frames, {processes} process"
                  f"{'es' if processes > 1 else ''}, pre-roll in learning | {ran:,} | - | {seconds:.0f} "
                  f"| {per / 60:.1f} min{scaled} | {per / base:.1f}x | |", flush=True)


if __name__ == "__main__":
    main()
