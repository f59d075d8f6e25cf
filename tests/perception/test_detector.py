import dataclasses

import numpy as np
import pytest
import torch

from perception.datasets.synthetic import synthetic_cloud
from perception.evaluation.evaluate import RECALL_IOU, RECALL_MIN_SCORE
from perception.evaluation.metrics import APEvaluator, matched_ground_truth
from perception.models.config import BackboneConfig, load_preset
from perception.models.detector import CooperativeDetector
from perception.models.fusion import fusion_names
from perception.models.fusion.pooling import masked_max, masked_mean
from perception.models.head import Detections, decode_detections
from perception.models.merging import in_view, merged_cloud
from perception.models.pretrained import pretrained_info, pretrained_names
from perception.models.stacking import fusion_stack, plan_slots, pooled_maps
from perception.models.structures import Request, Sample
from perception.utils.geometry import invert_pose, pose_matrix, relative, transform_boxes

TINY = dataclasses.replace(
    load_preset("lite"), point_range=(-12.8, -12.8, -3.0, 12.8, 12.8, 1.0), pfn_channels=16,
    backbone=BackboneConfig((1, 1, 1), (2, 2, 2), (16, 32, 32), (1, 2, 4), (16, 16, 16)), shrink_channels=32,
    compression_ratio=0, max_cav=3)
POSES = np.stack([pose_matrix(0, 0, 1.8), pose_matrix(4, -3, 1.8, yaw=0.5), pose_matrix(-5, 6, 1.8, yaw=2.0)])


def away_from_the_vehicles(rng):
    """A position in the scene that is not on one of the CAVs."""
    while True:
        x, y = rng.uniform(-9, 9, 2)
        if all(np.hypot(x - p[0, 3], y - p[1, 3]) > 3.5 for p in POSES):
            return x, y


def scene(rng, n_cars=3, n_peds=1):
    cars = np.array([[*away_from_the_vehicles(rng), 0.78, 3.9 * rng.uniform(0.95, 1.1), 1.6, 1.56,
                      rng.uniform(-np.pi, np.pi)] for _ in range(n_cars)])
    peds = np.array([[*away_from_the_vehicles(rng), 0.85, 0.6, 0.6, 1.7, 0.0] for _ in range(n_peds)])
    world = np.concatenate([cars, peds]).reshape(-1, 7)
    return world, np.array([0] * n_cars + [1] * n_peds)


def sample(rng, poses=POSES[:2]):
    world, labels = scene(rng)
    clouds = [synthetic_cloud(rng, world, invert_pose(p), per_box=100, ground=800, radius=14) for p in poses]
    return Sample(clouds, poses, transform_boxes(world, invert_pose(poses[0])), labels)


def test_overfits_a_handful_of_frames():
    """Loss falls tenfold and AP@0.5 reaches 0.9 on the training frames, with fusion of two vehicles."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    samples = [sample(rng) for _ in range(4)]
    detector = CooperativeDetector(TINY, "sada")
    optimiser = torch.optim.Adam(detector.parameters(), lr=3e-3)
    losses = []
    detector.train()
    for _ in range(150):
        optimiser.zero_grad()
        loss = detector.loss(samples)["loss"]
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 10
    detector.calibrate_batchnorm([samples])
    evaluator = APEvaluator(iou_thresholds={0: (0.5,), 1: (0.5,)})
    for s in samples:
        d = detector.detect(detector.encode(s.clouds, s.poses), 0)
        evaluator.add(d.boxes, d.scores, s.gt_boxes, d.labels, s.gt_labels)
    result = evaluator.result()
    assert result[0][0.5] >= 0.9 and result[1][0.5] >= 0.9, result


@pytest.fixture(scope="module")
def frame():
    rng = np.random.default_rng(1)
    world, _ = scene(rng, 4, 2)
    return [synthetic_cloud(rng, world, invert_pose(p), per_box=100, ground=800, radius=14) for p in POSES]


# Live intersection traffic with coop-synth's settings, the kind of frame the shipped detectors were trained on.
TRAFFIC_SEED, TRAFFIC_FRAME, TRAFFIC_CAVS = 20000, 16, 5


@pytest.fixture(scope="module")
def traffic():
    """The clouds and poses of one live frame, and the ego's ground truth (boxes, labels) in the lite range."""
    from coopenv.sources.highway import HighwaySource

    source = HighwaySource("intersection", n_cavs=TRAFFIC_CAVS, seed=TRAFFIC_SEED, frame_rate=2, substeps=5,
                           episode_frames=30, env_config={"initial_vehicle_count": 25, "spawn_probability": 0.9})
    frame = source.reset(TRAFFIC_SEED)
    for _ in range(TRAFFIC_FRAME):
        frame = source.step()
    x0, y0, _, x1, y1, _ = load_preset("lite").point_range
    ids = frame.cav_ids
    gt_boxes, gt_labels, _ = frame.ground_truth(ids[0], (x0, x1), (y0, y1))
    assert {0, 1} <= set(gt_labels.tolist()), f"no car or no pedestrian near the ego: seed {TRAFFIC_SEED} changed"
    return [frame.cavs[i].points for i in ids], [frame.cavs[i].pose for i in ids], gt_boxes, gt_labels


