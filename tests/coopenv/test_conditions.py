import numpy as np
import pytest

import coopenv
from coopenv.backends import Delivery, OracleBackend
from coopenv.conditions import PRESETS, Conditions, Latency, Loss, make_conditions
from coopenv.lidar import LidarSimulator
from coopenv.observation import SLOT, slot_features
from coopenv.oracle import OracleDetector
from perception.datasets.scene import CAV, Frame, Objects
from perception.models.structures import Request
from perception.utils.geometry import pose_matrix

FAST = {"detector": "oracle", "lidar": LidarSimulator(8, 256), "max_cycles": 6, "infos": "rich"}


def test_pose_noise_statistics_per_sender_and_frame():
    conditions = PRESETS["v2x-vit"]
    errors = np.stack([conditions.draw(episode_seed=5, frame_index=t, n=4).pose_errors for t in range(4000)])
    flat = errors.reshape(-1, 3)
    np.testing.assert_allclose(flat.std(axis=0), [0.2, 0.2, 0.2], rtol=0.03)
    np.testing.assert_allclose(flat.mean(axis=0), 0.0, atol=0.005)
    # Independent across the senders of one frame (OpenCOOD's reseeding would make them equal).
    correlation = np.corrcoef(errors[:, 0, 0], errors[:, 1, 0])[0, 1]
    assert abs(correlation) < 0.05
    assert not np.allclose(errors[0, 0], errors[0, 1])
    # Deterministic for a seed, different across frames and episodes.
    np.testing.assert_array_equal(conditions.draw(5, 3, 4).pose_errors, errors[3])
    assert not np.allclose(errors[3], errors[4])
    assert not np.allclose(conditions.draw(6, 3, 4).pose_errors, errors[3])


def test_latency_is_jitter_plus_airtime_plus_compute_and_loss_grows_with_distance():
    conditions = make_conditions("harsh")
    latency = conditions.latency_ms(np.array([0.0, 50.0]), np.array([90_000, 0]), link_rate=7_200_000)
    np.testing.assert_allclose(latency, [100.0 + 10.0, 50.0 + 10.0])
    p = conditions.loss.probability(np.array([0.0, 60.0, 120.0]))
    assert p[0] < 0.01 and p[1] == pytest.approx(0.5) and p[2] > 0.99
    lost = conditions.lost(np.full(3, 0.3), np.array([10.0, 60.0, 100.0]))
    assert lost.tolist() == [False, True, True]


def test_presets_and_overrides():
    assert make_conditions("ideal").ideal and not make_conditions().ideal
    assert make_conditions().name == "v2x-vit" and make_conditions().loss is None
    custom = make_conditions("v2x-vit", pose_noise=(0.0, 0.0), latency=False)
    assert custom.ideal
    assert make_conditions("ideal", loss=True).loss == Loss()
    assert make_conditions("ideal", latency=Latency((0, 10), 1)).latency.jitter_ms == (0.0, 10.0)


@pytest.mark.parametrize("kwargs, message", [
    ({"conditions": "noisy"}, "conditions"), ({"pose_noise": (-1, 0)}, "pose_noise"),
    ({"pose_noise": "big"}, "pose_noise"), ({"pose_noise": (float("nan"), 0)}, "pose_noise"),
    ({"latency": 30}, "latency"), ({"loss": "often"}, "loss"),
])
def test_bad_conditions_raise_a_named_error(kwargs, message):
    with pytest.raises(ValueError, match=message):
        coopenv.parallel_env(**FAST, **kwargs)
    with pytest.raises(ValueError, match="jitter_ms"):
        Latency((10, 5))
    with pytest.raises(ValueError, match="width"):
        Loss(60, 0)
    with pytest.raises(ValueError, match="history"):
        Conditions(history=0)


def rollout(env, seed, steps=5):
    env.reset(seed=seed)
    out = []
    for _ in range(steps):
        actions = {a: np.array([1, 3, 5]) for a in env.agents}
        _, rewards, _, _, infos = env.step(actions)
        out.append((rewards, {a: (i["latency_ms"], i["pose_errors"], i["lost"], i["detections"]["boxes"])
                              for a, i in infos.items()}))
    return out


