"""What ``infos[agent]`` holds after ``reset`` and ``step``: flat (the default) or rich (``infos="rich"``).

Flat infos have the same keys on ``reset`` and on every ``step``, each a number or an array of fixed shape (per
partner slot, in the observation's slot order), so that libraries that build tensor specs from ``reset``'s infos
and fill them on every step (TorchRL's ``PettingZooWrapper``, BenchMARL, Tianshou's batches) carry them:

    frame, quality, quality_ego, bytes, budget, handshake_bytes, detections   numbers
    partner          (P,) int   the slot's partner as its index in ``possible_agents``; -1 for an empty slot
    requested        (P,) int   the level asked of each slot (0 nothing)
    served           (P,) int   the level transmitted within the budget (0 nothing)
    arrived, lost, dropped (P,) bool   a message reached the receiver / was lost on the air / was requested
                                but neither transmitted nor queued
    queued           (P,) bool  the request waits in its sender's queue (the shared medium; never per receiver)
    held             (P,) bool  nothing new arrived and the partner's last message was fused again (``memory``)
    airtime_bytes, backlog_bytes   numbers   the bytes on the air this frame and waiting in the queues after it,
                                in the receiver's medium (per receiver: its own bytes, and 0)
    link_bytes       (P,) int   bytes of what was transmitted
    latency_ms, age_ms (P,) float   each arrived message's latency and the age of the data fused from each slot
                                (arrived or held; 0 where nothing was: read ``arrived`` and ``held``)
    pose_error       (P, 3) float   the error of each slot partner's reported pose (dx m, dy m, dyaw deg)
    reward_<term>    number     each term of the reward (:class:`coopenv.rewards.Reward`)

``reset``'s infos hold the same keys with nothing served: zeros, but ``frame``, ``budget`` and ``partner``.
Rich infos are today's per-partner dicts keyed by partner id (``requested``, ``served``, ``latency_ms``, ...)
with the receiver's ``detections`` and ``ground_truth``; ``env.details()`` returns them after any step.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from coopenv.channel import Requests, Served
from coopenv.comm import NOTHING
from coopenv.observation import FrameView
from perception.models.head import Detections

__all__ = ["StepRecord", "flat_infos", "reset_infos", "rich_infos"]


@dataclass(frozen=True)
class StepRecord:
    """One step's outcome, as the infos read it: the frame's view, the requests, what the channel served, each
    live receiver's detections and quality (agent order) and the reward's terms."""

    frame: int
    view: FrameView
    requests: Requests
    served: Served
    detections: list[Detections]
    quality: np.ndarray
    terms: dict[str, np.ndarray]


def _slot_partners(view: FrameView, receiver: int, agent_index: dict[str, int]) -> np.ndarray:
    """(P,) each slot's partner as its index in ``possible_agents``, -1 for an empty slot."""
    return np.array([agent_index[view.ids[k]] if k >= 0 else -1 for k in view.slots[receiver].tolist()], np.int64)


def reset_infos(view: FrameView, agents: Sequence[str], possible_agents: Sequence[str], budget: int,
                term_names: Sequence[str]) -> dict[str, dict]:
    """Flat infos before any step: every key, nothing served."""
    partners = view.slots.shape[1]
    agent_index = {a: k for k, a in enumerate(possible_agents)}
    infos = {}
    for agent in agents:
        infos[agent] = {
            "frame": 0, "quality": 0.0, "quality_ego": 0.0, "bytes": 0, "budget": int(budget), "handshake_bytes": 0,
            "detections": 0, "partner": _slot_partners(view, view.index[agent], agent_index),
            "requested": np.zeros(partners, np.int64), "served": np.zeros(partners, np.int64),
            "arrived": np.zeros(partners, bool), "lost": np.zeros(partners, bool),
            "dropped": np.zeros(partners, bool), "queued": np.zeros(partners, bool), "held": np.zeros(partners, bool),
            "airtime_bytes": 0, "backlog_bytes": 0, "link_bytes": np.zeros(partners, np.int64),
            "latency_ms": np.zeros(partners), "age_ms": np.zeros(partners), "pose_error": np.zeros((partners, 3)),
            **{f"reward_{name}": 0.0 for name in term_names},
        }
    return infos


