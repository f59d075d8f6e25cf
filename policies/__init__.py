"""Learned policies for coopenv: parameter-shared training (SB3, RLlib for clusters), the shipped policies, and
comparisons of AP against bytes with every baseline (the baselines themselves are ``coopenv.baselines``).

    policies.sb3          train / save_policy / load_policy (SuperSuit parameter sharing, SB3)
    policies.rllib        the same training on RLlib's multi-agent API
    policies.imitation    cloning a baseline before PPO
    policies.pretrained   the shipped policies (load_pretrained_policy)
    policies.compare      evaluate / sweep / tables / Pareto plots
    policies.demo, .cli   the main job and the ``coopenv`` command

The names below are the public API; each is loaded when first used.
"""

from __future__ import annotations

from perception.utils.public import lazy_exports

# Public name -> the module that defines it.
_PUBLIC = {
    "train": "policies.sb3",
    "load_policy": "policies.sb3",
    "save_policy": "policies.sb3",
    "load_pretrained_policy": "policies.pretrained",
    "policy_names": "policies.pretrained",
    "evaluate": "policies.compare",
    "sweep": "policies.compare",
    "markdown_table": "policies.compare",
    "pareto_plot": "policies.compare",
    "run_demo": "policies.demo",
}

__all__ = sorted(_PUBLIC)


__getattr__, __dir__ = lazy_exports(__name__, _PUBLIC, globals())
