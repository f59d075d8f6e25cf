import dataclasses

import numpy as np
import pytest
import torch
import yaml

from perception.datasets.samples import CachedStageDataset, CooperativeDataset, StageCache, open_frames, random_group
from perception.models.detector import CooperativeDetector
from perception.training.train import (
    Trainer,
    TrainSettings,
    epoch_order,
    loss_from_stages,
    model_parts,
    multistep_lr,
    validation_score,
)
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


# ------------------------------------------------------------------------------ what partners alone see

COMPRESSED = dataclasses.replace(TINY, name="tiny-compressed", compression_ratio=4)


@pytest.fixture(scope="module")
def compressed_preset(tmp_path_factory):
    path = tmp_path_factory.mktemp("preset") / "tiny-compressed.yaml"
    path.write_text(yaml.safe_dump(COMPRESSED.to_dict()))
    return str(path)


def _old_random_group(layout, max_cav, communication_range, rng):
    """random_group as it was before min_cav (the default must draw exactly this)."""
    from perception.datasets.samples import _in_range

    ego = int(rng.integers(len(layout)))
    candidates = _in_range(layout, ego, communication_range)
    size = int(rng.integers(1, min(max_cav, 1 + len(candidates)) + 1))
    partners = rng.choice(candidates, size=size - 1, replace=False) if size > 1 else []
    return [ego, *(int(p) for p in partners)]


def test_default_loss_is_the_detection_loss_and_reconstruction_trains_only_the_compressor(recording):
    torch.manual_seed(0)
    detector = CooperativeDetector(COMPRESSED, "max").train()
    batch = [CooperativeDataset(open_frames(recording), COMPRESSED, train=False)[i] for i in (0, 3)]
    default = detector.loss(batch)
    assert set(default) == {"loss", "cls", "reg"}
    assert torch.equal(default["loss"], default["cls"] + 2.0 * default["reg"])
    assert torch.equal(detector.loss(batch, 0.0)["loss"], default["loss"])
    weighted = detector.loss(batch, 0.5)
    assert set(weighted) == {"loss", "cls", "reg", "reconstruction"} and weighted["reconstruction"] > 0
    torch.testing.assert_close(weighted["loss"], weighted["cls"] + 2.0 * weighted["reg"]
                               + 0.5 * weighted["reconstruction"])
    detector.zero_grad()
    encoding = detector.encode([c for s in batch for c in s.clouds], np.concatenate([s.poses for s in batch]),
                               with_ego=False)
    detector.reconstruction_loss(encoding.local).backward()  # the maps are detached: only the compressor learns
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in detector.compressor.parameters()
               if p.requires_grad and p.ndim > 1)
    assert all(p.grad is None for name, p in detector.named_parameters() if not name.startswith("compressor."))
    with pytest.raises(ValueError, match="compressor"):
        CooperativeDetector(TINY, "max").loss(batch, 1.0)


def test_reconstruction_loss_falls_with_the_ego_alone(recording, compressed_preset, tmp_path, monkeypatch):
    """--max-cav 1: without the term the compressor gets no gradient (its weights stay as built); with it,
    the reconstruction error falls and the trainer logs it."""
    seen = []
    original = Trainer._loss

    def recording_loss(self, batch):
        losses = original(self, batch)
        seen.append(losses.get("reconstruction"))
        return losses

    monkeypatch.setattr(Trainer, "_loss", recording_loss)
    common = dict(fusion="max", max_cav=1, epochs=1, epoch_size=24, lr=1e-2, augment=False)
    plain = Trainer(settings(recording, compressed_preset, tmp_path / "plain", **common))
    before = {k: v.clone() for k, v in plain.detector.compressor.state_dict().items()}
    plain.fit()
    assert all(value is None for value in seen)
    for key, value in plain.detector.compressor.state_dict().items():
        if "weight" in key or "bias" in key:
            torch.testing.assert_close(value, before[key], rtol=0, atol=0)
    seen.clear()
    trainer = Trainer(settings(recording, compressed_preset, tmp_path / "rec", reconstruction_weight=1.0, **common))
    trainer.fit()
    values = [float(v.detach()) for v in seen]
    assert len(values) == 12 and np.mean(values[-3:]) < 0.5 * np.mean(values[:3]), values
    events = list((tmp_path / "rec" / "tensorboard").iterdir())
    assert events


