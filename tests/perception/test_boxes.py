import numpy as np
import pytest
import torch

from perception.utils.boxes import axis_aligned_bev_iou, bev_corners, bev_iou, box_corners, iou_3d, nms
from tests.perception import shapely_reference as ref


def random_boxes(rng, n, spread=4.0):
    boxes = np.zeros((n, 7))
    boxes[:, :2] = rng.uniform(-spread, spread, (n, 2))
    boxes[:, 2] = rng.uniform(-1, 1, n)
    boxes[:, 3:6] = rng.uniform(0.3, 5.0, (n, 3))
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, n)
    return boxes


def special_pairs(rng, n):
    """Identical, disjoint, contained, edge-touching, corner-touching and collinear-overlap pairs."""
    a = random_boxes(rng, n)
    heading = np.stack([np.cos(a[:, 6]), np.sin(a[:, 6])], 1)
    side = np.stack([-np.sin(a[:, 6]), np.cos(a[:, 6])], 1)
    identical = a.copy()
    disjoint = a.copy()
    disjoint[:, :2] += 20.0
    contained = a.copy()
    contained[:, 3:5] *= rng.uniform(0.1, 0.9, (n, 1))
    contained[:, 6] += rng.choice([0, np.pi / 2, np.pi], n) * (contained[:, 3] < contained[:, 4])
    touching = a.copy()
    touching[:, :2] += heading * a[:, 3:4]
    corner = a.copy()
    corner[:, :2] += heading * a[:, 3:4] + side * a[:, 4:5]
    sliding = a.copy()
    sliding[:, :2] += heading * a[:, 3:4] * rng.uniform(-0.9, 0.9, (n, 1))
    turned = a.copy()
    turned[:, 6] += np.pi / 2
    flipped = a.copy()
    flipped[:, 6] += np.pi
    others = [identical, disjoint, contained, touching, corner, sliding, turned, flipped]
    return np.concatenate([a] * len(others)), np.concatenate(others)


def test_bev_iou_matches_shapely_on_thousands_of_pairs():
    rng = np.random.default_rng(0)
    a, b = random_boxes(rng, 60), random_boxes(rng, 60)
    iou = bev_iou(a, b)
    expected = ref.iou_matrix(a, b)
    assert iou.shape == (60, 60) and iou.dtype == np.float64
    assert 0.2 < (expected > 0).mean() < 0.9  # a real mix of overlapping and disjoint pairs
    assert np.abs(iou - expected).max() < 1e-5


def test_bev_iou_matches_shapely_on_special_cases():
    rng = np.random.default_rng(1)
    a, b = special_pairs(rng, 300)
    got = bev_iou(a, b, elementwise=True)
    expected = np.array([ref.iou_matrix(a[i:i + 1], b[i:i + 1])[0, 0] for i in range(len(a))])
    assert np.abs(got - expected).max() < 1e-5
    n = 300
    np.testing.assert_allclose(got[:n], 1.0, atol=1e-9)  # identical
    np.testing.assert_array_equal(got[n:2 * n], 0.0)  # disjoint
    np.testing.assert_allclose(got[3 * n:5 * n], 0.0, atol=1e-9)  # touching along an edge or a corner
    np.testing.assert_allclose(got[7 * n:], 1.0, atol=1e-9)  # turned by 180 degrees


def test_bev_iou_known_values():
    a = np.array([[0, 0, 0, 2, 2, 1, 0]], float)
    half = np.array([[1, 0, 0, 2, 2, 1, 0]], float)
    diamond = np.array([[0, 0, 0, 2, 2, 1, np.pi / 4]], float)
    assert bev_iou(a, half)[0, 0] == pytest.approx(1 / 3)
    # Square against the same square turned 45 degrees: octagon of area 8 (sqrt 2 - 1).
    inter = 8 * (np.sqrt(2) - 1)
    assert bev_iou(a, diamond)[0, 0] == pytest.approx(inter / (8 - inter))
    # Far from the origin the answer is the same.
    shift = np.array([[1e4, -1e4, 0, 0, 0, 0, 0]])
    assert bev_iou(a + shift, diamond + shift)[0, 0] == pytest.approx(inter / (8 - inter), abs=1e-9)


