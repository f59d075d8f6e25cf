import dataclasses
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

import perception
from perception.datasets.samples import open_frames
from perception.evaluation.evaluate import evaluate
from perception.models.config import BackboneConfig, load_preset
from perception.models.detector import CooperativeDetector
from perception.models.pretrained import (
    PRETRAINED_DIR,
    ChecksumError,
    main,
    pretrained_info,
    pretrained_path,
    verify_file,
)
from perception.training.pack import pack
from tests.perception.test_partner_only import scene  # noqa: F401  (the fixture)

SHIPPED = ["lite-att", "lite-avg", "lite-c3d", "lite-c3d-ks1", "lite-cada", "lite-early", "lite-late", "lite-max",
           "lite-none", "lite-sada", "lite-sada-gate", "lite-sada-ks1", "lite-v2vnet", "lite-v2xvit",
           "lite-wide-sada-gate"]
# AP, absolute. The slice is regenerated from live traffic, and the recorded values come back to within about 0.04
# (lite-max 0.036, most below 0.02 on a CPU of this project's), so this check does not tell a model that fuses its
# partners from one that does not: test_a_shipped_cooperative_model_finds_a_car_only_with_its_partners does.
TOLERANCE = 0.05


def test_every_fusion_model_is_shipped_within_the_size_limit():
    names = perception.pretrained_names()
    assert set(SHIPPED) <= set(names)
    total = 0
    for name in names:
        info = pretrained_info(name)
        verify_file(PRETRAINED_DIR / info["file"], info["sha256"])
        assert info["bytes"] == (PRETRAINED_DIR / info["file"]).stat().st_size
        total += info["bytes"]
    assert total <= 20_000_000


