"""``conventions="opencood"`` scores as OpenCOOD's own evaluation does, on saved frames.

The fixture ``data/opencood_frames.npz`` holds 4 frames of one scene as coopenv's OPV2V reader gives them back
(CAV names, poses and object ids; world boxes, classes, ids and LiDAR point counts per CAV) and detections in
world coordinates (boxes, scores, labels; the third frame has none). Four CAVs: folders 98, 105 and 1000 (vehicles)
and -1 (a roadside unit), so that OpenCOOD's ego (1000: names sorted as text) is not coopenv's (98), OpenCOOD's
``max_cav = 3`` leaves the roadside unit out although it is in range, and 98 lies beyond 70 m of 1000. The objects
include a truck whose top is above z = 1 m in 1000's frame, boxes with a corner past x = 140 m or y = 40 m, objects
only a CAV outside OpenCOOD's group sees, the CAVs' own boxes seen by their partners and a pedestrian.

OPENCOOD_AP was produced with OpenCOOD at commit 31ba16025da27ffe4e336f011290dfbc66f9a1f1
(github.com/DerrickXuNu/OpenCOOD), outside this repository: the frames written as OPV2V folders by
``perception.datasets.opv2v.write_frame``, read by its ``IntermediateFusionDataset`` (train=False,
``max_cav`` 3, the point_pillar_intermediate_fusion hypes) for the ego and ground truth (``__getitem__``, then its
post-processor's ``generate_gt_bbx``); the vehicle detections moved into its ego's LiDAR frame, turned into
corners by ``box_utils.boxes_to_corners_3d`` and cropped by ``get_mask_for_boxes_within_range_torch`` as its
post-processor does after NMS; then ``eval_utils.caluclate_tp_fp`` per frame and ``calculate_ap`` (frame order,
its default). Only imports irrelevant to evaluation were stubbed (Open3D, cv2, cumm, the Cython box overlaps and
visualisation modules, the point preprocessor and the training-label generator). Command:
``PYTHONPATH=/tmp/opencood_check/stubs:/tmp/opencood_check python /tmp/opencood_check/check.py
tests/perception/data/opencood_frames.npz``. coopenv's conventions agreed to the last bit at 0.3 and 0.7 and to
3e-17 at 0.5.
"""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from perception.datasets.opv2v import write_frame
from perception.datasets.samples import SceneLayout, open_frames
from perception.datasets.scene import CAV, Frame, Objects
from perception.evaluation.conventions import (
    OPENCOOD_RANGE,
    ap_sort,
    cav_names,
    check_conventions,
    corners_inside,
    evaluation_ground_truth,
    evaluation_group,
    kept_detections,
    opencood_order,
)
from perception.evaluation.evaluate import evaluate, main
from perception.evaluation.metrics import APEvaluator
from perception.models.detector import CooperativeDetector
from perception.models.head import Detections
from perception.utils.geometry import invert_pose, transform_boxes
from tests.perception.test_samples import TINY

FIXTURE = Path(__file__).parent / "data" / "opencood_frames.npz"
OPENCOOD_AP = {0.3: 0.23653846153846153, 0.5: 0.19953547297297294, 0.7: 0.11264367816091952}
# The same frames under coopenv's conventions (ego 98, its group, centres inside +-140.8 x +-40 m, global sort).
COOPENV_AP = {0.3: 0.3433797257326669, 0.5: 0.3258041610314338, 0.7: 0.1987179487179487}
EXTENT = (-140.8, -40.0, 140.8, 40.0)
MAX_CAV = 3
CONFIG = dataclasses.replace(TINY, point_range=(-140.8, -40.0, -3.0, 140.8, 40.0, 1.0), max_cav=MAX_CAV,
                             communication_range=70.0)


def fixture_frames() -> list[dict]:
    data = np.load(FIXTURE, allow_pickle=False)
    return [{key[len(f"f{t}_"):]: data[key] for key in data.files if key.startswith(f"f{t}_")}
            for t in range(int(data["frames"]))]


def layout_of(f: dict) -> SceneLayout:
    return SceneLayout(f["poses"], f["cav_object_ids"], f["boxes"], f["classes"], f["ids"], f["num_points"])


