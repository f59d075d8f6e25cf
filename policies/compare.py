"""AP against communication cost: run a request policy over fixed-seed episodes and report detection AP
over the whole run (vehicles at IoU 0.5 / 0.7, pedestrians at 0.1), the bytes sent per link and per frame
(mean, and log2 as Where2comm reports it), the rate in Mbit/s at 10 Hz and the share of requests dropped;
sweep budgets, and tabulate (Markdown, CSV) and plot (PNG) the result.

    result = evaluate(make_policy("knapsack"), episodes=5, budget="cv2x-7.2")
    results = sweep({"knapsack": make_policy("knapsack"), ...}, budgets=("dsrc-3.6", "cv2x-7.2", "dsrc-27"))
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from coopenv.backends import make_backend
from coopenv.comm import FRAME_RATE
from coopenv.coop_perception import CoopPerceptionEnv
from coopenv.episode_cache import EpisodeCache
from perception.io import atomic_write
from perception.metrics import APEvaluator

__all__ = ["Evaluation", "evaluate", "sweep", "markdown_table", "write_csv", "pareto_plot"]

AP_THRESHOLDS = {0: (0.5, 0.7), 1: (0.1,)}


@dataclass
class Evaluation:
    """One policy at one budget over the evaluation episodes (AP in percent)."""

    policy: str
    budget: str
    budget_bytes: int
    episodes: int
    agent_frames: int
    ap_vehicle_50: float
    ap_vehicle_70: float
    ap_pedestrian_10: float
    bytes_per_frame: float  # per agent and frame: handshakes plus payloads taken in
    link_bytes: float  # mean payload of a served request (a link's message)
    log2_link_bytes: float
    mbit_per_s: float  # bytes_per_frame at 10 frames per second
    requests: int
    dropped_share: float
    mean_reward: float
    mean_quality_gain: float  # quality(fused) - quality(ego only)


def _act(policy, observation, space):
    return policy.act(observation) if hasattr(policy, "act") else policy(observation, space)


def evaluate(policy, name: str | None = None, episodes: int = 5, seed: int = 0, budget: str | int = "cv2x-7.2",
             env: CoopPerceptionEnv | None = None, **env_config) -> Evaluation:
    """Run ``policy`` (``act(observation)`` or ``(observation, action_space) -> action``) for every agent of
    ``episodes`` episodes with seeds ``seed``, ``seed + 1``, ... in ``env`` (or one built from
    ``env_config`` and ``budget``)."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    env = env or CoopPerceptionEnv(budget=budget, **env_config)
    evaluator = APEvaluator(iou_thresholds=AP_THRESHOLDS)
    frames = requests = dropped = 0
    taken, link, reward, gain = [], [], [], []
    for episode in range(episodes):
        observations, _ = env.reset(seed=seed + episode)
        while env.agents:
            actions = {a: _act(policy, observations[a], env.action_space(a)) for a in env.agents}
            observations, rewards, _, _, infos = env.step(actions)
            for agent, info in infos.items():
                d, gt = info["detections"], info["ground_truth"]
                evaluator.add(d["boxes"], d["scores"], gt["boxes"], d["labels"], gt["labels"])
                frames += 1
                taken.append(info["bytes"])
                link += list(info["link_bytes"].values())
                requests += len(info["requested"])
                dropped += len(info["dropped"])
                reward.append(rewards[agent])
                gain.append(info["quality"] - info["quality_alone"])
    ap = evaluator.result()
    link_mean = float(np.mean(link)) if link else 0.0
    per_frame = float(np.mean(taken))
    return Evaluation(
        policy=name or getattr(policy, "name", type(policy).__name__), budget=str(budget),
        budget_bytes=env.budget, episodes=episodes, agent_frames=frames,
        ap_vehicle_50=100 * ap[0][0.5], ap_vehicle_70=100 * ap[0][0.7], ap_pedestrian_10=100 * ap[1][0.1],
        bytes_per_frame=per_frame, link_bytes=link_mean, log2_link_bytes=math.log2(link_mean) if link_mean else 0.0,
        mbit_per_s=per_frame * 8 * FRAME_RATE / 1e6, requests=requests,
        dropped_share=dropped / requests if requests else 0.0, mean_reward=float(np.mean(reward)),
        mean_quality_gain=float(np.mean(gain)))


