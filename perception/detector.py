"""CooperativeDetector: PointPillars with cooperative fusion.

Each vehicle's cloud is encoded once per frame, in its own frame (:meth:`CooperativeDetector.encode`).
A receiver then asks each partner for one of:

- ``"boxes"``: the partner's own detections, moved into the receiver's frame and merged by NMS (late);
- ``"full"``: its whole feature map, warped into the receiver's grid and fused (intermediate);
- ``"sparse"``: only the cells where the partner's own confidence is highest (Where2comm-style);
- ``"points"``: its raw cloud, merged with the receiver's before encoding (early).

The fusion name picks the model: ``"none"`` and ``"late"`` (single-vehicle networks; late merges partners'
boxes), ``"early"``, or any intermediate model of :mod:`perception.fusion`. Receivers are batched.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from perception.backbone import BEVBackbone, ChannelCompressor, ShrinkHeader
from perception.boxes import nms
from perception.config import DetectorConfig, load_preset
from perception.fusion import FUSION_MODELS, build_fusion, fusion_names
from perception.geometry import as_pose, relative, transform_boxes
from perception.head import AnchorGrid, AnchorHead, Detections, assign_targets, decode_detections
from perception.io import atomic_write
from perception.loss import detection_loss
from perception.pillars import PillarEncoder
from perception.structures import REQUEST_KINDS, SINGLE_VEHICLE_MODES, Encoding, Request, Sample
from perception.warp import bev_affine, warp

CHECKPOINT_FORMAT = "coopenv-detector/1"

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
        self.intermediate = fusion not in SINGLE_VEHICLE_MODES
        model_cls = FUSION_MODELS.get(fusion)
        self.fuses_stages = bool(getattr(model_cls, "fuses_stages", False))
        c = self.config

        self.encoder = PillarEncoder(c)
        self.backbone = BEVBackbone(c.pfn_channels, c.backbone)
        channels = self.backbone.out_channels
        self.shrink = None
        stride = c.backbone.out_stride
        if self.intermediate and getattr(model_cls, "uses_shrink_header", True) and c.shrink_channels:
            self.shrink = ShrinkHeader(channels, c.shrink_channels, getattr(model_cls, "shrink_kernel", 1),
                                       getattr(model_cls, "shrink_stride", 1))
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

    # ------------------------------------------------------------------ encoding, once per vehicle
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

    def _maps(self, clouds: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
        """Per cloud: the map the head or fusion takes (after the shrink header) and the stage maps."""
        stages = self.backbone.stages(self.encoder(clouds))
        if self.fuses_stages:
            return self.backbone.decode(stages), stages
        maps = self.backbone.decode(stages)
        return (self.shrink(maps) if self.shrink is not None else maps), None

    def encode(self, clouds: Sequence, poses, solo: bool = True) -> Encoding:
        """Encode every vehicle's cloud ``(N, 4)`` in its own frame; ``poses`` ``(n, 4, 4)`` world_from_sensor.
        With ``solo``, also each vehicle's own detections and confidence map."""
        poses = as_pose(poses, "poses").reshape(-1, 4, 4)
        tensors = self._clouds(clouds)
        if len(tensors) != len(poses):
            raise ValueError(f"got {len(tensors)} clouds but {len(poses)} poses")
        encoding = Encoding(tensors, poses)
        if not tensors:
            return encoding
        if self.fusion_name == "early":
            encoding.local, _ = self._maps(tensors)
        else:
            encoding.local, encoding.stages = self._maps(tensors)
        encoding.sent = encoding.received = encoding.local
        if self.compressor is not None:
            encoding.sent = self.compressor.encoder(encoding.local)
            encoding.received = self.compressor.decoder(encoding.sent)
        if solo:
            logits, residuals = self._head(self._solo_maps(encoding))
            encoding.confidence = torch.sigmoid(logits.view(len(tensors), *self.feature_size, -1)).amax(-1)
            encoding.solo = [self._in_view(decode_detections(logits[k], residuals[k], self.anchors, self.config))
                             for k in range(len(tensors))]
        return encoding

    def _solo_maps(self, encoding: Encoding) -> torch.Tensor:
        """Each vehicle's map fused with nobody else's: what it detects on its own."""
        n = len(encoding)
        if not self.intermediate:
            return encoding.local
        if self.fuses_stages:
            fused = [f(s[:, None], torch.ones(n, 1, *s.shape[2:], dtype=torch.bool, device=s.device))
                     for f, s in zip(self.stage_fusions, encoding.stages, strict=True)]
            return self.backbone.decode(fused)
        ones = torch.ones(n, 1, *encoding.local.shape[2:], dtype=torch.bool, device=self.device)
        return self.fusion(encoding.local[:, None], ones, None)

    def _head(self, maps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return AnchorHead.flatten(*self.head(maps))

    # ------------------------------------------------------------------ fusion for a batch of receivers
    def _check(self, request: Request, n: int) -> None:
        if not 0 <= request.receiver < n:
            raise ValueError(f"receiver {request.receiver} is not one of the frame's {n} vehicles")
        for partner, kind in request.partners.items():
            if kind not in REQUEST_KINDS:
                raise ValueError(f"request kind {kind!r} for partner {partner}; choose from {REQUEST_KINDS}")
            if not 0 <= partner < n or partner == request.receiver:
                raise ValueError(f"partner {partner} is not another of the frame's {n} vehicles")
            if kind in ("full", "sparse") and not self.intermediate:
                raise ValueError(f"a {self.fusion_name!r} detector cannot fuse {kind!r} feature maps; it takes "
                                 f"'boxes'{' or points' if self.fusion_name == 'early' else ''}")
            if kind == "points" and self.fusion_name != "early":
                raise ValueError(f"only an 'early' detector takes 'points', this one is {self.fusion_name!r}")
        if not 0 < request.sparse_fraction <= 1:
            raise ValueError(f"sparse_fraction must be in (0, 1], got {request.sparse_fraction}")
        slots = 1 + sum(kind in ("full", "sparse") for kind in request.partners.values())
        if slots > self.config.max_cav:
            raise ValueError(f"{slots} vehicles exceed max_cav = {self.config.max_cav}")

    def _sparse_mask(self, confidence: torch.Tensor, fraction: float) -> torch.Tensor:
        """(H, W) mask of the ``fraction`` of cells where the sender's own confidence is highest."""
        flat = confidence.flatten()
        k = max(1, int(round(fraction * flat.numel())))
        mask = torch.zeros_like(flat, dtype=torch.bool)
        mask[torch.topk(flat, k).indices] = True
        return mask.view_as(confidence)

    def _fused(self, encoding: Encoding, requests: Sequence[Request],
               speeds: np.ndarray | None = None) -> torch.Tensor:
        """(B, C, H, W) fused maps, one per request, from the receivers' own maps and the partners'
        full or sparse maps warped into each receiver's grid."""
        slots = [[(r.receiver, None)] + [(p, k) for p, k in r.partners.items() if k in ("full", "sparse")]
                 for r in requests]
        depth = max(len(s) for s in slots)
        senders = [(b, k, sender, kind) for b, s in enumerate(slots) for k, (sender, kind) in enumerate(s) if k]
        x_min, y_min, _, x_max, y_max, _ = self.config.point_range
        if senders:
            transforms = np.stack([relative(encoding.poses[requests[b].receiver], encoding.poses[sender])
                                   for b, _, sender, _ in senders])
            theta = bev_affine(transforms, (x_min, y_min, x_max, y_max))
            sender_index = torch.tensor([s for _, _, s, _ in senders], device=self.device)
            sparse = [(i, requests[b].sparse_fraction) for i, (b, _, _, kind) in enumerate(senders)
                      if kind == "sparse"]
        priors = None
        if speeds is not None:
            priors = torch.zeros(len(requests), depth, 3, device=self.device)
            for b, s in enumerate(slots):
                priors[b, :len(s), 0] = torch.as_tensor([float(speeds[v]) for v, _ in s])

        def fuse_level(own: torch.Tensor, received: torch.Tensor, fusion: nn.Module) -> torch.Tensor:
            b, (c, h, w) = len(requests), own.shape[1:]
            stack = own.new_zeros(b, depth, c, h, w)
            mask = torch.zeros(b, depth, h, w, dtype=torch.bool, device=own.device)
            receivers = torch.tensor([r.receiver for r in requests], device=own.device)
            stack[:, 0] = own[receivers]
            mask[:, 0] = True
            if senders:
                maps = received[sender_index]
                sent_mask = None
                if sparse:
                    sent_mask = torch.ones(len(senders), h, w, dtype=torch.bool, device=own.device)
                    for i, fraction in sparse:
                        cell_mask = self._sparse_mask(encoding.confidence[senders[i][2]], fraction)
                        sent_mask[i] = _resize_mask(cell_mask, (h, w))
                    maps = maps * sent_mask[:, None].to(maps.dtype)
                warped, valid = warp(maps, theta, sent_mask)
                rows = torch.tensor([b for b, _, _, _ in senders], device=own.device)
                cols = torch.tensor([k for _, k, _, _ in senders], device=own.device)
                stack[rows, cols] = warped * valid[:, None].to(warped.dtype)
                mask[rows, cols] = valid
            return fusion(stack, mask, priors)

        if senders and sparse and encoding.confidence is None:
            raise ValueError("sparse requests need an encoding made with solo=True (the partners' confidence)")
        if self.fuses_stages:
            fused = [fuse_level(s, s, f) for s, f in zip(encoding.stages, self.stage_fusions, strict=True)]
            return self.backbone.decode(fused)
        return fuse_level(encoding.local, encoding.received, self.fusion)

    # ------------------------------------------------------------------ detection
    @torch.no_grad()
    def detect_batch(self, encoding: Encoding, requests: Sequence[Request], speeds=None) -> list[Detections]:
        """Detections for every request, in each receiver's frame. Receivers are fused in one batch."""
        n = len(encoding)
        for request in requests:
            self._check(request, n)
        if not requests:
            return []
        if not encoding.solo:
            raise ValueError("detect needs an encoding made with solo=True")
        own: list[Detections]
        if self.intermediate:
            needs_fusion = [k for k, r in enumerate(requests) if any(v in ("full", "sparse")
                                                                     for v in r.partners.values())]
            own = [encoding.solo[r.receiver] for r in requests]
            if needs_fusion:
                logits, residuals = self._head(self._fused(encoding, [requests[k] for k in needs_fusion], speeds))
                for row, k in enumerate(needs_fusion):
                    own[k] = decode_detections(logits[row], residuals[row], self.anchors, self.config)
        elif self.fusion_name == "early":
            own = self._early(encoding, requests)
        else:
            own = [encoding.solo[r.receiver] for r in requests]
        return [self._in_view(self._merge_boxes(encoding, r, d)) for r, d in zip(requests, own, strict=True)]

    def _in_view(self, detections: Detections) -> Detections:
        """What a receiver reports: boxes centred inside its range and not on its own footprint (partners'
        maps and boxes show the receiver itself, which it never detects)."""
        b = detections.boxes
        keep = self.config.in_range(b)
        if self.config.own_vehicle is not None:
            ox0, oy0, ox1, oy1 = self.config.own_vehicle
            keep &= ~((b[:, 0] >= ox0) & (b[:, 0] <= ox1) & (b[:, 1] >= oy0) & (b[:, 1] <= oy1))
        if keep.all():
            return detections
        return Detections(b[keep], detections.scores[keep], detections.labels[keep])

    def detect(self, encoding: Encoding, receiver: int, partners: Mapping[int, str] | None = None,
               sparse_fraction: float = 0.1, speeds=None) -> Detections:
        """Detections of one receiver; ``partners`` maps partner index -> request kind (default: every other
        vehicle with :attr:`default_request`)."""
        if partners is None:
            kind = self.default_request
            partners = {} if kind is None else {k: kind for k in range(len(encoding)) if k != receiver}
        return self.detect_batch(encoding, [Request(receiver, dict(partners), sparse_fraction)], speeds)[0]

    def _early(self, encoding: Encoding, requests: Sequence[Request]) -> list[Detections]:
        merged = [self._merged_cloud(encoding.clouds, encoding.poses, r.receiver,
                                     [p for p, k in r.partners.items() if k == "points"]) for r in requests]
        if all(len(m) == len(encoding.clouds[r.receiver]) for m, r in zip(merged, requests, strict=True)):
            return [encoding.solo[r.receiver] for r in requests]
        maps, _ = self._maps(merged)
        logits, residuals = self._head(maps)
        return [decode_detections(logits[k], residuals[k], self.anchors, self.config) for k in range(len(merged))]

    def _merged_cloud(self, clouds: Sequence[torch.Tensor], poses: np.ndarray, receiver: int,
                      partners: Sequence[int]) -> torch.Tensor:
        """The receiver's cloud plus its partners' (each without its own vehicle's points) in its frame."""
        parts = [clouds[receiver]]
        for p in partners:
            cloud = clouds[p]
            if self.config.own_vehicle is not None:
                x0, y0, x1, y1 = self.config.own_vehicle
                own = (cloud[:, 0] >= x0) & (cloud[:, 0] <= x1) & (cloud[:, 1] >= y0) & (cloud[:, 1] <= y1)
                cloud = cloud[~own]
            transform = torch.as_tensor(relative(poses[receiver], poses[p]), dtype=torch.float32,
                                        device=cloud.device)
            moved = cloud.clone()
            moved[:, :3] = cloud[:, :3] @ transform[:3, :3].T + transform[:3, 3]
            parts.append(moved)
        return torch.cat(parts)

    def _merge_boxes(self, encoding: Encoding, request: Request, own: Detections) -> Detections:
        """Late fusion: the partners' own boxes asked for, moved into the receiver's frame (those in its view),
        merged by NMS."""
        partners = [p for p, k in request.partners.items() if k == "boxes"]
        if not partners:
            return own
        parts = [own]
        for p in partners:
            receiver_from_partner = relative(encoding.poses[request.receiver], encoding.poses[p])
            moved = transform_boxes(encoding.solo[p].boxes, receiver_from_partner)
            parts.append(self._in_view(Detections(moved, encoding.solo[p].scores, encoding.solo[p].labels)))
        boxes = np.concatenate([d.boxes for d in parts])
        scores = np.concatenate([d.scores for d in parts])
        labels = np.concatenate([d.labels for d in parts])
        keep = nms(boxes, scores, self.config.nms_threshold, labels=labels)[:self.config.max_detections]
        return Detections(boxes[keep], scores[keep], labels[keep])

    # ------------------------------------------------------------------ training
    def loss(self, samples: Sequence[Sample]) -> dict[str, torch.Tensor]:
        """Training loss of a batch: each sample's ego fused with all its partners' full maps (intermediate),
        its merged cloud (early) or its own cloud alone (none, late)."""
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
                sample_clouds = [self._merged_cloud(sample_clouds, sample_poses, 0, range(1, len(sample_clouds)))]
                sample_poses = sample_poses[:1]
            elif not self.intermediate:
                sample_clouds, sample_poses = sample_clouds[:1], sample_poses[:1]
            base = len(clouds)
            requests.append(Request(base, {base + k: "full" for k in range(1, len(sample_clouds))}))
            clouds += sample_clouds
            poses.append(sample_poses)
        encoding = self.encode(clouds, np.concatenate(poses), solo=False)
        if self.intermediate:
            maps = self._fused(encoding, requests)
        else:
            maps = encoding.local[[r.receiver for r in requests]]
        logits, residuals = self._head(maps)
        labels, deltas = zip(*(assign_targets(self.anchors, torch.as_tensor(np.asarray(s.gt_boxes, np.float32),
                                                                            device=self.device).reshape(-1, 7),
                                              torch.as_tensor(np.asarray(s.gt_labels), dtype=torch.long,
                                                              device=self.device).reshape(-1))
                               for s in samples), strict=True)
        return detection_loss(logits, residuals, torch.stack(labels), torch.stack(deltas))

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

    # ------------------------------------------------------------------ checkpoints
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def describe(self) -> dict:
        """What a checkpoint records of this detector besides its weights."""
        return {"format": CHECKPOINT_FORMAT, "config": self.config.to_dict(), "fusion": self.fusion_name,
                "fusion_options": dict(self.fusion_options)}

    def save(self, path: str | Path, **extra) -> None:
        """Write weights, preset and fusion name to ``path`` atomically (temp file, then rename)."""
        path = Path(path)
        payload = {**self.describe(), "state_dict": self.state_dict(), "extra": extra}
        atomic_write(path, lambda handle: torch.save(payload, handle))

    @classmethod
    def from_pretrained(cls, name: str, device: str | None = None) -> CooperativeDetector:
        """A shipped detector by name (``perception.pretrained_names()`` lists them, e.g. ``"lite-sada"``),
        its checksum verified."""
        from perception.pretrained import load_pretrained

        return load_pretrained(name, device=device)

    @classmethod
    def load(cls, path: str | Path, device: str | None = None) -> CooperativeDetector:
        """A detector rebuilt from a checkpoint's preset and fusion name, with its weights."""
        checkpoint = _read_checkpoint(path)
        try:
            config = DetectorConfig.from_dict(checkpoint["config"])
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from error
        detector = cls(config, checkpoint["fusion"], device=device, **checkpoint.get("fusion_options", {}))
        detector._load_state(checkpoint, path)
        return detector

    def load_weights(self, path: str | Path) -> dict:
        """Load a checkpoint into this detector; fails, naming the part, if it was saved for another preset
        or fusion model. Returns the checkpoint's ``extra`` entries."""
        checkpoint = _read_checkpoint(path)
        mismatches = _differences(checkpoint["config"], self.config.to_dict())
        if checkpoint["fusion"] != self.fusion_name:
            mismatches.insert(0, f"fusion {checkpoint['fusion']!r} vs {self.fusion_name!r}")
        if checkpoint.get("fusion_options", {}) != self.fusion_options:
            mismatches.append(f"fusion options {checkpoint.get('fusion_options')} vs {self.fusion_options}")
        if mismatches:
            raise ValueError(f"{path} was saved for preset {checkpoint['config'].get('name')!r}, fusion "
                             f"{checkpoint['fusion']!r}; this detector differs in: " + "; ".join(mismatches))
        self._load_state(checkpoint, path)
        return checkpoint.get("extra", {})

    def _load_state(self, checkpoint: dict, path) -> None:
        try:
            self.load_state_dict(checkpoint["state_dict"])
        except RuntimeError as error:
            raise ValueError(f"{path}: weights do not fit this detector: {error}") from error


def _resize_mask(mask: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """A cell mask at another resolution: a coarser cell is sent if any of its finer cells is."""
    if tuple(mask.shape) == tuple(size):
        return mask
    return F.adaptive_max_pool2d(mask[None, None].float(), size)[0, 0] > 0



def _read_checkpoint(path: str | Path) -> dict:
    """A checkpoint's contents, read without unpickling arbitrary objects."""
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as error:  # torch raises many kinds for a corrupt or foreign file
        raise ValueError(f"{path}: not a readable detector checkpoint ({error})") from error
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a coopenv detector checkpoint (format {CHECKPOINT_FORMAT!r} expected)")
    for key in ("config", "fusion", "state_dict"):
        if key not in checkpoint:
            raise ValueError(f"{path}: checkpoint lacks {key!r}")
    return checkpoint


def _differences(saved, current, prefix: str = "") -> list[str]:
    """Human-readable differences between two nested config mappings."""
    if isinstance(saved, dict) and isinstance(current, dict):
        out = []
        for key in sorted(set(saved) | set(current)):
            if key == "name":
                continue
            out += _differences(saved.get(key), current.get(key), f"{prefix}{key}.")
        return out
    if isinstance(saved, (list, tuple)) and isinstance(current, (list, tuple)) and len(saved) == len(current):
        if all(isinstance(a, dict) for a in saved):
            return [d for k, (a, b) in enumerate(zip(saved, current, strict=True))
                    for d in _differences(a, b, f"{prefix}{k}.")]
        saved, current = list(saved), list(current)
    return [] if saved == current else [f"{prefix.rstrip('.')} {saved} vs {current}"]
