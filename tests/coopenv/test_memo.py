"""The fusion memo and the step's shortcuts change no result: the same episodes run with the memo on and off
give the same observations, rewards, terminations, truncations and infos, step by step."""


import numpy as np
import pytest

import coopenv
from coopenv.backends import Delivery
from coopenv.baselines import make_policy
from coopenv.episode_cache import FusionMemo
from coopenv.lidar import LidarSimulator
from coopenv.quality import qualities, step_qualities
from perception.models.head import Detections
from tests.coopenv.test_env import tiny_detector

SCENE = {"lidar": LidarSimulator(8, 256), "max_cycles": 10, "infos": "rich"}  # rich: detections compared


def sensitive_detector():
    """The tiny untrained detector with its class prior at a score of 0.5, so that it reports boxes whose scores
    follow its maps (at the trained prior an untrained head reports nothing, and any two fusions would agree)."""
    detector = tiny_detector()
    detector.head.cls.bias.data.fill_(0.0)
    return detector


def identical(a, b, where="") -> None:
    """Equal values of equal types, arrays bit for bit."""
    assert type(a) is type(b), f"{where}: {type(a)} vs {type(b)}"
    if isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            identical(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, tuple | list):
        assert len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            identical(x, y, f"{where}[{k}]")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), where
    else:
        assert a == b, f"{where}: {a!r} vs {b!r}"


def episodes(env, seeds, policy, rng=None) -> list:
    """Every reset's and step's output over the seeds' episodes, under ``policy`` (None: random levels)."""
    record = []
    for seed in seeds:
        observations, infos = env.reset(seed=seed)
        record.append((observations, infos))
        while env.agents:
            if policy is None:
                actions = {a: rng.integers(0, env.levels.count, env.partners) for a in env.agents}
            else:
                actions = {a: policy.act(observations[a]) for a in env.agents}
            observations, *rest = env.step(actions)
            record.append((observations, *rest))
    return record


@pytest.mark.parametrize("detector, conditions", [("oracle", "v2x-vit"), ("oracle", "ideal"), ("oracle", "harsh"),
                                                  ("tiny", "v2x-vit"), ("tiny", "ideal")])
def test_the_memo_changes_nothing_and_serves_a_repeated_pass(detector, conditions):
    tiny = detector == "tiny"  # a learned detector that reports boxes, in short episodes (it fuses slowly)
    config = {"detector": sensitive_detector() if tiny else detector, "conditions": conditions, "cache": 2,
              **SCENE, "max_cycles": 4 if tiny else 10}
    seeds = [0] if tiny else [0, 1]
    policy = make_policy("where2comm")
    off = coopenv.parallel_env(fusion_memo=0, **config)
    on = coopenv.parallel_env(**config)
    reference = episodes(off, seeds, policy)
    first = episodes(on, seeds, policy)
    fused = on.fusion_memo.misses
    assert fused > 0 and on.fusion_memo.hits == 0 and len(on.fusion_memo) == fused
    second = episodes(on, seeds, policy)
    identical(reference, first, "first pass")
    identical(reference, second, "second pass")
    assert on.fusion_memo.hits == fused and on.fusion_memo.misses == fused  # every fusion of the second pass
    assert off.fusion_memo.stats() == {"entries": 0, "capacity": 0, "hits": 0, "misses": 0}


@pytest.mark.parametrize("per_receiver", [True, False])
@pytest.mark.parametrize("detector", ["oracle", "learned"])
def test_partly_remembered_steps_fuse_what_fusing_without_the_memo_does(detector, per_receiver):
    """Random requests first, then other policies (each random pass draws other requests): steps where some
    receivers are remembered and others not, and where the memo holds fusions of other requests of the same frame
    and receiver, which it must not hand out. The learned detector reports boxes that follow what it fused;
    remembered per step's batch (``per_receiver=False``), each step's batch is fused whole."""
    if detector == "learned":
        config = {"detector": sensitive_detector(), "cache": 1, **SCENE, "max_cycles": 4}
        policies, seeds = (None, "where2comm", "where2comm"), [0]  # the last pass remembered whole
    else:
        config = {"detector": "oracle", "cache": 2, **SCENE, "max_cycles": 8}
        policies, seeds = (None, "knapsack", "where2comm", None, "where2comm"), [0, 1]
    on, off = coopenv.parallel_env(**config), coopenv.parallel_env(fusion_memo=0, **config)
    if not per_receiver:  # remembered per step's batch instead
        backend = on.backend
        if isinstance(type(backend).__dict__.get("batch_invariant"), property):  # the learned backend's
            backend.__class__ = type("Batchwise" + type(backend).__name__, (type(backend),), {"batch_invariant": False})
        else:
            backend.batch_invariant = False
    assert on.backend.batch_invariant is per_receiver
    passes = []
    for p, policy in enumerate(policies):
        chosen = None if policy is None else make_policy(policy)
        reference = episodes(off, seeds, chosen, np.random.default_rng(3 + p))
        identical(reference, episodes(on, seeds, chosen, np.random.default_rng(3 + p)), str(policy))
        passes.append(reference)
    assert on.fusion_memo.hits > 0
    # The passes asked for other things and were served other detections at some (frame, receiver): a memo keyed
    # by less than what was served would have handed the first pass's out in a later one.
    steps = [[step[4] for step in run if len(step) == 5] for run in passes]
    scores = [[{a: i["detections"]["scores"] for a, i in infos.items()} for infos in run] for run in steps]
    assert sum(len(s) for step in scores[0] for s in step.values()) > 0  # the detector reports boxes
    assert any(not np.array_equal(first[a], later[a]) for run in scores[1:]
               for first, later in zip(scores[0], run, strict=True) for a in first)


