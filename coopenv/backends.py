"""The detectors the environment runs, behind one small interface.

``prepare(frame, key)`` does the once-per-frame work -- every vehicle encoded in its own frame and its own
detections decoded -- and ``detect(state, requests)`` fuses for a batch of receivers. ``payload`` sizes the
messages. :class:`LearnedBackend` wraps a :class:`~perception.models.detector.CooperativeDetector` (a shipped name,
a checkpoint path or an instance); :class:`OracleBackend` is the visibility detector of :mod:`coopenv.oracle`.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from coopenv.comm import PayloadSizes
from coopenv.oracle import OracleDetector
from perception.datasets.scene import Frame
from perception.models.alignment import fit_correction
from perception.models.config import DetectorConfig, load_preset
from perception.models.detector import CooperativeDetector
from perception.models.head import Detections
from perception.models.merging import BY_SCORE, LateMerge, in_view
from perception.models.motion import extrapolate_features, flow_steps, move_object_cells
from perception.models.orientation import to_map_frame
from perception.models.resolve import resolve_detector
from perception.models.structures import Encoding, Request
from perception.utils.geometry import invert_trusted, relative, transform_boxes

__all__ = ["Backend", "Delivery", "Previous", "OracleBackend", "LearnedBackend", "make_backend", "DEFAULT_DETECTOR",
           "DEFAULT_PRESET"]

# The environment's default detector: the shipped S-AdaFusion with the ego gate on the default world's 89.6 m
# square (perception/weights/), fine-tuned under the default channel's latency and localisation error; where a
# late, misplaced partner map disagrees with the receiver's own, the gate keeps the receiver's
# (docs/training.md, "The environment's detector").
DEFAULT_DETECTOR = "lite-wide-sada-gate"
# Its preset, whose range is the default world's (what a vehicle detects and is scored on); the oracle's too.
DEFAULT_PRESET = "lite-wide"


@dataclass(frozen=True)
class Previous:
    """What a map's feature flow is computed from: the sender's ``state`` of the frame before the capture, its
    index there, ``now_from_before`` (4, 4): the sender's own motion between the two frames (its odometry, exact),
    and ``interval_ms`` between them."""

    state: object
    sender: int
    now_from_before: np.ndarray
    interval_ms: float


@dataclass(frozen=True)
class Delivery:
    """A partner's message as a receiver gets it under channel conditions: its ``kind`` ("boxes", "sparse",
    "full"), the per-frame ``state`` of the frame it was captured in (older than the receiver's under latency),
    the sender's index in that frame, the pose it reported with it (with its localisation error), for a
    sparse map the fraction of the cells it carries, ``age_ms``: how long before the receiver's frame the
    data were captured, and for boxes sent with their tracks' ``velocities`` (K, 2) (m/s, in the sender's frame
    of the capture; None: sent without), what lets the receiver move them to its own time (:meth:`moved`);
    ``previous``: for a map sent with its feature flow, the sender's frame before the capture."""

    kind: str
    state: object
    sender: int
    pose: np.ndarray
    fraction: float | None = None
    age_ms: float = 0.0
    velocities: np.ndarray | None = None
    previous: Previous | None = None

    @property
    def movable(self) -> bool:
        """Late and sent with velocities: what the receiver can move to its own time."""
        return self.velocities is not None and self.age_ms != 0

    def moved(self, detections: Detections) -> Detections:
        """The sender's ``detections`` (its boxes of the capture, in its frame), each moved by its velocity times
        the data's age: where the objects are at the receiver's time if they kept their speed (DAIR-V2X's
        time-compensated late fusion). As they are unless :attr:`movable`."""
        if not self.movable or not len(detections):
            return detections
        boxes = np.array(detections.boxes, dtype=np.float64)
        boxes[:, :2] += np.asarray(self.velocities, np.float64) * (self.age_ms / 1000.0)
        return Detections(boxes.astype(detections.boxes.dtype), detections.scores, detections.labels)


