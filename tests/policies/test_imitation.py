import numpy as np
import pytest

from coopenv.baselines import make_policy
from coopenv.lidar import LidarSimulator
from coopenv.observation import EGO, SLOT
from policies.imitation import clone, demonstrations
from policies.sb3 import train

FAST = {"detector": "oracle", "lidar": LidarSimulator(8, 256), "max_cycles": 12}
BUDGETS = [{"budget": "dsrc-3.6"}, {"budget": "cv2x-7.2"}]


def test_demonstrations_hold_every_agent_step_with_discounted_returns():
    teacher = make_policy("where2comm-fresh")
    bandit = demonstrations(teacher, FAST, BUDGETS, seeds=[0, 1], gamma=0.0)
    assert len(bandit) == 2 * 2 * 12 * 4 and bandit.observations.shape[1] == len(EGO) + 3 * len(SLOT)
    assert bandit.actions.shape == (len(bandit), 3) and bandit.actions.max() > 0
    discounted = demonstrations(teacher, FAST, BUDGETS[:1], seeds=[0], gamma=0.5)
    same = demonstrations(teacher, FAST, BUDGETS[:1], seeds=[0], gamma=0.0)
    np.testing.assert_array_equal(discounted.actions, same.actions)
    # Each agent's steps are stored last first: the return of a step is its reward plus half the next's return.
    rewards, returns = same.returns[:12], discounted.returns[:12]
    np.testing.assert_allclose(returns[1:], rewards[1:] + 0.5 * returns[:-1], rtol=1e-5, atol=1e-6)
    assert returns[0] == pytest.approx(rewards[0])
    with pytest.raises(ValueError, match="gamma"):
        demonstrations(teacher, FAST, BUDGETS, seeds=[0], gamma=2.0)
    with pytest.raises(ValueError, match="no agent-steps"):
        demonstrations(teacher, FAST, BUDGETS, seeds=[], gamma=0.0)


def test_training_from_a_clone_starts_where_the_baseline_acts():
    """Cloned, the network acts as the latency-aware where2comm on most of its agent-steps before PPO starts, and
    its critic predicts the discounted returns those actions got; on scenes it was not cloned on it still acts as
    the baseline far more often than the same network untrained does."""
    import torch

    teacher = make_policy("where2comm-fresh")
    config = {**FAST, "cache": 2, "episode_seeds": 2}
    model = train("ppo", total_timesteps=0, env_config=config, n_envs=2, env_configs=BUDGETS, progress_bar=False,
                  algo_kwargs={"n_steps": 16, "batch_size": 64, "gamma": 0.0}, imitate=teacher)
    assert model.imitation_match > 0.8
    demos = demonstrations(teacher, FAST, BUDGETS, seeds=[0, 1], gamma=0.0)  # the scenes it was cloned on
    held_out = demonstrations(teacher, FAST, BUDGETS, seeds=[2, 3], gamma=0.0)
    fresh = train("ppo", total_timesteps=0, env_config=config, n_envs=2, env_configs=BUDGETS, progress_bar=False,
                  algo_kwargs={"n_steps": 16, "batch_size": 64, "gamma": 0.0}, seed=1)

    def match(network, d):
        return (network.predict(d.observations, deterministic=True)[0] == d.actions).all(axis=1).mean()

    assert match(fresh, demos) < 0.3
    assert match(model, held_out) > 0.4 and match(model, held_out) > match(fresh, held_out) + 0.15
    # The critic: the returns (gamma 0: the rewards) of the cloned scenes, explained to within a few per cent.
    with torch.no_grad():
        values = model.policy.predict_values(torch.as_tensor(demos.observations)).squeeze(-1).numpy()
    assert ((values - demos.returns) ** 2).mean() < 0.1 * demos.returns.var()
    assert clone(fresh.policy, demos, updates=3) < model.imitation_match  # a few updates are not enough
    with pytest.raises(ValueError, match="updates"):
        clone(fresh.policy, demos, updates=0)