def test_loss_from_cached_stages_carries_the_reconstruction_term(recording, tmp_path):
    torch.manual_seed(0)
    detector = CooperativeDetector(COMPRESSED, "sada").eval()
    frames = open_frames(recording)
    cache = StageCache.build(tmp_path / "cache", frames, detector, tag={}, progress=False)
    raw = CooperativeDataset(frames, COMPRESSED, train=False)
    cached = CachedStageDataset(cache, COMPRESSED, train=False)
    expected = detector.loss([raw[i] for i in (0, 5)], 2.0)
    got = loss_from_stages(detector, [cached[i] for i in (0, 5)], 2.0)
    for key in ("loss", "reconstruction"):
        torch.testing.assert_close(got[key], expected[key], rtol=2e-2, atol=1e-3)


def assert_only_the_compressor_moved(trained: CooperativeDetector, init: CooperativeDetector) -> None:
    after, before = trained.state_dict(), init.state_dict()
    for key in before:
        if key.startswith("compressor.") and key.endswith("weight"):
            assert not torch.equal(after[key], before[key]), key
        elif not key.startswith("compressor."):
            torch.testing.assert_close(after[key], before[key], rtol=0, atol=0, msg=key)


def test_train_only_the_compressor_on_cached_maps(recording, compressed_preset, tmp_path):
    """Phase 1c: frozen backbone, cached maps, the ego alone; only the compressor moves."""
    torch.manual_seed(1)
    init = CooperativeDetector(COMPRESSED, "max")
    init.save(tmp_path / "init.pt")
    run = settings(recording, compressed_preset, tmp_path / "run", fusion="max", max_cav=1, epochs=1,
                   init=str(tmp_path / "init.pt"), freeze_backbone=True, cache=str(tmp_path / "cache"),
                   train_only=["compressor"], reconstruction_weight=1.0)
    trainer = Trainer(run)
    assert {id(p) for p in trainer.parameters} == {id(p) for p in trainer.detector.compressor.parameters()}
    trainer.fit()
    assert_only_the_compressor_moved(trainer.detector, init)
    with pytest.raises(ValueError, match="nothing in this run's loss trains"):
        Trainer(dataclasses.replace(run, out=str(tmp_path / "idle"), reconstruction_weight=0.0)).fit()


def test_model_parts_hold_every_parameter():
    for fusion in ("max", "att", "v2vnet", "none"):
        detector = CooperativeDetector(COMPRESSED, fusion)
        parts = [m for m in model_parts(detector).values() if m is not None]
        assert sum(p.numel() for m in parts for p in m.parameters()) == detector.num_parameters()


def test_new_settings_are_checked(recording, preset, compressed_preset, tmp_path):
    with pytest.raises(ValueError, match="train_only"):
        settings(recording, preset, tmp_path, train_only=["wheels"])
    with pytest.raises(ValueError, match="train_only"):
        settings(recording, preset, tmp_path, train_only=["encoder"], init="x", freeze_backbone=True)
    with pytest.raises(ValueError, match="pose_noise"):
        settings(recording, preset, tmp_path, pose_noise=[-1.0, 0.0])
    with pytest.raises(ValueError, match="min_cav"):
        settings(recording, preset, tmp_path, min_cav=3, max_cav=2)
    with pytest.raises(ValueError, match="min_cav"):
        settings(recording, preset, tmp_path, min_cav=2, fusion="none")
    with pytest.raises(ValueError, match="compressor"):
        Trainer(settings(recording, preset, tmp_path / "a", fusion="max", reconstruction_weight=1.0))
    with pytest.raises(ValueError, match="no shrink"):
        Trainer(settings(recording, compressed_preset, tmp_path / "b", fusion="att", train_only=["shrink"]))


def test_min_cav_draws_larger_groups_and_defaults_to_the_old_draw():
    from perception.datasets.samples import SceneLayout

    rng = np.random.default_rng(4)
    frame = synthetic_frame(rng, n_cavs=5, n_cars=7, spread=20.0)
    layout = SceneLayout.from_frame(frame)
    for seed in range(40):
        assert random_group(layout, 4, 30.0, np.random.default_rng(seed)) == \
            _old_random_group(layout, 4, 30.0, np.random.default_rng(seed))
    sizes = [len(random_group(layout, 4, 30.0, np.random.default_rng(seed), min_cav=3)) for seed in range(40)]
    assert min(sizes) >= 3 and max(sizes) == 4
    lonely = SceneLayout.from_frame(synthetic_frame(rng, n_cavs=2, n_cars=3, spread=9.0))
    assert len(random_group(lonely, 4, 30.0, np.random.default_rng(0), min_cav=3)) == 2  # all the frame has