def same(a, b):
    for (ra, ia), (rb, ib) in zip(a, b, strict=True):
        assert ra == rb
        for agent in ia:
            assert ia[agent][:3] == ib[agent][:3]
            np.testing.assert_array_equal(ia[agent][3], ib[agent][3])


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_cached_and_live_runs_agree_under_every_preset(preset):
    live = rollout(coopenv.parallel_env(**FAST, conditions=preset, budget="dsrc-27"), seed=11)
    cached = coopenv.parallel_env(**FAST, conditions=preset, budget="dsrc-27", cache=2)
    same(live, rollout(cached, seed=11))
    same(live, rollout(cached, seed=11))  # from the cache


def test_ideal_infos_are_exact_and_the_default_carries_noise_and_latency():
    env = coopenv.parallel_env(**FAST, conditions="ideal", budget="dsrc-27")
    env.reset(seed=2)
    _, _, _, _, infos = env.step({a: np.array([1, 3, 5]) for a in env.agents})
    for info in infos.values():
        assert set(info["latency_ms"].values()) <= {0.0} and info["lost"] == []
        assert all(e == (0.0, 0.0, 0.0) for e in info["pose_errors"].values())
    env = coopenv.parallel_env(**FAST, budget="dsrc-27", conditions="at-least-delay")
    env.reset(seed=2)
    _, _, _, _, infos = env.step({a: np.array([1, 3, 5]) for a in env.agents})
    info = infos["cav0"]
    assert info["latency_ms"] and all(10.0 <= ms <= 110.0 + 200_000 * 8 / 27e6 * 1e3
                                      for ms in info["latency_ms"].values())
    env = coopenv.parallel_env(**FAST, budget="dsrc-27")  # the default, V2X-ViT's published test: 100 ms
    env.reset(seed=2)
    _, _, _, _, infos = env.step({a: np.array([1, 3, 5]) for a in env.agents})
    info = infos["cav0"]
    assert info["latency_ms"] and set(info["latency_ms"].values()) == {100.0}
    assert all(any(v != 0 for v in e) for e in info["pose_errors"].values())
    # One sender's error is the same for every receiver in the frame.
    senders = {k: e for i in infos.values() for k, e in i["pose_errors"].items()}
    assert all(i["pose_errors"][k] == senders[k] for i in infos.values() for k in i["pose_errors"])


def test_the_observation_carries_each_links_delay_as_its_handshake_measured_it():
    """A served message's latency is the delay the slot's feature shows plus the message's extra airtime, so a
    policy can tell whether a map would arrive one frame old or two; without latency the feature is 0."""
    column = SLOT.index("latency")
    env = coopenv.parallel_env(**FAST, budget="cv2x-7.2", conditions="at-least-delay")
    observations, _ = env.reset(seed=4)
    view = env.unwrapped._now()
    rate = env.unwrapped.config.channel.link.rate
    handshakes = env.unwrapped.backend.payload.handshake([len(d) for d in view.ego_detections])
    _, _, _, _, infos = env.step({a: np.array([2, 4, 1]) for a in env.agents})
    checked = 0
    for agent, info in infos.items():
        i = view.index[agent]
        features = slot_features(observations[agent])
        for s, k in enumerate(view.slots[i]):
            sender = view.ids[k] if k >= 0 else None
            if sender not in info["latency_ms"]:
                continue
            level = [2, 4, 1][s]
            airtime = (view.costs[k, level] - handshakes[k]) * 8 / rate * 1000
            assert info["latency_ms"][sender] == pytest.approx(features[s, column] * 100 + airtime)
            checked += 1
    assert checked >= 3
    assert (slot_features(observations["cav0"])[:, column] > 0).any()
    env = coopenv.parallel_env(**FAST, conditions="ideal", budget="cv2x-7.2")
    observations, _ = env.reset(seed=4)
    assert all((slot_features(o)[:, column] == 0).all() for o in observations.values())


