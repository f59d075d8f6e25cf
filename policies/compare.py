"""AP against communication cost: run a request policy over fixed-seed episodes and report detection AP
over the whole run (vehicles at IoU 0.5 / 0.7, pedestrians at 0.1), the bytes sent per link and per frame
(mean, and log2 as Where2comm reports it), the rate in Mbit/s at 10 Hz and the share of requests dropped;
and, episodes being the independent units, the mean and a 95% Student-t interval over episodes of each
episode's mean reward and vehicle AP@0.7. Sweep budgets, and tabulate (Markdown, CSV) and plot (PNG) the result.

    result = evaluate(make_policy("knapsack"), episodes=5, budget="cv2x-7.2")
    results = sweep({"knapsack": make_policy("knapsack"), ...}, budgets=("dsrc-3.6", "cv2x-7.2", "dsrc-27"))

A policy with ``act_all(env, observations) -> actions`` (the evaluation-only :class:`coopenv.clairvoyant.Clairvoyant`)
is given the environment and acts for every agent at once.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np
from scipy.stats import t as student_t

from coopenv.backends import make_backend
from coopenv.comm import FRAME_RATE
from coopenv.coop_perception import CoopPerceptionEnv
from coopenv.episode_cache import EpisodeCache
from perception.datasets.samples import SceneLayout, fixed_group
from perception.datasets.scene import Frame
from perception.evaluation.conventions import (
    ap_sort,
    cav_names,
    check_conventions,
    evaluation_ground_truth,
    kept_detections,
    opencood_order,
)
from perception.evaluation.metrics import APEvaluator
from perception.utils.io import atomic_write

__all__ = ["Evaluation", "evaluate", "policy_actions", "sweep", "t_interval", "markdown_table", "write_csv",
           "pareto_plot"]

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
    airtime_per_frame: float  # per agent and frame: the bytes on the air in its medium (per receiver: its own)
    link_bytes: float  # mean payload of a served request (a link's message)
    log2_link_bytes: float
    mbit_per_s: float  # bytes_per_frame at 10 frames per second
    requests: int
    dropped_share: float
    mean_reward: float  # over every agent and frame
    mean_quality_gain: float  # quality(fused) - quality(ego only)
    # Over episodes (the independent units): the mean of each episode's value and the half-width of its 95%
    # Student-t interval (None with one episode).
    reward_episode_mean: float
    reward_ci95: float | None
    ap_vehicle_70_episode_mean: float  # episodes without vehicles in the ground truth left out
    ap_vehicle_70_ci95: float | None


def _act(policy, observation, space):
    return policy.act(observation) if hasattr(policy, "act") else policy(observation, space)


def policy_actions(policy, env: CoopPerceptionEnv, observations: dict) -> dict:
    """Every live agent's action: from ``act_all(env, observations)`` where the policy has it, else agent by agent."""
    if hasattr(policy, "act_all"):
        return policy.act_all(env, observations)
    return {a: _act(policy, observations[a], env.action_space(a)) for a in env.agents}


def _scored(agent: str, info: dict, scene: Frame | None, env: CoopPerceptionEnv) -> list[tuple[dict, dict]]:
    """The (detections, ground truth) pairs one agent's rich info adds to AP. coopenv's conventions (``scene`` None):
    the info's own. OpenCOOD's: only the frame's OpenCOOD ego scores, on the ground truth its partner slots' CAVs
    list, with its detections cropped (:mod:`perception.evaluation.conventions`)."""
    if scene is None:
        return [(info["detections"], info["ground_truth"])]
    ego = opencood_order(cav_names(scene))[0]
    if list(scene.cavs)[ego] != agent:
        return []
    layout = SceneLayout.from_frame(scene)
    group = fixed_group(layout, 1 + env.partners, env.config.scene.communication_range, ego)
    boxes, labels, _ = evaluation_ground_truth(layout, group, None, "opencood")
    detections = info["detections"]
    keep = kept_detections(detections["boxes"], None, "opencood")
    return [({key: np.asarray(value)[keep] for key, value in detections.items()}, {"boxes": boxes, "labels": labels})]


