"""The ``oracle`` backend: a visibility detector for fast tests and quick RL.

It finds an object when the LiDAR points a receiver holds on it reach a per-class threshold: its own,
plus those of every partner that sent its full map, plus those of partners that sent sparse maps whose
selected cells cover the object (a partner's sparse message carries, Where2comm-style, the objects that score
best on its own confidence times the receiver's request, 1 - the receiver's confidence, until their cells
fill the message; a vehicle's confidence on an object is 1 - exp(-points / 10)). Boxes are the true boxes
with seeded noise that shrinks with the points behind them; a partner's boxes (late fusion) are merged by
object, keeping the most confident detection. Each vehicle also raises a few seeded false alarms of low
score, which reach a receiver that asks for its boxes. Under channel conditions
(:meth:`OracleDetector.detect_delivered`) a partner's evidence is that of the frame its data was captured in,
placed with the pose it reported. Everything is a pure function of the frame, the requests and a frame key, so
cached and live runs agree; what a partner's message adds to a receiver's evidence is computed once per frame
and kept with it (:attr:`OracleFrame.kept`), since pre-rolled frames are visited again and again.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field

import numba
import numpy as np

from perception.datasets.scene import Frame
from perception.models.alignment import correction_from_pairs
from perception.models.head import Detections
from perception.models.merging import BY_SCORE, LateMerge
from perception.models.motion import flow_steps
from perception.models.structures import Request
from perception.utils.geometry import invert_pose, invert_trusted, transform_boxes, transform_boxes_trusted

__all__ = ["OracleDetector", "OracleFrame"]

_SERIALS = itertools.count()  # tells frames apart in the keys of what is kept of them
_SETTINGS: dict[tuple, int] = {}  # each detector setting's number in those keys (OracleDetector._signature)
_NO_PULL, _NO_WEIGHT = np.zeros((0, 3)), np.zeros(0)  # boxes that no partner's map moves
_NO_MAPS = np.zeros((0, 6))  # no map delivered: the rows _fused_boxes adds up
_NO_PULL.flags.writeable = _NO_WEIGHT.flags.writeable = _NO_MAPS.flags.writeable = False


@dataclass
class OracleFrame:
    """Per-frame evidence: every object's box in every vehicle's frame (n, M, 7), which objects each vehicle
    may report (in its range, not itself) (n, M), the points each vehicle has on each object (n, M), seeded
    noise draws, which objects each vehicle finds alone, each vehicle's false alarms, and the vehicles'
    relative transforms ``receiver_from_sender`` (n, n, 4, 4). ``kept``: what detection worked out from it
    (each partner's contribution to a receiver, by an exact key), for the next request that needs it."""

    boxes: np.ndarray
    reportable: np.ndarray
    points: np.ndarray
    classes: np.ndarray
    noise: np.ndarray  # (n, M, 4) standard normal draws: x, y, yaw, log-size
    ego_found: np.ndarray  # (n, M) bool
    false_alarms: list[Detections]
    relative: np.ndarray
    poses: np.ndarray
    ids: np.ndarray
    serial: int = field(default_factory=lambda: next(_SERIALS), compare=False)
    kept: dict = field(default_factory=dict, compare=False, repr=False)


class OracleDetector:
    """``min_points`` per class (vehicle, pedestrian) make an object detectable; the centre error is
    ``position_noise / sqrt(points)`` metres (the defaults leave a vehicle seen by 15 points often below IoU
    0.7 and one seen by 60 mostly above, so that partners' points help both finding and placing);
    ``false_alarms`` per vehicle and frame on average. ``extent``
    (x_min, y_min, x_max, y_max) is each vehicle's detection range; ``cell_area`` sizes a sparse message's
    cells as the learned detector's feature map would."""

    def __init__(self, extent: tuple[float, float, float, float], cell_area: float,
                 min_points: tuple[int, int] = (15, 8), position_noise: float = 1.5, yaw_noise: float = 0.15,
                 size_noise: float = 0.1, false_alarms: float = 0.3, seed: int = 0):
        self.extent = tuple(float(v) for v in extent)
        self.cell_area = float(cell_area)
        self.cells = (self.extent[2] - self.extent[0]) * (self.extent[3] - self.extent[1]) / self.cell_area
        self.min_points = np.asarray(min_points, dtype=np.int64)
        self.position_noise, self.yaw_noise, self.size_noise = position_noise, yaw_noise, size_noise
        self.false_alarm_rate = false_alarms
        self.seed = seed

    def prepare(self, frame: Frame, key: int) -> OracleFrame:
        """The frame's evidence; ``key`` (e.g. the frame's index in its episode, with the episode seed)
        seeds the noise."""
        cavs = list(frame.cavs.values())
        objects = frame.objects
        poses = np.stack([c.pose for c in cavs]).reshape(-1, 4, 4)
        boxes = transform_boxes(objects.boxes, invert_pose(poses)).reshape(len(cavs), len(objects), 7)
        x0, y0, x1, y1 = self.extent
        inside = (boxes[..., 0] >= x0) & (boxes[..., 0] <= x1) & (boxes[..., 1] >= y0) & (boxes[..., 1] <= y1)
        own = np.array([c.object_id if c.object_id is not None else -1 for c in cavs])[:, None] == objects.ids
        reportable = inside & ~own
        points = objects.num_points.T.astype(np.int64).reshape(len(cavs), len(objects))
        rng = np.random.default_rng([self.seed, key])
        noise = rng.standard_normal((len(cavs), len(objects), 4))
        found = reportable & (points >= self.min_points[objects.classes][None, :])
        alarms = [self._false_alarms(rng) for _ in cavs]
        relative = invert_pose(poses)[:, None] @ poses[None, :]
        return OracleFrame(boxes, reportable, points, objects.classes, noise, found, alarms, relative, poses,
                           np.asarray(objects.ids))

    def _false_alarms(self, rng: np.random.Generator) -> Detections:
        x0, y0, x1, y1 = self.extent
        count = rng.poisson(self.false_alarm_rate)
        labels = (rng.uniform(size=count) < 0.3).astype(np.int64)
        boxes = np.zeros((count, 7))
        boxes[:, 0], boxes[:, 1] = rng.uniform(x0, x1, count), rng.uniform(y0, y1, count)
        boxes[:, 2] = np.where(labels == 0, -1.0, -0.95)
        boxes[:, 3:6] = np.where(labels[:, None] == 0, [[3.9, 1.6, 1.56]], [[0.6, 0.6, 1.7]])
        boxes[:, 6] = rng.uniform(-np.pi, np.pi, count)
        return Detections(boxes, rng.uniform(0.2, 0.45, count), labels)

    def _found(self, evidence: OracleFrame, vehicle: int, points: np.ndarray, found: np.ndarray
               ) -> tuple[Detections, np.ndarray]:
        """Noisy boxes of the found objects in ``vehicle``'s frame, scored by the points behind them, and the
        objects they belong to (no partner's map pulls them: :func:`_fused_boxes` does that)."""
        index = np.flatnonzero(found)
        boxes, scores = _noisy_boxes(evidence.boxes[vehicle], evidence.noise[vehicle], index,
                                     np.asarray(points, dtype=np.int64), _NO_PULL, _NO_WEIGHT, self.position_noise,
                                     self.yaw_noise, self.size_noise)
        return Detections(boxes, scores, evidence.classes[index]), index

    def _signature(self) -> int:
        """The settings what is kept of a frame depends on (a frame may be seen by several detectors), as the
        number they were first given: a key of what is kept hashes one small int instead of every setting."""
        settings = self.extent, self.cell_area, self.cells, self.position_noise, self.yaw_noise, self.size_noise
        return _SETTINGS.setdefault(settings, len(_SETTINGS))

    def _ego(self, evidence: OracleFrame, vehicle: int) -> tuple[Detections, np.ndarray]:
        """A vehicle's own detections in its frame and their objects (-1 - k for its k-th false alarm)."""
        key = ("ego", self._signature(), vehicle)
        kept = evidence.kept.get(key)
        if kept is None:
            kept = evidence.kept[key] = _frozen(self._own(evidence, vehicle))
        return kept

    def _own(self, evidence: OracleFrame, vehicle: int) -> tuple[Detections, np.ndarray]:
        found, index = self._found(evidence, vehicle, evidence.points[vehicle], evidence.ego_found[vehicle])
        alarm = evidence.false_alarms[vehicle]
        return _concat([found, alarm]), np.concatenate([index, -1 - np.arange(len(alarm))])

    def ego_detections(self, evidence: OracleFrame) -> list[Detections]:
        """Each vehicle's own detections, in its own frame (arrays of their own, apart from what is kept, which
        this fills for the partners' boxes later)."""
        kept = [self._ego(evidence, k)[0] for k in range(len(evidence.boxes))]
        return [Detections(d.boxes.copy(), d.scores.copy(), d.labels.copy()) for d in kept]

    def _request(self, evidence: OracleFrame, receiver: int) -> np.ndarray:
        """(M,) the receiver's request on each object: 1 - its confidence, 0 outside its range (kept)."""
        key = ("request", receiver)
        kept = evidence.kept.get(key)
        if kept is None:
            request = evidence.reportable[receiver] * np.exp(-evidence.points[receiver] / 10.0)
            kept = evidence.kept[key] = _frozen(request)
        return kept

    @staticmethod
    def _sensor_from_world(evidence: OracleFrame, vehicle: int) -> np.ndarray:
        """(4, 4) the inverse of a vehicle's pose (kept)."""
        key = ("sensor_from_world", vehicle)
        kept = evidence.kept.get(key)
        if kept is None:
            kept = evidence.kept[key] = _frozen(invert_trusted(evidence.poses[vehicle]))
        return kept

    @staticmethod
    def _now(evidence: OracleFrame, then: OracleFrame) -> np.ndarray:
        """(M_then,) each object of the earlier frame ``then`` in this one, -1 if gone (kept)."""
        key = ("now", then.serial)
        kept = evidence.kept.get(key)
        if kept is None:
            kept = evidence.kept[key] = _frozen(_index_now(evidence.ids, then.ids))
        return kept

    def _sparse_cover(self, evidence: OracleFrame, sender: int, fraction: float, request: np.ndarray) -> np.ndarray:
        """(M,) objects a sender's sparse message of ``fraction`` of the cells covers: best first on its
        confidence times the receiver's ``request``, until their cells fill the message."""
        score = (1.0 - np.exp(-evidence.points[sender] / 10.0)) * request
        return _covered(evidence.boxes[sender], score, self.cell_area, max(1, round(fraction * self.cells)))

    def detect(self, evidence: OracleFrame, requests: Sequence[Request],
               merge: LateMerge = BY_SCORE) -> list[Detections]:
        """Each request's detections in its receiver's frame; a partner's box of an object the receiver found
        replaces the receiver's when more confident, or never with ``merge.own_first``."""
        signature = self._signature()
        out = []
        for request in requests:
            i = request.receiver
            points = evidence.points[i].copy()
            for partner, kind in request.partners.items():
                if kind == "full":
                    points += evidence.points[partner]
                elif kind == "sparse":
                    points += self._sparse_points(evidence, signature, i, partner, request.fraction(partner))
            found = evidence.reportable[i] & (points >= self.min_points[evidence.classes])
            fused, index = self._found(evidence, i, points, found)
            late = [self._late(evidence, signature, i, partner)  # the partners' boxes moved into the receiver's frame
                    for partner, kind in request.partners.items() if kind == "boxes"]
            out.append(_merge_by_object((fused, index), self._own_alarms(evidence, i), late, merge.own_first))
        return out

    def _own_alarms(self, evidence: OracleFrame, receiver: int) -> tuple[Detections, np.ndarray]:
        """The receiver's false alarms, with ids of their own."""
        key = ("alarms", receiver)
        kept = evidence.kept.get(key)
        if kept is None:
            alarm = evidence.false_alarms[receiver]
            kept = evidence.kept[key] = _frozen((alarm, np.full(len(alarm), -1 - 1000 * (receiver + 1))
                                                 - np.arange(len(alarm))))
        return kept

    def _sparse_points(self, evidence: OracleFrame, signature: int, receiver: int, partner: int,
                       fraction: float) -> np.ndarray:
        """(M,) the points a partner's sparse message of ``fraction`` gives the receiver (current frame)."""
        key = ("sparse", signature, receiver, partner, fraction)
        kept = evidence.kept.get(key)
        if kept is None:
            cover = self._sparse_cover(evidence, partner, fraction, self._request(evidence, receiver))
            kept = evidence.kept[key] = _frozen(evidence.points[partner] * cover)
        return kept

    def _late(self, evidence: OracleFrame, signature: int, receiver: int, partner: int
              ) -> tuple[Detections, np.ndarray]:
        """A partner's boxes moved into the receiver's frame (current frame, true poses), with their objects."""
        key = ("late", signature, receiver, partner)
        kept = evidence.kept.get(key)
        if kept is None:
            x0, y0, x1, y1 = self.extent
            theirs, objects = self._ego(evidence, partner)
            moved = transform_boxes_trusted(theirs.boxes, evidence.relative[receiver, partner])
            inside = (moved[:, 0] >= x0) & (moved[:, 0] <= x1) & (moved[:, 1] >= y0) & (moved[:, 1] <= y1)
            # Not the receiver's own vehicle, which its partners see.
            inside &= np.where(objects >= 0, evidence.reportable[receiver, np.maximum(objects, 0)], True)
            objects = np.where(objects < 0, objects - 1000 * (partner + 1), objects)
            kept = evidence.kept[key] = _frozen((Detections(moved[inside], theirs.scores[inside],
                                                            theirs.labels[inside]), objects[inside]))
        return kept


    def detect_delivered(self, evidence: OracleFrame, receivers: Sequence[int], deliveries: Sequence[Sequence],
                         merge: LateMerge = BY_SCORE) -> list[Detections]:
        """Each receiver's detections from its own evidence and what was delivered to it (each a
        :class:`coopenv.backends.Delivery`: kind, the captured frame's evidence, the sender's index there, its
        reported pose, the fraction of a sparse map). A partner's points count on the objects (by id)
        it saw when its data was captured, and pull the fused box towards where its message places them (its
        reported pose, its stale view): a box's centre and yaw move by the weighted mean of the offsets of
        every piece of evidence, the receiver's own (no offset) weighted by its points, a partner's by its
        points times the receiver's need there (1 - its own confidence), as an attentive fusion model trusts
        itself where it sees well. A partner's boxes are its stale detections moved with its reported pose, merged
        by object as in :meth:`detect` (the most confident wins; with ``merge.own_first`` the receiver's own), each
        first moved onto the receiver's boxes of the objects both found when ``merge`` aligns (the learned
        backend matches boxes by distance; here the objects are known)."""
        signature = self._signature()
        thresholds = self.min_points[evidence.classes]
        out = []
        for i, got in zip(receivers, deliveries, strict=True):
            maps, late, origins = [], [], []
            prior = merge.alignment_prior if merge.aligns else None
            for d in got:
                if d.kind in ("full", "sparse"):
                    maps.append(self._delivered(evidence, signature, i, d, prior))
                elif d.kind == "boxes":
                    detections, current, stale = self._delivered(evidence, signature, i, d)
                    # Stale detections that match no current object get ids of their own, apart from every other
                    # part's (objects of the capture odd, its false alarms even).
                    late.append((detections, np.where(current >= 0, current, -1_000_000 * (len(late) + 1) - stale)))
                    origins.append((self._sensor_from_world(evidence, i) @ d.pose)[:2, 3])
            boxes, scores, index = _fused_boxes(evidence.points[i], evidence.reportable[i], thresholds,
                                                np.concatenate(maps) if maps else _NO_MAPS, evidence.boxes[i],
                                                evidence.noise[i], self.position_noise, self.yaw_noise,
                                                self.size_noise)
            fused = Detections(boxes, scores, evidence.classes[index])
            out.append(_merge_by_object((fused, index), self._own_alarms(evidence, i), late, merge.own_first))
        return out

    def _delivered(self, evidence: OracleFrame, signature: int, receiver: int, delivery,
                   prior: tuple[float, float] | None = None) -> tuple:
        """What one delivery adds to the receiver's evidence, kept with the frame by the delivery's sender, kind,
        fraction, captured frame and reported pose. A map: the current objects it has points on, those
        points, their weights in the pull (the points times the receiver's need there) and the weighted
        offsets (x, y, yaw) of where it places them; sent with velocities (``map_compensation``), the objects the
        sender detected are first moved by their velocity x age, and with an alignment ``prior`` the map is
        placed where the sender's boxes align onto the receiver's (:meth:`_aligned_pose`). Boxes: the partner's
        detections moved into the receiver's frame and in its range, each one's current object (-1: none) and
        its id in the capture. A map's four are the columns of one (K, 6) array, so that a receiver's maps are
        added up in one compiled pass."""
        then, k = delivery.state, delivery.sender
        moving = delivery.movable
        is_map = delivery.kind in ("full", "sparse")
        flowing = is_map and delivery.previous is not None and delivery.age_ms != 0 and \
            flow_steps(delivery.age_ms, delivery.previous.interval_ms) is not None
        key = ("delivered", signature, receiver, then.serial, k, delivery.kind, delivery.fraction,
               delivery.pose.tobytes(), delivery.age_ms if moving or flowing else 0.0,
               prior if is_map and delivery.velocities is not None else None,
               delivery.previous.state.serial if flowing else None)
        kept = evidence.kept.get(key)
        if kept is not None:
            return kept
        receiver_from_sender = self._sensor_from_world(evidence, receiver) @ delivery.pose
        now = self._now(evidence, then)
        if is_map:
            sparse = delivery.kind == "sparse"
            boxes = then.boxes[k]
            if delivery.velocities is not None:  # the map carries its sender's boxes and their velocities
                detections, objects = self._ego(then, k)
                moved = delivery.moved(detections)
                if moving and not flowing:  # each object the sender detected moves as its track says
                    boxes = boxes.copy()
                    seen = objects >= 0
                    boxes[objects[seen], :2] += (moved.boxes[seen, :2] - detections.boxes[seen, :2])
                if prior is not None:
                    receiver_from_sender = self._aligned_pose(evidence, receiver, moved, objects, now,
                                                              receiver_from_sender, prior)
            if flowing:  # the map's feature flow: what the sender saw move since its frame before, moved on
                boxes = self._extrapolated(then, k, delivery.previous, delivery.age_ms)
            kept = _map_rows(boxes, then.points[k], now, receiver_from_sender, evidence.boxes[receiver],
                             self._request(evidence, receiver), sparse, self.cell_area,
                             max(1, round(delivery.fraction * self.cells)) if sparse else 0)
        else:
            detections, objects = self._ego(then, k)
            if moving:  # boxes sent with their velocities, moved to the receiver's time
                detections = delivery.moved(detections)
            moved, keep, current, stale = _moved_boxes(detections.boxes, objects, now, receiver_from_sender,
                                                       evidence.reportable[receiver], *self.extent)
            kept = (Detections(moved, detections.scores[keep], detections.labels[keep]), current, stale)
        evidence.kept[key] = kept = _frozen(kept)
        return kept

    def _extrapolated(self, then: OracleFrame, k: int, previous, age_ms: float) -> np.ndarray:
        """(M, 7) the objects of ``then`` in sender ``k``'s frame, each it had points on in both its frame before
        (``previous``: a :class:`coopenv.backends.Previous`) and this one moved on by its displacement between
        them times the data's age in frames (at most one: older maps move by velocity x age): what extrapolating
        the sender's map by its feature flow does to the evidence on it (the oracle's flow moves it exactly, where
        the learned map's first-order flow smears it)."""
        before, kb = previous.state, previous.sender
        index = self._now(then, before)
        both = (before.points[kb] > 0) & (index >= 0)
        both[both] = then.points[k][index[both]] > 0
        boxes = then.boxes[k].copy()
        if both.any():
            was = transform_boxes_trusted(before.boxes[kb][both], previous.now_from_before)
            boxes[index[both], :2] += (then.boxes[k][index[both], :2] - was[:, :2]) * (age_ms / previous.interval_ms)
        return boxes

    def _aligned_pose(self, evidence: OracleFrame, receiver: int, theirs: Detections, objects: np.ndarray,
                      now: np.ndarray, receiver_from_sender: np.ndarray, prior: tuple[float, float]) -> np.ndarray:
        """``receiver_from_sender`` corrected by the sender's boxes ``theirs`` (of the capture's ``objects``, at
        the receiver's time) of the objects the receiver also found, mapped onto the receiver's; as it is when
        they share none."""
        current = np.where(objects >= 0, now[np.maximum(objects, 0)], -1)
        placed = Detections(transform_boxes_trusted(np.asarray(theirs.boxes, np.float64), receiver_from_sender),
                            theirs.scores, theirs.labels)
        correction = _id_correction(self._ego(evidence, receiver), (placed, current), receiver_from_sender[:2, 3],
                                    prior)
        return receiver_from_sender if correction is None else correction @ receiver_from_sender


@numba.njit(cache=True, nogil=True)
def _wrap(angle):  # pragma: no cover - compiled
    """:func:`perception.utils.geometry.wrap_angle` of one angle."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


@numba.njit(cache=True, nogil=True)
def _noisy_boxes(boxes, noise, index, points, pull, weight, position_noise, yaw_noise, size_noise
                 ):  # pragma: no cover - compiled
    """(K, 7) boxes and (K,) scores of the objects ``index`` from their true ``boxes`` (M, 7), standard normal
    ``noise`` (M, 4) and ``points`` (M,): the centre, yaw and log-size errors shrink with the square root of
    the points (at least 1), the score is 1 - exp(-points / 10) clipped to [0.2, 0.99]; where ``pull`` (M, 3)
    is given, each box then moves by its object's pull (x, y, yaw) over its ``weight`` (M,). One compiled
    pass: the step's few boxes cost no numpy call each."""
    count = index.shape[0]
    out = np.empty((count, 7))
    scores = np.empty(count)
    shifted = pull.shape[0] > 0
    for r in range(count):
        m = index[r]
        support = float(max(points[m], 1))
        root = np.sqrt(support)
        for c in range(7):
            out[r, c] = boxes[m, c]
        out[r, 0] += position_noise / root * noise[m, 0]
        out[r, 1] += position_noise / root * noise[m, 1]
        out[r, 6] = _wrap(out[r, 6] + yaw_noise / root * noise[m, 2])
        scale = np.exp(size_noise / root * noise[m, 3])
        for c in range(3, 6):
            out[r, c] *= scale
        scores[r] = min(max(1.0 - np.exp(-support / 10.0), 0.2), 0.99)
        if shifted:
            w = max(weight[m], 1e-9)
            out[r, 0] += pull[m, 0] / w
            out[r, 1] += pull[m, 1] / w
            out[r, 6] = _wrap(out[r, 6] + pull[m, 2] / w)
    return out, scores


@numba.njit(cache=True, nogil=True)
def _fused_boxes(own_points, reportable, thresholds, maps, boxes, noise, position_noise, yaw_noise, size_noise
                 ):  # pragma: no cover - compiled
    """A receiver's noisy boxes, scores and objects from its own points (M,) and the rows of the maps delivered
    to it (K, 6: the current object, its points, their weight in the pull and the weighted x, y, yaw offsets),
    added up in delivery order as ``np.add.at`` would: an object is found when it is ``reportable`` and its
    points reach its class's threshold; each box then moves by its pull over its weight, the receiver's own
    points weighing in as they are."""
    count = own_points.shape[0]
    points = own_points.astype(np.float64)
    weight = points.copy()
    pull = np.zeros((count, 3))
    for r in range(maps.shape[0]):
        m = int(maps[r, 0])
        points[m] += maps[r, 1]
        weight[m] += maps[r, 2]
        for c in range(3):
            pull[m, c] += maps[r, 3 + c]
    index = np.flatnonzero(reportable & (points >= thresholds))
    out, scores = _noisy_boxes(boxes, noise, index, points.astype(np.int64), pull, weight, position_noise,
                               yaw_noise, size_noise)
    return out, scores, index


@numba.njit(cache=True, nogil=True)
def _covered(boxes, score, cell_area, cells):  # pragma: no cover - compiled
    """(M,) the objects a sparse message covers: those of positive ``score``, best first (the first of equal
    scores first), until their footprints (ceil(l w / ``cell_area``) cells each) fill ``cells``."""
    candidates = np.flatnonzero(score > 0)
    covered = np.zeros(score.shape[0], dtype=np.bool_)
    filled = 0.0
    for r in candidates[np.argsort(-score[candidates], kind="mergesort")]:
        filled += np.ceil(boxes[r, 3] * boxes[r, 4] / cell_area)
        if filled <= cells:
            covered[r] = True
    return covered


@numba.njit(cache=True, nogil=True)
def _map_rows(boxes, points, now, receiver_from_sender, truth, request_now, sparse, cell_area, cells
              ):  # pragma: no cover - compiled
    """What a sender's map captured in an earlier frame adds to a receiver's evidence, one row per object it saw
    there that is still in the current frame (``now`` >= 0): its current index, the sender's points on it (a
    sparse map: only on the objects it covers, best first on the sender's confidence times the receiver's
    ``request_now``, until their footprints fill ``cells``), their weight in the pull (points times the
    request) and the weighted offsets (x, y, yaw) of where the map places it (its box moved by
    ``receiver_from_sender``) from the truth, with :func:`perception.utils.geometry.transform_boxes_trusted`'s numbers,
    in one compiled pass."""
    count = boxes.shape[0]
    theirs = points.astype(np.float64)
    if sparse:
        score = np.zeros(count)
        for r in range(count):
            if now[r] >= 0:
                score[r] = (1.0 - np.exp(-points[r] / 10.0)) * request_now[now[r]]
        covered = _covered(boxes, score, cell_area, cells)
        for r in range(count):
            if not covered[r]:
                theirs[r] = 0.0
    rows = np.empty((count, 6))
    q = 0
    t = receiver_from_sender
    for r in range(count):
        m = now[r]
        if m < 0:
            continue
        x = t[0, 0] * boxes[r, 0] + t[0, 1] * boxes[r, 1] + t[0, 2] * boxes[r, 2] + t[0, 3]
        y = t[1, 0] * boxes[r, 0] + t[1, 1] * boxes[r, 1] + t[1, 2] * boxes[r, 2] + t[1, 3]
        c, s = np.cos(boxes[r, 6]), np.sin(boxes[r, 6])
        yaw = _wrap(np.arctan2(t[1, 0] * c + t[1, 1] * s, t[0, 0] * c + t[0, 1] * s))
        trust = theirs[r] * request_now[m]
        rows[q, 0], rows[q, 1], rows[q, 2] = m, theirs[r], trust
        rows[q, 3] = trust * (x - truth[m, 0])
        rows[q, 4] = trust * (y - truth[m, 1])
        rows[q, 5] = trust * _wrap(yaw - truth[m, 6])
        q += 1
    return rows[:q]


@numba.njit(cache=True, nogil=True)
def _moved_boxes(boxes, objects, now, receiver_from_sender, reportable, x0, y0, x1, y1
                 ):  # pragma: no cover - compiled
    """A sender's detections captured in an earlier frame, as a receiver gets them: moved by
    ``receiver_from_sender`` (:func:`perception.utils.geometry.transform_boxes_trusted`'s numbers), kept when inside
    the receiver's range and not on an object it may not report (its own vehicle); with the indices kept, each
    one's current object (-1: none, or gone) and its id in the capture (objects odd, false alarms even)."""
    count = boxes.shape[0]
    moved = np.empty((count, 7))
    keep = np.empty(count, dtype=np.int64)
    current = np.empty(count, dtype=np.int64)
    stale = np.empty(count, dtype=np.int64)
    t = receiver_from_sender
    q = 0
    for r in range(count):
        x = t[0, 0] * boxes[r, 0] + t[0, 1] * boxes[r, 1] + t[0, 2] * boxes[r, 2] + t[0, 3]
        y = t[1, 0] * boxes[r, 0] + t[1, 1] * boxes[r, 1] + t[1, 2] * boxes[r, 2] + t[1, 3]
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            continue
        m = now[objects[r]] if objects[r] >= 0 else -1
        if m >= 0 and not reportable[m]:
            continue
        c, s = np.cos(boxes[r, 6]), np.sin(boxes[r, 6])
        moved[q, 0], moved[q, 1] = x, y
        moved[q, 2] = t[2, 0] * boxes[r, 0] + t[2, 1] * boxes[r, 1] + t[2, 2] * boxes[r, 2] + t[2, 3]
        moved[q, 3], moved[q, 4], moved[q, 5] = boxes[r, 3], boxes[r, 4], boxes[r, 5]
        moved[q, 6] = _wrap(np.arctan2(t[1, 0] * c + t[1, 1] * s, t[0, 0] * c + t[0, 1] * s))
        keep[q], current[q] = r, m
        stale[q] = 2 * objects[r] + 1 if objects[r] >= 0 else -2 * objects[r]
        q += 1
    return moved[:q], keep[:q], current[:q], stale[:q]


def _index_now(ids_now: np.ndarray, ids_then: np.ndarray) -> np.ndarray:
    """(M_then,) index of each object of an earlier frame in the current one, -1 if it is gone."""
    if len(ids_now) == 0:
        return np.full(len(ids_then), -1, dtype=np.int64)
    order = np.argsort(ids_now, kind="stable")
    position = np.minimum(np.searchsorted(ids_now[order], ids_then), len(ids_now) - 1)
    return np.where(ids_now[order][position] == ids_then, order[position], -1)


def _merge_by_object(own: tuple[Detections, np.ndarray], alarms: tuple[Detections, np.ndarray],
                     late: list[tuple[Detections, np.ndarray]], own_first: bool = False) -> Detections:
    """One detection per object (the most confident among the parts, or with ``own_first`` the receiver's
    own where it has one, with the object's best score); false alarms (negative ids) as they are.
    The receiver's ``own`` detections and ``alarms`` name each object once, so without partners' boxes (``late``)
    they are kept as they are."""
    if not late and not len(alarms[0]):
        return own[0]
    parts = [own, alarms, *late]
    boxes = np.concatenate([d.boxes for d, _ in parts]).reshape(-1, 7)
    scores = np.concatenate([d.scores for d, _ in parts])
    labels = np.concatenate([d.labels for d, _ in parts]).astype(np.int64)
    if not late:
        return Detections(boxes, scores, labels)
    objects = np.concatenate([index for _, index in parts]).astype(np.int64)
    if not own_first:
        keep = _most_confident(objects, scores)
        return Detections(boxes[keep], scores[keep], labels[keep])
    # The receiver's own entry of each object it has (scores are at most 1), with the object's best score.
    keep = _most_confident(objects, scores + np.repeat([2.0, 2.0, *[0.0] * len(late)], [len(d) for d, _ in parts]))
    order = np.argsort(objects, kind="stable")
    names, starts = np.unique(objects[order], return_index=True)
    best = np.maximum.reduceat(scores[order], starts)[np.searchsorted(names, objects[keep])]
    return Detections(boxes[keep], best, labels[keep])


def _id_correction(own: tuple[Detections, np.ndarray], part: tuple[Detections, np.ndarray], origin: np.ndarray,
                   prior: tuple[float, float]) -> np.ndarray | None:
    """The correction that maps a partner's boxes ``part`` (in the receiver's frame, its reported position
    ``origin``) of the objects ``own`` also found (by id) onto ``own``'s, under the pose ``prior``
    (:func:`perception.models.alignment.correction_from_pairs`); None when they share none."""
    (mine, my_objects), (theirs, objects) = own, part
    shared, i, j = np.intersect1d(my_objects, objects, return_indices=True)
    i, j = i[shared >= 0], j[shared >= 0]
    if not len(i):
        return None
    weights = np.minimum(mine.scores[i], theirs.scores[j]).astype(np.float64)
    return correction_from_pairs(np.asarray(theirs.boxes[j, :2], np.float64), np.asarray(mine.boxes[i, :2], np.float64),
                                 weights, origin, prior)


def _aligned(own: tuple[Detections, np.ndarray], part: tuple[Detections, np.ndarray], origin: np.ndarray,
             prior: tuple[float, float]) -> tuple[Detections, np.ndarray]:
    """A partner's boxes ``part`` moved by :func:`_id_correction`; as it is when they share no object."""
    correction = _id_correction(own, part, origin, prior)
    if correction is None:
        return part
    theirs, objects = part
    moved = transform_boxes_trusted(theirs.boxes, correction).astype(theirs.boxes.dtype)
    return Detections(moved, theirs.scores, theirs.labels), objects


@numba.njit(cache=True, nogil=True)
def _most_confident(objects, scores):  # pragma: no cover - compiled
    """Indices, ascending, of the most confident entry of each object (the first of equal scores): what
    ``np.lexsort((-scores, objects))`` and taking each object's first gives."""
    order = np.argsort(-scores, kind="mergesort")
    order = order[np.argsort(objects[order], kind="mergesort")]
    first = np.ones(order.shape[0], dtype=np.bool_)
    for r in range(1, order.shape[0]):
        first[r] = objects[order[r]] != objects[order[r - 1]]
    return np.sort(order[first])


def _frozen(kept):
    """``kept`` (an array, Detections, or a tuple of them) with every array read-only: what a frame keeps is
    shared by every request after."""
    for item in kept if isinstance(kept, tuple) else (kept,):
        for array in (item.boxes, item.scores, item.labels) if isinstance(item, Detections) else (item,):
            array.flags.writeable = False
    return kept


def _concat(parts: list[Detections]) -> Detections:
    return Detections(np.concatenate([d.boxes for d in parts]).reshape(-1, 7),
                      np.concatenate([d.scores for d in parts]),
                      np.concatenate([d.labels for d in parts]).astype(np.int64))