def test_exact_current_deliveries_give_the_ideal_result():
    backend = OracleBackend()
    env = coopenv.parallel_env(**{**FAST, "detector": backend}, conditions="ideal", budget="dsrc-27")
    env.reset(seed=4)
    view = env._now()
    requests = [Request(0, {1: "full", 2: "boxes"}), Request(1, {0: "sparse"})]
    direct = backend.detect(view.state, requests)
    delivered = backend.detect_delivered(
        view.state, [0, 1], [[Delivery("full", view.state, 1, view.frame.cavs[view.ids[1]].pose),
                              Delivery("boxes", view.state, 2, view.frame.cavs[view.ids[2]].pose)],
                             [Delivery("sparse", view.state, 0, view.frame.cavs[view.ids[0]].pose, 0.1)]])
    for a, b in zip(direct, delivered, strict=True):
        np.testing.assert_allclose(a.boxes, b.boxes, atol=1e-9)
        np.testing.assert_array_equal(a.scores, b.scores)


def moving_frames(speed=10.0, dt=0.1, steps=4):
    """A receiver that sees nothing, a partner 20 m ahead that sees a car driving past at ``speed``."""
    frames = []
    for t in range(steps):
        cavs = {"a": CAV("a", pose_matrix(0, 0, 1.8), np.zeros((0, 4), np.float32), object_id=0),
                "b": CAV("b", pose_matrix(20, 0, 1.8), np.zeros((0, 4), np.float32), object_id=1)}
        boxes = np.array([[0, 0, 0.8, 4, 2, 1.5, 0], [20, 0, 0.8, 4, 2, 1.5, 0],
                          [10 + speed * dt * t, 8, 0.8, 4, 2, 1.5, 0]])
        frames.append(Frame(t * dt, cavs, Objects(boxes, [0, 0, 0], [0, 1, 2], np.array([[0, 30], [30, 0], [0, 60]]))))
    return frames


def test_a_moving_objects_served_box_lags_by_the_latency():
    detector = OracleDetector((-32, -32, 32, 32), cell_area=0.64, false_alarms=0.0,
                              min_points=(5, 3), position_noise=0.0, yaw_noise=0.0, size_noise=0.0)
    evidence = [detector.prepare(f, key=t) for t, f in enumerate(moving_frames())]
    now, three_frames_ago = evidence[3], evidence[0]
    pose_b = three_frames_ago.poses[1]
    for kind in ("boxes", "full"):
        current, = detector.detect_delivered(now, [0], [[Delivery(kind, now, 1, now.poses[1])]])
        stale, = detector.detect_delivered(now, [0], [[Delivery(kind, three_frames_ago, 1, pose_b)]])
        car = lambda d: d.boxes[np.argmin(np.abs(d.boxes[:, 1] - 8))]  # noqa: E731
        np.testing.assert_allclose(car(current)[:2], [13, 8], atol=1e-9)
        np.testing.assert_allclose(car(stale)[:2], [10, 8], atol=1e-9)  # 0.3 s old at 10 m/s


def test_a_reported_pose_error_moves_what_the_partner_sends():
    detector = OracleDetector((-32, -32, 32, 32), cell_area=0.64, false_alarms=0.0,
                              min_points=(5, 3), position_noise=0.0, yaw_noise=0.0, size_noise=0.0)
    evidence = detector.prepare(moving_frames()[0], key=0)
    off = evidence.poses[1] @ pose_matrix(0.5, 0.0)
    late, = detector.detect_delivered(evidence, [0], [[Delivery("boxes", evidence, 1, off)]])
    full, = detector.detect_delivered(evidence, [0], [[Delivery("full", evidence, 1, off)]])
    car = lambda d: d.boxes[np.argmin(np.abs(d.boxes[:, 1] - 8))]  # noqa: E731
    np.testing.assert_allclose(car(late)[:2], [10.5, 8], atol=1e-9)
    np.testing.assert_allclose(car(full)[:2], [10.5, 8], atol=1e-9)  # only the partner's points on it


