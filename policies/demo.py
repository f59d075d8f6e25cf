"""The main job (``coopenv demo``): every baseline and the shipped PPO policy on the embedded default scene
(highway-env intersection, four CAVs, the shipped lite detector) at the three V2X link rates, on fixed-seed
episodes; a table, a CSV, a Pareto plot of AP against bytes and one short episode as a GIF (who asked whom for
what)."""

from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

from coopenv.baselines import make_policy
from coopenv.coop_perception import CoopPerceptionEnv
from policies.compare import Evaluation, markdown_table, pareto_plot, sweep, write_csv
from policies.pretrained import DEFAULT_POLICY, load_pretrained_policy
from policies.video import episode_frames, write_video

__all__ = ["BASELINES", "BUDGETS", "run_demo"]

BASELINES = ("none", "boxes", "all-full", "random", "nearest-1", "where2comm", "where2comm-fresh", "when2com",
             "knapsack", "oldest-first")
BUDGETS = ("dsrc-3.6", "cv2x-7.2", "dsrc-27")


def run_demo(detector: str, policy: str | None = DEFAULT_POLICY, episodes: int = 3, frames: int = 60,
             seed: int = 1000, out: str | Path = "coopenv-demo", progress: bool = True,
             video_frames: int = 20) -> list[Evaluation]:
    """Evaluate the baselines (and ``policy``: a shipped name or a saved policy file) at :data:`BUDGETS`;
    write ``results.csv``, ``results.md``, ``pareto.png`` and, unless ``video_frames`` is 0, ``episode.gif`` (the
    first episode's first ``video_frames`` frames, at most ``frames``, at C-V2X 7.2 with ``policy``, or
    ``where2comm`` without one) to ``out``."""
    policies = {name: make_policy(name) for name in BASELINES}
    if policy is not None:
        policies["ppo"] = load_pretrained_policy(policy)
    bar = tqdm(total=len(policies) * len(BUDGETS), desc="demo", unit="run", disable=not progress)

    def advance(done, total):
        bar.update(done - bar.n)

    try:
        results = sweep(policies, budgets=BUDGETS, episodes=episodes, seed=seed, detector=detector,
                        max_cycles=frames, progress=advance)
    finally:
        bar.close()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(results, out / "results.csv")
    (out / "results.md").write_text(markdown_table(results) + "\n")
    pareto_plot(results, out / "pareto.png")
    if video_frames:
        env = CoopPerceptionEnv(detector=detector, budget="cv2x-7.2", max_cycles=min(video_frames, frames),
                                render_mode="rgb_array")
        write_video(episode_frames(env, policies.get("ppo", policies["where2comm"]), seed), out / "episode.gif")
    return results
