"""Quickstart: the single-agent Gymnasium view, then a PettingZoo loop over every CAV.

    python examples/quickstart.py [--steps 20] [--detector oracle]
"""

from __future__ import annotations

import argparse

import gymnasium
import numpy as np

import coopenv


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--detector", default="oracle", help="'oracle', a shipped detector name or a checkpoint")
    args = parser.parse_args(argv)

    # Gymnasium: one ego chooses its requests; the others ask for nothing.
    env = gymnasium.make("coopenv/CoopPerception-v0", detector=args.detector, budget="cv2x-7.2", others="none")
    observation, info = env.reset(seed=0)
    total = 0.0
    for _ in range(args.steps):
        observation, reward, terminated, truncated, info = env.step(env.action_space.sample())
        total += reward
        if terminated or truncated:
            break
    print(f"gymnasium: {args.steps} random steps of {env.unwrapped.ego}, reward {total:+.3f}, "
          f"last frame {info['bytes']} B received, F1 {info['quality']:.2f} (alone {info['quality_ego']:.2f})")

    # PettingZoo: every CAV chooses, per partner slot, nothing / boxes / a sparse map / the full map.
    parallel = coopenv.parallel_env(detector=args.detector, budget="cv2x-7.2", max_cycles=args.steps)
    observations, infos = parallel.reset(seed=0)
    rng = np.random.default_rng(0)
    rewards_sum = dict.fromkeys(parallel.agents, 0.0)
    while parallel.agents:
        actions = {agent: rng.integers(0, 4, parallel.partners) for agent in parallel.agents}
        observations, rewards, terminations, truncations, infos = parallel.step(actions)
        for agent, reward in rewards.items():
            rewards_sum[agent] += reward
    print("pettingzoo: " + ", ".join(f"{agent} {total:+.3f}" for agent, total in rewards_sum.items()))


if __name__ == "__main__":
    main()
