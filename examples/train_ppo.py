"""Train one PPO policy shared by every CAV (SuperSuit parameter sharing + Stable-Baselines3), then compare it
with two baselines on held-out episodes.

    python examples/train_ppo.py [--timesteps 20000] [--detector oracle] [--out runs/ppo]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from coopenv.baselines import make_policy
from policies.compare import evaluate, markdown_table
from policies.sb3 import SB3Policy, save_policy, train


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timesteps", type=int, default=20000)
    parser.add_argument("--detector", default="oracle")
    parser.add_argument("--budget", default="cv2x-7.2")
    parser.add_argument("--episodes", type=int, default=2, help="evaluation episodes")
    parser.add_argument("--frames", type=int, default=50, help="frames per episode")
    parser.add_argument("--out", default="runs/ppo")
    args = parser.parse_args(argv)

    config = {"detector": args.detector, "budget": args.budget, "max_cycles": args.frames,
              "cache": 8, "episode_seeds": 8}  # train on a fixed pool of 8 pre-rolled scenes
    model = train("ppo", total_timesteps=args.timesteps, env_config=config, n_envs=2, seed=0, log_dir=args.out,
                  progress_bar=False, algo_kwargs={"n_steps": 256, "batch_size": 256})
    Path(args.out).mkdir(parents=True, exist_ok=True)
    save_policy(model, Path(args.out) / "policy.pt", config, name="ppo")

    held_out = {"detector": args.detector, "max_cycles": args.frames}
    results = [evaluate(SB3Policy(model), "ppo", episodes=args.episodes, seed=1000, budget=args.budget, **held_out)]
    for name in ("random", "knapsack"):
        results.append(evaluate(make_policy(name), name, episodes=args.episodes, seed=1000, budget=args.budget,
                                **held_out))
    print(markdown_table(results))
    print(f"\npolicy saved to {Path(args.out) / 'policy.pt'}; TensorBoard logs in {args.out}/tensorboard")


if __name__ == "__main__":
    main()