class Backend:
    """What the environment needs of a detector."""

    name: str
    payload: PayloadSizes
    extent: tuple[float, float, float, float]  # x_min, y_min, x_max, y_max of a vehicle's detection range
    # Whether each receiver's detections are the same whoever else is in the batch (the environment's fusion
    # memo then keeps them per receiver; otherwise per batch).
    batch_invariant: bool = False
    # Whether it moves a late map's object cells by the velocities sent with it (Delivery.velocities).
    moves_map_objects: bool = False
    # Whether it extrapolates a late map by the feature flow sent with it (Delivery.previous).
    extrapolates_maps: bool = False

    def prepare(self, frame: Frame, key: int) -> tuple[object, list[Detections]]:
        """Per-frame state and every vehicle's own detections (in its own frame)."""
        raise NotImplementedError

    def detect(self, state: object, requests: Sequence[Request], merge: LateMerge = BY_SCORE) -> list[Detections]:
        """Detections of each request, in its receiver's frame, partners' boxes merged as ``merge`` says (own
        first, aligned onto the receiver's detections)."""
        raise NotImplementedError

    def detect_delivered(self, state: object, receivers: Sequence[int], deliveries: Sequence[Sequence[Delivery]],
                         merge: LateMerge = BY_SCORE) -> list[Detections]:
        """Detections of each receiver of ``state``'s frame (exact own pose and data) fused with what was
        delivered to it, each delivery from its own frame and at its reported pose (``merge`` as in
        :meth:`detect`)."""
        raise NotImplementedError


def _extent(config: DetectorConfig) -> tuple[float, float, float, float]:
    x0, y0, _, x1, y1, _ = config.point_range
    return x0, y0, x1, y1


class OracleBackend(Backend):
    """The visibility detector, with messages sized as ``preset``'s learned detectors that fuse one map at the
    backbone's resolution (S-AdaFusion, the default, and the pooling models) would send them: the shrunk map
    through the channel compressor, on the preset's output grid. Others send other sizes (stage maps, a coarser
    grid: :attr:`~perception.models.detector.CooperativeDetector.values_per_cell`)."""

    name = "oracle"
    batch_invariant = True  # each receiver on its own
    moves_map_objects = extrapolates_maps = True

    def __init__(self, preset: str = DEFAULT_PRESET, bytes_per_value: int = 2, seed: int = 0, **oracle_options):
        config = load_preset(preset)
        rows, cols = config.feature_size
        channels = config.shrink_channels // max(config.compression_ratio, 1)
        self.payload = PayloadSizes(rows * cols, channels, bytes_per_value)
        self.extent = _extent(config)
        x0, y0, x1, y1 = self.extent
        self.oracle = OracleDetector(self.extent, (x1 - x0) * (y1 - y0) / (rows * cols), seed=seed, **oracle_options)

    def prepare(self, frame: Frame, key: int):
        state = self.oracle.prepare(frame, key)
        return state, self.oracle.ego_detections(state)

    def detect(self, state, requests: Sequence[Request], merge: LateMerge = BY_SCORE) -> list[Detections]:
        return self.oracle.detect(state, requests, merge)

    def detect_delivered(self, state, receivers, deliveries, merge: LateMerge = BY_SCORE) -> list[Detections]:
        return self.oracle.detect_delivered(state, receivers, deliveries, merge)


