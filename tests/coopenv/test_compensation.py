"""Late data moved to the receiver's time: boxes by their tracks' velocity x age, maps' object cells likewise."""

import numpy as np
import pytest

import coopenv
import coopenv.backends as backends
from coopenv.backends import Delivery
from coopenv.comm import BOX_BYTES
from coopenv.lidar import LidarSimulator
from perception.models.head import Detections
from tests.coopenv.test_memo import sensitive_detector

SCENE = {"lidar": LidarSimulator(8, 256), "max_cycles": 3}


def test_a_delivery_moves_its_boxes_by_velocity_times_age_and_only_when_late_and_sent_with_velocities():
    boxes = Detections(np.array([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.3]], np.float32), np.array([0.8]), np.array([0]))
    late = Delivery("boxes", None, 0, np.eye(4), age_ms=200.0, velocities=np.array([[10.0, -5.0]]))
    moved = late.moved(boxes)
    np.testing.assert_allclose(moved.boxes[0], [3.0, 1.0, 0.0, 4.0, 2.0, 1.5, 0.3], rtol=1e-6)
    assert moved.boxes.dtype == np.float32 and boxes.boxes[0, 0] == 1.0
    assert Delivery("boxes", None, 0, np.eye(4), age_ms=200.0).moved(boxes) is boxes
    assert Delivery("boxes", None, 0, np.eye(4), velocities=np.array([[10.0, -5.0]])).moved(boxes) is boxes


def test_every_cav_tracks_its_own_boxes_and_the_channel_sends_their_velocities_with_the_kinds_asked():
    env = coopenv.parallel_env(detector="oracle", **SCENE)
    env.reset(seed=1)
    env.step({a: np.array([1, 1, 1]) for a in env.agents})
    view = env.unwrapped._now()
    assert len(view.velocities) == len(view.ids)
    assert all(v.shape == (len(d), 2) for v, d in zip(view.velocities, view.ego_detections, strict=True))
    assert env.unwrapped.channel.velocities_with == {"boxes", "sparse", "full"}  # feature-flow maps align by them
    ideal = coopenv.parallel_env(detector="oracle", conditions="ideal", **SCENE)
    assert ideal.map_compensation == "none" and ideal.channel.velocities_with == {"boxes"}
    off = coopenv.parallel_env(detector="oracle", box_compensation=False, map_compensation="none", **SCENE)
    off.reset(seed=1)
    assert off.unwrapped._now().velocities is None and not off.unwrapped.channel.velocities_with


def test_maps_sent_with_boxes_cost_their_bytes_and_their_object_cells_move_by_velocity_times_age(monkeypatch):
    detector = sensitive_detector()
    plain = coopenv.parallel_env(detector=detector, cache=1, map_compensation="none", **SCENE)
    env = coopenv.parallel_env(detector=detector, cache=1, map_compensation="object-motion", **SCENE)
    plain.reset(seed=0)
    env.reset(seed=0)
    view, before = env._now(), plain._now()
    boxes = np.array([len(d) for d in view.ego_detections])
    np.testing.assert_array_equal(view.costs[:, 2:] - before.costs[:, 2:], (BOX_BYTES * boxes)[:, None]
                                  * np.ones((1, view.costs.shape[1] - 2), np.int64))
    np.testing.assert_array_equal(view.costs[:, :2], before.costs[:, :2])
    assert env.channel.velocities_with == {"boxes", "sparse", "full"}

    calls = []
    real = backends.move_object_cells

    def spy(features, moved_boxes, shifts, extent, **kw):
        calls.append((moved_boxes, shifts))
        return real(features, moved_boxes, shifts, extent, **kw)

    monkeypatch.setattr(backends, "move_object_cells", spy)
    sender = int(np.argmax(boxes))
    assert boxes[sender] > 0
    pose = view.frame.cavs[view.ids[sender]].pose
    velocity = np.tile([[8.0, -2.0]], (boxes[sender], 1))
    receiver = (sender + 1) % len(view.ids)
    state = view.state
    still = env.backend.detect_delivered(state, [receiver], [[Delivery("full", state, sender, pose)]])
    assert not calls
    late = Delivery("full", state, sender, pose, age_ms=300.0, velocities=velocity)
    moved = env.backend.detect_delivered(state, [receiver], [[late]])
    (sent_boxes, shifts), = calls
    frame = state.map_frames[sender]
    np.testing.assert_allclose(shifts, velocity @ frame[:2, :2].T * 0.3)
    assert len(sent_boxes) == boxes[sender]
    assert len(still) == len(moved) == 1