def test_every_fusion_family_has_trained_weights():
    shipped = {pretrained_info(name)["fusion"] for name in pretrained_names()}
    assert shipped == {"none", "late", "early", *fusion_names()}


@pytest.mark.parametrize("name", pretrained_names())
def test_every_shipped_model_detects(name, traffic):
    """Asking every partner for what it fuses, a shipped detector finds at least one car and one pedestrian of
    the live frame (the evaluation's recall IoU and score); an intermediate model finds objects from a mix of
    sparse maps and boxes too."""
    clouds, poses, gt_boxes, gt_labels = traffic
    detector = CooperativeDetector.from_pretrained(name)
    with torch.no_grad():
        encoding = detector.encode(clouds, poses)
        assert len(encoding.ego_detections) == len(clouds)
        found = found_objects(detector.detect(encoding, 0), gt_boxes, gt_labels)
        assert found[gt_labels == 0].any() and found[gt_labels == 1].any(), found
        if detector.intermediate:
            mixed = detector.detect(encoding, 0, {1: "sparse", 2: "boxes"}, sparse_fraction=0.2)
            assert found_objects(mixed, gt_boxes, gt_labels).any()


def found_objects(detections: Detections, gt_boxes: np.ndarray, gt_labels: np.ndarray) -> np.ndarray:
    """Which ground-truth objects ``detections`` find, as the evaluation's recall counts them."""
    return matched_ground_truth(detections.boxes, detections.scores, gt_boxes, detections.labels, gt_labels,
                                RECALL_IOU, RECALL_MIN_SCORE)


def test_batched_receivers_equal_one_at_a_time(frame):
    torch.manual_seed(0)
    detector = CooperativeDetector(TINY, "sada").eval()
    with torch.no_grad():
        detector.head.cls.bias.fill_(0.0)  # an untrained head that still reports boxes
    encoding = detector.encode(frame, POSES)
    requests = [Request(0, {1: "full", 2: "sparse"}, 0.3), Request(1, {0: "boxes"}), Request(2, {0: "full"})]
    together = detector.detect_batch(encoding, requests)
    for request, batched in zip(requests, together, strict=True):
        alone = detector.detect(encoding, request.receiver, request.partners, request.sparse_fraction)
        assert len(alone) == len(batched) > 0
        np.testing.assert_allclose(batched.boxes, alone.boxes, atol=1e-4)
        np.testing.assert_allclose(batched.scores, alone.scores, atol=1e-5)


def test_no_partners_means_solo_detections(frame):
    detector = CooperativeDetector(TINY, "sada").eval()
    with torch.no_grad():
        detector.head.cls.bias.fill_(0.0)
    encoding = detector.encode(frame, POSES)
    alone = detector.detect(encoding, 1, {})
    np.testing.assert_array_equal(alone.boxes, encoding.ego_detections[1].boxes)


