"""The README's quickstart code runs as written (the training snippet with fewer steps and episodes)."""

import re
from pathlib import Path

import pytest

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()
SNIPPETS = re.findall(r"```python\n(.*?)```", README, flags=re.S)
# What the training snippet shrinks to run in seconds: (as written, as run).
SHORTER = (("episodes=3)", 'episodes=1, max_cycles=3, detector="oracle")'),
           ("total_timesteps=50_000", "total_timesteps=256"),
           ('"cache": 8, "episode_seeds": 8}', '"cache": 1, "episode_seeds": 1, "max_cycles": 4}, n_envs=1, '
                                               'algo_kwargs={"n_steps": 64, "batch_size": 64}'))


def snippet(marker: str) -> str:
    found = [s for s in SNIPPETS if marker in s]
    assert len(found) == 1, f"the README has {len(found)} python snippets with {marker!r}"
    return found[0]


def test_the_rl_quickstart_runs():
    namespace = {}
    exec(compile(snippet("coopenv.parallel_env("), "README", "exec"), namespace)
    assert namespace["env"].agents == [] and namespace["single"].observation_space is not None


def test_the_baselines_and_training_snippet_runs_shortened():
    code = snippet("policies.sweep(")
    for written, run in SHORTER:
        assert written in code, f"the README's training snippet no longer says {written!r}"
        code = code.replace(written, run)
    namespace = {}
    exec(compile(code, "README", "exec"), namespace)
    assert len(namespace["results"]) == 3 * 3 and namespace["model"] is not None  # 3 policies x 3 budgets


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_the_perception_quickstart_and_ap_snippets_run():
    namespace = {}
    exec(compile(snippet("CooperativeDetector.from_pretrained") + snippet("APEvaluator("), "README", "exec"),
         namespace)
    result = namespace["evaluator"].result()
    assert set(result) <= {0, 1} and 0.3 in result[0]