@pytest.mark.parametrize("cached", [False, True])
def test_min_cav_and_pose_noise_in_the_datasets(recording, tmp_path, cached):
    frames = open_frames(recording)
    if cached:
        cache = StageCache.build(tmp_path / "cache", frames, CooperativeDetector(TINY, "sada"), tag={},
                                 progress=False)

        def dataset(**options):
            return CachedStageDataset(cache, TINY, train=True, seed=5, **options)
    else:
        def dataset(**options):
            return CooperativeDataset(frames, TINY, train=True, seed=5, **options)

    plain, noisy, big = dataset(), dataset(pose_noise=(0.2, 0.2)), dataset(min_cav=3)
    assert {len(plain[i].poses) for i in range(len(plain))} != {3}
    assert {len(big[i].poses) for i in range(len(big))} == {3}
    errors = []
    for epoch in (0, 1):
        for d in (plain, noisy):
            d.set_epoch(epoch)
        for i in range(len(plain)):
            a, b = plain[i], noisy[i]
            assert len(a.poses) == len(b.poses)  # the same groups
            np.testing.assert_array_equal(b.gt_boxes, a.gt_boxes)
            np.testing.assert_array_equal(b.poses[0], a.poses[0])
            np.testing.assert_array_equal(b.poses, noisy[i].poses)  # deterministic
            if len(a.poses) > 1:
                assert not np.array_equal(b.poses[1:], a.poses[1:])
                errors.append(b.poses[1:, :2, 3] - a.poses[1:, :2, 3])
                yaw = np.arctan2(b.poses[1:, 1, 0], b.poses[1:, 0, 0]) - np.arctan2(a.poses[1:, 1, 0],
                                                                                    a.poses[1:, 0, 0])
                assert np.all(np.abs(np.degrees(yaw)) < 1.5)
                np.testing.assert_allclose(b.poses[:, 3], a.poses[:, 3])
    errors = np.concatenate(errors)
    assert 0.02 < np.abs(errors).mean() < 0.5


def test_a_killed_run_with_the_new_options_resumes_exactly(recording, compressed_preset, tmp_path, monkeypatch):
    options = dict(fusion="max", epoch_size=6, checkpoint_every=1, min_cav=2, pose_noise=[0.3, 1.0],
                   reconstruction_weight=0.5)
    uninterrupted = Trainer(settings(recording, compressed_preset, tmp_path / "a", **options))
    uninterrupted.fit()
    changed = Trainer(settings(recording, compressed_preset, tmp_path / "c", **{**options, "pose_noise": [0, 0]}))
    changed.fit()
    assert not torch.equal(changed.detector.head.cls.weight, uninterrupted.detector.head.cls.weight)

    calls = {"n": 0}
    original = Trainer._loss

    def dying(self, batch):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return original(self, batch)

    monkeypatch.setattr(Trainer, "_loss", dying)
    with pytest.raises(KeyboardInterrupt):
        Trainer(settings(recording, compressed_preset, tmp_path / "b", **options)).fit()
    monkeypatch.setattr(Trainer, "_loss", original)
    resumed = Trainer(settings(recording, compressed_preset, tmp_path / "b", **options))
    summary = resumed.fit()
    for key, value in uninterrupted.detector.state_dict().items():
        torch.testing.assert_close(resumed.detector.state_dict()[key], value, rtol=0, atol=0)
    assert [r["loss"] for r in summary["history"]] == [r["loss"] for r in uninterrupted.fit()["history"]]


def test_settings_files_without_the_new_options_still_resume(recording, preset, tmp_path):
    import json

    run = settings(recording, preset, tmp_path / "run", epochs=1, epoch_size=2)
    Trainer(run).fit()
    path = tmp_path / "run" / "settings.json"
    saved = json.loads(path.read_text())
    for key in ("reconstruction_weight", "train_only", "min_cav", "pose_noise"):
        del saved[key]
    path.write_text(json.dumps(saved))
    Trainer(run)
    with pytest.raises(ValueError, match="other settings"):
        Trainer(dataclasses.replace(run, min_cav=2))


def test_validation_logs_partner_only_recall(recording, preset, tmp_path, capsys):
    summary = Trainer(settings(recording, preset, tmp_path / "run", epochs=1, epoch_size=2, val=str(recording),
                               val_frames=2)).fit()
    record = summary["history"][0]
    assert set(record["partner_only"]) == {"vehicle", "pedestrian"}
    assert record["score"] == validation_score(record["ap"]) or np.isnan(record["score"])
    assert "partner-only vehicle recall" in capsys.readouterr().err


