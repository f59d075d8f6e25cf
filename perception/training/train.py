"""Train a cooperative detector on recorded frames: ``python -m perception.training.train``.

    python -m perception.training.train --data runs/coop-synth/train --val runs/coop-synth/validate \\
        --fusion none --out runs/none --epochs 10 --epoch-size 1000
    python -m perception.training.train --data runs/coop-synth/train --val runs/coop-synth/validate \\
        --fusion sada --init runs/none/best.pt --freeze-backbone --cache runs/cache/train --out runs/sada

Samples come from :mod:`perception.datasets.samples`: in training a random ego with a random subset of the CAVs in its
range (at most ``max_cav``), augmented consistently across the group; at validation the fixed ego and
group of :mod:`perception.evaluation.evaluate`. Adam with weight decay, a multi-step learning-rate schedule by epoch,
early stopping on the validation score (the mean of vehicle AP@0.7 and pedestrian AP@0.1), a progress bar
and TensorBoard logs (``<out>/tensorboard``).

Checkpoints: ``<out>/best.pt`` (a detector checkpoint, the best validation score so far) and
``<out>/state.pt`` (everything needed to resume: weights, optimizer, epoch and position inside it, best
score, early-stopping counter, RNG state), written atomically at every epoch end and every
``--checkpoint-every`` steps. Re-running the same command resumes from ``state.pt`` (after removing the temp
files a run killed mid-write left in ``<out>``; a ``state.pt`` that a weights-only load refuses is reported,
never unpickled); every sample is drawn from (seed, epoch, index), so a resumed run continues exactly as an
uninterrupted one would.

``--freeze-backbone`` keeps the pillar encoder and the backbone stages of ``--init`` fixed (eval mode, no
gradients) and trains the rest; with ``--cache`` their outputs are computed once for every CAV of every
training frame (:class:`perception.datasets.samples.StageCache`) and training runs on the cached maps (no augmentation
then, since the maps are fixed). ``--train-only`` narrows what trains to some parts of the detector
(:data:`PARTS`), freezing the rest the same way.

Options for what partners alone see, each off by default (the defaults compute exactly what they computed before):
``--reconstruction-weight W`` adds W times the channel compressor's reconstruction error on every vehicle's
map, the ego's included (:meth:`CooperativeDetector.reconstruction_loss`), so the compressor trains even
with ``--max-cav 1``; ``--min-cav K`` draws training groups of at least K CAVs where the frame has them;
``--pose-noise METRES DEGREES`` perturbs the partners' relative poses, which only the warp (and early
fusion's merge) sees, the ground truth staying exact; ``--delay-ms LOW HIGH`` (on a stage cache of frames
recorded at the environment's rate) gives each partner's map and pose of the earlier frame that the
environment's latency would deliver, against the ego's current ground truth, in training and validation.
Validation also logs the recall on the objects only partners see (``partner_only``,
:func:`perception.evaluation.evaluate.evaluate`), outside the early-stopping score. ``--partner-only-weight W``
(stage-cache training) multiplies the focal and regression terms of the anchors assigned to those objects by W
(:func:`partner_only_box_weights`).

Under ``torchrun --nproc-per-node N -m perception.training.train ...`` (:mod:`perception.training.distributed`)
the N processes train one detector: every step takes N x ``--batch-size``
samples of the epoch's order, each process its slice, and computes the step one process computes on the whole batch
(global loss normalisation, summed gradients, synchronised batch norms). Rank 0 alone validates and writes
(checkpoints, logs, TensorBoard, ``summary.json``, which records ``world_size``); the others follow its
early-stopping decisions. A run resumes only with the world size it started with (the global batch would change);
``--out`` and ``--cache`` need to be on storage rank 0 sees, ``--cache`` on storage every rank sees.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from perception.datasets.latency import delay_pair
from perception.datasets.samples import (
    Augmentation,
    CachedSample,
    CachedStageDataset,
    CooperativeDataset,
    StageCache,
    open_frames,
)
from perception.models.config import load_preset
from perception.models.detector import CooperativeDetector
from perception.models.modes import EGO_ONLY_MODES, SINGLE_VEHICLE_MODES
from perception.models.structures import Request, Sample
from perception.training.distributed import Ranks, backward_anchor, norm_outputs, process_group, synchronise_batchnorm
from perception.utils.io import atomic_write, remove_temporaries

__all__ = ["TrainSettings", "Trainer", "PARTS", "model_parts", "loss_from_stages", "partner_only_box_weights",
           "load_matching_weights", "backbone_fingerprint", "validation_score", "main"]

STATE_FORMAT = "coopenv-train-state/1"
# Settings a resumed run may change: they do not alter what is computed.
_RESUMABLE_CHANGES = ("device", "threads", "checkpoint_every", "epochs", "patience", "workers", "progress")
# The detector's parts, in the order data passes through them (``--train-only`` names some of them).
PARTS = ("encoder", "backbone", "deblocks", "shrink", "compressor", "fusion", "head")
_BACKBONE_PARTS = ("encoder", "backbone")


@dataclass
class TrainSettings:
    """Everything a run depends on; stored in ``<out>/settings.json`` and checked on resume."""

    data: str
    out: str
    val: str | None = None
    preset: str = "lite"
    fusion: str = "sada"
    kernel_size: int | None = None
    ego_gate: bool = False
    frames: str | None = None
    init: str | None = None
    freeze_backbone: bool = False
    cache: str | None = None
    augment: bool = True
    visibility: str | None = None
    max_cav: int | None = None
    epochs: int = 10
    epoch_size: int | None = None
    batch_size: int = 2
    lr: float = 1e-3
    weight_decay: float = 1e-4
    milestones: list[int] = field(default_factory=list)
    gamma: float = 0.2
    clip_grad: float = 10.0
    patience: int = 3
    val_frames: int | None = None
    val_stride: int = 1
    bn_momentum: float = 0.1
    seed: int = 0
    reconstruction_weight: float = 0.0
    train_only: list[str] | None = None
    reconstruction_only: bool = False
    init_parts: list[str] | None = None
    min_cav: int = 1
    pose_noise: list[float] = field(default_factory=lambda: [0.0, 0.0])
    delay_ms: list[float] = field(default_factory=lambda: [0.0, 0.0])
    partner_only_weight: float = 1.0
    checkpoint_every: int = 200
    workers: int = 0
    device: str = "cpu"
    threads: int = 1
    progress: bool = True

    def __post_init__(self):
        if self.batch_size < 1 or self.epochs < 1 or (self.epoch_size is not None and self.epoch_size < 1) \
                or self.val_stride < 1:
            raise ValueError("batch_size, epochs, epoch_size and val_stride must be at least 1")
        if self.lr <= 0 or self.weight_decay < 0 or not 0 < self.gamma <= 1 or self.patience < 1:
            raise ValueError("need lr > 0, weight_decay >= 0, 0 < gamma <= 1 and patience >= 1")
        if self.freeze_backbone and self.init is None:
            raise ValueError("freeze_backbone needs an init checkpoint whose backbone it keeps")
        if self.cache is not None and not self.freeze_backbone:
            raise ValueError("a stage cache needs freeze_backbone (cached maps come from a fixed backbone)")
        if self.cache is not None and self.fusion == "early":
            raise ValueError("early fusion merges clouds before the backbone, so it cannot train on cached maps")
        if not self.reconstruction_weight >= 0:
            raise ValueError(f"reconstruction_weight must be >= 0, got {self.reconstruction_weight}")
        if self.reconstruction_only:
            if self.train_only not in (None, ["compressor"]) or self.reconstruction_weight:
                raise ValueError("reconstruction_only trains the compressor alone on its own loss: it takes neither "
                                 "train_only nor reconstruction_weight")
            self.train_only = ["compressor"]
        if self.init_parts is not None:
            self.init_parts = list(self.init_parts)
            if self.init is None or not self.init_parts or not set(self.init_parts) <= set(PARTS):
                raise ValueError(f"init_parts must list parts of {PARTS} to load from init, got {self.init_parts}")
        if self.train_only is not None:
            self.train_only = list(self.train_only)
            unknown = [p for p in self.train_only if p not in PARTS]
            if unknown or not self.train_only or len(set(self.train_only)) != len(self.train_only):
                raise ValueError(f"train_only must list distinct parts of {PARTS}, got {self.train_only}")
            if self.freeze_backbone and set(self.train_only) & set(_BACKBONE_PARTS):
                raise ValueError("train_only cannot train the encoder or backbone stages that freeze_backbone keeps")
        self.pose_noise = [float(v) for v in self.pose_noise]
        if len(self.pose_noise) != 2 or not all(math.isfinite(v) and v >= 0 for v in self.pose_noise):
            raise ValueError(f"pose_noise must be two non-negative numbers (metres, degrees), got {self.pose_noise}")
        self.delay_ms = list(delay_pair(self.delay_ms))
        if any(self.delay_ms) and self.cache is None:
            raise ValueError("delay_ms draws partners' maps from earlier frames of the stage cache: it needs cache "
                             "(and freeze_backbone); training on live clouds with latency is not built")
        self.partner_only_weight = float(self.partner_only_weight)
        if not (math.isfinite(self.partner_only_weight) and self.partner_only_weight > 0):
            raise ValueError(f"partner_only_weight must be a positive number, got {self.partner_only_weight}")
        if self.partner_only_weight != 1.0 and (self.cache is None or self.reconstruction_only):
            raise ValueError("partner_only_weight weights the detection loss of stage-cache training: it needs cache "
                             "(and freeze_backbone) and no reconstruction_only")
        if self.min_cav < 1 or (self.max_cav is not None and self.min_cav > self.max_cav):
            raise ValueError(f"min_cav must be in [1, max_cav], got {self.min_cav} (max_cav {self.max_cav})")
        if self.min_cav > 1 and self.fusion in EGO_ONLY_MODES:
            raise ValueError(f"{self.fusion!r} trains on the ego alone, so min_cav must be 1")

    @property
    def fusion_options(self) -> dict:
        options = {} if self.kernel_size is None else {"kernel_size": self.kernel_size}
        return {**options, "ego_gate": True} if self.ego_gate else options

    @property
    def sample_visibility(self) -> str:
        """Ground truth of training samples: what the ego sees for single-vehicle networks, else the group's."""
        if self.visibility is not None:
            return self.visibility
        return "ego" if self.fusion in EGO_ONLY_MODES else "group"