def test_the_learned_backend_fuses_each_receiver_alike_in_any_batch():
    """What lets the memo keep learned detections per receiver on the CPU."""
    env = coopenv.parallel_env(detector=sensitive_detector(), cache=1, **{**SCENE, "max_cycles": 2})
    env.reset(seed=0)
    view = env._now()
    assert env.backend.batch_invariant
    pose = lambda k: view.frame.cavs[view.ids[k]].pose  # noqa: E731
    jobs = {0: [Delivery("full", view.state, 1, pose(1)), Delivery("sparse", view.state, 2, pose(2), 0.02)],
            1: [Delivery("sparse", view.state, 0, pose(0), 0.1), Delivery("boxes", view.state, 2, pose(2))],
            2: [Delivery("full", view.state, 1, pose(1))]}
    together = env.backend.detect_delivered(view.state, list(jobs), list(jobs.values()))
    assert all(len(d) > 0 for d in together)
    for (receiver, got), both in zip(jobs.items(), together, strict=True):
        alone, = env.backend.detect_delivered(view.state, [receiver], [got])
        identical(alone.boxes, both.boxes)
        identical(alone.scores, both.scores)
        identical(alone.labels, both.labels)




def test_receivers_that_send_to_each_other_fuse_as_they_do_apart():
    """The ideal channel fuses a frame's own vehicles: a receiver may be another's sender in the same batch, and
    then fuses its own map, not its map as a receiver decodes it (the compressor's output)."""
    from perception.models.structures import Request

    env = coopenv.parallel_env(detector=sensitive_detector(), cache=1, conditions="ideal",
                               **{**SCENE, "max_cycles": 2})
    env.reset(seed=0)
    state = env._now().state
    assert env.backend.detector.compressor is not None
    requests = [Request(0, {1: "full", 2: "sparse"}, fractions={2: 0.1}), Request(1, {0: "full"}),
                Request(2, {0: "sparse", 1: "boxes"}, fractions={0: 0.02})]
    together = env.backend.detect(state, requests)
    assert all(len(d) > 0 for d in together)
    for request, both in zip(requests, together, strict=True):
        alone, = env.backend.detect(state, [request])
        identical((alone.boxes, alone.scores, alone.labels), (both.boxes, both.scores, both.labels))

def test_decoded_maps_are_kept_bounded_and_change_nothing():
    """The backend keeps the maps it decoded (a sender's map reaches several receivers, and again under latency):
    with room for one map or for many, fusing gives what a backend that keeps none gives."""
    from coopenv.backends import LearnedBackend

    detector = sensitive_detector()
    env = coopenv.parallel_env(detector=detector, cache=1, **{**SCENE, "max_cycles": 2})
    env.reset(seed=0)
    view = env._now()
    pose = lambda k: view.frame.cavs[view.ids[k]].pose  # noqa: E731
    jobs = [[Delivery("full", view.state, 1, pose(1)), Delivery("sparse", view.state, 2, pose(2), 0.1)],
            [Delivery("full", view.state, 2, pose(2))]]
    results = []
    for room in (0, 1, 64):
        backend = LearnedBackend(detector, decoded_maps=room)
        runs = [backend.detect_delivered(view.state, [0, 1], jobs) for _ in range(2)]
        assert len(backend._decoded) == min(room, 2) and all(len(d) > 0 for d in runs[0])
        results += runs
    for got in results[1:]:
        for a, b in zip(results[0], got, strict=True):
            identical((a.boxes, a.scores, a.labels), (b.boxes, b.scores, b.labels))