def test_the_learned_backend_fuses_deliveries_as_the_frame_would():
    from coopenv.backends import make_backend

    backend = make_backend("lite-sada")
    env = coopenv.parallel_env(detector=backend, max_cycles=3, infos="rich", conditions="ideal", budget="dsrc-27")
    env.reset(seed=4)
    view = env._now()
    pose = lambda k: view.frame.cavs[view.ids[k]].pose  # noqa: E731
    direct = backend.detect(view.state, [Request(0, {1: "full", 2: "boxes", 3: "sparse"})])
    delivered = backend.detect_delivered(view.state, [0], [[Delivery("full", view.state, 1, pose(1)),
                                                            Delivery("boxes", view.state, 2, pose(2)),
                                                            Delivery("sparse", view.state, 3, pose(3), 0.1)]])
    assert len(direct[0]) >= 2
    np.testing.assert_allclose(direct[0].boxes, delivered[0].boxes, atol=1e-4)
    np.testing.assert_allclose(direct[0].scores, delivered[0].scores, atol=1e-5)
    noisy = coopenv.parallel_env(detector=backend, max_cycles=3, infos="rich", budget="dsrc-27")
    noisy.reset(seed=4)
    _, rewards, _, _, _ = noisy.step({a: np.array([5, 4, 1]) for a in noisy.agents})
    assert all(np.isfinite(list(rewards.values())))


def test_every_constructor_takes_conditions_and_levels():
    import gymnasium

    single = gymnasium.make("coopenv/CoopPerception-v0", conditions="harsh", levels=(0.01,), **FAST)
    single.reset(seed=1)
    _, _, _, _, info = single.step(np.array([2, 3, 1]))
    assert single.action_space.nvec.tolist() == [4, 4, 4] and "lost" in info
    aec = coopenv.env(conditions="ideal", **FAST)
    aec.reset(seed=1)
    assert aec.unwrapped.config.channel.conditions.ideal
    for bad in ((1.0,), (0.1, 0.01), "small"):
        with pytest.raises(ValueError, match="levels"):
            coopenv.parallel_env(levels=bad, **FAST)


def test_the_reported_poses_are_each_senders_pose_with_its_error():
    from coopenv.conditions import PRESETS

    draws = PRESETS["harsh"].draw(7, 3, 4)
    poses = np.stack([pose_matrix(5.0 * k, -2.0 * k, 1.8, yaw=0.4 * k) for k in range(4)])
    reported = draws.reported_poses(poses)
    for k, (dx, dy, dyaw) in enumerate(draws.pose_errors):
        np.testing.assert_allclose(reported[k], poses[k] @ pose_matrix(dx, dy, 0.0, yaw=np.radians(dyaw)), atol=1e-12)
    assert not reported.flags.writeable and np.abs(reported - poses).max() > 0.01


# ---------------------------------------------------------------------------------------- through the environment
def spied(env) -> list:
    """``env``'s channel, recording each step's (view, Served) as the environment got it."""
    record, serve = [], env.channel.serve

    def spy(view, requests, receivers):
        served = serve(view, requests, receivers)
        record.append((view, served))
        return served

    env.channel.serve = spy
    return record