class LearnedBackend(Backend):
    """A learned cooperative detector; messages are its transmitted maps (after the channel compressor). A late
    map sent with its boxes' velocities has its objects' cells moved to the receiver's time
    (:mod:`perception.models.motion`), except for models that fuse every backbone stage.

    A sender's map as receivers decode it depends on nothing but the sender's frame, so the backend keeps the
    last ``decoded_maps`` of them (least recently used out): a map that reaches several receivers, or again a
    frame later under latency, is decoded once."""

    def __init__(self, detector: CooperativeDetector, bytes_per_value: int = 2, decoded_maps: int = 64):
        self.detector = detector.eval()
        self.name = f"{detector.config.name}-{detector.fusion_name}"
        rows, cols = detector.feature_size
        self.payload = PayloadSizes(rows * cols, detector.values_per_cell, bytes_per_value)
        self.extent = _extent(detector.config)
        self._decoded: OrderedDict[tuple[int, int], tuple[_Stored, torch.Tensor]] = OrderedDict()
        # Maps of one fused stage can be moved or extrapolated (early fusion sends clouds, late fusion boxes).
        self.moves_map_objects = not detector.fuses_stages
        self.extrapolates_maps = detector.intermediate and not detector.fuses_stages
        self._decoded_capacity = decoded_maps

    @property
    def batch_invariant(self) -> bool:
        """On the CPU a receiver's fused detections do not depend on the other receivers of the batch
        (tests/coopenv/test_memo.py checks it); GPU kernels may pick other algorithms for other batch sizes."""
        parameter = next(self.detector.parameters(), None)
        return parameter is None or parameter.device.type == "cpu"

    @torch.no_grad()
    def prepare(self, frame: Frame, key: int):
        """Encode every vehicle once; keep its map in float16 (a frame's state may be cached for a whole
        episode) and what it detects alone."""
        cavs = list(frame.cavs.values())
        encoding = self.detector.encode([c.points for c in cavs], np.stack([c.pose for c in cavs]).reshape(-1, 4, 4))
        state = _Stored(
            clouds=encoding.clouds if self.detector.fusion_name == "early" else [],
            poses=encoding.poses, local=None if encoding.local is None else encoding.local.half(),
            stages=None if encoding.stages is None else [s.half() for s in encoding.stages],
            confidence=encoding.confidence.half(), speeds=np.array([c.speed for c in cavs]),
            map_frames=encoding.map_frames)
        state.ego_detections = list(encoding.ego_detections)
        return state, state.ego_detections

    @torch.no_grad()
    def detect(self, state, requests: Sequence[Request], merge: LateMerge = BY_SCORE) -> list[Detections]:
        return self.detector.detect_batch(self._encoding(state, requests), requests,
                                          speeds=state.speeds if self.detector.intermediate else None, merge=merge)

    @torch.no_grad()
    def detect_delivered(self, state, receivers, deliveries, merge: LateMerge = BY_SCORE) -> list[Detections]:
        """Each delivery becomes one more vehicle (its data from the frame it was captured in, at its reported
        pose), which its receiver asks for; of the frame's own vehicles only the receivers take part. A message
        that reached several receivers is one vehicle of the batch. The vehicles whose maps are asked for come
        first (after the receivers), so that the maps the batch holds stop where the boxes-only ones begin."""
        receivers = list(receivers)
        if merge.aligns:  # maps that carry their sender's boxes: the pose corrected per receiver
            deliveries = [[self._pose_aligned(state, r, d, merge.alignment_prior)
                           if d.kind != "boxes" and d.velocities is not None else d for d in got]
                          for r, got in zip(receivers, deliveries, strict=True)]
        # A message is its frame's state, sender and reported pose; each one once, in arrival order.
        keyed = [[((id(d.state), d.sender, d.pose.tobytes()), d) for d in got] for got in deliveries]
        messages = {}
        for row in keyed:
            for key, d in row:
                messages.setdefault(key, d)
        with_maps = {key for row in keyed for key, d in row if d.kind != "boxes"}
        order = [key for key in messages if key in with_maps] + [key for key in messages if key not in with_maps]
        vehicle = {key: len(receivers) + v for v, key in enumerate(order)}
        parts = [(state, receivers, state.poses[receivers])] + [
            (messages[key].state, [messages[key].sender], messages[key].pose[None]) for key in order]
        batch = _Stored.combine(parts)
        for key in order:  # maps with a flow young enough for it: extrapolated by it
            d = messages[key]
            steps = None if d.previous is None or d.kind == "boxes" or d.age_ms == 0 else \
                flow_steps(d.age_ms, d.previous.interval_ms)
            if steps is not None:
                batch.flows[vehicle[key]] = (d.previous, steps)
        for key in order:  # the other data sent with velocities, moved to the receivers' time
            d, v = messages[key], vehicle[key]
            if not d.movable or v in batch.flows:
                continue
            if d.kind == "boxes":
                batch.ego_detections[v] = d.moved(batch.ego_detections[v])
            else:  # a map: its objects' cells move with them
                then, k = batch.origin(v)
                frame = None if then.map_frames is None else then.map_frames[k]
                rotation = np.eye(2) if frame is None else frame[:2, :2]
                boxes = to_map_frame(np.asarray(then.ego_detections[k].boxes, np.float64).reshape(-1, 7), frame)
                batch.motions[v] = (boxes, np.asarray(d.velocities) @ rotation.T * (d.age_ms / 1000.0))
        requests = []
        for receiver, row in enumerate(keyed):
            partners, fractions = {}, {}
            for key, d in row:
                v = vehicle[key]
                partners[v] = d.kind
                if d.fraction is not None:
                    fractions[v] = d.fraction
            requests.append(Request(receiver, partners, fractions=fractions))
        return self.detect(batch, requests, merge)

    def _pose_aligned(self, state: _Stored, receiver: int, delivery: Delivery, prior: tuple[float, float]) -> Delivery:
        """A map ``delivery`` that carries its sender's boxes, its reported pose corrected by moving those boxes
        (to the receiver's time) onto the receiver's own detections, as the late merge aligns boxes
        (:mod:`perception.models.alignment`)."""
        world_from_receiver = state.poses[receiver]
        receiver_from_sender = relative(world_from_receiver, delivery.pose)
        theirs = delivery.moved(delivery.state.ego_detections[delivery.sender])
        placed = in_view(self.detector.config, Detections(transform_boxes(theirs.boxes, receiver_from_sender),
                                                          theirs.scores, theirs.labels))
        correction = fit_correction(state.ego_detections[receiver], placed, receiver_from_sender[:2, 3], prior)
        if np.array_equal(correction, np.eye(4)):
            return delivery
        return replace(delivery, pose=world_from_receiver @ correction @ receiver_from_sender)

    def _encoding(self, state: _Stored, requests: Sequence[Request]) -> Encoding:
        """The detector's encoding back from the stored state, with the maps fusion reads: the receivers' own
        (``local``) and, as a receiver decodes it, the map of every vehicle asked for one (``received``: the
        channel compressor's output decoded; ``sent`` is left out, as fusion reads only what arrives). Rows past
        the last vehicle a request reads are left out."""
        encoding = Encoding(state.clouds, state.poses, ego_detections=state.ego_detections, map_frames=state.map_frames)
        encoding.confidence = state.confidence.float()
        senders = sorted({p for r in requests for p, kind in r.partners.items() if kind in ("full", "sparse")})
        if not senders:
            return encoding
        if state.stages is not None:  # stage-fusing models send their stage maps uncompressed
            encoding.stages = [s.float() for s in state.stages]
            return encoding
        receivers = {r.receiver for r in requests}
        rows = max(senders + sorted(receivers)) + 1
        decoded = {k: self._received(*state.origin(k)) for k in senders}
        for k, (boxes, shifts) in state.motions.items():
            if k in decoded:
                decoded[k] = move_object_cells(decoded[k], boxes, shifts, self.extent)
        extrapolated = {}  # a message that reached several receivers (at poses aligned per receiver) once
        for k, (previous, steps) in state.flows.items():
            if k in decoded:
                then, index = state.origin(k)
                key = (id(then), index, id(previous.state), previous.sender, steps)
                if key not in extrapolated:
                    extrapolated[key] = self._extrapolated(decoded[k], (then, index), previous, steps)
                decoded[k] = extrapolated[key]
        # Row k: vehicle k's own map (float32, converted as it is copied in), or the map decoded from it if k is
        # a sender only.
        first = next(iter(decoded.values()))
        encoding.local = first.new_empty(rows, *first.shape)
        for k in range(rows):
            if k in decoded and k not in receivers:
                encoding.local[k] = decoded[k]
            else:
                encoding.local[k] = state.own_map(k)
        # A receiver that another receiver asks for (the ideal channel fuses a frame's own vehicles) fuses its own
        # map and sends its decoded one: two tensors then; otherwise one serves both.
        encoding.received = encoding.local
        if receivers & decoded.keys():
            encoding.received = encoding.local.clone()
            for k in receivers & decoded.keys():
                encoding.received[k] = decoded[k]
        return encoding

    def _extrapolated(self, decoded: torch.Tensor, origin: tuple[_Stored, int], previous: Previous,
                      steps: float) -> torch.Tensor:
        """A sender's decoded map (of ``origin``: its frame's state and index) extrapolated ``steps`` frames by its
        feature flow: its change since the sender's previous frame, decoded alike and moved into the map's frame
        by the sender's own motion."""
        then, k = origin
        now_frame = np.eye(4) if then.map_frames is None else then.map_frames[k]
        before_frame = np.eye(4) if previous.state.map_frames is None else previous.state.map_frames[previous.sender]
        now_from_before = now_frame @ previous.now_from_before @ invert_trusted(before_frame)
        return extrapolate_features(decoded, self._received(previous.state, previous.sender), now_from_before,
                                    steps, self.extent)

    def _received(self, state: _Stored, vehicle: int) -> torch.Tensor:
        """(C, H, W) float32: ``vehicle``'s map of ``state``'s frame as a receiver decodes it, each decoded on
        its own (the same numbers whichever batch asks first) and kept for the next receivers."""
        key = (id(state), vehicle)
        held = self._decoded.get(key)
        if held is not None:
            self._decoded.move_to_end(key)
            return held[1]
        _, received = self.detector.transmit(state.local[vehicle:vehicle + 1].float())
        self._decoded[key] = (state, received[0])  # the state is held too, so that its id names it alone
        while len(self._decoded) > self._decoded_capacity:
            self._decoded.popitem(last=False)
        return received[0]