@pytest.mark.parametrize("cached", [False, True])
def test_reconstruction_only_trains_the_compressor_on_every_map(recording, compressed_preset, tmp_path, cached):
    """``--reconstruction-only``: the loss is the compressor's reconstruction error over every vehicle's map
    of each group (no detection term), and nothing but the compressor moves."""
    torch.manual_seed(2)
    init = CooperativeDetector(COMPRESSED, "max")
    init.save(tmp_path / "init.pt")
    cache = {"cache": str(tmp_path / "cache")} if cached else {}
    run = settings(recording, compressed_preset, tmp_path / "run", fusion="max", epochs=1,
                   init=str(tmp_path / "init.pt"), freeze_backbone=True, reconstruction_only=True, **cache)
    assert run.train_only == ["compressor"]
    trainer = Trainer(run)
    trainer.detector.eval()  # no batch-norm statistics move before the run
    batch = [trainer.dataset[0], trainer.dataset[1]]
    losses = trainer._loss(batch)
    assert set(losses) == {"loss", "reconstruction"}
    if cached:
        stages = [torch.from_numpy(np.concatenate([s.stages[k] for s in batch])).float() for k in range(3)]
        local = trainer.detector.encode_stages(stages, np.concatenate([s.poses for s in batch])).local
    else:
        local = trainer.detector.encode([c for s in batch for c in s.clouds],
                                        np.concatenate([s.poses for s in batch]), with_ego=False).local
    assert len(local) == sum(len(s.poses) for s in batch) > 2  # the partners' maps too
    torch.testing.assert_close(losses["loss"], trainer.detector.reconstruction_loss(local))
    trainer.fit()
    assert_only_the_compressor_moved(trainer.detector, init)
    for bad in ({"train_only": ["head"]}, {"train_only": None, "reconstruction_weight": 1.0}):
        with pytest.raises(ValueError, match="reconstruction_only"):
            dataclasses.replace(run, **bad)


def test_init_parts_load_only_those_parts(recording, compressed_preset, tmp_path):
    torch.manual_seed(3)
    CooperativeDetector(COMPRESSED, "c3d").save(tmp_path / "init.pt")
    source = CooperativeDetector.load(tmp_path / "init.pt").state_dict()
    run = settings(recording, compressed_preset, tmp_path / "run", fusion="c3d", init=str(tmp_path / "init.pt"),
                   init_parts=["encoder", "backbone", "deblocks", "shrink", "compressor", "head"])
    fresh = CooperativeDetector(COMPRESSED, "c3d").state_dict()
    trainer = Trainer(run)
    assert trainer.init_report["new"] == ["fusion.conv.weight", "fusion.conv.bias"]
    for key, value in trainer.detector.state_dict().items():
        torch.testing.assert_close(value, fresh[key] if key.startswith("fusion.") else source[key], rtol=0, atol=0)
    with pytest.raises(ValueError, match="init_parts"):
        dataclasses.replace(run, init_parts=["wheels"])
    with pytest.raises(ValueError, match="init_parts"):
        dataclasses.replace(run, init=None, init_parts=["head"])


def test_a_restarted_run_removes_the_temp_files_a_killed_one_left(recording, preset, tmp_path):
    out = tmp_path / "run"
    (out / "tensorboard").mkdir(parents=True)
    leftovers = [out / ".state.pt.123-deadbeef.tmp", out / ".settings.json.123-deadbeef.tmp",
                 out / "tensorboard" / ".events.123-deadbeef.tmp"]
    for path in leftovers:
        path.write_bytes(b"half a file")
    (out / "notes.tmp").write_text("not ours: kept")
    Trainer(settings(recording, preset, out))
    assert not any(path.exists() for path in leftovers) and (out / "notes.tmp").exists()


class NotWeights:
    """An object a weights-only load refuses."""


@pytest.mark.parametrize("payload", [b"not a checkpoint", {"format": "x", "smuggled": NotWeights()}],
                         ids=["garbage", "pickled-object"])
def test_a_bad_state_is_named_without_advice_to_unpickle_it(recording, preset, tmp_path, payload):
    out = tmp_path / "run"
    out.mkdir()
    if isinstance(payload, bytes):
        (out / "state.pt").write_bytes(payload)
    else:
        torch.save(payload, out / "state.pt")
    with pytest.raises(ValueError, match="not a valid training state") as error:
        Trainer(settings(recording, preset, out)).fit()
    message = str(error.value)
    assert str(out / "state.pt") in message
    assert "weights_only" not in message and "pickle" not in message.lower() and "trusted" not in message