def test_at_least_delay_delivers_the_latest_frame_captured_at_least_the_latency_before_at_its_reported_pose():
    """What the environment delivers, not what it drew: each message carries the sender's data of the latest frame
    captured at least its latency before (an earlier frame: latency is at least 10 ms, frames 100 ms apart), and
    the sender's true pose of that frame moved by the error drawn for it."""
    env = coopenv.parallel_env(**{**FAST, "max_cycles": 6}, conditions="at-least-delay", budget="dsrc-27")
    record = spied(env)
    env.reset(seed=3)
    for _ in range(5):
        env.step({a: np.array([1, 3, 5]) for a in env.agents})
    views = [view for view, _ in record]
    checked = older = 0
    for t, (view, served) in enumerate(record):
        for r, got in served.deliveries.items():
            for k, delivery in got.items():
                past = next(p for p, v in enumerate(views) if v.state is delivery.state)
                assert past <= t
                deadline = view.frame.timestamp - served.latency_ms[r][k] / 1000.0 + 1e-9
                if t > 0:
                    assert past < t and delivery.state is not view.state  # never the current frame's data
                    older += 1
                assert views[past].frame.timestamp <= deadline or past == 0  # captured at least that long before
                assert past == t or views[past + 1].frame.timestamp > deadline  # the latest such frame
                assert delivery.age_ms == pytest.approx((view.frame.timestamp - views[past].frame.timestamp) * 1e3)
                sender = views[past].ids[delivery.sender]
                assert sender == view.ids[k] and delivery.kind == env.levels.kind(served.transmitted[r][k])
                true = views[past].frame.cavs[sender].pose
                dx, dy, dyaw = views[past].links.draws.pose_errors[delivery.sender]
                assert np.abs(np.array([dx, dy, dyaw])).max() > 0
                np.testing.assert_allclose(delivery.pose, true @ pose_matrix(dx, dy, 0.0, yaw=np.radians(dyaw)),
                                           atol=1e-9)
                assert np.abs(delivery.pose[:2, 3] - true[:2, 3]).max() > 1e-6  # not the true pose
                checked += 1
    assert checked >= 20 and older >= 15
    assert any(served.latency_ms[r][k] > 100.0 for _, served in record for r in served.deliveries
               for k in served.deliveries[r])  # some two frames old


def test_under_harsh_the_long_links_lose_messages_and_a_receiver_that_lost_all_fuses_nothing():
    """The messages lost are those whose luck falls under the loss curve at the link's distance (computed here from
    the curve, not asked of the conditions); a receiver whose every message was lost keeps its own detections and
    its ego-only quality, one that got some fuses them."""
    # highway-env's own intersection traffic, whose seed 0 spreads the CAVs out to the loss curve's distances
    sparse = {"env_config": {"initial_vehicle_count": 10, "spawn_probability": 0.6}}
    env = coopenv.parallel_env(**{**FAST, "max_cycles": 8}, conditions="harsh", budget="dsrc-27",
                               source_options=sparse, shared_channel=False, memory=0)
    record = spied(env)
    env.reset(seed=0)
    lost = kept = all_lost = fused = 0
    for _ in range(7):
        _, _, _, _, infos = env.step({a: np.array([1, 3, 5]) for a in env.agents})
        view, served = record[-1]
        for r, got in served.transmitted.items():
            for k in got:
                distance = np.linalg.norm(view.relative[r, k, :2, 3])
                p = 1.0 - 1.0 / (1.0 + np.exp((distance - 60.0) / 10.0))
                expected = view.links.draws.luck[r, k] < p
                assert (k in served.lost[r]) == expected and (k in served.deliveries[r]) != expected
                lost, kept = lost + expected, kept + (not expected)
        for agent, info in infos.items():
            r = view.index[agent]
            assert set(info["lost"]) == {view.ids[k] for k in served.lost[r]}
            if info["served"] and not served.deliveries[r]:
                all_lost += 1
                assert info["quality"] == info["quality_ego"]
                np.testing.assert_array_equal(info["detections"]["boxes"], view.ego_detections[r].boxes)
                np.testing.assert_array_equal(info["detections"]["scores"], view.ego_detections[r].scores)
            elif served.deliveries[r]:
                fused += not np.array_equal(info["detections"]["scores"], view.ego_detections[r].scores)
    assert lost >= 5 and kept >= 5 and all_lost >= 3 and fused >= 3


class MovingSource:
    """:func:`moving_frames` as a frame source for the environment."""

    def __init__(self, steps: int):
        self.frames = moving_frames(steps=steps)
        self._t = None

    @property
    def remaining(self):
        return 0 if self._t is None else len(self.frames) - 1 - self._t

    def reset(self, seed=None):
        self._t = 0
        return self.frames[0]

    def step(self):
        if self._t is None or self.remaining == 0:
            raise RuntimeError("no frame to step to")
        self._t += 1
        return self.frames[self._t]


