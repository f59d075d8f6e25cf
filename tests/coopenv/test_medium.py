"""The shared medium (shared_channel=True): broadcasts once, the queue, and what a request does to later frames."""

import numpy as np
import pytest

import coopenv
from coopenv.lidar import LidarSimulator
from coopenv.medium import Message, domains, schedule

SCENE = {"detector": "oracle", "lidar": LidarSimulator(8, 256), "max_cycles": 5, "shared_channel": True}
SPARSE_10 = 4  # nothing, boxes, sparse 0.5 %, 2 %, 10 %, full
FULL = 5


def message(sender: str, cost: int, asked_s: float = 0.0) -> Message:
    return Message(sender, SPARSE_10, ("r",), cost, asked_s)


def test_the_queue_goes_first_then_new_messages_cheapest_first_and_what_does_not_fit_waits_or_is_dropped():
    old = message("a", 300, asked_s=0.0)
    small, big, huge = message("b", 100, 0.1), message("a", 600, 0.1), message("c", 2000, 0.1)
    plan = schedule([old], [big, small, huge], handshakes=100, frame_bytes=1000, queue_bytes=600)
    assert plan.sent == (old, small) and plan.airtime == 500
    assert plan.waiting == (big,)  # a 600-byte message in a queue of 600
    assert plan.dropped == (huge,)  # it could never fit a frame
    still = message("a", 500, 0.05)
    full_queue = schedule([message("b", 600), still], [message("a", 300, 0.1)], 0, 1000, queue_bytes=600)
    assert full_queue.waiting == (still,)  # b's went first; a's still waits
    assert full_queue.dropped[0].cost == 300  # 500 + 300 exceed a's queue
    with pytest.raises(ValueError, match="frame_bytes"):
        schedule([], [], 0, 0, 10)


def test_vehicles_share_a_medium_with_everyone_they_reach_through_one_another():
    slots = np.array([[1, -1], [0, 2], [1, -1], [-1, -1], [5, -1], [4, -1]])
    assert domains(slots).tolist() == [0, 0, 0, 3, 4, 4]


def test_a_full_map_asked_by_two_receivers_is_broadcast_once():
    env = coopenv.parallel_env(budget=500_000, conditions="ideal", **SCENE)
    env.reset(seed=1)
    view = env.unwrapped._now()
    sender = view.ids.index("cav0")
    askers = [a for a in env.agents if (view.slots[view.index[a]] == sender).any()]
    assert len(askers) >= 2
    actions = {a: np.where(view.slots[view.index[a]] == sender, FULL, 0) for a in env.agents}
    _, _, _, _, infos = env.step(actions)
    for a in askers:
        assert infos[a]["served"].max() == FULL and infos[a]["arrived"].any()
    handshakes = sum(int(env.unwrapped.payload.handshake(len(d))) for d in view.ego_detections)
    assert infos[askers[0]]["airtime_bytes"] == handshakes + view.costs[sender, FULL]  # once, for both


def test_what_a_frame_cannot_carry_arrives_in_the_next_one_a_frame_older():
    env = coopenv.parallel_env(budget=100_000, conditions="ideal", **SCENE)
    env.reset(seed=1)
    _, _, _, _, infos = env.step({a: np.array([SPARSE_10, 0, 0]) for a in env.agents})
    waited = [a for a, i in infos.items() if i["queued"][0]]
    assert waited and all(not infos[a]["dropped"].any() for a in waited)
    assert sum(i["served"][0] == SPARSE_10 for i in infos.values()) == len(env.agents) - len(waited)
    assert infos[waited[0]]["backlog_bytes"] > 0
    _, _, _, _, infos = env.step({a: np.zeros(3, np.int64) for a in env.agents})  # nothing asked now
    for a in waited:
        assert infos[a]["served"][0] == SPARSE_10 and infos[a]["arrived"][0]
        assert infos[a]["age_ms"][0] == pytest.approx(100.0)  # the frame it waited
    assert all(i["backlog_bytes"] == 0 for i in infos.values())


