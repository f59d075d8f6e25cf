import dataclasses

import numpy as np
import pytest
import torch
import yaml

from perception.detector import CooperativeDetector
from perception.samples import CachedStageDataset, CooperativeDataset, StageCache, open_frames
from perception.train import Trainer, TrainSettings, epoch_order, loss_from_stages, multistep_lr
from tests.perception.test_samples import TINY, synthetic_frame, write_recording


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A tiny split: two episodes of three frames, three CAVs each."""
    root = tmp_path_factory.mktemp("recording")
    rng = np.random.default_rng(11)
    for episode in ("ep_a", "ep_b"):
        write_recording(root, [synthetic_frame(rng, timestamp=t / 2) for t in range(3)], episode=episode)
    return root


@pytest.fixture(scope="module")
def preset(tmp_path_factory):
    path = tmp_path_factory.mktemp("preset") / "tiny.yaml"
    path.write_text(yaml.safe_dump(TINY.to_dict()))
    return str(path)


def settings(recording, preset, out, **overrides) -> TrainSettings:
    base = dict(data=str(recording), out=str(out), preset=preset, fusion="sada", epochs=2, epoch_size=4,
                batch_size=2, lr=3e-3, checkpoint_every=0, progress=False, seed=3)
    return TrainSettings(**{**base, **overrides})


def test_loss_falls_and_the_best_checkpoint_round_trips(recording, preset, tmp_path):
    trainer = Trainer(settings(recording, preset, tmp_path / "run", fusion="none", epochs=10, epoch_size=12, lr=5e-3,
                               augment=False))
    summary = trainer.fit()
    losses = [record["loss"] for record in summary["history"]]
    assert losses[-1] < 0.5 * losses[0], losses
    loaded = CooperativeDetector.load(tmp_path / "run" / "best.pt")
    for key, value in trainer.detector.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[key], value, rtol=0, atol=0)
    assert (tmp_path / "run" / "tensorboard").is_dir() and any((tmp_path / "run" / "tensorboard").iterdir())


def test_a_killed_run_resumes_exactly(recording, preset, tmp_path, monkeypatch):
    """Killed mid-epoch, the re-run continues from the saved batch and ends in the same state as a run that
    was never interrupted (same weights, optimizer moments and history)."""
    uninterrupted = Trainer(settings(recording, preset, tmp_path / "a", epoch_size=6, checkpoint_every=1))
    uninterrupted.fit()

    calls = {"n": 0}
    original = Trainer._loss

    def dying(self, batch):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt  # killed during the 5th step: steps 1-4 are saved
        return original(self, batch)

    monkeypatch.setattr(Trainer, "_loss", dying)
    with pytest.raises(KeyboardInterrupt):
        Trainer(settings(recording, preset, tmp_path / "b", epoch_size=6, checkpoint_every=1)).fit()
    monkeypatch.setattr(Trainer, "_loss", original)
    saved = torch.load(tmp_path / "b" / "state.pt", weights_only=True)
    assert (saved["epoch"], saved["position"], saved["step"]) == (1, 1, 4)
    resumed = Trainer(settings(recording, preset, tmp_path / "b", epoch_size=6, checkpoint_every=1))
    summary = resumed.fit()
    assert summary["steps"] == 6 and summary["epochs_run"] == 2
    for key, value in uninterrupted.detector.state_dict().items():
        torch.testing.assert_close(resumed.detector.state_dict()[key], value, rtol=0, atol=0)
    a, b = uninterrupted.optimizer.state_dict()["state"], resumed.optimizer.state_dict()["state"]
    for index in a:
        torch.testing.assert_close(b[index]["exp_avg_sq"], a[index]["exp_avg_sq"], rtol=0, atol=0)
    assert [r["loss"] for r in summary["history"]] == [r["loss"] for r in uninterrupted.fit()["history"]]


@pytest.mark.parametrize("fusion", ["none", "sada", "att"])
def test_loss_from_cached_stages_equals_the_detector_loss(recording, fusion, tmp_path):
    config = dataclasses.replace(TINY, compression_ratio=2)
    torch.manual_seed(0)
    detector = CooperativeDetector(config, fusion).eval()
    frames = open_frames(recording)
    cache = StageCache.build(tmp_path / "cache", frames, detector, tag={}, progress=False)
    raw = CooperativeDataset(frames, config, train=False, visibility="group")
    cached = CachedStageDataset(cache, config, train=False, visibility="group")
    indices = [0, 2, 4]
    expected = detector.loss([raw[i] for i in indices])
    got = loss_from_stages(detector, [cached[i] for i in indices])
    for key in ("loss", "cls", "reg"):
        torch.testing.assert_close(got[key], expected[key], rtol=2e-2, atol=1e-3)


def test_frozen_backbone_stays_fixed_and_other_settings_are_refused(recording, preset, tmp_path):
    torch.manual_seed(1)
    init = CooperativeDetector(TINY, "none")
    init.save(tmp_path / "init.pt")
    run = settings(recording, preset, tmp_path / "run", epochs=1, init=str(tmp_path / "init.pt"),
                   freeze_backbone=True, cache=str(tmp_path / "cache"))
    trainer = Trainer(run)
    trainer.fit()
    after, before = trainer.detector.state_dict(), init.state_dict()
    for key in before:
        if key.startswith(("encoder.", "backbone.blocks.")):
            torch.testing.assert_close(after[key], before[key], rtol=0, atol=0)
    assert not torch.equal(after["backbone.deblocks.0.0.weight"], before["backbone.deblocks.0.0.weight"])
    with pytest.raises(ValueError, match="other settings"):
        Trainer(dataclasses.replace(run, lr=1e-4)).fit()


def test_bad_settings_are_refused(recording, preset, tmp_path):
    with pytest.raises(ValueError, match="init"):
        settings(recording, preset, tmp_path, freeze_backbone=True)
    with pytest.raises(ValueError, match="freeze_backbone"):
        settings(recording, preset, tmp_path, cache="x")
    with pytest.raises(ValueError, match="early"):
        settings(recording, preset, tmp_path, fusion="early", init="x", freeze_backbone=True, cache="x")
    with pytest.raises(ValueError, match="batch_size"):
        settings(recording, preset, tmp_path, batch_size=0)


def test_schedule_and_epoch_order():
    assert [multistep_lr(1.0, e, [2, 4], 0.5) for e in range(6)] == [1, 1, 0.5, 0.5, 0.25, 0.25]
    order = epoch_order(5, 12, seed=0, epoch=3)
    assert len(order) == 12 and sorted(order[:5]) == list(range(5))
    np.testing.assert_array_equal(order, epoch_order(5, 12, seed=0, epoch=3))
    assert not np.array_equal(order, epoch_order(5, 12, seed=0, epoch=4))
