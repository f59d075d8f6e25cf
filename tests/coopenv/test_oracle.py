import numpy as np

from coopenv.oracle import OracleDetector
from perception.datasets.scene import CAV, Frame, Objects
from perception.models.structures import Request
from perception.utils.geometry import pose_matrix


def frame():
    cavs = {"a": CAV("a", pose_matrix(0, 0, 1.8), np.zeros((0, 4), np.float32), object_id=0),
            "b": CAV("b", pose_matrix(20, 0, 1.8, yaw=np.pi), np.zeros((0, 4), np.float32), object_id=1)}
    boxes = np.array([[0, 0, 0.8, 4, 2, 1.5, 0], [20, 0, 0.8, 4, 2, 1.5, np.pi], [10, 5, 0.8, 4, 2, 1.5, 0],
                      [10, -5, 0.8, 4, 2, 1.5, 0], [12, 8, 0.85, 0.6, 0.6, 1.7, 0]])
    # points: object 2 seen by a only, 3 by b only, 4 (a pedestrian) by both a little.
    num_points = np.array([[0, 30], [30, 0], [40, 0], [0, 40], [2, 2]])
    return Frame(0.0, cavs, Objects(boxes, [0, 0, 0, 0, 1], [0, 1, 2, 3, 4], num_points))


def oracle(**kw):
    kw = {"min_points": (5, 3), "position_noise": 0.5, **kw}
    return OracleDetector((-32, -32, 32, 32), cell_area=0.64, false_alarms=0.0, **kw)


def test_alone_each_finds_what_it_sees():
    detector = oracle()
    evidence = detector.prepare(frame(), key=0)
    solo = detector.ego_detections(evidence)
    assert len(solo[0]) == 2 and len(solo[1]) == 2  # the other CAV and its own private object
    assert solo[0].labels.tolist() == [0, 0]


def test_full_maps_pool_points_sparse_maps_only_the_requested_cells():
    detector = oracle()
    evidence = detector.prepare(frame(), key=0)
    full, sparse, small, boxes, nothing = detector.detect(evidence, [
        Request(0, {1: "full"}), Request(0, {1: "sparse"}), Request(0, {1: "sparse"}, fractions={1: 13 / 6400}),
        Request(0, {1: "boxes"}), Request(0, {})])
    assert len(nothing) == 2
    assert len(full) == 4  # + b's private car + the pedestrian (2 + 2 points reach 3)
    assert len(sparse) == 4  # 10 % of the cells hold both objects the receiver asks for
    # 13 cells hold one car: b's private one, which b is sure of and a has no point on, before the pedestrian.
    assert len(small) == 3 and 1 not in small.labels
    assert len(boxes) == 3
    # Late boxes land where the object is in the receiver's frame, within the noise.
    car = boxes.boxes[np.argmin(np.abs(boxes.boxes[:, 1] - (-5)))]
    np.testing.assert_allclose(car[:2], [10, -5], atol=0.5)


def test_noise_shrinks_with_points_and_is_seeded():
    detector = oracle()
    evidence = detector.prepare(frame(), key=7)
    again = detector.prepare(frame(), key=7)
    np.testing.assert_array_equal(detector.ego_detections(evidence)[0].boxes, detector.ego_detections(again)[0].boxes)
    other = detector.prepare(frame(), key=8)
    assert not np.array_equal(detector.ego_detections(evidence)[0].boxes, detector.ego_detections(other)[0].boxes)
    few = oracle(min_points=(1, 1), position_noise=1.0).prepare(frame(), key=0)
    alone, pooled = oracle(min_points=(1, 1), position_noise=1.0).detect(few, [Request(0, {}),
                                                                               Request(0, {1: "full"})])
    pedestrian = lambda d: d.boxes[d.labels == 1][0]  # noqa: E731
    assert np.abs(pedestrian(pooled)[:2] - [12, 8]).sum() < np.abs(pedestrian(alone)[:2] - [12, 8]).sum()


