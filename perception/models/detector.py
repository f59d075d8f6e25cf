"""CooperativeDetector: PointPillars with cooperative fusion.

Each vehicle's cloud is encoded once per frame, in its own frame (:meth:`CooperativeDetector.encode`).
A receiver then asks each partner for one of:

- ``"boxes"``: the partner's own detections, moved into the receiver's frame and merged by NMS (late);
- ``"full"``: its whole feature map, warped into the receiver's grid and fused (intermediate);
- ``"sparse"``: only the cells where the partner's own confidence is highest (Where2comm-style);
- ``"points"``: its raw cloud, merged with the receiver's before encoding (early).

The fusion name picks the model: ``"none"`` and ``"late"`` (single-vehicle networks; late merges partners'
boxes), ``"early"``, or any intermediate model of :mod:`perception.models.fusion`. Receivers are batched.

The steps, in the order of this file: encode (:meth:`~CooperativeDetector.encode`, with
:meth:`~CooperativeDetector.transmit` for the channel compressor) -> warp (partners' maps into each receiver's
grid: :mod:`perception.models.stacking`) -> fuse (:meth:`~CooperativeDetector.fuse`) -> head
(:meth:`~CooperativeDetector.head_outputs`) -> decode, then late fusion's box merge (:mod:`perception.models.merging`,
which also holds early fusion's merged cloud). Training (:meth:`~CooperativeDetector.loss`,
:meth:`~CooperativeDetector.loss_from_encoding`) runs the same path; checkpoint files are
:mod:`perception.models.checkpoint`'s.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from perception.models.backbone import BEVBackbone, ChannelCompressor, ShrinkHeader
from perception.models.checkpoint import (
    check_compatible,
    checkpoint_config,
    checkpoint_header,
    load_state,
    read_checkpoint,
    write_checkpoint,
)
from perception.models.config import DetectorConfig, load_preset
from perception.models.fusion.registry import build_fusion, fusion_class, fusion_names
from perception.models.head import (
    AnchorGrid,
    AnchorHead,
    Detections,
    assign_targets,
    assign_weighted_targets,
    decode_detections,
)
from perception.models.merging import BY_SCORE, LateMerge, in_view, merge_boxes, merged_cloud
from perception.models.modes import SINGLE_VEHICLE_MODES, is_intermediate
from perception.models.orientation import from_map_frame, into_map_frames, map_frames, to_map_frame
from perception.models.pillars import PillarEncoder
from perception.models.pretrained import pretrained_path
from perception.models.stacking import fusion_stack, plan_slots, pooled_maps
from perception.models.structures import Encoding, Request, Sample, check_request
from perception.training.loss import detection_loss
from perception.utils.geometry import as_pose, relative

__all__ = ["CooperativeDetector"]


class CooperativeDetector(nn.Module):
    """encode -> warp -> fuse -> head -> decode, on CPU or CUDA (``device``)."""

    def __init__(self, config: DetectorConfig | str = "lite", fusion: str = "sada", device: str | None = None,
                 **fusion_options):
        super().__init__()
        self.config = load_preset(config) if isinstance(config, str) else config
        known = [*SINGLE_VEHICLE_MODES, *fusion_names()]
        if fusion not in known:
            raise ValueError(f"unknown fusion {fusion!r}; known: {', '.join(known)}")
        self.fusion_name = fusion
        self.fusion_options = dict(fusion_options)
        self.intermediate = is_intermediate(fusion)
        model_cls = fusion_class(fusion) if self.intermediate else None
        self.fuses_stages = self.intermediate and model_cls.fuses_stages
        c = self.config

        self.encoder = PillarEncoder(c)
        self.backbone = BEVBackbone(c.pfn_channels, c.backbone)
        channels = self.backbone.out_channels
        self.shrink = None
        stride = c.backbone.out_stride
        if self.intermediate and not self.fuses_stages and model_cls.uses_shrink_header and c.shrink_channels:
            self.shrink = ShrinkHeader(channels, c.shrink_channels, model_cls.shrink_kernel, model_cls.shrink_stride)
            channels, stride = c.shrink_channels, stride * self.shrink.stride
        rows, cols = c.grid_size
        if rows % stride or cols % stride:
            raise ValueError(f"the {rows} x {cols} pillar grid of preset {c.name!r} is not divisible by the "
                             f"{fusion!r} model's output stride {stride}")
        self.feature_size = (rows // stride, cols // stride)
        self.compressor = None
        if self.intermediate and not self.fuses_stages and c.compression_ratio:
            self.compressor = ChannelCompressor(channels, c.compression_ratio)
        self.fusion = None
        self.stage_fusions = None
        if self.fuses_stages:
            self.stage_fusions = nn.ModuleList(build_fusion(fusion, ch, c.max_cav, **fusion_options)
                                               for ch in self.backbone.stage_channels)
        elif self.intermediate:
            self.fusion = build_fusion(fusion, channels, c.max_cav, **fusion_options)
        self.head = AnchorHead(channels, c.num_anchors_per_cell)
        self.anchors = AnchorGrid(c, self.feature_size)
        if device is not None:
            self.to(device)

    @property
    def device(self) -> torch.device:
        return self.head.cls.weight.device

    @property
    def default_request(self) -> str | None:
        """What :meth:`detect` asks every partner for when no request is given."""
        return {"none": None, "late": "boxes", "early": "points"}.get(self.fusion_name, "full")

    @property
    def values_per_cell(self) -> float:
        """Values a full message carries per cell of the output map, which sizes it on the channel: the channel
        compressor's output, else the head's input map; for stage-fusing models every stage map (sent
        uncompressed), averaged over the output cells; 1 for the single-vehicle modes, which send no maps."""
        c = self.config
        if self.fuses_stages:
            rows, cols = self.feature_size
            h, w = c.grid_size
            values, stride = 0, 1
            for s, channels in zip(c.backbone.layer_strides, c.backbone.num_filters, strict=True):
                stride *= s
                values += channels * (h // stride) * (w // stride)
            return values / (rows * cols)
        if self.compressor is not None:
            return self.compressor.sent_channels
        return self.head.cls.in_channels if self.intermediate else 1

    # ------------------------------------------------------------------ encode, once per vehicle
    def encode(self, clouds: Sequence, poses, with_ego: bool = True) -> Encoding:
        """Encode every vehicle's cloud ``(N, 4)``, given in its own frame; ``poses`` ``(n, 4, 4)``
        world_from_sensor. The maps are in each sensor's frame, or turned to world axes when the preset has
        ``align_to_world`` (:mod:`perception.models.orientation`). With ``with_ego``, also each vehicle's own detections
        (in its sensor frame) and confidence map."""
        poses = as_pose(poses, "poses").reshape(-1, 4, 4)
        tensors = self._clouds(clouds)
        if len(tensors) != len(poses):
            raise ValueError(f"got {len(tensors)} clouds but {len(poses)} poses")
        encoding = Encoding(tensors, poses, map_frames=map_frames(self.config, poses))
        if not tensors:
            return encoding
        encoding.local, encoding.stages = self._local_maps(into_map_frames(self.config, tensors, encoding.map_frames))
        encoding.sent, encoding.received = self.transmit(encoding.local)
        if with_ego:
            logits, residuals = self.head_outputs(self._ego_maps(encoding))
            encoding.confidence = torch.sigmoid(logits.view(len(tensors), *self.feature_size, -1)).amax(-1)
            encoding.ego_detections = [in_view(self.config, self._in_sensor_frame(d, encoding, k))
                             for k, d in enumerate(self._decode(logits, residuals))]
        return encoding

    def encode_stages(self, stages: Sequence[torch.Tensor], poses, frames: np.ndarray | None = None
                      ) -> Encoding:
        """The encoding of vehicles whose backbone stage maps (per stage, (n, C, H, W)) are given, as a stage
        cache stores them: the stages themselves for stage-fusing models, else the decoded (and shrunk) maps
        and what they transmit. ``frames`` (n, 4, 4): the map frames they were encoded in
        (:mod:`perception.models.orientation`; None: sensor frames); ``poses`` may differ from the poses they were
        encoded at (localisation error). No clouds, no ego detections."""
        encoding = Encoding([], as_pose(poses, "poses").reshape(-1, 4, 4),
                            map_frames=None if frames is None else np.asarray(frames, np.float64).reshape(-1, 4, 4))
        if self.fuses_stages:
            encoding.stages = list(stages)
        else:
            encoding.local = self._head_input(stages)
            encoding.sent, encoding.received = self.transmit(encoding.local)
        return encoding

    def transmit(self, local: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(sent, received) of vehicles' maps ``local``: the channel compressor's encoding, as transmitted,
        and its decoding, as a receiver fuses it; both ``local`` itself without a compressor."""
        if self.compressor is None:
            return local, local
        sent = self.compressor.encoder(local)
        return sent, self.compressor.decoder(sent)

    def _clouds(self, clouds: Sequence) -> list[torch.Tensor]:
        out = []
        for k, cloud in enumerate(clouds):
            tensor = cloud if isinstance(cloud, torch.Tensor) else torch.from_numpy(np.array(cloud, np.float32))
            if tensor.ndim != 2 or tensor.shape[1] != 4:
                raise ValueError(f"clouds[{k}] must have shape (N, 4), got {tuple(tensor.shape)}")
            tensor = tensor.to(self.device, torch.float32)
            if not bool(torch.isfinite(tensor).all()):
                raise ValueError(f"clouds[{k}] contains NaN or infinite values")
            out.append(tensor)
        return out

    def _local_maps(self, clouds: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
        """Per cloud: the map the head or fusion takes (after the shrink header) and, for stage-fusing models,
        the stage maps."""
        stages = self.backbone.stages(self.encoder(clouds))
        if self.fuses_stages:
            return self.backbone.decode(stages), stages
        return self._head_input(stages), None

    def _head_input(self, stages: Sequence[torch.Tensor]) -> torch.Tensor:
        """The backbone's stage maps decoded to one map, through the shrink header if there is one."""
        maps = self.backbone.decode(stages)
        return self.shrink(maps) if self.shrink is not None else maps

    # ------------------------------------------------------------------ fuse
    def fuse(self, encoding: Encoding, requests: Sequence[Request], speeds=None) -> torch.Tensor:
        """(B, C, H, W) fused maps, one per request, from the receivers' own maps and the partners' full or
        sparse maps warped into each receiver's grid (every stage, then decoded, for stage-fusing models).
        ``speeds`` (n,) m/s become the fusion priors. Requests are not checked here (:meth:`detect_batch`
        does)."""
        plan = plan_slots(self.config, encoding, requests, speeds, self.device)
        if self.fuses_stages:
            return self.backbone.decode([fusion(*fusion_stack(plan, s, s), plan.priors)
                                         for s, fusion in zip(encoding.stages, self.stage_fusions, strict=True)])
        if self.fusion.pooled_inputs and not torch.is_grad_enabled():
            # Inference: the max and mean straight from the sent cells (the same numbers, no stack to build).
            fused = self.fusion.from_pooled(pooled_maps(plan, encoding.local, encoding.received))
            return self._gated(lambda: encoding.local[torch.tensor(plan.receivers, device=fused.device)], fused)
        return self._fused(*fusion_stack(plan, encoding.local, encoding.received), plan.priors)

    def _fused(self, features: torch.Tensor, mask: torch.Tensor, priors: torch.Tensor | None) -> torch.Tensor:
        """The fusion model's map, through its ego gate (slot 0 is the receiver) when it has one."""
        return self._gated(lambda: features[:, 0], self.fusion(features, mask, priors))

    def _gated(self, ego: Callable[[], torch.Tensor], fused: torch.Tensor) -> torch.Tensor:
        """``fused`` through the ego gate with the receivers' own maps (``ego()``, read only if there is a gate)."""
        return fused if self.fusion.ego_gate is None else self.fusion.ego_gate(ego(), fused)

    def _ego_maps(self, encoding: Encoding) -> torch.Tensor:
        """Each vehicle's map fused with nobody else's: what it detects on its own."""
        n = len(encoding)
        if not self.intermediate:
            return encoding.local
        if self.fuses_stages:
            fused = [f(s[:, None], torch.ones(n, 1, *s.shape[2:], dtype=torch.bool, device=s.device))
                     for f, s in zip(self.stage_fusions, encoding.stages, strict=True)]
            return self.backbone.decode(fused)
        ones = torch.ones(n, 1, *encoding.local.shape[2:], dtype=torch.bool, device=self.device)
        return self._fused(encoding.local[:, None], ones, None)

    # ------------------------------------------------------------------ head and decode
    def head_outputs(self, maps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The head on (B, C, H, W) maps: per map, class logits (A, classes) and box residuals (A, 7) over the
        flattened anchors."""
        return AnchorHead.flatten(*self.head(maps))

    def _decode(self, logits: torch.Tensor, residuals: torch.Tensor) -> list[Detections]:
        return [decode_detections(logits[k], residuals[k], self.anchors, self.config) for k in range(len(logits))]

    @staticmethod
    def _in_sensor_frame(detections: Detections, encoding: Encoding, vehicle: int) -> Detections:
        """Detections decoded on ``vehicle``'s map, moved from its map frame into its sensor frame."""
        if encoding.map_frames is None:
            return detections
        boxes = from_map_frame(detections.boxes, encoding.map_frames[vehicle]).astype(detections.boxes.dtype)
        return Detections(boxes, detections.scores, detections.labels)

    # ------------------------------------------------------------------ detection
    @torch.no_grad()
    def detect_batch(self, encoding: Encoding, requests: Sequence[Request], speeds=None,
                     merge: LateMerge = BY_SCORE) -> list[Detections]:
        """Detections for every request, in each receiver's frame. Receivers are fused in one batch; partners'
        boxes merge as ``merge`` says (:func:`merge_boxes`; by default by score)."""
        for request in requests:
            check_request(request, len(encoding), self.fusion_name, self.config.max_cav)
        if not requests:
            return []
        if not encoding.ego_detections:
            raise ValueError("detect needs an encoding made with with_ego=True")
        own = [encoding.ego_detections[r.receiver] for r in requests]
        if self.intermediate:
            fused = [k for k, r in enumerate(requests) if any(v in ("full", "sparse") for v in r.partners.values())]
            if fused:
                maps = self.fuse(encoding, [requests[k] for k in fused], speeds)
                for k, detections in zip(fused, self._decode(*self.head_outputs(maps)), strict=True):
                    own[k] = self._in_sensor_frame(detections, encoding, requests[k].receiver)
        elif self.fusion_name == "early":
            own = self._early(encoding, requests)
        return [in_view(self.config, self._late(encoding, r, d, merge))
                for r, d in zip(requests, own, strict=True)]

    def detect(self, encoding: Encoding, receiver: int, partners: Mapping[int, str] | None = None,
               sparse_fraction: float = 0.1, speeds=None) -> Detections:
        """Detections of one receiver; ``partners`` maps partner index -> request kind (default: every other
        vehicle with :attr:`default_request`)."""
        if partners is None:
            kind = self.default_request
            partners = {} if kind is None else {k: kind for k in range(len(encoding)) if k != receiver}
        return self.detect_batch(encoding, [Request(receiver, dict(partners), sparse_fraction)], speeds)[0]

    def _early(self, encoding: Encoding, requests: Sequence[Request]) -> list[Detections]:
        """Early fusion: each receiver's detections on its cloud merged with the partners' it asked for."""
        merged = [merged_cloud(self.config, encoding.clouds, encoding.poses, r.receiver,
                               [p for p, k in r.partners.items() if k == "points"]) for r in requests]
        if all(len(m) == len(encoding.clouds[r.receiver]) for m, r in zip(merged, requests, strict=True)):
            return [encoding.ego_detections[r.receiver] for r in requests]
        receivers = [r.receiver for r in requests]
        maps, _ = self._local_maps(into_map_frames(self.config, merged, None if encoding.map_frames is None
                                                   else encoding.map_frames[receivers]))
        return [self._in_sensor_frame(d, encoding, r)
                for d, r in zip(self._decode(*self.head_outputs(maps)), receivers, strict=True)]

    def _late(self, encoding: Encoding, request: Request, own: Detections,
              merge: LateMerge = BY_SCORE) -> Detections:
        """Late fusion: ``own`` merged with the own detections of the partners asked for their boxes."""
        return merge_boxes(self.config, own, [(encoding.ego_detections[p], relative(encoding.poses[request.receiver],
                                                                          encoding.poses[p]))
                                              for p, k in request.partners.items() if k == "boxes"], merge)

    # ------------------------------------------------------------------ training
    def loss(self, samples: Sequence[Sample], reconstruction_weight: float = 0.0,
             total: Callable[[torch.Tensor], torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """Training loss of a batch: each sample's ego fused with all its partners' full maps (intermediate),
        its merged cloud (early) or its own cloud alone (none, late); ``reconstruction_weight`` and ``total``
        as in :meth:`loss_from_encoding`."""
        if not samples:
            raise ValueError("loss needs at least one sample")
        clouds: list[torch.Tensor] = []
        poses: list[np.ndarray] = []
        requests: list[Request] = []
        for sample in samples:
            sample_clouds = self._clouds(sample.clouds)
            sample_poses = as_pose(sample.poses, "poses").reshape(-1, 4, 4)
            if len(sample_clouds) != len(sample_poses):
                raise ValueError(f"a sample has {len(sample_clouds)} clouds but {len(sample_poses)} poses")
            if self.fusion_name == "early":
                sample_clouds = [merged_cloud(self.config, sample_clouds, sample_poses, 0,
                                              range(1, len(sample_clouds)))]
                sample_poses = sample_poses[:1]
            elif not self.intermediate:
                sample_clouds, sample_poses = sample_clouds[:1], sample_poses[:1]
            base = len(clouds)
            requests.append(Request(base, {base + k: "full" for k in range(1, len(sample_clouds))}))
            clouds += sample_clouds
            poses.append(sample_poses)
        return self.loss_from_encoding(self.encode(clouds, np.concatenate(poses), with_ego=False), requests, samples,
                                       reconstruction_weight, total)

    def loss_from_encoding(self, encoding: Encoding, requests: Sequence[Request], samples: Sequence[Sample],
                           reconstruction_weight: float = 0.0,
                           total: Callable[[torch.Tensor], torch.Tensor] | None = None,
                           box_weights: Sequence[np.ndarray] | None = None) -> dict[str, torch.Tensor]:
        """Training loss of ``encoding``'s receivers, one per request and sample, against each sample's ground
        truth: the receiver's map fused with its partners' full maps (intermediate) or its own map alone.
        Returns {"loss", "cls", "reg"}; with ``reconstruction_weight`` W > 0 also "reconstruction"
        (:meth:`reconstruction_loss` over every vehicle's map of the encoding, receivers included), and "loss"
        gains W times it. W = 0 computes nothing more: the loss is exactly the detection loss. ``total`` maps a
        count this batch's loss terms divide by (positive anchors, reconstructed elements) to the count to divide
        by instead: in data-parallel training, the count over every process's batch
        (:meth:`perception.training.distributed.Ranks.total`), so the processes' losses add up to the whole batch's.
        ``box_weights`` (one (K,) array per sample) weigh each ground-truth box's anchors in the detection loss
        (:func:`perception.models.head.assign_weighted_targets`;
        ``perception.training.train --partner-only-weight``)."""
        if reconstruction_weight < 0:
            raise ValueError(f"reconstruction_weight must be >= 0, got {reconstruction_weight}")
        if box_weights is not None and len(box_weights) != len(samples):
            raise ValueError(f"box_weights has {len(box_weights)} entries for {len(samples)} samples")
        if self.intermediate:
            maps = self.fuse(encoding, requests)
        else:
            maps = encoding.local[[r.receiver for r in requests]]
        logits, residuals = self.head_outputs(maps)
        frames = [None if encoding.map_frames is None else encoding.map_frames[r.receiver] for r in requests]
        targets = []
        for k, (s, frame) in enumerate(zip(samples, frames, strict=True)):
            boxes = torch.as_tensor(to_map_frame(np.asarray(s.gt_boxes, np.float64).reshape(-1, 7), frame),
                                    dtype=torch.float32, device=self.device)
            labels = torch.as_tensor(np.asarray(s.gt_labels), dtype=torch.long, device=self.device).reshape(-1)
            if box_weights is None:
                targets.append(assign_targets(self.anchors, boxes, labels))
            else:
                targets.append(assign_weighted_targets(self.anchors, boxes, labels, torch.as_tensor(
                    box_weights[k], dtype=torch.float32, device=self.device)))
        stacked = [torch.stack(column) for column in zip(*targets, strict=True)]
        weights = stacked[2] if box_weights is not None else None
        losses = detection_loss(logits, residuals, stacked[0], stacked[1], total=total, anchor_weights=weights)
        if reconstruction_weight > 0:
            losses["reconstruction"] = self.reconstruction_loss(encoding.local, total)
            losses["loss"] = losses["loss"] + reconstruction_weight * losses["reconstruction"]
        return losses

    def reconstruction_loss(self, local: torch.Tensor,
                            total: Callable[[torch.Tensor], torch.Tensor] | None = None) -> torch.Tensor:
        """Mean squared error between ``compressor.decoder(compressor.encoder(x))`` and ``x`` over maps ``local``
        (n, C, H, W), every element weighted alike (without it the compressor is never asked to reconstruct).

        ``x`` is detached, as input and as target, so the term trains the compressor alone: with gradient
        into ``x``, the cheapest way to lower it is to make the maps themselves smaller or simpler (the MSE
        scales with them), trading detection features for compressibility; the detection loss alone shapes
        the maps, and the compressor learns to reproduce them. (In training mode this second pass moves the
        compressor's batch-norm statistics once more per step, on the same maps.) With ``total``, the summed
        error divided by ``total`` of the number of elements (:meth:`loss_from_encoding`)."""
        if self.compressor is None:
            raise ValueError(f"a {self.fusion_name!r} detector of preset {self.config.name!r} has no channel "
                             "compressor to reconstruct with")
        target = local.detach()
        if total is None:
            return torch.nn.functional.mse_loss(self.compressor(target), target)
        return torch.nn.functional.mse_loss(self.compressor(target), target, reduction="sum") / total(
            torch.tensor(target.numel(), device=target.device))

    @torch.no_grad()
    def calibrate_batchnorm(self, batches: Sequence[Sequence[Sample]]) -> None:
        """Re-estimate every batch-norm layer's running statistics as the plain average over ``batches``
        (with momentum 0.01 they take thousands of steps to settle), then return to eval mode."""
        norms = [m for m in self.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
        momenta = [m.momentum for m in norms]
        for m in norms:
            m.reset_running_stats()
            m.momentum = None  # cumulative average
        self.train()
        try:
            for batch in batches:
                self.loss(batch)
        finally:
            for m, momentum in zip(norms, momenta, strict=True):
                m.momentum = momentum
            self.eval()

    # ------------------------------------------------------------------ checkpoints (perception.models.checkpoint)
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def describe(self) -> dict:
        """What a checkpoint records of this detector besides its weights."""
        return checkpoint_header(self.config, self.fusion_name, self.fusion_options)

    def save(self, path: str | Path, **extra) -> None:
        """Write weights, preset and fusion name to ``path`` atomically (temp file, then rename)."""
        write_checkpoint(path, {**self.describe(), "state_dict": self.state_dict(), "extra": extra})

    @classmethod
    def from_pretrained(cls, name: str, device: str | None = None) -> CooperativeDetector:
        """A shipped detector by name (``perception.pretrained_names()`` lists them, e.g. ``"lite-sada"``),
        its checksum verified, in eval mode."""
        return cls.load(pretrained_path(name), device=device).eval()

    @classmethod
    def load(cls, path: str | Path, device: str | None = None) -> CooperativeDetector:
        """A detector rebuilt from a checkpoint's preset and fusion name, with its weights."""
        checkpoint = read_checkpoint(path)
        try:
            detector = cls(checkpoint_config(checkpoint, path), checkpoint["fusion"], device=device,
                           **checkpoint.get("fusion_options", {}))
        except (TypeError, ValueError) as error:  # an unknown fusion name, options the model does not take
            raise ValueError(f"{path}: not a valid detector checkpoint for this project: {error}") from error
        load_state(detector, checkpoint, path)
        return detector

    def load_weights(self, path: str | Path) -> dict:
        """Load a checkpoint into this detector; fails, naming the part, if it was saved for another preset
        or fusion model. Returns the checkpoint's ``extra`` entries."""
        checkpoint = read_checkpoint(path)
        check_compatible(checkpoint, self.config, self.fusion_name, self.fusion_options, path)
        load_state(self, checkpoint, path)
        return checkpoint.get("extra", {})