@pytest.fixture
def moving_scene():
    from coopenv.sources.registry import register_source, unregister_source

    @register_source("moving-car-test", claims=lambda request: request.scenario == "moving-car-test")
    def open_moving(request):
        return (lambda: MovingSource(request.max_cycles)), ["a", "b"]

    yield {"scenario": "moving-car-test", "max_cycles": 6}
    unregister_source("moving-car-test")


@pytest.mark.parametrize("compensated", [False, True])
def test_a_moving_car_only_a_partner_sees_is_placed_where_it_was_or_moved_to_now_by_its_track(moving_scene,
                                                                                             compensated):
    """Through the environment: the receiver sees nothing, its partner sees a car driving past at 10 m/s; with a
    fixed 150 ms latency the partner's boxes arrive from two frames before (the car 2 m behind). Uncompensated
    they are merged where they were; compensated, each box moves by its track's velocity times the data's age
    (200 ms): to where the car is now, once the partner's track has a velocity (from its second frame)."""
    backend = OracleBackend(false_alarms=0.0, min_points=(5, 3), position_noise=0.0, yaw_noise=0.0, size_noise=0.0)
    lag = Conditions("lag", latency=Latency((150.0, 150.0), 0.0))
    env = coopenv.parallel_env(detector=backend, conditions=lag, infos="rich", budget="dsrc-27",
                               box_compensation=compensated, **moving_scene)
    env.reset(seed=0)
    assert env.levels.kind(1) == "boxes" and env.partners == 1
    places = []
    for _ in range(5):
        _, _, _, _, infos = env.step({a: np.array([1]) for a in env.agents})
        info = infos["a"]
        assert info["served"] == {"b": "boxes"} and info["lost"] == []
        found = info["detections"]["boxes"]
        car = found[np.abs(found[:, 1] - 8) < 1]
        assert len(car) == 1
        places.append(car[0, 0])
    if not compensated:
        np.testing.assert_allclose(places, [10.0, 10.0, 10.0, 11.0, 12.0], atol=1e-6)  # frame max(t - 2, 0)
    else:  # frames 0 to 2 carry frame 0's box, whose track is too young for a velocity
        np.testing.assert_allclose(places, [10.0, 10.0, 10.0, 13.0, 14.0], atol=0.1)  # a filtered velocity