def evaluate(policy, name: str | None = None, episodes: int = 5, seed: int = 0, budget: str | int = "cv2x-7.2",
             env: CoopPerceptionEnv | None = None, conventions: str = "coopenv", **env_config) -> Evaluation:
    """Run ``policy`` (``act(observation)``, ``(observation, action_space) -> action`` or ``act_all(env,
    observations) -> actions``) for every agent of ``episodes`` episodes with seeds ``seed``, ``seed + 1``, ... in
    ``env`` (or one built from ``env_config`` and ``budget``; pre-rolled for an ``act_all`` policy, so that the
    fusion memo serves what it previews again). ``conventions="opencood"`` scores AP as OpenCOOD does: one receiver
    a frame (OpenCOOD's ego), its ground truth rebuilt by OpenCOOD's rules, frame-order AP; the other measures
    are the same."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    sort = ap_sort(check_conventions(conventions))
    if env is None:
        config = {"cache": 1, **env_config} if hasattr(policy, "act_all") else env_config
        env = CoopPerceptionEnv(budget=budget, **config)
    if hasattr(policy, "check_env"):  # a policy file for other levels or partner slots: refused before it acts
        policy.check_env(env)
    evaluator = APEvaluator(iou_thresholds=AP_THRESHOLDS, sort=sort)
    frames = requests = dropped = 0
    taken, airtime, link, reward, gain, episode_rewards, episode_aps = [], [], [], [], [], [], []
    for episode in range(episodes):
        observations, _ = env.reset(seed=seed + episode)
        per_episode = APEvaluator(iou_thresholds={0: (0.7,)}, sort=sort)
        start = len(reward)
        while env.agents:
            scene = None if conventions == "coopenv" else env.scene_frame
            observations, rewards, _, _, _ = env.step(policy_actions(policy, env, observations))
            for agent, info in env.details().items():  # the rich infos, whatever the env returns
                for d, gt in _scored(agent, info, scene, env):
                    for scored in (evaluator, per_episode):
                        scored.add(d["boxes"], d["scores"], gt["boxes"], d["labels"], gt["labels"])
                frames += 1
                taken.append(info["bytes"])
                airtime.append(info["airtime_bytes"])
                link += list(info["link_bytes"].values())
                requests += len(info["requested"])
                dropped += len(info["dropped"])
                reward.append(rewards[agent])
                gain.append(info["quality"] - info["quality_ego"])
        episode_rewards.append(float(np.mean(reward[start:])))
        episode_aps.append(100 * per_episode.result()[0][0.7])
    ap = evaluator.result()
    link_mean = float(np.mean(link)) if link else 0.0
    per_frame = float(np.mean(taken))
    reward_mean, reward_ci = t_interval(episode_rewards)
    ap_mean, ap_ci = t_interval([v for v in episode_aps if not math.isnan(v)])
    return Evaluation(
        policy=name or getattr(policy, "name", type(policy).__name__), budget=str(budget),
        budget_bytes=env.budget, episodes=episodes, agent_frames=frames,
        ap_vehicle_50=100 * ap[0][0.5], ap_vehicle_70=100 * ap[0][0.7], ap_pedestrian_10=100 * ap[1][0.1],
        bytes_per_frame=per_frame, airtime_per_frame=float(np.mean(airtime)), link_bytes=link_mean,
        log2_link_bytes=math.log2(link_mean) if link_mean else 0.0,
        mbit_per_s=per_frame * 8 * FRAME_RATE / 1e6, requests=requests,
        dropped_share=dropped / requests if requests else 0.0, mean_reward=float(np.mean(reward)),
        mean_quality_gain=float(np.mean(gain)), reward_episode_mean=reward_mean, reward_ci95=reward_ci,
        ap_vehicle_70_episode_mean=ap_mean, ap_vehicle_70_ci95=ap_ci)


def t_interval(values: Sequence[float], confidence: float = 0.95) -> tuple[float, float | None]:
    """The mean of ``values`` (independent units, e.g. episodes) and the half-width of its Student-t confidence
    interval, ``t(n - 1) * s / sqrt(n)``; no interval (None) for one value, NaN mean for none."""
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    x = np.asarray(values, dtype=np.float64)
    if len(x) == 0:
        return math.nan, None
    mean = float(x.mean())
    if len(x) == 1:
        return mean, None
    return mean, float(student_t.ppf((1 + confidence) / 2, len(x) - 1)) * float(x.std(ddof=1)) / math.sqrt(len(x))


def sweep(policies: Mapping[str, object], budgets: Sequence[str | int] = ("dsrc-3.6", "cv2x-7.2", "dsrc-27"),
          episodes: int = 5, seed: int = 0, detector="oracle", progress: Callable | None = None,
          conventions: str = "coopenv", **env_config) -> list[Evaluation]:
    """Every policy at every budget on the same episodes. The episodes are rolled once (traffic, LiDAR,
    detector work) and shared by all runs; ``progress(done, total)`` is called after each run; AP under
    ``conventions`` (:func:`evaluate`)."""
    check_conventions(conventions)
    backend = make_backend(detector)
    cache = EpisodeCache(episodes)
    results, total = [], len(policies) * len(budgets)
    for budget in budgets:
        env = CoopPerceptionEnv(detector=backend, cache=cache, budget=budget, **env_config)
        for name, policy in policies.items():
            results.append(evaluate(policy, name, episodes, seed, budget, env=env, conventions=conventions))
            if progress is not None:
                progress(len(results), total)
    return results


def _plain(key: str, fmt: str) -> Callable[[dict], str]:
    return lambda values: fmt.format(values[key])


def _interval(key: str, fmt: str) -> Callable[[dict], str]:
    """``key``'s mean over episodes, with `` ± `` its 95% interval's half-width where there is one."""
    def cell(values: dict) -> str:
        mean, half = values[f"{key}_episode_mean"], values[f"{key}_ci95"]
        return fmt.format(mean) + ("" if half is None else " ± " + fmt.format(half).lstrip("+"))
    return cell


_COLUMNS = (("policy", _plain("policy", "{}")), ("budget", _plain("budget", "{}")),
            ("AP@0.5 veh", _plain("ap_vehicle_50", "{:.1f}")), ("AP@0.7 veh", _plain("ap_vehicle_70", "{:.1f}")),
            ("AP@0.7 veh / episode", _interval("ap_vehicle_70", "{:.1f}")),
            ("AP@0.1 ped", _plain("ap_pedestrian_10", "{:.1f}")), ("kB / frame", _plain("bytes_per_frame", "{:.1f}")),
            ("airtime kB / frame", _plain("airtime_per_frame", "{:.1f}")), ("Mbit/s", _plain("mbit_per_s", "{:.2f}")),
            ("log2 B / link", _plain("log2_link_bytes", "{:.1f}")),
            ("dropped", _plain("dropped_share", "{:.0%}")), ("reward / episode", _interval("reward", "{:+.3f}")))


def markdown_table(results: Sequence[Evaluation]) -> str:
    """The results as a Markdown table (kB per frame per agent, including handshakes, and on the air in its medium;
    AP over the whole run, and per episode as its mean ± the half-width of a 95% Student-t interval over episodes,
    as is the reward)."""
    lines = ["| " + " | ".join(c for c, _ in _COLUMNS) + " |", "|" + " --- |" * len(_COLUMNS)]
    for r in results:
        values = asdict(r)
        values["bytes_per_frame"] /= 1000
        values["airtime_per_frame"] /= 1000
        lines.append("| " + " | ".join(cell(values) for _, cell in _COLUMNS) + " |")
    return "\n".join(lines)


def write_csv(results: Sequence[Evaluation], path: str | os.PathLike) -> None:
    """All fields of every result, one row each; written atomically."""
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=list(asdict(results[0])))
    writer.writeheader()
    writer.writerows(asdict(r) for r in results)
    atomic_write(path, lambda handle: handle.write(text.getvalue().encode()))


# The x axis of pareto_plot by its ``log2`` option: label, each result's value (None: not drawn), the budget's value.
_X_AXES = {
    None: ("Mbit/s received per vehicle (10 Hz)", lambda r: r.mbit_per_s,
           lambda budget: budget * 8 * FRAME_RATE / 1e6),
    "frame": ("log2 bytes received per vehicle and frame", lambda r: math.log2(r.bytes_per_frame)
              if r.bytes_per_frame > 0 else None, math.log2),
    "link": ("log2 bytes per served link", lambda r: r.log2_link_bytes if r.link_bytes > 0 else None, math.log2),
}
_MARKERS = "os^DvP*X<>hp"


def _marker_styles(names: Sequence[str]) -> dict[str, tuple[str, float]]:
    """Each policy's marker shape and area, largest first, so that points which coincide stay visible when drawn
    in this order."""
    step = 90 / max(len(names) - 1, 1)
    return {n: (_MARKERS[k % len(_MARKERS)], 120 - step * k) for k, n in enumerate(names)}


def pareto_plot(results: Sequence[Evaluation], path: str | os.PathLike, metric: str = "ap_vehicle_50",
                log2: str | None = None) -> None:
    """AP against Mbit/s, one panel per budget, each policy a point; the Pareto front of each panel drawn.
    ``log2="frame"``: against log2 of the bytes received per vehicle and frame, ``"link"``: of a served link's
    mean bytes (as Where2comm reports it; a policy that was served no link is left out). Each policy has its own
    marker shape and size, drawn largest first, so that coinciding points stay visible."""
    if log2 not in _X_AXES:
        raise ValueError(f"log2 must be None, 'frame' or 'link', got {log2!r}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x_label, x_of, budget_x = _X_AXES[log2]
    budgets = list(dict.fromkeys(r.budget for r in results))
    figure, axes = plt.subplots(1, len(budgets), figsize=(4.2 * len(budgets), 3.8), squeeze=False)
    names = list(dict.fromkeys(r.policy for r in results))
    colours = {n: plt.cm.tab10(k % 10) for k, n in enumerate(names)}
    styles = _marker_styles(names)
    legend = {}
    for axis, budget in zip(axes[0], budgets, strict=True):
        rows = [r for r in results if r.budget == budget]
        points = [(r, x_of(r), getattr(r, metric)) for r in sorted(rows, key=lambda r: names.index(r.policy))]
        points = [(r, x, y) for r, x, y in points if x is not None]
        for z, (r, x, y) in enumerate(points):
            marker, size = styles[r.policy]
            legend[r.policy] = axis.scatter(x, y, color=colours[r.policy], marker=marker, s=size, zorder=3 + z,
                                            edgecolors="black", linewidths=0.4, label=r.policy)
        front = pareto_front([(x, y) for _, x, y in points])
        axis.plot(*zip(*front, strict=True), color="gray", linewidth=0.8, linestyle="--")
        axis.axvline(budget_x(rows[0].budget_bytes), color="black", linewidth=0.6, linestyle=":")
        axis.set_title(f"budget {budget}")
        axis.set_xlabel(x_label)
        axis.set_ylabel({"ap_vehicle_50": "AP@0.5 vehicles (%)", "ap_vehicle_70": "AP@0.7 vehicles (%)",
                         "ap_pedestrian_10": "AP@0.1 pedestrians (%)"}.get(metric, metric))
    handles = [legend[n] for n in names if n in legend]
    figure.legend(handles, [h.get_label() for h in handles], loc="lower center", ncol=min(len(names), 6), fontsize=8)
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
