import json

import numpy as np
import pytest

from perception.datasets.common import count_points_in_boxes
from perception.datasets.samples import open_frames
from perception.datasets.scene import CAV, Frame, Objects
from perception.datasets.synthetic import surface_points
from perception.evaluation.evaluate import evaluate, format_by_cavs, format_table, main
from perception.models.detector import CooperativeDetector
from perception.models.head import Detections
from perception.utils.geometry import invert_pose, pose_matrix, transform_boxes, transform_points
from tests.perception.test_samples import TINY, write_recording

# Ego at the origin, partners 1 (8 m ahead) and 2 (8 m to the left). Vehicles 0-3 and pedestrian 4 lie in
# the ego's range; each CAV's cloud holds points on the objects listed for it only (occlusion by hand).
POSES = [pose_matrix(0, 0, 1.9), pose_matrix(8, 0, 1.9, yaw=np.pi), pose_matrix(0, 8, 1.9, yaw=-np.pi / 2)]
BOXES = np.array([[5, -4, 0.78, 4.2, 1.8, 1.56, 0.0], [-6, 3, 0.78, 4.2, 1.8, 1.56, 0.5],
                  [9, 7, 0.78, 4.2, 1.8, 1.56, 1.0], [-7, -8, 0.78, 4.2, 1.8, 1.56, -1.0],
                  [3, 5, 0.85, 0.6, 0.6, 1.7, 0.0]])
CLASSES = np.array([0, 0, 0, 0, 1])
SEEN_BY = [[0, 1], [2, 4], [3]]  # the objects on which CAV k has points


def occluded_frame(timestamp: float) -> Frame:
    rng = np.random.default_rng(int(timestamp * 10))
    cavs, counts = {}, np.zeros((len(BOXES), 3), np.int64)
    for k, pose in enumerate(POSES):
        world = surface_points(rng, BOXES[SEEN_BY[k]], per_box=80)
        cloud = np.column_stack([transform_points(world, invert_pose(pose)), np.full(len(world), 0.5)])
        counts[:, k] = count_points_in_boxes(cloud, transform_boxes(BOXES, invert_pose(pose)))
        cavs[str(k)] = CAV(str(k), pose, cloud.astype(np.float32))
    return Frame(timestamp, cavs, Objects(BOXES, CLASSES, np.arange(len(BOXES)) + 10, counts))  # not CAV ids


class VisibilityOracle:
    """A stand-in detector that finds exactly the objects with points in the clouds it is given."""

    fusion_name, fusion_options, config = "oracle", {}, TINY

    def __init__(self, request_kind="full"):
        self.default_request = request_kind

    def eval(self):
        return self

    def num_parameters(self):
        return 0

    def encode(self, clouds, poses):
        return list(zip(clouds, poses, strict=True))

    def detect_batch(self, encoding, requests):
        out = []
        for request in requests:
            seen = np.zeros(len(BOXES), bool)
            for k in [request.receiver, *request.partners]:
                cloud, pose = encoding[k]
                seen |= count_points_in_boxes(cloud, transform_boxes(BOXES, invert_pose(pose))) > 0
            boxes = transform_boxes(BOXES[seen], invert_pose(encoding[request.receiver][1]))
            out.append(Detections(boxes, np.full(len(boxes), 0.9), CLASSES[seen]))
        return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return write_recording(tmp_path_factory.mktemp("occluded"), [occluded_frame(t / 2) for t in range(3)])


def test_ap_grows_with_the_partners_that_see_more(recording):
    result = evaluate(VisibilityOracle(), open_frames(recording), progress=False)
    assert result["ground_truth"] == {"vehicle": 12, "pedestrian": 3}
    assert result["frames_with_at_least"] == {"1": 3, "2": 3, "3": 3}
    by_cavs = result["by_cavs"]
    # The ego sees 2 of 4 vehicles; partner 1 (the nearest) adds one and the pedestrian, partner 2 the last.
    assert [by_cavs[k]["vehicle"]["0.7"] for k in "123"] == pytest.approx([0.5, 0.75, 1.0])
    assert [by_cavs[k]["pedestrian"]["0.1"] for k in "123"] == pytest.approx([0.0, 1.0, 1.0])
    assert result["ap"] == by_cavs["3"]
    alone = evaluate(VisibilityOracle(None), open_frames(recording), progress=False)
    assert alone["ap"]["vehicle"]["0.5"] == pytest.approx(0.5) and alone["by_cavs"]["3"] == alone["by_cavs"]["1"]
    # With groups of two, ground truth is what the ego and its nearest partner see: 3 vehicles, all found.
    two = evaluate(VisibilityOracle(), open_frames(recording), max_cav=2, by_cavs=False, progress=False)
    assert two["ap"]["vehicle"]["0.3"] == pytest.approx(1.0) and two["ground_truth"]["vehicle"] == 9
    assert "| 2 | 3 | 75.0 |" in format_by_cavs(result)


