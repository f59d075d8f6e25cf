"""Train MAPPO with TorchRL on coopenv's parallel API as it is: one policy shared by every CAV, a centralised
critic that sees every CAV's observation, PPO's clipped loss; then compare the policy with two baselines on
held-out episodes.

    python examples/train_mappo_torchrl.py [--total-frames 4096] [--detector oracle] [--out runs/mappo]

TorchRL's ``PettingZooWrapper`` takes ``coopenv.parallel_env()`` with no wrapper of ours: every CAV in one group
``cavs``, observations (cavs, obs), actions (cavs, slots) of request levels, the infos as tensors. A frame of the
collector is one step of the scene (every CAV acts).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torch.distributions import Categorical, Independent
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.envs import PettingZooWrapper
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MultiAgentMLP, ProbabilisticActor
from torchrl.objectives import ClipPPOLoss, ValueEstimators

import coopenv
from coopenv.baselines import make_policy
from policies.compare import evaluate, markdown_table

GROUP = "cavs"


class SlotLevels(Independent):
    """One categorical over the request levels per partner slot; an action's log-probability sums its slots."""

    def __init__(self, logits: torch.Tensor):
        super().__init__(Categorical(logits=logits), 1)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        return self.base_dist.probs.argmax(-1)


def make_env(config: dict, seed: int) -> PettingZooWrapper:
    """coopenv's parallel env in TorchRL, every CAV in the group ``cavs``."""
    parallel = coopenv.parallel_env(**config)
    return PettingZooWrapper(env=parallel, group_map={GROUP: list(parallel.possible_agents)}, seed=seed,
                             categorical_actions=True)


def make_modules(env: PettingZooWrapper, cells: int = 64) -> tuple[ProbabilisticActor, TensorDictModule]:
    """The shared actor (each CAV's own observation -> logits per slot and level) and the centralised critic."""
    n_agents = len(env.group_map[GROUP])
    observations = env.observation_spec[GROUP, "observation"].shape[-1]
    spec = env.full_action_spec[GROUP, "action"]
    slots, levels = spec.shape[-1], int(spec.space.n)
    actor_net = nn.Sequential(
        MultiAgentMLP(n_agent_inputs=observations, n_agent_outputs=slots * levels, n_agents=n_agents,
                      centralised=False, share_params=True, depth=2, num_cells=cells, activation_class=nn.Tanh),
        nn.Unflatten(-1, (slots, levels)))
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "logits")]),
        in_keys={"logits": (GROUP, "logits")}, out_keys=[(GROUP, "action")], spec=env.full_action_spec[GROUP, "action"],
        distribution_class=SlotLevels, return_log_prob=True, log_prob_key=(GROUP, "action_log_prob"))
    critic_net = MultiAgentMLP(n_agent_inputs=observations, n_agent_outputs=1, n_agents=n_agents, centralised=True,
                               share_params=True, depth=2, num_cells=cells, activation_class=nn.Tanh)
    critic = TensorDictModule(critic_net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "state_value")])
    return actor, critic


def train(config: dict, total_frames: int, frames_per_batch: int, epochs: int = 4, minibatch: int = 64,
          lr: float = 3e-4, gamma: float = 0.9, seed: int = 0) -> tuple[ProbabilisticActor, list[float]]:
    """MAPPO: collect ``frames_per_batch`` scene steps, GAE with the centralised critic, ``epochs`` passes of the
    clipped loss over minibatches. Returns the actor and each batch's mean reward."""
    torch.manual_seed(seed)
    env = make_env(config, seed)
    actor, critic = make_modules(env)
    loss = ClipPPOLoss(actor_network=actor, critic_network=critic, clip_epsilon=0.2, entropy_coeff=0.01,
                       normalize_advantage=False)
    loss.set_keys(reward=(GROUP, "reward"), action=(GROUP, "action"), value=(GROUP, "state_value"),
                  sample_log_prob=(GROUP, "action_log_prob"), done=(GROUP, "done"),
                  terminated=(GROUP, "terminated"))
    loss.make_value_estimator(ValueEstimators.GAE, gamma=gamma, lmbda=0.95)
    optimiser = torch.optim.Adam(loss.parameters(), lr)
    collector = Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=total_frames,
                          auto_register_policy_transforms=False)
    buffer = ReplayBuffer(storage=LazyTensorStorage(frames_per_batch), sampler=SamplerWithoutReplacement(),
                          batch_size=min(minibatch, frames_per_batch))
    rewards = []
    for batch in collector:
        with torch.no_grad():
            loss.value_estimator(batch, params=loss.critic_network_params,
                                 target_params=loss.target_critic_network_params)
        buffer.extend(batch.reshape(-1))
        for _ in range(epochs * max(1, frames_per_batch // buffer.batch_size)):
            terms = loss(buffer.sample())
            total = terms["loss_objective"] + terms["loss_critic"] + terms["loss_entropy"]
            optimiser.zero_grad()
            total.backward()
            nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
            optimiser.step()
        collector.update_policy_weights_()
        rewards.append(float(batch["next", GROUP, "reward"].mean()))
        print(f"frames {len(rewards) * frames_per_batch:>6}: mean reward {rewards[-1]:+.4f}", flush=True)
    collector.shutdown()
    return actor, rewards


class TorchRLPolicy:
    """The trained actor as a coopenv policy: every live CAV's action at once (``act_all``), most likely levels."""

    name = "mappo"

    def __init__(self, actor: ProbabilisticActor):
        self.net = actor.module[0].module  # the MLP and its reshape: (cavs, obs) -> (cavs, slots, levels)

    def act_all(self, env, observations: dict) -> dict:
        agents = list(env.possible_agents)
        stacked = np.stack([observations.get(a, np.zeros(env.observation_space(a).shape, np.float32))
                            for a in agents])
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            levels = self.net(torch.as_tensor(stacked, dtype=torch.float32)).argmax(-1).numpy()
        return {a: levels[agents.index(a)] for a in env.agents}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--total-frames", type=int, default=4096, help="scene steps to train on")
    parser.add_argument("--frames-per-batch", type=int, default=256)
    parser.add_argument("--detector", default="oracle")
    parser.add_argument("--budget", default="cv2x-7.2")
    parser.add_argument("--episodes", type=int, default=2, help="evaluation episodes")
    parser.add_argument("--frames", type=int, default=50, help="frames per episode")
    parser.add_argument("--out", default="runs/mappo")
    args = parser.parse_args(argv)

    config = {"detector": args.detector, "budget": args.budget, "max_cycles": args.frames,
              "cache": 8, "episode_seeds": 8}  # train on a fixed pool of 8 pre-rolled scenes
    actor, _ = train(config, args.total_frames, min(args.frames_per_batch, args.total_frames))
    Path(args.out).mkdir(parents=True, exist_ok=True)
    torch.save(actor.state_dict(), Path(args.out) / "actor.pt")

    held_out = {"detector": args.detector, "max_cycles": args.frames}
    results = [evaluate(TorchRLPolicy(actor), "mappo", episodes=args.episodes, seed=1000, budget=args.budget,
                        **held_out)]
    for name in ("random", "knapsack"):
        results.append(evaluate(make_policy(name), name, episodes=args.episodes, seed=1000, budget=args.budget,
                                **held_out))
    print(markdown_table(results))
    print(f"\nactor weights saved to {Path(args.out) / 'actor.pt'}")


if __name__ == "__main__":
    main()