def test_false_alarms_reach_receivers_that_ask_for_boxes():
    detector = OracleDetector((-32, -32, 32, 32), cell_area=0.64, false_alarms=5.0, min_points=(5, 3))
    evidence = detector.prepare(frame(), key=1)
    alone, boxes = detector.detect(evidence, [Request(0, {}), Request(0, {1: "boxes"})])
    assert len(boxes) > len(alone)
    assert (boxes.scores < 0.5).sum() > (alone.scores < 0.5).sum()


def test_what_a_frame_keeps_changes_no_detection():
    """Kept contributions are served again only to the same detector settings, and give what computing gives."""
    from coopenv.backends import Delivery

    def deliveries(evidence):
        return [[Delivery("full", evidence, 1, evidence.poses[1] @ pose_matrix(0.3, -0.2, yaw=0.01)),
                 Delivery("boxes", evidence, 1, evidence.poses[1])],
                [Delivery("sparse", evidence, 0, evidence.poses[0], 0.002)]]

    def answers(detector, evidence):
        return (detector.detect(evidence, [Request(0, {1: "sparse"}), Request(1, {0: "boxes"}),
                                           Request(0, {1: "full"}, fractions={})])
                + detector.detect_delivered(evidence, [0, 1], deliveries(evidence)))

    detector = oracle()
    evidence = detector.prepare(frame(), key=3)
    first = answers(detector, evidence)
    assert evidence.kept  # the frame now keeps contributions
    again = answers(detector, evidence)
    fresh = answers(detector, detector.prepare(frame(), key=3))
    for a, b, c in zip(first, again, fresh, strict=True):
        for x, y, z in ((a.boxes, b.boxes, c.boxes), (a.scores, b.scores, c.scores), (a.labels, b.labels, c.labels)):
            np.testing.assert_array_equal(x, y)
            np.testing.assert_array_equal(x, z)
    # Another detector's settings on the same frame: its own answers, not the kept ones.
    noisier = oracle(position_noise=3.0)
    for a, b in zip(answers(noisier, evidence), answers(noisier, noisier.prepare(frame(), key=3)), strict=True):
        np.testing.assert_array_equal(a.boxes, b.boxes)
    assert not np.array_equal(answers(noisier, evidence)[3].boxes, first[3].boxes)
    # What is kept is read-only, and the own detections handed out are not what is kept.
    assert all(not v.flags.writeable for v in evidence.kept.values() if isinstance(v, np.ndarray))
    solo = detector.ego_detections(evidence)
    solo[0].boxes[...] = 0.0
    for a, b in zip(answers(detector, evidence), first, strict=True):
        np.testing.assert_array_equal(a.boxes, b.boxes)


def test_the_compiled_merge_keeps_what_lexsort_keeps():
    """Each object's most confident entry, the first of equal scores, in input order (ties drawn on purpose)."""
    from coopenv.oracle import _most_confident

    rng = np.random.default_rng(3)
    for _ in range(50):
        objects = rng.integers(-3, 6, 40)
        scores = rng.choice([0.2, 0.5, 0.5, 0.9], 40)
        order = np.lexsort((-scores, objects))
        first = np.ones(len(order), dtype=bool)
        first[1:] = objects[order][1:] != objects[order][:-1]
        np.testing.assert_array_equal(_most_confident(objects, scores), np.sort(order[first]))


def _numpy_map_rows(boxes, points, now, transform, truth, request_now, sparse, cell_area, cells):
    """The rows a delivered map adds, the numpy way (the reference of the compiled ``_map_rows``)."""
    from perception.utils.geometry import transform_boxes_trusted, wrap_angle

    seen = now >= 0
    theirs = points.copy()
    if sparse:
        score = (1.0 - np.exp(-points / 10.0)) * np.where(seen, request_now[np.maximum(now, 0)], 0.0)
        candidates = np.flatnonzero(score > 0)
        order = candidates[np.argsort(-score[candidates], kind="stable")]
        covered = np.zeros(len(points), dtype=bool)
        covered[order[np.cumsum(np.ceil(boxes[order, 3] * boxes[order, 4] / cell_area)) <= cells]] = True
        theirs = theirs * covered
    placed = transform_boxes_trusted(boxes[seen], transform)
    target = truth[now[seen]]
    offset = np.stack([placed[:, 0] - target[:, 0], placed[:, 1] - target[:, 1],
                       wrap_angle(placed[:, 6] - target[:, 6])], axis=1)
    trust = theirs[seen] * request_now[now[seen]]
    return np.column_stack([now[seen], theirs[seen], trust, trust[:, None] * offset])


