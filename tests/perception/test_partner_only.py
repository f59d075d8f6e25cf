"""A shipped intermediate-fusion model must find an object that only a partner has LiDAR points on,
as late fusion does with the partner's boxes.

The frame is live highway-env traffic with coop-synth's validation settings (intersection, 5 CAVs, 2 Hz, 5
substeps, seed 10000, the 7th frame); the object is a car 30 m ahead of the ego, which none of the ego's beams
reach and its partners see. The shipped S-AdaFusion, F-Cooper and C-3DFusion, retrained on lattice maps with a
fitted compressor (docs/training.md, "The recipe of the shipped weights"), find it.
"""

import numpy as np
import pytest
import torch

from perception.datasets.samples import SceneLayout, crop_to_range, fixed_group, group_ground_truth
from perception.evaluation.evaluate import RECALL_IOU, RECALL_MIN_SCORE, partner_only_mask
from perception.evaluation.metrics import matched_ground_truth
from perception.models.resolve import resolve_detector
from perception.models.structures import Request

SEED, STEPS = 10000, 6
TARGET_XY = (30.4, 4.0)  # the car's centre in the ego's frame, metres


@pytest.fixture(scope="module")
def scene():
    from coopenv.sources.highway import HighwaySource

    torch.set_num_threads(1)
    source = HighwaySource("intersection", n_cavs=5, seed=SEED, frame_rate=2, substeps=5, episode_frames=30,
                           env_config={"initial_vehicle_count": 25, "spawn_probability": 0.9})
    frame = source.reset(SEED)
    for _ in range(STEPS):
        frame = source.step()
    layout = SceneLayout.from_frame(frame)
    config = resolve_detector("lite-late").config
    group = fixed_group(layout, config.max_cav, config.communication_range)
    gt_boxes, gt_labels = crop_to_range(*group_ground_truth(layout, group, "group"), config)
    distance = np.hypot(gt_boxes[:, 0] - TARGET_XY[0], gt_boxes[:, 1] - TARGET_XY[1])
    target = int(np.argmin(distance))
    assert distance[target] < 1.0, f"no object near {TARGET_XY}: the traffic of seed {SEED} changed"
    return frame, layout, group, gt_boxes, gt_labels, target


def finds_target(model: str, scene) -> bool:
    """Whether the shipped ``model``, fusing the whole group as it asks by default, detects the target."""
    frame, layout, group, gt_boxes, gt_labels, target = scene
    detector = resolve_detector(f"lite-{model}")
    kind = detector.default_request
    members = group[:1] if kind is None else group
    cavs = list(frame.cavs.values())
    with torch.no_grad():
        encoding = detector.encode([cavs[k].points for k in members], layout.poses[members])
        partners = {} if kind is None else {j: kind for j in range(1, len(members))}
        detections = detector.detect_batch(encoding, [Request(0, partners)])[0]
    found = matched_ground_truth(detections.boxes, detections.scores, gt_boxes, detections.labels, gt_labels,
                                 RECALL_IOU, RECALL_MIN_SCORE)
    return bool(found[target])


def test_the_case_is_fair(scene):
    """Only partners see the car, the ego alone misses it, and late fusion finds it from the partners' boxes."""
    _, layout, group, _, gt_labels, target = scene
    config = resolve_detector("lite-late").config
    assert partner_only_mask(layout, group, config)[target] and gt_labels[target] == 0
    assert not finds_target("none", scene)
    assert finds_target("late", scene)


@pytest.mark.parametrize("model", ["sada", "max", "c3d"])
def test_intermediate_fusion_finds_what_only_a_partner_sees(scene, model):
    assert finds_target(model, scene), f"lite-{model} misses the car only its partners see"
