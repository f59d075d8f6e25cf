"""PettingZoo-based MARL libraries this project does not wrap run coopenv as it is: TorchRL's wrapper passes its
own spec check and a 30-step rollout, Tianshou's collector gathers 30 steps, with the defaults and the oracle."""

import numpy as np
import pytest

import coopenv

torchrl = pytest.importorskip("torchrl")
tianshou = pytest.importorskip("tianshou")

DETECTORS = [{}, {"detector": "oracle"}]  # {}: every default (the learned default detector)


@pytest.mark.parametrize("config", DETECTORS, ids=["default", "oracle"])
def test_torchrl_checks_and_rolls_out_the_parallel_env(config):
    from torchrl.envs import PettingZooWrapper
    from torchrl.envs.utils import MarlGroupMapType, check_env_specs

    env = PettingZooWrapper(env=coopenv.parallel_env(max_cycles=40, **config), use_mask=True, seed=0,
                            group_map=MarlGroupMapType.ALL_IN_ONE_GROUP)
    check_env_specs(env, seed=0)
    rollout = env.rollout(30, break_when_any_done=False)
    group = next(iter(env.group_map))
    assert rollout.batch_size == (30,)
    info = rollout["next", group, "info"]
    assert info["served"].shape == (30, 4, 3) and info["pose_error"].shape == (30, 4, 3, 3)
    assert (info["frame"][:, 0] == torch_arange(30)).all()
    terms = sum(info[key] for key in ("reward_gain", "reward_bytes", "reward_dropped"))
    np.testing.assert_allclose(terms.numpy(), rollout["next", group, "reward"][..., 0].numpy(), atol=1e-6)


def torch_arange(n):
    import torch

    return torch.arange(n, dtype=torch.float32)


@pytest.mark.parametrize("config", DETECTORS, ids=["default", "oracle"])
def test_tianshou_collects_the_aec_env(config):
    from tianshou.algorithm.algorithm_base import Policy
    from tianshou.algorithm.multiagent.marl import MultiAgentPolicy
    from tianshou.data import Batch, Collector, VectorReplayBuffer
    from tianshou.env import DummyVectorEnv, PettingZooEnv

    class RandomLevels(Policy):
        def forward(self, batch, state=None, **kwargs):
            return Batch(act=np.stack([self.action_space.sample() for _ in range(len(batch.obs))]))

    def make():
        return PettingZooEnv(coopenv.env(max_cycles=40, **config))

    probe = make()
    policy = MultiAgentPolicy({a: RandomLevels(action_space=probe.action_space,
                                               observation_space=probe.observation_space) for a in probe.agents})
    collector = Collector(policy, DummyVectorEnv([make]), VectorReplayBuffer(64, 1))
    collector.reset()
    assert collector.collect(n_step=30).n_collected_steps == 30
    info = collector.buffer.info
    assert info["served"][:30].shape == (30, 3) and info["bytes"][:30].min() >= 0
    assert {"age_ms", "latency_ms", "reward_gain"} <= set(info.keys())