def test_a_corrupt_or_unknown_checkpoint_is_refused(tmp_path):
    info = pretrained_info("lite-sada")
    copy = tmp_path / info["file"]
    shutil.copy(PRETRAINED_DIR / info["file"], copy)
    data = bytearray(copy.read_bytes())
    data[len(data) // 2] ^= 0xFF
    copy.write_bytes(bytes(data))
    with pytest.raises(ChecksumError, match="sha256"):
        verify_file(copy, info["sha256"])
    with pytest.raises(ValueError, match="no shipped detector"):
        CooperativeDetector.from_pretrained("lite-nothing")


def test_the_shipped_files_verify_without_the_detector(capsys):
    assert pretrained_path("lite-sada") == PRETRAINED_DIR / pretrained_info("lite-sada")["file"]
    assert main(["verify"]) == 0
    assert "lite-sada: ok" in capsys.readouterr().out
    # the manifest and checkpoint modules stand alone: loading them does not load the detector
    code = ("import sys, perception.models.pretrained, perception.models.checkpoint; "
            "sys.exit(any(m in sys.modules for m in ('perception.models.detector', 'perception.evaluation.evaluate')))")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_pack_ships_a_checkpoint_in_float16(tmp_path):
    tiny = dataclasses.replace(load_preset("lite"), point_range=(-12.8, -12.8, -3.0, 12.8, 12.8, 1.0),
                               pfn_channels=8, backbone=BackboneConfig((1, 1, 1), (2, 2, 2), (8, 16, 16), (1, 2, 4),
                                                                       (8, 8, 8)))
    torch.manual_seed(0)
    CooperativeDetector(tiny, "none").save(tmp_path / "none.pt")
    entry = pack(tmp_path / "none.pt", "tiny-late", fusion="late", directory=tmp_path / "weights")
    assert entry["fusion"] == "late" and entry["file"] == "tiny-late.pt" and "slice_ap" not in entry
    manifest = json.loads((tmp_path / "weights" / "manifest.json").read_text())
    assert manifest["models"]["tiny-late"] == entry
    saved = torch.load(tmp_path / "weights" / "tiny-late.pt", weights_only=True)
    assert all(v.dtype == torch.float16 for v in saved["state_dict"].values() if v.is_floating_point())
    verify_file(tmp_path / "weights" / "tiny-late.pt", entry["sha256"])
    with pytest.raises(ValueError, match="only none and late"):
        pack(tmp_path / "none.pt", "tiny-sada", fusion="sada", directory=tmp_path / "weights")


def test_rescore_records_every_shipped_ap_on_a_new_slice_and_leaves_the_weights(tmp_path):
    from perception.training.pack import rescore, slice_ap
    from tests.perception.test_samples import TINY, synthetic_frame, write_recording

    torch.manual_seed(0)
    CooperativeDetector(TINY, "max").save(tmp_path / "max.pt")
    weights = tmp_path / "weights"
    pack(tmp_path / "max.pt", "tiny-max", directory=weights)
    before = (weights / "tiny-max.pt").read_bytes()
    rng = np.random.default_rng(4)
    folder = write_recording(tmp_path / "slice", [synthetic_frame(rng, timestamp=t / 2) for t in range(3)])
    scores = rescore(folder, ["export", "--seed", "7"], (1, 3), directory=weights)
    manifest = json.loads((weights / "manifest.json").read_text())
    assert manifest["slice"] == {"export": ["export", "--seed", "7"], "frames": [1, 3]}
    assert manifest["models"]["tiny-max"]["slice_ap"] == scores["tiny-max"]
    assert scores["tiny-max"] == slice_ap(CooperativeDetector.load(weights / "tiny-max.pt"), folder, (1, 3))
    assert (weights / "tiny-max.pt").read_bytes() == before


@pytest.fixture(scope="module")
def fixed_slice(tmp_path_factory):
    """The slice each shipped detector's AP was recorded on, regenerated by the recorded export command."""
    from policies.cli import main

    manifest = json.loads((PRETRAINED_DIR / "manifest.json").read_text())
    out = tmp_path_factory.mktemp("slice") / "slice"
    assert main([*manifest["slice"]["export"], "--out", str(out)]) == 0
    return open_frames(out, tuple(manifest["slice"]["frames"]))


@pytest.fixture(scope="module")
def slice_results(fixed_slice):
    """Each shipped detector's evaluation on the slice, computed once per module (one thread: reproducible)."""
    results = {}

    def result(name: str) -> dict:
        if name not in results:
            detector = CooperativeDetector.from_pretrained(name)
            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                results[name] = evaluate(detector, fixed_slice, by_cavs=False, progress=False)
            finally:
                torch.set_num_threads(threads)
        return results[name]

    return result


@pytest.mark.parametrize("name", SHIPPED)
def test_a_shipped_detector_reproduces_its_recorded_ap(name, slice_results):
    detector = CooperativeDetector.from_pretrained(name)
    info = pretrained_info(name)
    assert detector.fusion_name == info["fusion"] and detector.fusion_options == info["fusion_options"]
    assert all(p.dtype == torch.float32 for p in detector.parameters())
    result = slice_results(name)
    for label, per in info["slice_ap"].items():
        for threshold, recorded in per.items():
            assert recorded is not None, "the slice has ground truth of every class"
            assert result["ap"][label][threshold] == pytest.approx(recorded, abs=TOLERANCE), (label, threshold)


@pytest.mark.parametrize("name", ["lite-max", "lite-sada", "lite-sada-gate"])
def test_the_retrained_fusion_models_beat_no_fusion_on_the_slice(name, slice_results):
    """Quality, not only regression: on the recorded slice (36 frames of coop-synth's test intersections), the
    models trained to use partners' maps are above the ego alone at vehicle AP@0.7 (the slice tells models apart),
    as the weights give it here, and as recorded in the manifest."""
    alone = slice_results("lite-none")["ap"]["vehicle"]["0.7"]
    assert slice_results(name)["ap"]["vehicle"]["0.7"] > alone + 0.03
    recorded = pretrained_info("lite-none")["slice_ap"]["vehicle"]["0.7"]
    assert pretrained_info(name)["slice_ap"]["vehicle"]["0.7"] > recorded + 0.03
    shipped = {json.dumps(pretrained_info(n)["slice_ap"], sort_keys=True) for n in SHIPPED}
    assert len(shipped) >= len(SHIPPED) - 2  # at most a couple of models tie on the whole slice


# The shipped cooperative models that find the car of tests/perception/test_partner_only.py (only partners' LiDARs
# reach it) when fusing what they ask of every partner by default; lite-avg, lite-cada, lite-sada-gate, lite-v2vnet
# and lite-v2xvit miss it even with their partners, so this frame does not test them.
FIND_THE_PARTNER_ONLY_CAR = ["lite-att", "lite-c3d", "lite-c3d-ks1", "lite-early", "lite-late", "lite-max",
                             "lite-sada", "lite-sada-ks1"]


@pytest.mark.parametrize("name", FIND_THE_PARTNER_ONLY_CAR)
def test_a_shipped_cooperative_model_finds_a_car_only_with_its_partners(name, scene):  # noqa: F811
    """Cooperation switched on and off in one model: with what it asks of every partner it finds the car no ego
    beam reaches, with the same encoding and no partners it does not."""
    from perception.evaluation.evaluate import RECALL_IOU, RECALL_MIN_SCORE
    from perception.evaluation.metrics import matched_ground_truth
    from perception.models.structures import Request

    frame, layout, group, gt_boxes, gt_labels, target = scene
    detector = CooperativeDetector.from_pretrained(name)
    assert detector.default_request is not None
    cavs = list(frame.cavs.values())
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            encoding = detector.encode([cavs[k].points for k in group], layout.poses[group])
            partners = dict.fromkeys(range(1, len(group)), detector.default_request)
            alone, shared = detector.detect_batch(encoding, [Request(0, {}), Request(0, partners)])
    finally:
        torch.set_num_threads(threads)
    found = [matched_ground_truth(d.boxes, d.scores, gt_boxes, d.labels, gt_labels, RECALL_IOU, RECALL_MIN_SCORE)
             for d in (alone, shared)]
    assert not found[0][target] and found[1][target]
    assert found[1].sum() > found[0].sum()