def vehicle_ap(conventions: str) -> dict[float, float]:
    evaluator = APEvaluator({0: (0.3, 0.5, 0.7)}, sort=ap_sort(conventions))
    for f in fixture_frames():
        layout = layout_of(f)
        group = evaluation_group(layout, f["names"].tolist(), MAX_CAV, 70.0, conventions)
        gt_boxes, gt_labels, _ = evaluation_ground_truth(layout, group, EXTENT, conventions)
        boxes = transform_boxes(f["det_boxes"], invert_pose(layout.poses[group[0]]))
        keep = kept_detections(boxes, EXTENT, conventions)
        evaluator.add(boxes[keep], f["det_scores"][keep], gt_boxes, f["det_labels"][keep], gt_labels)
    return evaluator.result()[0]


def test_the_opencood_conventions_give_opencoods_ap_on_the_saved_frames():
    assert vehicle_ap("opencood") == pytest.approx(OPENCOOD_AP, abs=1e-6)
    coopenv = vehicle_ap("coopenv")
    assert coopenv == pytest.approx(COOPENV_AP, abs=1e-12)
    assert all(abs(coopenv[t] - OPENCOOD_AP[t]) > 0.05 for t in OPENCOOD_AP)


def test_each_difference_shows_on_the_saved_frames():
    """OpenCOOD's ego, group and ground truth on the fixture's first frame, piece by piece."""
    f = fixture_frames()[0]
    layout, names = layout_of(f), f["names"].tolist()
    assert names == ["98", "105", "1000", "-1"]
    assert opencood_order(names) == [2, 1, 0, 3]  # as text 1000 < 105 < 98; the roadside unit goes last
    assert evaluation_group(layout, names, MAX_CAV, 70.0, "opencood") == [2, 1]  # 98 is 75 m away, -1 cut
    assert evaluation_group(layout, names, MAX_CAV, 70.0, "coopenv") == [0, 1, 3]
    boxes, labels, only_partners = evaluation_ground_truth(layout, [2, 1], None, "opencood")
    ids = f["ids"][_rows(layout, boxes, 2)]
    # in: the ego's own box (1000), the partners' (98, 105) and the pedestrian (300); out: the truck (205), the boxes
    # with a corner outside the range (206, 207) and what only 98 (202) or the roadside unit (203) sees
    assert sorted(ids.tolist()) == [98, 105, 200, 201, 204, 208, 209, 210, 300, 1000]
    assert labels[ids == 300].tolist() == [1] and only_partners[ids == 1000].tolist() == [True]
    coopenv_boxes, _, _ = evaluation_ground_truth(layout, [0, 1, 3], EXTENT, "coopenv")
    assert sorted(f["ids"][_rows(layout, coopenv_boxes, 0)].tolist()) == [105, 200, 202, 203, 204, 205, 206, 207,
                                                                         208, 209, 300, 1000]


def _rows(layout: SceneLayout, boxes: np.ndarray, ego: int) -> np.ndarray:
    """Which layout objects ``boxes`` (in CAV ``ego``'s frame) are."""
    world = transform_boxes(boxes, layout.poses[ego])
    return np.array([int(np.argmin(np.abs(layout.boxes[:, :2] - b[:2]).sum(axis=1))) for b in world], np.int64)


class FixtureDetector:
    """Gives the fixture's detections of the frame whose CAV it is asked as the receiver, in that CAV's frame."""

    fusion_name, fusion_options, config, default_request = "fixture", {}, CONFIG, "full"

    def __init__(self, frames: list[dict]):
        self.frames = frames

    def eval(self):
        return self

    def num_parameters(self) -> int:
        return 0

    def encode(self, clouds, poses):
        return poses

    def detect_batch(self, poses, requests):
        ego = poses[0]
        found = [f for f in self.frames if any(np.allclose(p, ego, atol=1e-9) for p in f["poses"])]
        assert len(found) == 1
        f = found[0]
        return [Detections(transform_boxes(f["det_boxes"], invert_pose(ego)), f["det_scores"], f["det_labels"])
                for _ in requests]


def write_fixture(root: Path, frames: list[dict]) -> Path:
    """The fixture frames as OPV2V folders, tiny clouds (the fixture detector never reads them)."""
    for t, f in enumerate(frames):
        cavs = {}
        for name, pose, own in zip(f["names"].tolist(), f["poses"], f["cav_object_ids"].tolist(), strict=True):
            cav_id = name if own < 0 else f"cav{name}"
            cavs[cav_id] = CAV(cav_id, pose, np.full((4, 4), 0.5, np.float32), 10.0, None if own < 0 else own)
        write_frame(Frame(3.4 + 0.1 * t, cavs, Objects(f["boxes"], f["classes"], f["ids"], f["num_points"])),
                    root / "scenario_0")
    return root