def test_late_fusion_moves_partner_boxes_into_the_receiver_frame(frame):
    detector = CooperativeDetector(TINY, "late").eval()
    encoding = detector.encode(frame, POSES)
    box = np.array([[3.0, 1.0, -1.0, 4.0, 1.7, 1.5, 0.3]])
    encoding.ego_detections[0] = Detections.empty()
    encoding.ego_detections[1] = Detections(box, np.array([0.9]), np.array([0]))
    merged = detector.detect(encoding, 0, {1: "boxes"})
    np.testing.assert_allclose(merged.boxes, transform_boxes(box, relative(POSES[0], POSES[1])), atol=1e-9)


def test_early_fusion_merges_partner_points(frame):
    detector = CooperativeDetector(TINY, "early").eval()
    encoding = detector.encode(frame, POSES)
    merged = merged_cloud(detector.config, encoding.clouds, POSES, 0, [1])
    assert len(merged) > len(frame[0])
    moved = merged[len(frame[0]):, :3].numpy()
    back = (moved - relative(POSES[0], POSES[1])[:3, 3]) @ relative(POSES[0], POSES[1])[:3, :3]
    partner = frame[1]
    own = ((partner[:, 0] >= -1.95) & (partner[:, 0] <= 2.95) & (partner[:, 1] >= -1.1) & (partner[:, 1] <= 1.1))
    np.testing.assert_allclose(back, partner[~own, :3], atol=1e-4)


@pytest.mark.parametrize("fusion, partners, message", [
    ("none", {1: "full"}, "cannot fuse"),
    ("sada", {1: "points"}, "only an 'early'"),
    ("sada", {1: "everything"}, "request kind"),
    ("sada", {0: "full"}, "partner 0"),
    ("sada", {7: "full"}, "partner 7"),
])
def test_bad_requests(fusion, partners, message, frame):
    detector = CooperativeDetector(TINY, fusion).eval()
    encoding = detector.encode(frame, POSES)
    with pytest.raises(ValueError, match=message):
        detector.detect(encoding, 0, partners)


def test_too_many_vehicles_for_max_cav(frame):
    detector = CooperativeDetector(dataclasses.replace(TINY, max_cav=2), "c3d").eval()
    encoding = detector.encode(frame, POSES)
    with pytest.raises(ValueError, match="max_cav"):
        detector.detect(encoding, 0, {1: "full", 2: "full"})


def test_bad_clouds_and_fusion_names():
    with pytest.raises(ValueError, match="unknown fusion 'nope'"):
        CooperativeDetector(TINY, "nope")
    detector = CooperativeDetector(TINY, "none")
    with pytest.raises(ValueError, match=r"clouds\[0\]"):
        detector.encode([np.zeros((5, 3), np.float32)], POSES[:1])
    with pytest.raises(ValueError, match=r"clouds\[0\]"):
        detector.encode([np.full((5, 4), np.nan, np.float32)], POSES[:1])
    with pytest.raises(ValueError, match="2 clouds but 1 poses"):
        detector.encode([np.zeros((5, 4), np.float32)] * 2, POSES[:1])


def test_checkpoint_round_trip_and_mismatch(tmp_path, frame):
    torch.manual_seed(0)
    detector = CooperativeDetector(TINY, "sada", kernel_size=1).eval()
    path = tmp_path / "sada.pt"
    detector.save(path, epoch=3)
    loaded = CooperativeDetector.load(path).eval()
    assert loaded.fusion_name == "sada" and loaded.config == TINY and loaded.fusion_options == {"kernel_size": 1}
    for a, b in zip(detector.state_dict().values(), loaded.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b)
    assert CooperativeDetector(TINY, "sada", kernel_size=1).load_weights(path) == {"epoch": 3}
    with pytest.raises(ValueError, match=r"backbone.num_filters"):
        CooperativeDetector(dataclasses.replace(TINY, backbone=BackboneConfig(
            (1, 1, 1), (2, 2, 2), (16, 32, 64), (1, 2, 4), (16, 16, 16))), "sada", kernel_size=1).load_weights(path)
    with pytest.raises(ValueError, match="fusion 'sada' vs 'max'"):
        CooperativeDetector(TINY, "max").load_weights(path)
    with pytest.raises(ValueError, match="fusion options"):
        CooperativeDetector(TINY, "sada").load_weights(path)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt"):
        CooperativeDetector.load(tmp_path / "junk.pt")


