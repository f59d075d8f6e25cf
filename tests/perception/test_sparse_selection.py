"""Where2comm's sparse selection: a sparse message carries the sender's cells that score highest on its own
confidence times the receiver's request map (1 - the receiver's confidence, moved into the sender's grid), and
such a message from a partner that sees an object the ego does not lets the ego find it."""

from types import SimpleNamespace

import numpy as np
import torch

from perception.evaluation.evaluate import RECALL_IOU, RECALL_MIN_SCORE
from perception.evaluation.metrics import matched_ground_truth
from perception.models.orientation import maps_relative
from perception.models.resolve import resolve_detector
from perception.models.stacking import plan_slots, request_maps, sparse_mask
from perception.models.structures import Request
from perception.utils.geometry import pose_matrix
from tests.perception.test_partner_only import scene  # noqa: F401  (the fixture)

EXTENT = SimpleNamespace(point_range=(-8.0, -8.0, -3.0, 8.0, 8.0, 1.0))  # 20 x 20 cells of 0.8 m below


def test_sparse_mask_keeps_the_cells_highest_on_confidence_times_request():
    rng = np.random.default_rng(0)
    confidence = torch.from_numpy(rng.permutation(20).reshape(4, 5) / 20.0)
    request = torch.ones(4, 5, dtype=torch.float64)
    top = np.unravel_index(np.argsort(-confidence.numpy(), axis=None)[:3], (4, 5))
    request[top] = 0.0  # the receiver sees the sender's three most confident cells itself: none of them is sent
    request[0, 0], request[3, 4] = 0.5, 0.9
    score = (confidence * request).numpy()
    for fraction, k in ((0.15, 3), (0.25, 5), (0.01, 1)):
        expected = np.zeros(20, dtype=bool)
        expected[np.argsort(-score, axis=None)[:k]] = True
        mask = sparse_mask(confidence, fraction, request)
        assert mask.shape == (4, 5) and mask.dtype == torch.bool and int(mask.sum()) == k
        np.testing.assert_array_equal(mask.numpy().ravel(), expected)
        assert not mask[top].any()
        # Without a request map: the sender's own most confident cells.
        alone = np.zeros(20, dtype=bool)
        alone[np.argsort(-confidence.numpy(), axis=None)[:k]] = True
        np.testing.assert_array_equal(sparse_mask(confidence, fraction).numpy().ravel(), alone)
    assert score[sparse_mask(confidence, 0.25, request).numpy()].min() > score[~sparse_mask(confidence, 0.25,
                                                                                              request).numpy()].max()


def test_a_request_map_asks_for_what_the_receiver_does_not_see_in_the_senders_grid():
    rng = np.random.default_rng(1)
    confidence = torch.from_numpy(rng.uniform(0, 1, (2, 20, 20)).astype(np.float32))
    same = request_maps(confidence, np.stack([np.eye(4), np.eye(4)]), EXTENT)
    torch.testing.assert_close(same, 1.0 - confidence, atol=1e-6, rtol=0)
    # The sender 1.6 m (two cells) along x from the receiver: its column c is the receiver's column c - 2, and
    # the two columns the receiver's grid does not cover are asked for nothing.
    moved = request_maps(confidence[:1], pose_matrix(1.6, 0.0)[None], EXTENT)
    torch.testing.assert_close(moved[0, :, 2:], 1.0 - confidence[0, :, :-2], atol=1e-6, rtol=0)
    assert (moved[0, :, :2] == 0).all()


FRACTION = 0.01  # 1 % of the cells: the smallest level of the environment


def test_a_sparse_map_from_partners_that_see_a_car_the_ego_misses_finds_it(scene):  # noqa: F811
    """The car only the partners' LiDARs reach: lite-sada alone misses it, with 1 % of each partner's cells (the
    cells the plan picks are the top of confidence x request) it finds it."""
    frame, layout, group, gt_boxes, gt_labels, target = scene
    detector = resolve_detector("lite-sada")
    cavs = list(frame.cavs.values())
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            encoding = detector.encode([cavs[k].points for k in group], layout.poses[group])
            partners = range(1, len(group))
            sparse = Request(0, dict.fromkeys(partners, "sparse"), FRACTION)
            alone, shared = detector.detect_batch(encoding, [Request(0, {}), sparse])
            plan = plan_slots(detector.config, encoding, [sparse])
    finally:
        torch.set_num_threads(threads)

    def found(d):
        return matched_ground_truth(d.boxes, d.scores, gt_boxes, d.labels, gt_labels, RECALL_IOU, RECALL_MIN_SCORE)

    assert not found(alone)[target] and found(shared)[target]
    assert found(shared).sum() > found(alone).sum()
    # The plan's masks: per partner the FRACTION of its cells that score highest on its confidence times the ego's
    # request (1 - the ego's confidence, in the partner's grid).
    confidence = encoding.confidence.float()
    requested = request_maps(confidence[[0] * len(partners)],
                             maps_relative(encoding.poses, encoding.map_frames, list(partners), [0] * len(partners)),
                             detector.config)
    assert [i for i, _ in plan.cells] == list(range(len(partners)))
    for (_, mask), k, request in zip(plan.cells, partners, requested, strict=True):
        score = (confidence[k] * request).flatten()
        chosen = mask.flatten()
        assert int(chosen.sum()) == max(1, round(FRACTION * score.numel()))
        assert score[chosen].min() >= score[~chosen].max()
        assert score[chosen].min() > 0  # cells the ego asks for