def test_evaluate_scores_a_recording_with_either_conventions(tmp_path):
    frames = fixture_frames()
    recording = open_frames(write_fixture(tmp_path, frames))
    assert [cav_names(recording[t]) for t in range(len(recording))] == [f["names"].tolist() for f in frames]
    detector = FixtureDetector(frames)
    opencood = evaluate(detector, recording, by_cavs=False, progress=False, conventions="opencood")
    assert opencood["conventions"] == "opencood" and opencood["sort"] == "frame"
    assert {float(t): v for t, v in opencood["ap"]["vehicle"].items()} == pytest.approx(OPENCOOD_AP, abs=1e-6)
    coopenv = evaluate(detector, recording, by_cavs=False, progress=False)
    assert coopenv["conventions"] == "coopenv" and coopenv["sort"] == "global"
    assert {float(t): v for t, v in coopenv["ap"]["vehicle"].items()} == pytest.approx(COOPENV_AP, abs=1e-9)
    with pytest.raises(ValueError, match="conventions must be one of"):
        evaluate(detector, recording, progress=False, conventions="kitti")


def test_the_command_takes_the_conventions(tmp_path):
    frames = fixture_frames()
    recording = write_fixture(tmp_path / "recording", frames)
    CooperativeDetector(TINY, "none").save(tmp_path / "tiny.pt")
    out = tmp_path / "out.json"
    assert main(["--checkpoint", str(tmp_path / "tiny.pt"), "--data", str(recording), "--no-by-cavs", "--quiet",
                 "--conventions", "opencood", "--json", str(out)]) == 0
    run = json.loads(out.read_text())["runs"][0]
    assert run["conventions"] == "opencood" and run["sort"] == "frame"
    counts = [evaluation_ground_truth(layout_of(f), evaluation_group(layout_of(f), f["names"].tolist(), MAX_CAV,
                                                                     70.0, "opencood"), None, "opencood")[1]
              for f in frames]
    assert run["ground_truth"] == {"vehicle": sum(int((c == 0).sum()) for c in counts),
                                   "pedestrian": sum(int((c == 1).sum()) for c in counts)}
    with pytest.raises(SystemExit):
        main(["--checkpoint", str(tmp_path / "tiny.pt"), "--data", str(recording), "--conventions", "kitti"])


def test_the_pieces_check_their_input_and_keep_the_range_bounds():
    assert check_conventions("opencood") == "opencood"
    with pytest.raises(ValueError, match="conventions"):
        ap_sort("OpenCOOD")
    assert opencood_order(["-1", "-2", "7"]) == [1, 2, 0]  # only the first name is moved: a second unit leads
    assert opencood_order(["b", "a"]) == [1, 0]
    with pytest.raises(ValueError, match="names must be unique"):
        opencood_order(["1", "1"])
    # a 4 x 2 x 2 box whose front corners touch x = 140 and whose top touches z = 1 is inside; 1 mm more is not
    box = np.array([[138.0, 0.0, 0.0, 4.0, 2.0, 2.0, 0.0], [138.001, 0.0, 0.0, 4.0, 2.0, 2.0, 0.0],
                    [0.0, 0.0, 0.001, 4.0, 2.0, 2.0, 0.0]])
    assert corners_inside(box, OPENCOOD_RANGE).tolist() == [True, False, False]
    assert corners_inside(box, OPENCOOD_RANGE, with_z=False).tolist() == [True, False, True]
    with pytest.raises(ValueError, match="limits"):
        corners_inside(box, OPENCOOD_RANGE[:4])
    layout = layout_of(fixture_frames()[0])
    with pytest.raises(ValueError, match="max_cav"):
        evaluation_group(layout, ["98", "105", "1000", "-1"], 0, 70.0, "opencood")
    with pytest.raises(ValueError, match="names must name"):
        evaluation_group(layout, ["98"], 3, 70.0, "opencood")
    with pytest.raises(ValueError, match="extent"):
        evaluation_ground_truth(layout, [0], None, "coopenv")
    with pytest.raises(ValueError, match="group"):
        evaluation_ground_truth(layout, [7], None, "opencood")