def test_a_request_changes_the_rewards_of_a_later_frame():
    """On the shared medium, asking now fills the queue: the next frame's reward changes with this frame's request."""
    def second_rewards(first: int) -> dict:
        env = coopenv.parallel_env(budget=100_000, conditions="v2x-vit", **SCENE)
        env.reset(seed=1)
        env.step({a: np.array([first, 0, 0]) for a in env.agents})
        _, rewards, _, _, _ = env.step({a: np.array([SPARSE_10, SPARSE_10, 0]) for a in env.agents})
        return rewards

    assert second_rewards(0) != second_rewards(SPARSE_10)


def test_a_preview_leaves_the_queue_as_it_was():
    env = coopenv.parallel_env(budget=100_000, conditions="ideal", **SCENE)
    env.reset(seed=1)
    ask = {a: np.array([SPARSE_10, 0, 0]) for a in env.agents}
    env.unwrapped.preview(ask)
    assert env.unwrapped.channel.backlog.bytes == 0
    env.step(ask)
    assert env.unwrapped.channel.backlog.bytes > 0
    env.reset(seed=1)
    assert env.unwrapped.channel.backlog.bytes == 0  # a new episode starts with empty queues


@pytest.mark.parametrize("shared_channel", [False, True])
def test_a_memory_fuses_a_partners_last_message_again_for_its_frames(shared_channel):
    config = {**SCENE, "shared_channel": shared_channel, "conditions": "v2x-vit", "budget": "dsrc-27"}
    nothing = np.zeros(3, np.int64)

    def run(memory: int):
        env = coopenv.parallel_env(memory=memory, **config)
        env.reset(seed=1)
        env.step({a: nothing for a in env.agents})  # the first frame's data are its own: ask in the second
        _, _, _, _, infos = env.step({a: np.ones(3, np.int64) for a in env.agents})  # every partner's boxes
        arrived = {a: i["arrived"].copy() for a, i in infos.items()}
        frames = []
        for _ in range(3):  # then nothing
            _, rewards, _, _, infos = env.step({a: nothing for a in env.agents})
            assert all(i["served"].sum() == 0 and i["bytes"] == i["handshake_bytes"] for i in infos.values())
            frames.append((infos, rewards))
        return arrived, frames

    arrived, plain = run(0)
    _, kept = run(2)
    agent = next(a for a in arrived if arrived[a].any())
    assert not any(infos[agent]["held"].any() for infos, _ in plain)  # without a memory nothing is held
    # A memory of two frames fuses what arrived again for two frames, a frame older each time (v2x-vit's data
    # arrive a frame old: 200 ms, then 300 ms), then lets it go.
    for (infos, _), age in zip(kept[:2], (200.0, 300.0), strict=True):
        assert infos[agent]["held"].tolist() == arrived[agent].tolist()
        np.testing.assert_allclose(infos[agent]["age_ms"][arrived[agent]], age)
    assert not kept[2][0][agent]["held"].any()
    assert [r for _, r in kept[:2]] != [r for _, r in plain[:2]]  # what was asked earlier changes later rewards
    assert kept[2][1] == plain[2][1]


@pytest.mark.parametrize("config", [{"shared_channel": False, "memory": 2}, {"memory": 2}])
def test_queues_and_memory_give_the_same_rewards_live_pre_rolled_and_remembered(config):
    """The fusion memo of a pre-rolled episode names what waited and what was held, so it serves what fusing gives."""
    from coopenv.episode_cache import EpisodeCache

    def rewards(env):
        env.reset(seed=1)
        rng = np.random.default_rng(0)
        out = []
        while env.agents:
            out.append(env.step({a: rng.integers(0, FULL + 1, 3) for a in env.agents})[1])
        return out

    scene = {**SCENE, "conditions": "v2x-vit", "max_cycles": 6, **config}
    live = rewards(coopenv.parallel_env(**scene))
    cached = coopenv.parallel_env(cache=EpisodeCache(1), **scene)
    assert rewards(cached) == live == rewards(cached)  # the second run reads the fusion memo
    assert rewards(coopenv.parallel_env(cache=EpisodeCache(1), fusion_memo=0, **scene)) == live


