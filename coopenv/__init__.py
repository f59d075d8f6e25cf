"""coopenv: a multi-agent RL environment for bandwidth-constrained cooperative perception.

    import coopenv, gymnasium
    parallel = coopenv.parallel_env(scenario="intersection", detector="oracle")   # PettingZoo ParallelEnv
    aec = coopenv.env()                                                           # PettingZoo AEC
    single = gymnasium.make("coopenv/CoopPerception-v0")                          # one ego, Gymnasium
"""

from coopenv.coop_perception import CoopPerceptionEnv, env, parallel_env
from coopenv.gym_env import CoopPerceptionGym, register_envs

register_envs()

__all__ = ["CoopPerceptionEnv", "CoopPerceptionGym", "env", "parallel_env"]