def _random_boxes(rng, count):
    return np.column_stack([rng.uniform(-40, 40, (count, 2)), rng.uniform(-1, 1, count),
                            rng.uniform(0.5, 5, (count, 3)), rng.uniform(-np.pi, np.pi, count)])


def test_the_compiled_delivery_rows_are_the_numpy_numbers():
    """A delivered map's rows and a partner's moved boxes, compiled, against the numpy reference: the same
    objects, points and weights exactly, the same positions to rounding."""
    from coopenv.oracle import _map_rows, _moved_boxes
    from perception.utils.geometry import transform_boxes_trusted

    rng = np.random.default_rng(5)
    for trial in range(60):
        then, current = int(rng.integers(0, 14)), int(rng.integers(1, 14))
        boxes, truth = _random_boxes(rng, then), _random_boxes(rng, current)
        points = rng.integers(0, 60, then)
        now = np.where(rng.uniform(size=then) < 0.8, rng.permutation(max(then, current))[:then] % current, -1)
        request_now = rng.uniform(0, 1, current) * (rng.uniform(size=current) < 0.8)
        transform = pose_matrix(*rng.uniform(-20, 20, 2), 0.1, yaw=rng.uniform(-np.pi, np.pi))
        sparse, cells = trial % 3 != 0, int(rng.integers(1, 40))
        rows = _map_rows(boxes, points, now, transform, truth, request_now, sparse, 0.64, cells)
        expected = _numpy_map_rows(boxes, points, now, transform, truth, request_now, sparse, 0.64, cells)
        np.testing.assert_array_equal(rows[:, :3], expected[:, :3])
        np.testing.assert_allclose(rows, expected, rtol=0, atol=1e-9)

        objects = rng.integers(-3, max(then, 1), then) if then else np.zeros(0, dtype=np.int64)
        objects = np.where(objects >= then, -1, objects)
        reportable = rng.uniform(size=current) < 0.8
        moved, keep, found, stale = _moved_boxes(boxes, objects, now, transform, reportable, -32.0, -32.0, 32.0, 32.0)
        reference = transform_boxes_trusted(boxes, transform)
        inside = ((reference[:, 0] >= -32) & (reference[:, 0] <= 32) & (reference[:, 1] >= -32)
                  & (reference[:, 1] <= 32))
        object_now = np.where(objects >= 0, now[np.maximum(objects, 0)] if then else -1, -1)
        inside &= np.where(object_now >= 0, reportable[np.maximum(object_now, 0)], True)
        np.testing.assert_array_equal(keep, np.flatnonzero(inside))
        np.testing.assert_array_equal(found, object_now[inside])
        np.testing.assert_array_equal(stale, np.where(objects >= 0, 2 * objects + 1, -2 * objects)[inside])
        np.testing.assert_allclose(moved, reference[inside], rtol=0, atol=1e-9)


def test_the_oracle_backend_sizes_messages_as_the_default_detector_sends_them():
    """The oracle's payload (from the preset) is the shipped default's (lite S-AdaFusion with the ego gate), cells
    and values per cell alike: the same bytes for the same requests."""
    from coopenv.backends import LearnedBackend, OracleBackend
    from perception.models.detector import CooperativeDetector

    learned = LearnedBackend(CooperativeDetector("lite", "sada", ego_gate=True))
    assert OracleBackend("lite").payload == learned.payload