def flat_infos(record: StepRecord, agents: Sequence[str], possible_agents: Sequence[str],
               budget: int) -> dict[str, dict]:
    """Flat infos of one step (every live agent's, in agent order)."""
    view, served = record.view, record.served
    partners = view.slots.shape[1]
    agent_index = {a: k for k, a in enumerate(possible_agents)}
    errors = np.asarray(served.draws.pose_errors, np.float64)
    terms = {name: np.asarray(term, np.float64) for name, term in record.terms.items()}
    infos = {}
    for j, agent in enumerate(agents):
        i = view.index[agent]
        slots = view.slots[i]
        got, lost = served.transmitted[i], set(served.lost[i])
        arrived, waits, held = set(served.arrived(i)), set(served.queued.get(i, ())), served.held.get(i, {})
        airtime, backlog = served.on_air(i)
        requested = np.where(slots >= 0, np.asarray(record.requests.per_slot[agent], np.int64), NOTHING)
        level = np.zeros(partners, np.int64)
        link_bytes = np.zeros(partners, np.int64)
        reached, was_lost, queued, again = (np.zeros(partners, bool) for _ in range(4))
        latency, age = np.zeros(partners), np.zeros(partners)
        pose_error = np.zeros((partners, 3))
        for slot, k in enumerate(slots.tolist()):
            if k < 0:
                continue
            pose_error[slot] = errors[k]
            if k in got:
                level[slot] = got[k]
                link_bytes[slot] = served.link_bytes(i, k, view.costs)
            was_lost[slot], queued[slot] = k in lost, k in waits
            if k in arrived:
                reached[slot] = True
                latency[slot] = served.latency_ms[i].get(k, 0.0)
                age[slot] = 0.0 if served.deliveries is None else served.deliveries[i][k].age_ms
            elif k in held:
                again[slot], age[slot] = True, held[k].age_ms
        infos[agent] = {
            "frame": record.frame, "quality": float(record.quality[j]), "quality_ego": float(view.ego_quality[i]),
            "bytes": int(served.allocation.bytes[i]), "budget": int(budget),
            "handshake_bytes": int(view.handshake_in[i]), "detections": len(record.detections[j].scores),
            "partner": _slot_partners(view, i, agent_index), "requested": requested, "served": level,
            "arrived": reached, "lost": was_lost, "dropped": (requested != NOTHING) & (level == NOTHING) & ~queued,
            "queued": queued, "held": again, "airtime_bytes": int(airtime), "backlog_bytes": int(backlog),
            "link_bytes": link_bytes, "latency_ms": latency, "age_ms": age, "pose_error": pose_error,
            **{f"reward_{name}": float(term[j]) for name, term in terms.items()},
        }
    return infos


def rich_infos(record: StepRecord, agents: Sequence[str], level_names: Sequence[str], budget: int) -> dict[str, dict]:
    """Rich infos of one step: per live agent what it asked, was served and paid (dicts by partner id), its
    detections, ground truth, quality and reward terms."""
    view, served = record.view, record.served
    allocation = served.allocation
    errors = served.draws.pose_errors.tolist()
    ids = view.ids
    taken, costs = allocation.bytes.tolist(), view.costs.tolist()
    quality, ego_quality, handshake = record.quality.tolist(), view.ego_quality.tolist(), view.handshake_in.tolist()
    terms = {name: np.asarray(term, dtype=np.float64).tolist() for name, term in record.terms.items()}
    infos = {}
    for j, agent in enumerate(agents):
        i = view.index[agent]
        got = served.transmitted[i]
        slots = view.slots[i].tolist()
        requested = {ids[k]: level_names[level]
                     for k, level in zip(slots, record.requests.per_slot[agent].tolist(), strict=True)
                     if level != NOTHING and k >= 0}
        served_names = {ids[k]: level_names[level] for k, level in got.items()}
        lost, waits = served.lost[i], {ids[k] for k in served.queued.get(i, ())}
        airtime, backlog = served.on_air(i)
        gt_boxes, gt_labels = view.ground_truth[i]
        detections = record.detections[j]
        infos[agent] = {
            "frame": record.frame, "quality": quality[j], "quality_ego": ego_quality[i],
            "bytes": taken[i], "budget": budget, "requested": requested,
            "served": served_names,
            "link_bytes": {ids[k]: served.link_bytes(i, k, costs) for k in got},
            "handshake_bytes": handshake[i], "dropped": sorted(set(requested) - set(served_names) - waits),
            "queued": sorted(waits), "airtime_bytes": int(airtime), "backlog_bytes": int(backlog),
            "held": {ids[k]: d.age_ms for k, d in served.held.get(i, {}).items()},
            "lost": sorted(ids[k] for k in lost),
            "latency_ms": {ids[k]: ms for k, ms in served.latency_ms[i].items() if k not in lost},
            "age_ms": {ids[k]: (0.0 if served.deliveries is None else served.deliveries[i][k].age_ms)
                       for k in served.arrived(i)},
            "pose_errors": {ids[k]: tuple(errors[k]) for k in slots if k >= 0},
            "detections": {"boxes": detections.boxes, "scores": detections.scores, "labels": detections.labels},
            "ground_truth": {"boxes": gt_boxes, "labels": gt_labels},
            "reward_terms": {name: term[j] for name, term in terms.items()},
        }
    return infos