def test_registered_models_all_build():
    for name in fusion_names():
        assert CooperativeDetector(TINY, name).num_parameters() > 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu(frame):
    torch.manual_seed(0)
    cpu = CooperativeDetector(TINY, "sada").eval()
    with torch.no_grad():
        cpu.head.cls.bias.fill_(0.0)
    gpu = CooperativeDetector(TINY, "sada", device="cuda").eval()
    gpu.load_state_dict(cpu.state_dict())
    a = cpu.detect(cpu.encode(frame, POSES), 0)
    b = gpu.detect(gpu.encode(frame, POSES), 0)
    assert len(a) == len(b)
    np.testing.assert_allclose(a.boxes, b.boxes, atol=1e-3)


def test_late_fusion_drops_partner_boxes_of_the_receiver_itself(frame):
    detector = CooperativeDetector(TINY, "late").eval()
    encoding = detector.encode(frame, POSES)
    receiver_in_partner = transform_boxes(np.array([[0.5, 0.0, -1.0, 4.0, 1.7, 1.5, 0.0]]),
                                          relative(POSES[1], POSES[0]))
    encoding.ego_detections[0] = Detections.empty()
    encoding.ego_detections[1] = Detections(receiver_in_partner, np.array([0.9]), np.array([0]))
    assert len(detector.detect(encoding, 0, {1: "boxes"})) == 0


def test_receivers_report_only_their_view():
    detector = CooperativeDetector(TINY, "none")
    boxes = np.array([[0.5, 0.2, -1.0, 4.0, 1.7, 1.5, 0.0],  # on its own footprint
                      [20.0, 0.0, -1.0, 4.0, 1.7, 1.5, 0.0],  # beyond its range
                      [5.0, 5.0, -1.0, 4.0, 1.7, 1.5, 0.0]])
    kept = in_view(detector.config, Detections(boxes, np.array([0.9, 0.8, 0.7]), np.zeros(3, np.int64)))
    np.testing.assert_array_equal(kept.boxes, boxes[2:])


def test_the_own_vehicle_footprint_test_takes_arrays_and_tensors():
    points = np.array([[0.5, 0.2, 0.0, 1.0], [2.95, -1.1, 0.0, 1.0], [3.0, 0.0, 0.0, 1.0], [0.0, 1.2, 0.0, 1.0]],
                      np.float32)
    expected = [True, True, False, False]
    np.testing.assert_array_equal(TINY.on_own_vehicle(points), expected)
    assert TINY.on_own_vehicle(torch.from_numpy(points)).tolist() == expected
    bare = dataclasses.replace(TINY, own_vehicle=None)
    assert not bare.on_own_vehicle(points).any() and not bare.on_own_vehicle(torch.from_numpy(points)).any()


def test_transmit_is_the_compressor_round_trip_or_the_identity(frame):
    torch.manual_seed(0)
    plain = CooperativeDetector(TINY, "sada").eval()
    local = torch.rand(2, TINY.shrink_channels, *plain.feature_size)
    sent, received = plain.transmit(local)
    assert sent is local and received is local
    compressed = CooperativeDetector(dataclasses.replace(TINY, compression_ratio=4), "sada").eval()
    with torch.no_grad():
        sent, received = compressed.transmit(local)
        assert sent.shape[1] == TINY.shrink_channels // 4 and received.shape == local.shape
        encoding = compressed.encode(frame, POSES)
        again = compressed.transmit(encoding.local)
    assert torch.equal(again[0], encoding.sent) and torch.equal(again[1], encoding.received)


def test_fuse_and_head_outputs_are_the_detection_path(frame):
    torch.manual_seed(0)
    detector = CooperativeDetector(TINY, "sada").eval()
    with torch.no_grad():
        detector.head.cls.bias.fill_(0.0)
        encoding = detector.encode(frame, POSES)
        request = Request(0, {1: "full", 2: "sparse"}, 0.3)
        logits, residuals = detector.head_outputs(detector.fuse(encoding, [request]))
    expected = in_view(TINY, decode_detections(logits[0], residuals[0], detector.anchors, TINY))
    got = detector.detect_batch(encoding, [request])[0]
    np.testing.assert_array_equal(got.boxes, expected.boxes)
    np.testing.assert_array_equal(got.scores, expected.scores)