def validation_score(ap: dict) -> float:
    """The early-stopping score: the mean of vehicle AP@0.7 and pedestrian AP@0.1 (those with ground truth)."""
    values = [ap.get("vehicle", {}).get("0.7"), ap.get("pedestrian", {}).get("0.1")]
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else float("nan")


def multistep_lr(base: float, epoch: int, milestones: Sequence[int], gamma: float) -> float:
    """The learning rate of ``epoch`` (0-based): ``base`` times ``gamma`` for every milestone reached."""
    return base * gamma ** sum(epoch >= m for m in milestones)


def epoch_order(n: int, size: int | None, seed: int, epoch: int) -> np.ndarray:
    """The sample indices of one epoch: ``size`` of them (default ``n``) from permutations of range(n)."""
    size = n if size is None else size
    rng = np.random.default_rng((seed, epoch))
    reps = -(-size // n)
    return np.concatenate([rng.permutation(n) for _ in range(reps)])[:size]


def backbone_fingerprint(detector: CooperativeDetector) -> str:
    """sha256 of the frozen backbone's tensors (names, shapes and float32 values): runs that start from
    different checkpoints with the same backbone share one stage cache."""
    digest = hashlib.sha256()
    for prefix, module in (("encoder.", detector.encoder), ("backbone.blocks.", detector.backbone.blocks)):
        for name, tensor in sorted(module.state_dict().items()):
            digest.update(f"{prefix}{name}{tuple(tensor.shape)}".encode())
            digest.update(tensor.detach().to("cpu", torch.float32 if tensor.is_floating_point() else torch.int64)
                          .contiguous().numpy().tobytes())
    return digest.hexdigest()


def load_matching_weights(detector: CooperativeDetector, path: str | os.PathLike,
                          parts: Sequence[str] | None = None) -> tuple[list[str], list[str]]:
    """Copy every tensor of a checkpoint whose name and shape match into ``detector`` (a fusion model
    starting from a no-fusion backbone, say), only those of the :data:`PARTS` ``parts`` if given (the others
    keep their fresh initialisation). Returns the names loaded and the names left as they were."""
    source = CooperativeDetector.load(path).state_dict()
    target = detector.state_dict()
    prefixes = None if parts is None else tuple(part_prefixes(detector)[p] for p in parts)
    loaded = [k for k, v in target.items() if k in source and source[k].shape == v.shape
              and (prefixes is None or k.startswith(prefixes))]
    detector.load_state_dict({**target, **{k: source[k] for k in loaded}})
    return loaded, [k for k in target if k not in loaded]


def frozen_modules(detector: CooperativeDetector) -> list[nn.Module]:
    """The shared backbone: the pillar encoder and the backbone's strided stages (not its upsampling)."""
    return [detector.encoder, detector.backbone.blocks]


def model_parts(detector: CooperativeDetector) -> dict[str, nn.Module | None]:
    """The detector's parts by :data:`PARTS` name (None where its architecture has none): the pillar encoder,
    the backbone's strided stages, its upsampling (``deblocks``), the shrink header, the channel compressor,
    the fusion (one model, or one per stage for stage-fusing models) and the head. Together they hold every
    parameter."""
    fusion = detector.fusion if detector.fusion is not None else detector.stage_fusions
    return {"encoder": detector.encoder, "backbone": detector.backbone.blocks, "deblocks": detector.backbone.deblocks,
            "shrink": detector.shrink, "compressor": detector.compressor, "fusion": fusion, "head": detector.head}


def part_prefixes(detector: CooperativeDetector) -> dict[str, str]:
    """The state-dict prefix of each :data:`PARTS` name the detector has (``"backbone.deblocks."``, say)."""
    names = {id(module): name for name, module in detector.named_modules()}
    return {part: names[id(module)] + "." for part, module in model_parts(detector).items() if module is not None}


def reconstruction_only_loss(detector: CooperativeDetector, samples: Sequence[Sample | CachedSample],
                             total: Callable[[torch.Tensor], torch.Tensor] | None = None
                             ) -> dict[str, torch.Tensor]:
    """The channel compressor's reconstruction error alone (:meth:`CooperativeDetector.reconstruction_loss`)
    on every map of the samples, each vehicle of each group: what ``--reconstruction-only`` trains, with no
    fusion, head or targets computed (the compressor is all it moves); ``total`` as in
    :meth:`CooperativeDetector.loss_from_encoding`. Returns {"loss", "reconstruction"}."""
    if not samples:
        raise ValueError("reconstruction_only_loss needs at least one sample")
    if isinstance(samples[0], CachedSample):
        stages = [torch.from_numpy(np.concatenate([s.stages[k] for s in samples])).to(detector.device, torch.float32)
                  for k in range(len(samples[0].stages))]
        local = detector.encode_stages(stages, np.concatenate([s.poses for s in samples])).local
    else:
        local = detector.encode([c for s in samples for c in s.clouds], np.concatenate([s.poses for s in samples]),
                                with_ego=False).local
    loss = detector.reconstruction_loss(local, total)
    return {"loss": loss, "reconstruction": loss}


def loss_from_stages(detector: CooperativeDetector, samples: Sequence[CachedSample],
                     reconstruction_weight: float = 0.0,
                     total: Callable[[torch.Tensor], torch.Tensor] | None = None,
                     partner_only_weight: float = 1.0) -> dict[str, torch.Tensor]:
    """:meth:`CooperativeDetector.loss` for samples whose backbone stage maps are cached: the same decoding,
    shrink header, compressor, fusion of all partners' full maps, head and targets, from the stored maps
    (:meth:`CooperativeDetector.encode_stages`, then :meth:`CooperativeDetector.loss_from_encoding`, with
    ``reconstruction_weight`` and ``total``). ``partner_only_weight`` W != 1 multiplies the focal and
    regression terms of the anchors assigned to objects only partners see (``CachedSample.gt_partner_only``)
    by W (:func:`partner_only_box_weights`); W = 1 is exactly the unweighted loss."""
    if not samples:
        raise ValueError("loss_from_stages needs at least one sample")
    device = detector.device
    members = [1 if not detector.intermediate else len(s.poses) for s in samples]
    stages = [torch.from_numpy(np.concatenate([s.stages[k][:m] for s, m in zip(samples, members, strict=True)]))
              .to(device, torch.float32) for k in range(len(samples[0].stages))]
    poses = np.concatenate([s.poses[:m] for s, m in zip(samples, members, strict=True)])
    frames = None if samples[0].map_frames is None else np.concatenate(
        [s.map_frames[:m] for s, m in zip(samples, members, strict=True)])
    starts = np.cumsum([0, *members[:-1]]).tolist()
    requests = [Request(b, {b + j: "full" for j in range(1, m)}) for b, m in zip(starts, members, strict=True)]
    encoding = detector.encode_stages(stages, poses, frames)
    weights = None if partner_only_weight == 1.0 else [partner_only_box_weights(s, partner_only_weight)
                                                       for s in samples]
    return detector.loss_from_encoding(encoding, requests, samples, reconstruction_weight, total, weights)


def partner_only_box_weights(sample: CachedSample, partner_only_weight: float) -> np.ndarray:
    """(K,) loss weight per ground-truth box of ``sample``: ``partner_only_weight`` on the boxes only partners
    see, 1 on the others (the objects cooperation exists to find count more)."""
    flags = sample.gt_partner_only
    if flags is None:
        raise ValueError("partner_only_weight needs samples that flag their partner-only boxes (gt_partner_only)")
    flags = np.asarray(flags, bool).reshape(-1)
    if len(flags) != len(np.asarray(sample.gt_labels).reshape(-1)):
        raise ValueError(f"gt_partner_only has {len(flags)} flags for {len(sample.gt_labels)} boxes")
    return np.where(flags, float(partner_only_weight), 1.0)


def _atomic_torch_save(payload: dict, path: Path) -> None:
    atomic_write(path, lambda handle: torch.save(payload, handle))


def _parts(text: str) -> list[str]:
    parts = [p.strip() for p in text.split(",") if p.strip()]
    unknown = [p for p in parts if p not in PARTS]
    if unknown or not parts:
        raise argparse.ArgumentTypeError(f"unknown parts {unknown or text!r}; choose from {','.join(PARTS)}")
    return parts


def _window(text: str | None) -> tuple[int | None, int | None] | None:
    if text is None:
        return None
    start, _, stop = text.partition(":")
    return (int(start) if start else None, int(stop) if stop else None)


class Trainer:
    """One training run (see the module docstring); :meth:`fit` trains or resumes it to the end."""

    def __init__(self, settings: TrainSettings):
        self.settings = s = settings
        self.ranks = Ranks.current()
        self.out = Path(s.out)
        if self.ranks.main:
            self.out.mkdir(parents=True, exist_ok=True)
            remove_temporaries(self.out)  # what a run killed mid-write (state.pt, settings.json) left behind
            self._claim_folder()
        torch.set_num_threads(s.threads)
        torch.manual_seed(s.seed)
        self.config = load_preset(s.preset)
        self.detector = CooperativeDetector(self.config, s.fusion, device=s.device, **s.fusion_options)
        if self.ranks.distributed:
            synchronise_batchnorm(self.detector)
        for module in self.detector.modules():
            if isinstance(module, nn.modules.batchnorm._BatchNorm):
                module.momentum = s.bn_momentum
        self.init_report = None
        if s.init is not None:
            loaded, kept = load_matching_weights(self.detector, s.init, s.init_parts)
            self.init_report = {"loaded": len(loaded), "new": kept}
        if s.reconstruction_weight > 0 and self.detector.compressor is None:
            raise ValueError(f"reconstruction_weight needs a channel compressor, which a {s.fusion!r} detector of "
                             f"preset {self.config.name!r} lacks")
        self.frozen = frozen_modules(self.detector) if s.freeze_backbone else []
        if s.freeze_backbone:
            missing = [k for k in self.init_report["new"] if k.startswith(("encoder.", "backbone.blocks."))]
            if missing:
                raise ValueError(f"{s.init} does not hold the backbone to freeze (missing {missing[:3]} ...)")
        if s.train_only is not None:
            parts = model_parts(self.detector)
            absent = [name for name in s.train_only if parts[name] is None]
            if absent:
                raise ValueError(f"a {s.fusion!r} detector of preset {self.config.name!r} has no {', '.join(absent)}"
                                 " to train")
            self.frozen += [m for name, m in parts.items()
                            if name not in s.train_only and m is not None and all(m is not f for f in self.frozen)]
            if s.reconstruction_weight > 0 and "compressor" not in s.train_only:
                raise ValueError("reconstruction_weight trains the compressor, which train_only leaves frozen")
        for module in self.frozen:
            module.requires_grad_(False)
        self.parameters = [p for p in self.detector.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(self.parameters, lr=s.lr, weight_decay=s.weight_decay)
        self.dataset = self._training_set()
        self._check_shards()
        self.val_frames = open_frames(s.val) if s.val is not None else None

    # ------------------------------------------------------------------------------------------ data
    def _training_set(self):
        s = self.settings
        max_cav = 1 if s.fusion in EGO_ONLY_MODES else s.max_cav
        frames = open_frames(s.data, _window(s.frames))
        if s.cache is not None:
            tag = {"backbone_sha256": backbone_fingerprint(self.detector), "data": str(Path(s.data).resolve()),
                   "frames": s.frames, "preset": self.config.to_dict()}
            with self.ranks.main_first():  # rank 0 builds the cache, the others open it
                cache = StageCache.build(s.cache, frames, self.detector, tag, progress=s.progress and self.ranks.main)
            return CachedStageDataset(cache, self.config, train=True, visibility=s.sample_visibility,
                                      max_cav=max_cav, seed=s.seed, min_cav=s.min_cav, pose_noise=s.pose_noise,
                                      delay_ms=s.delay_ms)
        augmentation = Augmentation() if s.augment else None
        return CooperativeDataset(frames, self.config, train=True, visibility=s.sample_visibility,
                                  augmentation=augmentation, max_cav=max_cav, seed=s.seed, min_cav=s.min_cav,
                                  pose_noise=s.pose_noise)

    def _check_shards(self) -> None:
        """Refuse an epoch whose last global batch leaves a process without samples (its batch norms and
        gradients must take part in every step)."""
        size = len(self.dataset) if self.settings.epoch_size is None else self.settings.epoch_size
        last = size % (self.ranks.world_size * self.settings.batch_size)
        if 0 < last < self.ranks.world_size:
            raise ValueError(f"an epoch of {size} samples ends in a batch of {last}, too few for "
                             f"{self.ranks.world_size} processes; choose another epoch_size or batch_size")

    def _loss(self, batch) -> dict[str, torch.Tensor]:
        total = self.ranks.total if self.ranks.distributed else None
        if self.settings.reconstruction_only:
            return reconstruction_only_loss(self.detector, batch, total)
        weight = self.settings.reconstruction_weight
        if isinstance(self.dataset, CachedStageDataset):
            return loss_from_stages(self.detector, batch, weight, total, self.settings.partner_only_weight)
        return self.detector.loss(batch, weight, total)

    def _backward(self, loss: torch.Tensor, outputs: list[torch.Tensor]) -> None:
        """The whole (global) batch's gradients on every rank: of this rank's share of the loss, summed."""
        anchor = backward_anchor(loss, outputs)
        objective = loss if anchor is None else loss + anchor
        self.optimizer.zero_grad(set_to_none=True)
        if objective.requires_grad:
            objective.backward()
        self.ranks.sync_gradients(self.parameters)
        if all(p.grad is None for p in self.parameters):
            raise ValueError("nothing in this run's loss trains: the trainable parts (--train-only) get no "
                             "gradient (a compressor alone with --max-cav 1 needs --reconstruction-weight)")

    def _train_mode(self) -> None:
        self.detector.train()
        for module in self.frozen:
            module.eval()

    # ----------------------------------------------------------------------------------------- state
    def _fresh_state(self) -> dict:
        return {"epoch": 0, "position": 0, "step": 0, "best": -math.inf, "stale": 0, "finished": False,
                "history": [], "epoch_loss": 0.0}

    def _save_state(self, state: dict) -> None:
        """Write ``<out>/state.pt`` (rank 0; every rank calls this, with its torch RNG state to keep)."""
        rngs = self.ranks.gather(torch.get_rng_state())
        if not self.ranks.main:
            return
        payload = {"format": STATE_FORMAT, "settings": dataclasses.asdict(self.settings),
                   "model": self.detector.state_dict(), "optimizer": self.optimizer.state_dict(),
                   "torch_rng": rngs[0], "rank_torch_rng": rngs, "world_size": self.ranks.world_size, **state}
        _atomic_torch_save(payload, self.out / "state.pt")

    def _claim_folder(self) -> None:
        """Record the settings in ``<out>/settings.json``, refusing a folder that holds another run."""
        from perception.utils.io import atomic_write

        settings_path = self.out / "settings.json"
        current = dataclasses.asdict(self.settings)
        if settings_path.is_file():
            # a setting added since the folder was written reads as its default (which computes what runs did then)
            saved = {**dataclasses.asdict(TrainSettings(data="", out="")), **json.loads(settings_path.read_text())}
            differing = sorted(k for k in set(saved) | set(current)
                               if k not in _RESUMABLE_CHANGES and saved.get(k) != current.get(k))
            if differing:
                raise ValueError(f"{self.out} holds a run with other settings "
                                 f"({', '.join(f'{k}: {saved.get(k)!r} vs {current.get(k)!r}' for k in differing)});"
                                 " choose another --out")
        text = (json.dumps(current, indent=2) + "\n").encode()
        atomic_write(settings_path, lambda handle: handle.write(text))

    def _read_state(self) -> dict | None:
        """The checkpoint in ``<out>/state.pt``, or None if there is none yet."""
        path = self.out / "state.pt"
        if not path.is_file():
            return None
        try:
            checkpoint = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:  # torch raises many kinds; its message may advise unpickling, never repeated here
            raise ValueError(f"{path} is not a valid training state: it is corrupt, or holds more than tensors and "
                             f"plain values ({type(error).__name__})") from None
        if not isinstance(checkpoint, dict) or checkpoint.get("format") != STATE_FORMAT:
            raise ValueError(f"{path} is not a valid training state (format {STATE_FORMAT!r} expected)")
        return checkpoint

    def _load_state(self) -> dict:
        """Rank 0's ``state.pt`` loaded on every rank (a fresh state without one)."""
        checkpoint = self.ranks.broadcast(self._read_state() if self.ranks.main else None)
        if checkpoint is None:
            return self._fresh_state()
        if checkpoint.get("world_size", 1) != self.ranks.world_size:
            raise ValueError(f"{self.out} holds a run of {checkpoint.get('world_size', 1)} processes, not "
                             f"{self.ranks.world_size}; resume it with as many")
        self.detector.load_state_dict(checkpoint["model"])
        self.optimizer.load_state_dict(checkpoint["optimizer"])
        torch.set_rng_state(checkpoint.get("rank_torch_rng", [checkpoint["torch_rng"]])[self.ranks.rank])
        return {key: checkpoint.get(key, default) for key, default in self._fresh_state().items()}

    # ----------------------------------------------------------------------------------------- loop
    def validate(self) -> dict:
        """AP of the current weights on the validation frames (no sweep over the number of CAVs), with the
        training's latency (``delay_ms``) if it has one."""
        from perception.evaluation.evaluate import evaluate

        return evaluate(self.detector, self.val_frames, max_cav=self.settings.max_cav, by_cavs=False,
                        max_frames=self.settings.val_frames, stride=self.settings.val_stride, progress=False,
                        delay_ms=self.settings.delay_ms)

    def fit(self) -> dict:
        """Train (or resume) to the last epoch or until early stopping; returns the run's summary."""
        from torch.utils.data import DataLoader
        from torch.utils.tensorboard import SummaryWriter
        from tqdm import tqdm

        s = self.settings
        state = self._load_state()
        if (state["step"] or state["epoch"]) and self.ranks.main:
            print(f"resuming {self.out} at epoch {state['epoch']}, batch {state['position']} (step {state['step']})",
                  file=sys.stderr)
        writer = SummaryWriter(str(self.out / "tensorboard"), purge_step=state["step"]) if self.ranks.main \
            else _NoWriter()
        try:
            while not state["finished"] and state["epoch"] < s.epochs:
                self._run_epoch(state, writer, DataLoader, tqdm)
        finally:
            writer.close()
        summary = {"out": str(self.out), "fusion": s.fusion, "fusion_options": s.fusion_options,
                   "epochs_run": state["epoch"], "steps": state["step"], "best_score": state["best"],
                   "stopped_early": state["finished"], "history": state["history"],
                   "trainable_parameters": sum(p.numel() for p in self.parameters),
                   "init": self.init_report, "world_size": self.ranks.world_size}
        if self.ranks.main:
            text = (json.dumps(summary, indent=2) + "\n").encode()
            atomic_write(self.out / "summary.json", lambda handle: handle.write(text))
        return summary

    def _run_epoch(self, state: dict, writer, loader_class, tqdm) -> None:
        s, epoch = self.settings, state["epoch"]
        lr = multistep_lr(s.lr, epoch, s.milestones, s.gamma)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.dataset.set_epoch(epoch)
        order = epoch_order(len(self.dataset), s.epoch_size, s.seed, epoch)
        step = s.batch_size * self.ranks.world_size  # the global batch, of which each rank takes its shard
        batches = [order[i:i + step] for i in range(0, len(order), step)]
        loader = loader_class(self.dataset, batch_sampler=[self.ranks.shard(b) for b in batches[state["position"]:]],
                              collate_fn=list, num_workers=s.workers)
        with tqdm(total=len(batches), initial=state["position"], desc=f"{s.fusion} epoch {epoch + 1}/{s.epochs}",
                  disable=not (s.progress and self.ranks.main), file=sys.stderr) as bar:
            for batch in loader:
                self._train_mode()
                with norm_outputs(self.detector) as outputs:
                    losses = self._loss(batch)
                values = self.ranks.summed(losses)  # the whole batch's losses
                if not math.isfinite(values["loss"]):
                    raise FloatingPointError(f"non-finite loss at epoch {epoch}, step {state['step']}: {values}")
                self._backward(losses["loss"], outputs)
                if s.clip_grad:
                    nn.utils.clip_grad_norm_(self.parameters, s.clip_grad)
                self.optimizer.step()
                state["step"] += 1
                state["position"] += 1
                for key, value in values.items():
                    writer.add_scalar(f"train/{key}", value, state["step"])
                state["epoch_loss"] += values["loss"]
                bar.set_postfix(loss=f"{values['loss']:.3f}")
                bar.update(1)
                if s.checkpoint_every and state["position"] % s.checkpoint_every == 0 \
                        and state["position"] < len(batches):
                    self._save_state(state)
        writer.add_scalar("train/lr", lr, state["step"])
        record = {"epoch": epoch + 1, "lr": lr, "steps": state["step"],
                  "loss": state["epoch_loss"] / len(batches)}
        if self.val_frames is not None:
            if self.ranks.main:
                self._validate_into(record, writer, state["step"])
            record = self.ranks.broadcast(record)  # rank 0's score decides for all
            score = record["score"]
        else:
            score = -record["loss"]  # no validation: keep the last epoch
        improved = score > state["best"] or self.val_frames is None
        if improved:
            state["best"], state["stale"] = score, 0
            if self.ranks.main:
                self.detector.save(self.out / "best.pt", epoch=epoch + 1, validation=record,
                                   settings=dataclasses.asdict(s))
        else:
            state["stale"] += 1
        state["history"].append(record)
        state["epoch"], state["position"], state["epoch_loss"] = epoch + 1, 0, 0.0
        state["finished"] = state["stale"] >= s.patience
        self._save_state(state)
        shown = "n/a" if self.val_frames is None else f"{score:.4f}"
        if self.ranks.main:
            print(f"{s.fusion} epoch {epoch + 1}: lr {lr:.2e}, validation score {shown}"
                  f"{' (best)' if improved else ''}{_partner_only_text(record)}"
                  f"{', early stop' if state['finished'] else ''}", file=sys.stderr)

    def _validate_into(self, record: dict, writer, step: int) -> None:
        """Validate, adding the score, the AP and the partner-only recall to the epoch's ``record`` and logs."""
        result = self.validate()
        score = validation_score(result["ap"])
        record.update(score=score, ap=result["ap"])
        writer.add_scalar("val/score", score, step)
        for name, per in result["ap"].items():
            for threshold, ap in per.items():
                if ap is not None:
                    writer.add_scalar(f"val/{name}_AP@{threshold}", ap, step)
        for subset in ("partner_only", "ego_seen"):  # recall on what only partners see, not scored
            if subset in result:
                record[subset] = result[subset]
                for name, per in result[subset].items():
                    if per["recall"] is not None:
                        writer.add_scalar(f"val/{name}_{subset}_recall", per["recall"], step)


class _NoWriter:
    """The TensorBoard writer of ranks other than 0, which write nothing."""

    def add_scalar(self, *args, **kwargs) -> None:
        pass

    def close(self) -> None:
        pass


def _partner_only_text(record: dict) -> str:
    """", partner-only vehicle recall 0.50 (5/10)" from a validation record (empty without one)."""
    vehicles = record.get("partner_only", {}).get("vehicle")
    if not vehicles:
        return ""
    recall = "n/a" if vehicles["recall"] is None else f"{vehicles['recall']:.2f}"
    return f", partner-only vehicle recall {recall} ({vehicles['found']}/{vehicles['objects']})"


def _parser() -> argparse.ArgumentParser:
    defaults = TrainSettings(data="", out="")
    p = argparse.ArgumentParser(prog="python -m perception.training.train", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="training recording (OPV2V, export, coop-synth split, CODD)")
    p.add_argument("--val", help="validation recording (early stopping and best.pt need it)")
    p.add_argument("--out", required=True, help="run folder; re-run the same command to resume")
    p.add_argument("--preset", default=defaults.preset, help="detector preset name or YAML file (default lite)")
    p.add_argument("--fusion", default=defaults.fusion,
                   help=f"{', '.join(SINGLE_VEHICLE_MODES)} or a fusion model (default sada)")
    p.add_argument("--kernel-size", type=int, choices=(1, 3), help="kernel size of c3d / sada")
    p.add_argument("--ego-gate", action="store_true",
                   help="add the ego gate to the fusion model (perception.models.fusion._ego_gate: the receiver "
                   "keeps its own map where the fused one disagrees; for late, misplaced partner maps)")
    p.add_argument("--frames", help="window START:STOP of every training episode (CODD: 0:100)")
    p.add_argument("--init", help="checkpoint to start from (every tensor whose name and shape match)")
    p.add_argument("--freeze-backbone", action="store_true", help="keep --init's pillar encoder and stages fixed")
    p.add_argument("--cache", help="stage-cache folder: train on cached backbone maps (needs --freeze-backbone)")
    p.add_argument("--no-augment", action="store_true", help="no rotation / mirror / scaling")
    p.add_argument("--visibility", choices=("group", "ego"), help="training ground truth (default: ego for "
                   "none and late, else the group)")
    p.add_argument("--max-cav", type=int, help="largest training group (default: the preset's)")
    p.add_argument("--epochs", type=int, default=defaults.epochs)
    p.add_argument("--epoch-size", type=int, help="samples per epoch (default: one pass over the frames)")
    p.add_argument("--batch-size", type=int, default=defaults.batch_size)
    p.add_argument("--lr", type=float, default=defaults.lr)
    p.add_argument("--weight-decay", type=float, default=defaults.weight_decay)
    p.add_argument("--milestones", type=int, nargs="*", default=[], help="epochs where lr is multiplied by gamma")
    p.add_argument("--gamma", type=float, default=defaults.gamma)
    p.add_argument("--clip-grad", type=float, default=defaults.clip_grad, help="gradient norm limit (0: none)")
    p.add_argument("--patience", type=int, default=defaults.patience, help="epochs without improvement to stop")
    p.add_argument("--val-frames", type=int, help="validate on the first N validation frames")
    p.add_argument("--val-stride", type=int, default=defaults.val_stride, help="validate on every k-th frame")
    p.add_argument("--bn-momentum", type=float, default=defaults.bn_momentum)
    p.add_argument("--seed", type=int, default=defaults.seed)
    p.add_argument("--reconstruction-weight", type=float, default=defaults.reconstruction_weight, metavar="W",
                   help="add W x the channel compressor's reconstruction MSE on every vehicle's map, the ego's "
                   "included (default 0: none)")
    p.add_argument("--train-only", type=_parts, metavar="PARTS",
                   help=f"comma-separated parts to train, the rest frozen ({','.join(PARTS)}; default: all but "
                   "what --freeze-backbone keeps)")
    p.add_argument("--reconstruction-only", action="store_true",
                   help="train the channel compressor alone on reconstructing every vehicle's map (no detection "
                   "loss, no fusion or head computed)")
    p.add_argument("--init-parts", type=_parts, metavar="PARTS",
                   help="load only these parts from --init, the others freshly initialised (default: all)")
    p.add_argument("--min-cav", type=int, default=defaults.min_cav, metavar="K",
                   help="training groups of at least K CAVs where the frame has them (default 1)")
    p.add_argument("--pose-noise", type=float, nargs=2, default=defaults.pose_noise, metavar=("METRES", "DEGREES"),
                   help="std of the partners' Gaussian localisation error in x, y and yaw (default 0 0: none)")
    p.add_argument("--delay-ms", type=float, nargs=2, default=defaults.delay_ms, metavar=("LOW", "HIGH"),
                   help="each partner's map and pose from the earlier frame a message of a latency uniform in "
                   "LOW..HIGH ms carries, in training (needs --cache) and validation (default 0 0: none)")
    p.add_argument("--partner-only-weight", type=float, default=defaults.partner_only_weight, metavar="W",
                   help="multiply the focal and regression loss of anchors assigned to objects only partners see "
                   "(the ego has no LiDAR point on them) by W (needs --cache; default 1: unweighted)")
    p.add_argument("--checkpoint-every", type=int, default=defaults.checkpoint_every,
                   help="steps between mid-epoch checkpoints (0: only at epoch ends)")
    p.add_argument("--workers", type=int, default=defaults.workers, help="data-loading processes")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, default=defaults.threads, help="torch CPU threads (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    settings = TrainSettings(
        data=args.data, out=args.out, val=args.val, preset=args.preset, fusion=args.fusion,
        kernel_size=args.kernel_size, ego_gate=args.ego_gate, frames=args.frames, init=args.init,
        freeze_backbone=args.freeze_backbone,
        cache=args.cache, augment=not args.no_augment, visibility=args.visibility, max_cav=args.max_cav,
        epochs=args.epochs, epoch_size=args.epoch_size, batch_size=args.batch_size, lr=args.lr,
        weight_decay=args.weight_decay, milestones=list(args.milestones), gamma=args.gamma, clip_grad=args.clip_grad,
        patience=args.patience, val_frames=args.val_frames, val_stride=args.val_stride,
        bn_momentum=args.bn_momentum, seed=args.seed, reconstruction_weight=args.reconstruction_weight,
        train_only=args.train_only, reconstruction_only=args.reconstruction_only, init_parts=args.init_parts,
        min_cav=args.min_cav, pose_noise=list(args.pose_noise), delay_ms=list(args.delay_ms),
        partner_only_weight=args.partner_only_weight, checkpoint_every=args.checkpoint_every, workers=args.workers,
        device=args.device, threads=args.threads,
        progress=not args.quiet)
    with process_group(settings.device) as ranks:  # under torchrun (WORLD_SIZE > 1): one of its processes
        summary = Trainer(settings).fit()
    if ranks.main:
        print(json.dumps({k: v for k, v in summary.items() if k != "history"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