def test_the_command_evaluates_a_checkpoint_and_writes_json(recording, tmp_path, capsys):
    CooperativeDetector(TINY, "sada").save(tmp_path / "tiny.pt")
    assert main(["--checkpoint", str(tmp_path / "tiny.pt"), "--data", str(recording), "--json",
                 str(tmp_path / "out.json"), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "by number of CAVs" in printed and "veh AP@0.7" in printed
    report = json.loads((tmp_path / "out.json").read_text())
    run = report["runs"][0]
    assert run["fusion"] == "sada" and run["ground_truth"] == {"vehicle": 12, "pedestrian": 3}
    assert run["ap"]["vehicle"]["0.7"] == 0.0  # an untrained head scores below the threshold everywhere
    assert set(run["by_cavs"]) == {"1", "2", "3"} and run["inference_ms"] > 0
    assert "tiny.pt" in format_table(report["runs"])
    with pytest.raises(FileNotFoundError, match="neither a checkpoint"):
        main(["--checkpoint", str(tmp_path / "missing.pt"), "--data", str(recording)])


def test_checkpoints_and_shipped_names_resolve_the_same_everywhere(tmp_path):
    from coopenv.backends import make_backend
    from perception.evaluation.evaluate import load_detector
    from perception.models.resolve import resolve_detector

    CooperativeDetector(TINY, "none").save(tmp_path / "tiny.pt")
    assert resolve_detector(tmp_path / "tiny.pt").fusion_name == "none"
    assert resolve_detector("lite-late").fusion_name == "late"
    assert load_detector is resolve_detector
    assert make_backend(str(tmp_path / "tiny.pt")).detector.config == TINY
    for missing in (str(tmp_path / "missing.pt"), str(tmp_path), "lite-nothing"):
        # a missing file and an unknown name at once: callers catching either error keep working
        for error in (FileNotFoundError, ValueError):
            with pytest.raises(error, match="neither a checkpoint file nor a shipped detector"):
                resolve_detector(missing)
        with pytest.raises(FileNotFoundError):
            make_backend(missing)


def test_a_shipped_name_means_the_shipped_detector_whatever_the_working_directory_holds(tmp_path, monkeypatch):
    from perception.models.resolve import resolve_detector

    monkeypatch.chdir(tmp_path)
    CooperativeDetector(TINY, "none").save(tmp_path / "lite-late")  # a stranger's file under a shipped name
    (tmp_path / "lite-sada").mkdir()  # and a folder under another
    assert resolve_detector("lite-late").fusion_name == "late"  # not the stranger's "none"
    assert resolve_detector("lite-sada").fusion_name == "sada"


def test_the_plot_draws_every_run_with_a_sweep(recording, tmp_path):
    from perception.evaluation.plots import plot_ap_vs_cavs

    runs = [{"checkpoint": name, "data": str(recording), **evaluate(VisibilityOracle(kind), open_frames(recording),
                                                                     progress=False)}
            for name, kind in (("oracle", "full"), ("alone", None))]
    out = plot_ap_vs_cavs(runs, tmp_path / "ap.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    with pytest.raises(ValueError, match="no run"):
        plot_ap_vs_cavs(runs, tmp_path / "none.png", models=["missing"])


def test_recall_on_the_objects_only_partners_see(recording):
    from perception.datasets.samples import SceneLayout, fixed_group
    from perception.evaluation.evaluate import partner_only_mask

    frame = occluded_frame(0.0)
    layout = SceneLayout.from_frame(frame)
    # The ego sees vehicles 0, 1; vehicles 2, 3 and the pedestrian are seen by partners only.
    assert partner_only_mask(layout, [0, 1, 2], TINY).tolist() == [False, False, True, True, True]
    assert partner_only_mask(layout, [0, 2], TINY).tolist() == [False, False, True]  # 0, 1 and 3
    assert partner_only_mask(layout, fixed_group(layout, 1, 30.0), TINY).tolist() == [False, False]
    result = evaluate(VisibilityOracle(), open_frames(recording), progress=False)
    assert result["partner_only"] == {"vehicle": {"objects": 6, "found": 6, "recall": 1.0},
                                      "pedestrian": {"objects": 3, "found": 3, "recall": 1.0}}
    assert result["ego_seen"]["vehicle"] == {"objects": 6, "found": 6, "recall": 1.0}
    assert result["recall_iou"] == {"vehicle": 0.5, "pedestrian": 0.1} and result["recall_min_score"] == 0.3
    alone = evaluate(VisibilityOracle(None), open_frames(recording), progress=False)
    assert alone["partner_only"]["vehicle"] == {"objects": 6, "found": 0, "recall": 0.0}
    assert alone["ego_seen"]["vehicle"]["recall"] == 1.0
    runs = [{"checkpoint": "oracle", "data": "x/test", **result}, {"checkpoint": "alone", "data": "x/test", **alone}]
    table = format_table(runs)
    assert "test partner-only veh recall |" in table.splitlines()[0]
    assert table.splitlines()[2].endswith("| 100.0 (6/6) |") and table.splitlines()[3].endswith("| 0.0 (0/6) |")
    # Results written before the column existed show n/a.
    old = {k: v for k, v in result.items() if k not in ("partner_only", "ego_seen")}
    assert format_table([{"checkpoint": "old", "data": "x/test", **old}]).splitlines()[2].endswith("| n/a |")


def test_matched_ground_truth_uses_the_ap_matching_rule():
    from perception.evaluation.metrics import matched_ground_truth

    gt = np.array([[0, 0, 0, 4, 2, 1.5, 0], [10, 0, 0, 4, 2, 1.5, 0], [0, 5, 0, 0.6, 0.6, 1.7, 0]])
    labels = np.array([0, 0, 1])
    pred = np.array([[0.2, 0, 0, 4, 2, 1.5, 0], [0.1, 0, 0, 4, 2, 1.5, 0], [10, 0, 0, 4, 2, 1.5, 0],
                     [0.3, 5, 0, 0.6, 0.6, 1.7, 0]])
    scores = np.array([0.9, 0.8, 0.2, 0.5])
    # The second box near object 0 finds nothing (used up); the one on object 1 scores below 0.3.
    found = matched_ground_truth(pred, scores, gt, np.array([0, 0, 0, 1]), labels, {0: 0.5, 1: 0.1}, 0.3)
    assert found.tolist() == [True, False, True]
    assert matched_ground_truth(pred, scores, gt, np.array([0, 0, 0, 1]), labels, 0.5).tolist() == [True, True, False]
    assert matched_ground_truth(pred, scores, gt, np.array([0, 0, 0, 0]), labels, 0.5).tolist() == [True, True, False]
    assert matched_ground_truth(np.zeros((0, 7)), np.zeros(0), gt, None, labels).tolist() == [False] * 3


def test_pose_noise_moves_what_partners_send_and_not_the_ground_truth(recording, capsys):
    """With the partners' poses off by metres, what they see lands in the wrong place (the oracle finds fewer
    objects); the ground truth and the ego's own objects stay; the same seed draws the same errors."""
    exact = evaluate(VisibilityOracle(), open_frames(recording), by_cavs=False, progress=False)
    noisy = evaluate(VisibilityOracle(), open_frames(recording), by_cavs=False, progress=False,
                     pose_noise=(3.0, 10.0), seed=1)
    again = evaluate(VisibilityOracle(), open_frames(recording), by_cavs=False, progress=False,
                     pose_noise=(3.0, 10.0), seed=1)
    assert noisy["ground_truth"] == exact["ground_truth"] and noisy["pose_noise"] == [3.0, 10.0]
    assert 0.5 <= noisy["ap"]["vehicle"]["0.3"] < exact["ap"]["vehicle"]["0.3"] == pytest.approx(1.0)
    assert noisy["ap"] == again["ap"]
    with pytest.raises(ValueError, match="pose_noise"):
        evaluate(VisibilityOracle(), open_frames(recording), pose_noise=(-1.0, 0.0), progress=False)
    table = format_table([{"checkpoint": "oracle", "data": str(recording), **run} for run in (exact, noisy)])
    assert "(3 m / 10 deg noise) veh AP@0.5" in table.splitlines()[0]