@pytest.mark.parametrize("fusion, gate", [("max", False), ("avg", False), ("sada", False), ("sada", True)])
def test_the_pooling_models_fuse_from_the_sent_cells_as_from_the_stack(fusion, gate, frame):
    """At inference the pooling models' max and mean come from the sent cells (no stack); the numbers are the
    stack's, full and sparse messages alike, in every receiver of a batch."""
    torch.manual_seed(0)
    detector = CooperativeDetector(TINY, fusion, ego_gate=gate).eval()
    if gate:
        torch.nn.init.normal_(detector.fusion.ego_gate.conv.weight, std=0.1)
    with torch.no_grad():
        encoding = detector.encode(frame, POSES)
        requests = [Request(0, {1: "full", 2: "sparse"}, 0.3), Request(1, {2: "full"}), Request(2, {0: "sparse"}, 0.1)]
        fast = detector.fuse(encoding, requests)
        plan = plan_slots(TINY, encoding, requests)
        stack, mask = fusion_stack(plan, encoding.local, encoding.received)
        pooled = pooled_maps(plan, encoding.local, encoding.received)
        assert torch.equal(pooled[:, 0], masked_max(stack, mask))
        assert torch.equal(pooled[:, 1], masked_mean(stack, mask))
        stacked = detector._fused(stack, mask, None)
    assert not torch.equal(stack[:, 0], stacked)  # the partners changed the maps (else the test tells nothing)
    torch.testing.assert_close(fast, stacked, rtol=0, atol=0)


def test_a_fusion_model_opts_into_the_pooled_inputs_by_its_hook(frame):
    """A model that sets ``pooled_inputs`` (without subclassing PoolingFusion) is fed the max and mean from the
    sent cells at inference, and the stack in training; the numbers agree."""
    from perception.models.fusion import FUSION_MODELS, FusionModel, register

    calls = []

    @register("_pooled_probe")
    class Probe(FusionModel):
        pooled_inputs = True

        def __init__(self, channels, max_cav):
            super().__init__()

        def forward(self, features, mask, priors=None):
            return masked_max(features, mask)

        def from_pooled(self, pooled):
            calls.append(pooled.shape)
            return pooled[:, 0]

    try:
        detector = CooperativeDetector(TINY, "_pooled_probe").eval()
        requests = [Request(0, {1: "full", 2: "sparse"}, 0.3)]
        with torch.no_grad():
            encoding = detector.encode(frame, POSES)
            calls.clear()  # encode's solo maps go through the stack (one slot each)
            fast = detector.fuse(encoding, requests)
        assert len(calls) == 1
        stacked = detector.fuse(encoding, requests)  # with gradients: the stack
        assert len(calls) == 1
        torch.testing.assert_close(fast, stacked, rtol=0, atol=0)
    finally:
        del FUSION_MODELS["_pooled_probe"]


@pytest.mark.parametrize("fusion, cells, values", [
    ("sada", (80, 80), 16), ("max", (80, 80), 16),  # the 64-channel shrunk map through the 4:1 compressor
    ("v2vnet", (40, 40), 16), ("v2xvit", (40, 40), 16),  # the same at the shrink header's stride 2
    ("att", (80, 80), (32 * 80 * 80 + 64 * 40 * 40 + 96 * 20 * 20) / (80 * 80)),  # every stage map, uncompressed
    ("none", (80, 80), 1), ("late", (80, 80), 1), ("early", (80, 80), 1),  # no maps sent
])
def test_values_per_cell_is_what_a_full_message_of_the_lite_preset_carries(fusion, cells, values):
    detector = CooperativeDetector("lite", fusion)
    assert detector.feature_size == cells and detector.values_per_cell == values
    assert CooperativeDetector(TINY, "sada").values_per_cell == TINY.shrink_channels  # no compressor