def test_the_observation_tells_what_each_partner_sent_how_long_ago_and_what_waits():
    """Per slot, by partner (whatever slot it moves to): the age of its last data and of its last map, its time in
    range, whether its queue holds a message for the receiver; per agent its own queue and the medium's load."""
    from coopenv.observation import EGO, SLOT, slot_features

    env = coopenv.parallel_env(budget=100_000, conditions="ideal", **SCENE)
    observations, _ = env.reset(seed=1)
    column = {name: SLOT.index(name) for name in ("age", "map_age", "tracked", "waiting")}
    first = slot_features(observations["cav0"])
    valid = first[:, SLOT.index("valid")] > 0
    assert (first[valid, column["age"]] == 1).all() and (first[valid, column["map_age"]] == 1).all()
    assert (first[valid, column["tracked"]] == 0).all() and (first[valid, column["waiting"]] == 0).all()
    assert observations["cav0"][EGO.index("load")] == 0 and observations["cav0"][EGO.index("backlog")] == 0
    # Everyone asks its nearest partner for a 10 % map: a frame cannot carry them all, some wait in the queue.
    observations, _, _, _, infos = env.step({a: np.array([SPARSE_10, 1, 0]) for a in env.agents})
    view = env.unwrapped._now()
    for agent, info in infos.items():
        slots = slot_features(observations[agent])
        i = view.index[agent]
        for s, k in enumerate(view.slots[i].tolist()):
            if k < 0:
                continue
            was = int(np.flatnonzero(info["partner"] == env.possible_agents.index(view.ids[k]))[0]) \
                if (info["partner"] == env.possible_agents.index(view.ids[k])).any() else None
            arrived = was is not None and bool(info["arrived"][was])
            got_map = arrived and info["served"][was] >= 2
            assert slots[s, column["age"]] == (0.0 if arrived else 1.0)
            assert slots[s, column["map_age"]] == (0.0 if got_map else 1.0)
            assert slots[s, column["tracked"]] == pytest.approx(0.1 if was is not None else 0.0)
            assert slots[s, column["waiting"]] == float(was is not None and bool(info["queued"][was]))
        assert observations[agent][EGO.index("load")] == pytest.approx(info["airtime_bytes"] / 100_000)
    own = {a: sum(m.cost for m in env.unwrapped.channel.backlog.messages if m.sender == a) for a in env.agents}
    assert any(own.values())
    for agent in env.agents:
        assert observations[agent][EGO.index("backlog")] == pytest.approx(own[agent] / 100_000)


def test_a_snapshot_brings_the_episode_back_queue_memory_and_observations_included():
    env = coopenv.parallel_env(budget=100_000, conditions="v2x-vit", cache=1, **SCENE)
    env.reset(seed=1)
    actions = {a: np.array([SPARSE_10, 1, 0]) for a in env.agents}
    env.step(actions)
    snapshot = env.snapshot()
    first = env.step(actions)
    env.step({a: np.array([FULL, FULL, 1]) for a in env.agents})
    env.restore(snapshot)
    again = env.step(actions)
    for one, other in zip(first, again, strict=True):
        assert one.keys() == other.keys()
        for agent in one:
            if isinstance(one[agent], dict):
                for key in one[agent]:
                    np.testing.assert_array_equal(one[agent][key], other[agent][key], err_msg=key)
            else:
                np.testing.assert_array_equal(one[agent], other[agent])
    live = coopenv.parallel_env(budget=100_000, **SCENE)
    live.reset(seed=1)
    with pytest.raises(ValueError, match="pre-rolled"):
        live.snapshot()


def test_the_clairvoyant_with_a_horizon_steps_ahead_and_leaves_the_episode_as_it_was():
    from coopenv.clairvoyant import Clairvoyant

    config = {**SCENE, "budget": 100_000, "cache": 1}
    searched, plain = coopenv.parallel_env(**config), coopenv.parallel_env(**config)
    observations, _ = searched.reset(seed=2)
    plain.reset(seed=2)
    bound = Clairvoyant(horizon=3)
    for _ in range(3):
        before = bound.previews
        actions = bound.act_all(searched, observations)
        assert bound.previews > before
        observations, rewards, _, _, _ = searched.step(actions)
        _, expected, _, _, _ = plain.step(actions)
        assert rewards == expected  # the lookahead's steps were undone
    with pytest.raises(ValueError, match="horizon"):
        Clairvoyant(horizon=0)