@pytest.mark.parametrize("preset", ["v2x-vit", "v2x-vit-real"])
def test_v2x_vit_presets_floor_the_delay_to_whole_frames_as_v2x_vit_does(preset):
    """V2X-ViT's ``time_delay_calculation``: the delay floored to whole 100 ms frames. Its published test ("sim",
    100 ms) serves every partner's data exactly one frame old; its "real" mode (U(0, 100) + 39.3 + 10 ms) one
    frame old when the delay reaches 100 ms (about half the time) and current otherwise. ``infos["age_ms"]`` says
    how old each delivered message's data were."""
    env = coopenv.parallel_env(**{**FAST, "max_cycles": 8}, conditions=preset, budget="dsrc-27")
    record = spied(env)
    env.reset(seed=3)
    ages = []
    for _ in range(7):
        _, _, _, _, infos = env.step({a: np.array([1, 3, 5]) for a in env.agents})
        ages.append(infos)
    views = [view for view, _ in record]
    counts = {0: 0, 1: 0}
    for t, (view, served) in enumerate(record):
        for r, got in served.deliveries.items():
            for k, delivery in got.items():
                past = next(p for p, v in enumerate(views) if v.state is delivery.state)
                frames = int(served.latency_ms[r][k] // 100)
                assert past == max(t - frames, 0)
                assert delivery.age_ms == pytest.approx(100.0 * (t - past))
                assert ages[t][view.ids[r]]["age_ms"][view.ids[k]] == delivery.age_ms
                if t > 0:
                    counts[t - past] += 1
    if preset == "v2x-vit":
        assert counts[0] == 0 and counts[1] >= 20
    else:
        assert counts[0] >= 10 and counts[1] >= 10


def test_staleness_is_checked_and_floors_to_the_frame():
    latency = Latency(staleness="whole-frames")
    assert [latency.stale_ms(ms) for ms in (0.0, 99.9, 100.0, 149.0, 250.0)] == [0.0, 0.0, 100.0, 100.0, 200.0]
    assert Latency().stale_ms(49.0) == 49.0
    with pytest.raises(ValueError, match="staleness"):
        Latency(staleness="rounded")
    with pytest.raises(ValueError, match="frame_ms"):
        Latency(frame_ms=0)
    with pytest.raises(ValueError, match="transmission"):
        Latency(transmission="yes")


def test_own_first_merging_keeps_the_receivers_box_with_the_partners_confidence_and_adds_what_it_missed():
    from perception.models.config import load_preset
    from perception.models.head import Detections
    from perception.models.merging import LateMerge, merge_boxes

    config = load_preset("lite")
    own = Detections(np.array([[10.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.0]]), np.array([0.4]), np.array([0]))
    theirs = Detections(np.array([[10.6, 0.3, -1.0, 4.0, 1.8, 1.5, 0.05], [20.0, 5.0, -1.0, 4.0, 1.8, 1.5, 0.0]]),
                        np.array([0.9, 0.8]), np.array([0, 0]))
    by_score = merge_boxes(config, own, [(theirs, np.eye(4))])
    assert by_score.boxes[0, 0] == 10.6 and len(by_score) == 2  # the partner's misplaced box displaces the own
    first = merge_boxes(config, own, [(theirs, np.eye(4))], LateMerge(own_first=True))
    np.testing.assert_array_equal(first.boxes[:, 0], [10.0, 20.0])
    np.testing.assert_allclose(first.scores, [0.9, 0.8])  # confirmed by the partner; the missed car added


def test_the_oracle_merges_own_first_by_object():
    from coopenv.oracle import _merge_by_object
    from perception.models.head import Detections

    def part(xs, scores, ids):
        boxes = np.zeros((len(xs), 7))
        boxes[:, 0] = xs
        return Detections(boxes, np.array(scores, float), np.zeros(len(xs), np.int64)), np.array(ids)

    own, alarms = part([1.0, 2.0], [0.3, 0.6], [7, 8]), part([], [], [])
    late = [part([1.5, 9.0], [0.9, 0.5], [7, 9])]
    merged = _merge_by_object(own, alarms, late, own_first=True)
    order = np.argsort(merged.boxes[:, 0])
    np.testing.assert_array_equal(merged.boxes[order, 0], [1.0, 2.0, 9.0])
    np.testing.assert_allclose(merged.scores[order], [0.9, 0.6, 0.5])
    by_score = _merge_by_object(own, alarms, late)
    assert sorted(by_score.boxes[:, 0]) == [1.5, 2.0, 9.0]


def test_infos_say_how_old_each_delivered_messages_data_were_and_the_ideal_channel_none():
    env = coopenv.parallel_env(**FAST, conditions="ideal", budget="dsrc-27")
    env.reset(seed=2)
    _, _, _, _, infos = env.step({a: np.array([1, 3, 5]) for a in env.agents})
    assert all(set(i["age_ms"]) == set(i["served"]) and set(i["age_ms"].values()) <= {0.0} for i in infos.values())
    env = coopenv.parallel_env(**FAST, budget="dsrc-27")
    env.reset(seed=2)
    for _ in range(2):
        _, _, _, _, infos = env.step({a: np.array([1, 3, 5]) for a in env.agents})
    for info in infos.values():
        assert set(info["age_ms"]) == set(info["served"]) - set(info["lost"])
        assert set(info["age_ms"].values()) <= {100.0}
    assert sum(len(i["age_ms"]) for i in infos.values()) >= 3
