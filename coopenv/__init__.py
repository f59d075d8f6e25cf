"""coopenv: a multi-agent RL environment for bandwidth-constrained cooperative perception.

    import coopenv, gymnasium
    parallel = coopenv.parallel_env(scenario="intersection", detector="oracle")   # PettingZoo ParallelEnv
    aec = coopenv.env()                                                           # PettingZoo AEC
    single = gymnasium.make("coopenv/CoopPerception-v0")                          # one ego, Gymnasium
    policy = coopenv.make_policy("where2comm")                                    # a rule baseline by name

The environment's keywords are listed by ``coopenv.KEYWORDS`` (each checked in :mod:`coopenv.config`); the
channel is :mod:`coopenv.channel`, its conditions :mod:`coopenv.conditions`, the reward :mod:`coopenv.rewards`.
"""

from coopenv.baselines import make_policy, policy_names
from coopenv.conditions import Conditions, Latency, Loss
from coopenv.config import KEYWORDS
from coopenv.coop_perception import CoopPerceptionEnv, env, parallel_env
from coopenv.gym_env import CoopPerceptionGym, register_envs
from coopenv.rewards import Reward

register_envs()

__all__ = ["CoopPerceptionEnv", "CoopPerceptionGym", "env", "parallel_env", "make_policy", "policy_names", "KEYWORDS",
           "Conditions", "Latency", "Loss", "Reward"]