def test_float32_and_torch_inputs():
    rng = np.random.default_rng(2)
    a, b = random_boxes(rng, 40), random_boxes(rng, 30)
    expected = ref.iou_matrix(a, b)
    got32 = bev_iou(a.astype(np.float32), b.astype(np.float32))
    assert got32.dtype == np.float32 and np.abs(got32 - expected).max() < 1e-4
    got_torch = bev_iou(torch.from_numpy(a), b)
    assert isinstance(got_torch, torch.Tensor)
    np.testing.assert_allclose(got_torch.numpy(), expected, atol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_tensors():
    rng = np.random.default_rng(3)
    a, b = random_boxes(rng, 50), random_boxes(rng, 50)
    got = bev_iou(torch.from_numpy(a).cuda(), torch.from_numpy(b).cuda())
    assert got.is_cuda
    np.testing.assert_allclose(got.cpu().numpy(), ref.iou_matrix(a, b), atol=1e-5)
    keep = nms(torch.from_numpy(a).cuda(), torch.rand(50).cuda(), 0.3)
    assert keep.is_cuda


def test_iou_3d_is_bev_area_times_height_overlap():
    rng = np.random.default_rng(4)
    a, b = random_boxes(rng, 30), random_boxes(rng, 30)
    pa, pb = ref.polygons(a), ref.polygons(b)
    expected = np.zeros((30, 30))
    for i in range(30):
        for j in range(30):
            overlap = max(0.0, min(a[i, 2] + a[i, 5] / 2, b[j, 2] + b[j, 5] / 2)
                          - max(a[i, 2] - a[i, 5] / 2, b[j, 2] - b[j, 5] / 2))
            inter = pa[i].intersection(pb[j]).area * overlap
            expected[i, j] = inter / (np.prod(a[i, 3:6]) + np.prod(b[j, 3:6]) - inter)
    assert np.abs(iou_3d(a, b) - expected).max() < 1e-5
    same = iou_3d(a, a, elementwise=True)
    np.testing.assert_allclose(same, 1.0, atol=1e-9)


def test_axis_aligned_iou():
    a = np.array([[0, 0, 0, 4, 2, 1, 0], [0, 0, 0, 4, 2, 1, np.pi / 2]])
    b = np.array([[1, 0, 0, 4, 2, 1, 0]])
    np.testing.assert_allclose(axis_aligned_bev_iou(a, b)[:, 0], [6 / 10, 4 / 12])
    # A box turned by 45 degrees is enclosed by a square of side (l + w) / sqrt 2.
    turned = np.array([[0, 0, 0, 4, 2, 1, np.pi / 4]])
    side = 6 / np.sqrt(2)
    assert axis_aligned_bev_iou(turned, turned)[0, 0] == pytest.approx(1.0)
    square = np.array([[0, 0, 0, side, side, 1, 0]])
    assert axis_aligned_bev_iou(turned, square)[0, 0] == pytest.approx(1.0)


def test_corners_order_and_centre():
    box = np.array([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, np.pi / 2]])
    corners = box_corners(box)[0]
    assert corners.shape == (8, 3)
    np.testing.assert_allclose(corners.mean(0), [1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(corners[0], [0.0, 4.0, 2.5], atol=1e-12)  # front-left, bottom
    np.testing.assert_allclose(corners[4], [0.0, 4.0, 3.5], atol=1e-12)  # front-left, top
    flat = bev_corners(box)[0]
    edges = np.roll(flat, -1, 0) - flat
    nxt = np.roll(edges, -1, 0)
    assert np.all(edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0] > 0)  # counter-clockwise


def test_nms_matches_plain_reference():
    rng = np.random.default_rng(5)
    for _ in range(5):
        centres = random_boxes(rng, 15, spread=30)
        boxes = np.repeat(centres, 12, axis=0)
        boxes[:, :2] += rng.normal(0, 0.6, (len(boxes), 2))
        boxes[:, 6] += rng.normal(0, 0.3, len(boxes))
        scores = rng.uniform(0, 1, len(boxes))
        labels = rng.integers(0, 2, len(boxes))
        for threshold in (0.01, 0.15, 0.5):
            np.testing.assert_array_equal(nms(boxes, scores, threshold), ref.nms(boxes, scores, threshold))
            np.testing.assert_array_equal(nms(boxes, scores, threshold, labels=labels),
                                          ref.nms(boxes, scores, threshold, labels=labels))
        top = np.argsort(-scores, kind="stable")[:50]
        expected = [int(top[k]) for k in ref.nms(boxes[top], scores[top], 0.15)]
        np.testing.assert_array_equal(nms(boxes, scores, 0.15, top_k=50), expected)


def test_nms_keeps_score_order_and_ties_in_input_order():
    boxes = np.array([[0, 0, 0, 4, 2, 1, 0], [20, 0, 0, 4, 2, 1, 0], [0.1, 0, 0, 4, 2, 1, 0]], float)
    np.testing.assert_array_equal(nms(boxes, [0.5, 0.9, 0.7], 0.15), [1, 2])
    np.testing.assert_array_equal(nms(boxes, [0.5, 0.5, 0.5], 0.15), [0, 1])
    keep = nms(torch.from_numpy(boxes), torch.tensor([0.5, 0.9, 0.7]), 0.15)
    assert isinstance(keep, torch.Tensor) and keep.tolist() == [1, 2]


def test_empty_inputs_give_empty_results():
    empty = np.zeros((0, 7))
    some = random_boxes(np.random.default_rng(6), 3)
    assert bev_iou(empty, some).shape == (0, 3)
    assert bev_iou(some, empty).shape == (3, 0)
    assert iou_3d(empty, empty).shape == (0, 0)
    assert axis_aligned_bev_iou(empty, some).shape == (0, 3)
    assert box_corners(empty).shape == (0, 8, 3)
    assert bev_corners(empty).shape == (0, 4, 2)
    assert bev_iou(empty, empty, elementwise=True).shape == (0,)
    keep = nms(empty, np.zeros(0), 0.5)
    assert keep.shape == (0,) and keep.dtype == np.int64
    assert nms(some, np.ones(3), 0.5, top_k=0).shape == (0,)


def test_zero_size_boxes_have_zero_iou():
    point = np.array([[0, 0, 0, 0, 0, 0, 0.0]])
    assert bev_iou(point, point)[0, 0] == 0.0
    assert iou_3d(point, point)[0, 0] == 0.0


@pytest.mark.parametrize("call, name", [
    (lambda: bev_iou(np.zeros((3, 6)), np.zeros((2, 7))), "a"),
    (lambda: bev_iou(np.zeros((3, 7)), np.full((2, 7), np.nan)), "b"),
    (lambda: bev_iou(np.array([[0, 0, 0, -1, 1, 1, 0]]), np.zeros((1, 7))), "negative"),
    (lambda: bev_iou(np.zeros((3, 7)), np.zeros((2, 7)), elementwise=True), "same length"),
    (lambda: iou_3d(np.zeros((2, 2, 7)), np.zeros((2, 7))), "a"),
    (lambda: nms(np.zeros((3, 7)), np.zeros(2), 0.5), "scores"),
    (lambda: nms(np.zeros((3, 7)), np.array([0, np.inf, 0]), 0.5), "scores"),
    (lambda: nms(np.zeros((3, 7)), np.zeros(3), 0.5, labels=[0, 1]), "labels"),
    (lambda: nms(np.zeros((3, 7)), np.zeros(3), float("nan")), "iou_threshold"),
    (lambda: box_corners(np.zeros((3, 8))), "boxes"),
])
def test_bad_input_names_the_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call()


def test_sweep_and_dense_candidate_search_agree(monkeypatch):
    import perception.utils.boxes as boxes_module

    rng = np.random.default_rng(7)
    a, b = random_boxes(rng, 80, spread=20), random_boxes(rng, 70, spread=20)
    monkeypatch.setattr(boxes_module, "_DENSE_PAIRS", 1 << 30)
    dense = bev_iou(a, b)
    monkeypatch.setattr(boxes_module, "_DENSE_PAIRS", 0)
    np.testing.assert_array_equal(bev_iou(a, b), dense)
    assert (dense > 0).sum() > 50


def test_compiled_clipper_and_torch_path_agree():
    """The CPU uses a compiled polygon clipper, CUDA the batched candidate-vertex method: same areas."""
    from perception.utils.boxes import _clipped_areas, _intersection_area_chunk

    rng = np.random.default_rng(8)
    a, b = special_pairs(rng, 200)
    a, b = np.concatenate([a, random_boxes(rng, 500)]), np.concatenate([b, random_boxes(rng, 500)])
    torch_path = _intersection_area_chunk(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    np.testing.assert_allclose(_clipped_areas(a, b), torch_path, atol=1e-8)


def test_the_compiled_pair_iou_is_bev_iou_to_the_bit():
    """bev_iou_pair64 (which the environment's reward and the AP matcher call, pair by pair): the numbers of
    bev_iou(elementwise=True)."""
    from perception.utils.boxes import bev_iou_pair64

    rng = np.random.default_rng(10)
    a, b = special_pairs(rng, 200)
    a, b = np.concatenate([a, random_boxes(rng, 500)]), np.concatenate([b, random_boxes(rng, 500)])
    polygon, clipped, corners = np.empty((16, 2)), np.empty((16, 2)), np.empty((4, 2))
    pairs = [bev_iou_pair64(x, y, polygon, clipped, corners) for x, y in zip(a, b, strict=True)]
    np.testing.assert_array_equal(np.array(pairs), bev_iou(a, b, elementwise=True))


def test_compiled_and_batched_nms_agree():
    from perception.utils.boxes import _nms_sorted

    rng = np.random.default_rng(9)
    centres = random_boxes(rng, 40, spread=30)
    boxes = torch.from_numpy(np.repeat(centres, 15, axis=0) + rng.normal(0, 0.4, (600, 7)) * [1, 1, 0, 0, 0, 0, 0.2])
    labels = torch.from_numpy(rng.integers(0, 2, 600))
    for threshold in (0.05, 0.15, 0.5):
        np.testing.assert_array_equal(_nms_sorted(boxes, labels, threshold, compiled=True),
                                      _nms_sorted(boxes, labels, threshold, compiled=False))