def test_the_memo_is_bounded_read_only_and_never_used_for_live_traffic():
    policy = make_policy("where2comm")
    for capacity in (5, 10_000):
        env = coopenv.parallel_env(detector="oracle", cache=1, fusion_memo=capacity, **SCENE)
        for _ in range(2):
            observations, _ = env.reset(seed=0)
            while env.agents:
                observations, _, _, _, infos = env.step({a: policy.act(observations[a]) for a in env.agents})
                assert len(env.fusion_memo) <= capacity
    assert env.fusion_memo.hits == env.fusion_memo.misses > 0
    info = next(i for i in infos.values() if i["served"])
    with pytest.raises(ValueError, match="read-only"):
        info["detections"]["boxes"][...] = 0.0  # the memo hands the same arrays out again

    live = coopenv.parallel_env(detector="oracle", **SCENE)
    observations, _ = live.reset(seed=0)
    for _ in range(3):
        observations, *_ = live.step({a: policy.act(observations[a]) for a in live.agents})
    assert live.fusion_memo.stats()["hits"] == live.fusion_memo.stats()["misses"] == len(live.fusion_memo) == 0
    for bad in (-1, 1.5, True, "10"):
        with pytest.raises(ValueError, match="fusion_memo"):
            coopenv.parallel_env(detector="oracle", fusion_memo=bad, **SCENE)


def test_fusion_memo_keeps_the_most_recently_used():
    memo = FusionMemo(2)
    memo.put("a", 1)
    memo.put("b", 2)
    assert memo.get("a") == 1  # "b" is now the least recently used
    memo.put("c", 3)
    assert memo.get("b") is None and memo.get("a") == 1 and memo.get("c") == 3
    assert memo.stats() == {"entries": 2, "capacity": 2, "hits": 3, "misses": 1}
    memo.clear()
    assert len(memo) == 0 and memo.hits == memo.misses == 0
    off = FusionMemo(0)
    off.put("a", 1)
    assert not off and len(off) == 0


def random_frame(rng, n_pred, n_gt, ties: bool):
    """Detections and ground truth that overlap a lot (duplicated boxes, equal scores, two classes)."""
    gt = np.zeros((n_gt, 7))
    gt[:, :2] = rng.uniform(-6, 6, (n_gt, 2))
    gt[:, 3:6] = rng.uniform(0.5, 4.5, (n_gt, 3))
    gt[:, 6] = rng.uniform(-np.pi, np.pi, n_gt)
    if ties and n_gt > 1:
        gt[1] = gt[0]  # two equal ground-truth boxes: equal IoUs
    gt_labels = rng.integers(0, 2, n_gt)
    source = rng.integers(0, max(n_gt, 1), n_pred)
    boxes = gt[source] if n_gt else np.zeros((n_pred, 7)) + [0, 0, 0, 1, 1, 1, 0]
    boxes = boxes + np.concatenate([rng.normal(0, 0.4, (n_pred, 2)), np.zeros((n_pred, 1)),
                                    rng.normal(0, 0.1, (n_pred, 3)), rng.normal(0, 0.2, (n_pred, 1))], axis=1)
    boxes[:, 3:6] = np.abs(boxes[:, 3:6]) + 0.1
    scores = rng.choice([0.3, 0.5, 0.7, 0.9], n_pred) if ties else rng.uniform(0, 1, n_pred)
    base = gt_labels[source] if n_gt else np.zeros(n_pred, dtype=np.int64)
    labels = np.where(rng.uniform(size=n_pred) < 0.8, base, 1 - base)  # some of the other class
    return Detections(boxes, scores, labels.astype(np.int64)), (gt, gt_labels.astype(np.int64))


@pytest.mark.parametrize("measure", ["f1", "recall", "precision", "ap"])
def test_a_steps_qualities_are_those_of_the_reference(measure):
    rng = np.random.default_rng(0)
    for trial in range(150):
        frames = [random_frame(rng, int(rng.integers(0, 12)), int(rng.integers(0, 8)), ties=trial % 2 == 0)
                  for _ in range(int(rng.integers(1, 6)))]
        detections, truth = [d for d, _ in frames], [t for _, t in frames]
        for iou_threshold, score_threshold in ((0.5, 0.5), (0.1, 0.0), (0.7, 0.3), (1.0, 0.0)):
            identical(qualities(detections, truth, measure, iou_threshold, score_threshold),
                      step_qualities(detections, truth, measure, iou_threshold, score_threshold), f"trial {trial}")


@pytest.mark.parametrize("flip", [False, True])
def test_a_tie_goes_to_the_first_ground_truth_box_as_in_the_reference(flip):
    """The best detection overlaps two boxes equally; which it takes decides whether the next one finds its own."""
    car = [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]
    left, right = [-1.0, *car[1:]], [1.0, *car[1:]]
    gt = np.array([right, left] if flip else [left, right])
    detections = Detections(np.array([car, [1.2, *car[1:]]]), np.array([0.9, 0.8]), np.array([0, 0]))
    truth = (gt, np.array([0, 0]))
    expected = qualities([detections], [truth], "recall", 0.3, 0.0)
    identical(expected, step_qualities([detections], [truth], "recall", 0.3, 0.0))
    assert expected.tolist() == ([0.5] if flip else [1.0])