@dataclass
class _Stored:
    """A frame's encoding as the learned backend keeps it: maps in float16, clouds only for early fusion;
    ``map_frames`` its maps' frames (:mod:`perception.models.orientation`; None: sensor frames). A batch of vehicles
    drawn from several frames (:meth:`combine`) keeps where each came from (``origins``) instead of its maps."""

    clouds: list
    poses: np.ndarray
    local: torch.Tensor | None
    stages: list[torch.Tensor] | None
    confidence: torch.Tensor
    speeds: np.ndarray
    ego_detections: list[Detections] = field(default_factory=list)
    map_frames: np.ndarray | None = None
    origins: list[tuple[_Stored, int]] | None = None
    # Per vehicle of a batch whose map arrived late with its boxes' velocities: the boxes in its map frame and
    # each one's displacement since the capture (metres), which move its objects' cells (perception.models.motion).
    motions: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    # Per vehicle of a batch whose map arrived late with its feature flow: the sender's frame before the capture
    # and the data's age in frames, how far the map is extrapolated (perception.models.motion).
    flows: dict[int, tuple[Previous, float]] = field(default_factory=dict)

    def origin(self, vehicle: int) -> tuple[_Stored, int]:
        """The prepared frame's state ``vehicle`` is of, and its index there."""
        return (self, vehicle) if self.origins is None else self.origins[vehicle]

    def own_map(self, vehicle: int) -> torch.Tensor:
        """(C, H, W) float16: the vehicle's own map."""
        state, k = self.origin(vehicle)
        return state.local[k]

    @staticmethod
    def combine(parts: Sequence[tuple[_Stored, list[int], np.ndarray]]) -> _Stored:
        """One state of the vehicles ``indices`` of each part's state, at the given poses, in order; the maps
        stay where they are (``origins``), except the stage maps of stage-fusing models."""
        first = parts[0][0]
        stages = None if first.stages is None else [
            torch.cat([state.stages[level][indices] for state, indices, _ in parts])
            for level in range(len(first.stages))]
        return _Stored(
            clouds=[state.clouds[k] for state, indices, _ in parts for k in indices] if first.clouds else [],
            poses=np.concatenate([poses for _, _, poses in parts]),
            local=None, stages=stages,
            confidence=torch.cat([state.confidence[indices] for state, indices, _ in parts]),
            speeds=np.concatenate([state.speeds[indices] for state, indices, _ in parts]),
            ego_detections=[state.ego_detections[k] for state, indices, _ in parts for k in indices],
            map_frames=None if first.map_frames is None else np.concatenate(
                [state.map_frames[indices] for state, indices, _ in parts]),
            origins=[state.origin(k) for state, indices, _ in parts for k in indices])


def make_backend(detector: str | CooperativeDetector | Backend, device: str | None = None, bytes_per_value: int = 2,
                 seed: int = 0) -> Backend:
    """``"oracle"``, a shipped detector name (``perception.pretrained_names()``), a checkpoint path, a
    :class:`CooperativeDetector` or a ready :class:`Backend`."""
    if isinstance(detector, Backend):
        return detector
    if isinstance(detector, CooperativeDetector):
        return LearnedBackend(detector.to(device) if device else detector, bytes_per_value)
    if detector == "oracle":
        return OracleBackend(bytes_per_value=bytes_per_value, seed=seed)
    if not isinstance(detector, str):
        raise ValueError(f"detector must be 'oracle', a shipped name, a checkpoint path or a CooperativeDetector, "
                         f"got {type(detector).__name__}")
    return LearnedBackend(resolve_detector(detector, device=device), bytes_per_value)