def sweep(policies: Mapping[str, object], budgets: Sequence[str | int] = ("dsrc-3.6", "cv2x-7.2", "dsrc-27"),
          episodes: int = 5, seed: int = 0, detector="oracle", progress: Callable | None = None,
          **env_config) -> list[Evaluation]:
    """Every policy at every budget on the same episodes. The episodes are rolled once (traffic, LiDAR,
    detector work) and shared by all runs; ``progress(done, total)`` is called after each run."""
    backend = make_backend(detector)
    cache = EpisodeCache(episodes)
    results, total = [], len(policies) * len(budgets)
    for budget in budgets:
        env = CoopPerceptionEnv(detector=backend, cache=cache, budget=budget, **env_config)
        for name, policy in policies.items():
            results.append(evaluate(policy, name, episodes, seed, budget, env=env))
            if progress is not None:
                progress(len(results), total)
    return results


_COLUMNS = (("policy", "policy", "{}"), ("budget", "budget", "{}"), ("AP@0.5 veh", "ap_vehicle_50", "{:.1f}"),
            ("AP@0.7 veh", "ap_vehicle_70", "{:.1f}"), ("AP@0.1 ped", "ap_pedestrian_10", "{:.1f}"),
            ("kB / frame", "bytes_per_frame", "{:.1f}"), ("Mbit/s", "mbit_per_s", "{:.2f}"),
            ("log2 B / link", "log2_link_bytes", "{:.1f}"), ("dropped", "dropped_share", "{:.0%}"),
            ("reward", "mean_reward", "{:+.3f}"))


def markdown_table(results: Sequence[Evaluation]) -> str:
    """The results as a Markdown table (kB per frame per agent, including handshakes)."""
    lines = ["| " + " | ".join(c for c, _, _ in _COLUMNS) + " |", "|" + " --- |" * len(_COLUMNS)]
    for r in results:
        values = asdict(r)
        values["bytes_per_frame"] /= 1000
        lines.append("| " + " | ".join(fmt.format(values[key]) for _, key, fmt in _COLUMNS) + " |")
    return "\n".join(lines)


def write_csv(results: Sequence[Evaluation], path: str | os.PathLike) -> None:
    """All fields of every result, one row each; written atomically."""
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=list(asdict(results[0])))
    writer.writeheader()
    writer.writerows(asdict(r) for r in results)
    atomic_write(path, lambda handle: handle.write(text.getvalue().encode()))


def pareto_plot(results: Sequence[Evaluation], path: str | os.PathLike, metric: str = "ap_vehicle_50") -> None:
    """AP against Mbit/s, one panel per budget, each policy a point; the Pareto front of each panel drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    budgets = list(dict.fromkeys(r.budget for r in results))
    figure, axes = plt.subplots(1, len(budgets), figsize=(4.2 * len(budgets), 3.8), squeeze=False)
    names = list(dict.fromkeys(r.policy for r in results))
    colours = {n: plt.cm.tab10(k % 10) for k, n in enumerate(names)}
    for axis, budget in zip(axes[0], budgets, strict=True):
        rows = [r for r in results if r.budget == budget]
        for r in rows:
            axis.scatter(r.mbit_per_s, getattr(r, metric), color=colours[r.policy], label=r.policy, s=30)
        front = pareto_front([(r.mbit_per_s, getattr(r, metric)) for r in rows])
        axis.plot(*zip(*front, strict=True), color="gray", linewidth=0.8, linestyle="--")
        axis.axvline(rows[0].budget_bytes * 8 * FRAME_RATE / 1e6, color="black", linewidth=0.6, linestyle=":")
        axis.set_title(f"budget {budget}")
        axis.set_xlabel("Mbit/s received per vehicle (10 Hz)")
        axis.set_ylabel({"ap_vehicle_50": "AP@0.5 vehicles (%)", "ap_vehicle_70": "AP@0.7 vehicles (%)",
                         "ap_pedestrian_10": "AP@0.1 pedestrians (%)"}.get(metric, metric))
    handles, labels = axes[0][0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="lower center", ncol=min(len(names), 6), fontsize=8)
    figure.tight_layout(rect=(0, 0.12, 1, 1))
    try:
        atomic_write(path, lambda handle: figure.savefig(handle, dpi=120, format="png"))
    finally:
        plt.close(figure)


def pareto_front(points: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    """The points no other point beats on both cost (lower) and quality (higher), by increasing cost."""
    front, best = [], -math.inf
    for cost, value in sorted(points, key=lambda p: (p[0], -p[1])):
        if value > best:
            front.append((cost, value))
            best = value
    return front