def test_maps_sent_with_their_feature_flow_cost_twice_the_values_and_are_extrapolated_by_their_age(monkeypatch):
    detector = sensitive_detector()
    plain = coopenv.parallel_env(detector=detector, cache=1, map_compensation="none", **SCENE)
    env = coopenv.parallel_env(detector=detector, cache=1, **SCENE)  # the default: feature flow
    plain.reset(seed=0)
    env.reset(seed=0)
    view, before = env._now(), plain._now()
    np.testing.assert_array_equal(view.costs[:, :2], before.costs[:, :2])  # boxes cost what they did
    full, payload = env.levels.full, env.backend.payload
    boxes = np.array([len(d) for d in view.ego_detections])  # a map carries its sender's boxes too (to align it)
    np.testing.assert_array_equal(view.costs[:, full] - before.costs[:, full],
                                  payload.cells * payload.values_per_cell * payload.bytes_per_value + BOX_BYTES * boxes)
    assert env.map_compensation == "feature-flow" and env.channel.feature_flow and not plain.channel.feature_flow

    calls = []
    real = backends.extrapolate_features

    def spy(now, previous, now_from_before, steps, extent):
        calls.append((steps, now_from_before))
        return real(now, previous, now_from_before, steps, extent)

    monkeypatch.setattr(backends, "extrapolate_features", spy)
    ages = []
    for _ in range(3):  # frame 0 has no past; frame 1's data (of frame 0) have no frame before them; frame 2's do
        env.step({a: np.full(env.partners, full - 1) for a in env.agents})
        ages += [age for info in env.details().values() for age in info["age_ms"].values()]
    assert calls and all(steps == 1.0 for steps, _ in calls)  # V2X-ViT's test: data exactly one frame old
    assert set(ages) == {0.0, 100.0}  # frame 0 serves its own data
    moved = [m for _, m in calls]
    assert all(m.shape == (4, 4) for m in moved) and any(not np.allclose(m, np.eye(4)) for m in moved)  # some drove

    # Data two frames old are past the flow's horizon: their objects' cells move by velocity x age instead.
    moves = []
    real_move = backends.move_object_cells
    monkeypatch.setattr(backends, "move_object_cells", lambda *a, **kw: moves.append(a) or real_move(*a, **kw))
    calls.clear()
    view, state = env._now(), env._now().state
    sender = int(np.argmax([len(d) for d in view.ego_detections]))
    receiver = (sender + 1) % len(view.ids)
    previous = backends.Previous(env._episode[0].state, sender, np.eye(4), 100.0)
    velocities = np.ones((len(view.ego_detections[sender]), 2))
    pose = view.frame.cavs[view.ids[sender]].pose
    for age, flowed in ((100.0, True), (200.0, False)):
        env.backend.detect_delivered(state, [receiver], [[Delivery("full", state, sender, pose, age_ms=age,
                                                                   velocities=velocities, previous=previous)]])
        assert (len(calls), len(moves)) == ((1, 0) if flowed else (1, 1))


def test_map_compensation_is_refused_where_it_is_not_built():
    with pytest.raises(ValueError, match="not built for the lite-att"):  # AttFuse fuses every backbone stage
        coopenv.parallel_env(detector="lite-att", map_compensation="object-motion", **SCENE)
    with pytest.raises(ValueError, match="'feature-flow' is not built for the lite-att"):
        coopenv.parallel_env(detector="lite-att", map_compensation="feature-flow", **SCENE)


def _centre_error(**settings) -> float:
    """Mean distance from each ground-truth vehicle to the nearest detection within 3 m, over the receivers of
    an oracle episode in which everyone asks everyone for its full map."""
    env = coopenv.parallel_env(detector="oracle", budget=10_000_000, max_cycles=8, lidar=LidarSimulator(16, 512),
                               infos="rich", **settings)
    env.reset(seed=2)
    errors = []
    while env.agents:
        _, _, _, _, infos = env.step({a: np.full(env.action_space(a).shape, 5) for a in env.agents})
        for info in infos.values():
            truth = info["ground_truth"]["boxes"][info["ground_truth"]["labels"] == 0]
            found = info["detections"]["boxes"]
            if len(truth) and len(found):
                distance = np.hypot(*(truth[:, None, :2] - found[None, :, :2]).transpose(2, 0, 1)).min(axis=1)
                errors += distance[distance < 3.0].tolist()
    return float(np.mean(errors))


def test_the_oracle_moves_a_late_maps_objects_and_aligns_its_pose():
    from coopenv.conditions import Conditions, Latency

    late = Conditions("late", (0.0, 0.0), Latency((100.0, 100.0), 0.0, transmission=False, staleness="whole-frames"))
    assert _centre_error(conditions=late, map_compensation="object-motion") < \
        _centre_error(conditions=late, map_compensation="none")
    noisy = Conditions("noisy", (0.5, 0.5))
    aligned = _centre_error(conditions=noisy, map_compensation="object-motion")
    assert aligned < _centre_error(conditions=noisy, map_compensation="object-motion", box_alignment=False)


def test_the_oracle_extrapolates_a_late_map_by_its_feature_flow():
    from coopenv.conditions import Conditions, Latency

    late = Conditions("late", (0.0, 0.0), Latency((100.0, 100.0), 0.0, transmission=False, staleness="whole-frames"))
    assert _centre_error(conditions=late, map_compensation="feature-flow") < \
        _centre_error(conditions=late, map_compensation="none")
