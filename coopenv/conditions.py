"""Channel conditions, as the field evaluates robustness (V2X-ViT): localisation noise, latency and loss.

- **Localisation noise.** Each sender's reported pose carries an error of ``pose_noise = (metres, degrees)``
  standard deviation per axis (x, y) and of yaw, drawn per sender and frame, independently across senders
  (OpenCOOD reseeds its generator on every call, which gives every partner the same offset; not so here).
  The error belongs to what the sender reports, so every receiver of one sender in one frame sees the same
  one, and the receiver fuses with the reported pose.
- **Latency**: a uniform jitter of ``jitter_ms``, plus (``transmission``) the payload's bits over the link rate,
  plus ``compute_ms`` of processing. How stale that makes the data (``staleness``):
  ``"whole-frames"`` is V2X-ViT's ``time_delay_calculation``, which floors the delay to whole frames of
  ``frame_ms`` (``delay // 100`` at 10 Hz) and serves the data of that many frames before; ``"at-least"`` serves
  the latest frame captured at least the delay before the receiver's frame (one frame more than the floor
  whenever the delay is not a whole number of frames). Either way the data come with the pose the sender
  reported for their frame. A partner's data can be at most ``history`` frames old (older frames are not kept).
- **Loss**: each message is lost with a probability that grows with the link's distance, a logistic packet
  reception curve ``1 / (1 + exp((d - d50) / width))`` (the shape of measured DSRC / C-V2X reception-versus-
  distance curves; the parameters of ``harsh`` are ours, a dense urban setting, not a fit to measurements).
  A lost message still took its airtime: its bytes count against the budget.

Presets (:data:`PRESETS`):

- ``"ideal"``: exact poses, no latency, no loss.
- ``"v2x-vit"`` (the default): V2X-ViT's published noisy test (its "sim" mode with ``async_overhead`` 100 ms):
  0.2 m / 0.2 deg, every partner's data exactly one frame (100 ms) old, no loss.
- ``"v2x-vit-real"``: V2X-ViT's "real" mode, floored as it floors it: 0.2 m / 0.2 deg, U(0, 100) ms + its fixed
  transmission term (1.06 / 27 * 1000 = 39.3 ms, whatever is sent) + 10 ms, in whole frames (0 frames old with
  probability 0.49, else 1), no loss.
- ``"at-least-delay"``: U(0, 100) ms + the payload's bits over the link rate + 10 ms, the data of the latest
  frame captured at least that long before (1 or 2 frames old), 0.2 m / 0.2 deg, no loss.
- ``"harsh"``: 0.5 m / 0.5 deg, the delay of ``"at-least-delay"``, and loss.

Every draw is a pure function of the episode seed, the frame index and the vehicles' positions in the frame, so
cached and live runs, and replays, agree.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from perception.utils.geometry import pose_matrix
from perception.utils.validation import flag, integer, non_negative_number, real_number

__all__ = ["Latency", "Loss", "Conditions", "PRESETS", "STALENESS", "make_conditions", "FrameDraws"]

STALENESS = ("at-least", "whole-frames")

_SEED = 0x5EED_C0DE  # keeps the conditions' draws apart from the detector's and the traffic's


def _pair(name: str, value) -> tuple[float, float]:
    """``value``, two finite real numbers (not strings or bools), as a pair of floats."""
    try:
        if isinstance(value, str | bytes):
            raise TypeError
        items = list(value)
    except TypeError:
        items = None
    if items is None or len(items) != 2:
        raise ValueError(f"{name} must be a pair of numbers, got {value!r}")
    a, b = (real_number(v, f"{name}[{k}]") for k, v in enumerate(items))
    return a, b


@dataclass(frozen=True)
class Latency:
    """Uniform jitter in ``jitter_ms`` (low, high), plus the payload's bits over the link rate (``transmission``),
    plus ``compute_ms``; ``staleness`` (one of :data:`STALENESS`) says which frame's data that delay serves,
    ``frame_ms`` the frame the ``"whole-frames"`` rule counts in."""

    jitter_ms: tuple[float, float] = (0.0, 100.0)
    compute_ms: float = 10.0
    transmission: bool = True
    staleness: str = "at-least"
    frame_ms: float = 100.0

    def __post_init__(self):
        low, high = _pair("latency jitter_ms", self.jitter_ms)
        if not 0 <= low <= high:
            raise ValueError(f"latency jitter_ms must satisfy 0 <= low <= high, got {self.jitter_ms!r}")
        object.__setattr__(self, "jitter_ms", (low, high))
        object.__setattr__(self, "compute_ms", non_negative_number(self.compute_ms, "latency compute_ms"))
        object.__setattr__(self, "transmission", flag(self.transmission, "latency transmission"))
        if self.staleness not in STALENESS:
            raise ValueError(f"latency staleness must be one of {STALENESS}, got {self.staleness!r}")
        if non_negative_number(self.frame_ms, "latency frame_ms") == 0:
            raise ValueError("latency frame_ms must be positive, got 0")
        object.__setattr__(self, "frame_ms", float(self.frame_ms))

    def stale_ms(self, latency_ms: float) -> float:
        """How much earlier than the receiver's frame the data of a message ``latency_ms`` late were captured, at
        least: the delay itself (``"at-least"``) or the delay floored to whole frames (``"whole-frames"``)."""
        if self.staleness == "at-least":
            return float(latency_ms)
        return float(np.floor(latency_ms / self.frame_ms + 1e-9)) * self.frame_ms


@dataclass(frozen=True)
class Loss:
    """Message loss ``1 - 1 / (1 + exp((distance - d50) / width))``: half the messages are lost at ``d50`` m."""

    d50: float = 60.0
    width: float = 10.0

    def __post_init__(self):
        object.__setattr__(self, "d50", non_negative_number(self.d50, "loss d50"))
        width = non_negative_number(self.width, "loss width")
        if width == 0:
            raise ValueError("loss width must be positive, got 0")
        object.__setattr__(self, "width", width)

    def probability(self, distance: np.ndarray) -> np.ndarray:
        return 1.0 - 1.0 / (1.0 + np.exp((np.asarray(distance, float) - self.d50) / self.width))


@dataclass(frozen=True)
class Conditions:
    """Localisation noise (std metres per axis, std degrees of yaw), latency (None: none) and loss (None)."""

    name: str = "custom"
    pose_noise: tuple[float, float] = (0.0, 0.0)
    latency: Latency | None = None
    loss: Loss | None = None
    history: int = 20

    def __post_init__(self):
        metres, degrees = _pair("pose_noise", self.pose_noise)
        if metres < 0 or degrees < 0:
            raise ValueError(f"pose_noise must be (metres, degrees) >= 0, got {self.pose_noise!r}")
        object.__setattr__(self, "pose_noise", (metres, degrees))
        for name, value, kind in (("latency", self.latency, Latency), ("loss", self.loss, Loss)):
            if value is not None and not isinstance(value, kind):
                raise ValueError(f"{name} must be a coopenv.conditions.{kind.__name__} or None, got {value!r}")
        object.__setattr__(self, "history", integer(self.history, "history (frames)", 1))

    @property
    def ideal(self) -> bool:
        """Exact poses, no latency, no loss: what a receiver is served is the partner's current frame. The
        channel then skips :meth:`latency_ms`, :meth:`lost` and the reported poses; a subclass that changes
        what a message meets through them says False here."""
        return self.pose_noise == (0.0, 0.0) and self.latency is None and self.loss is None

    def draw(self, episode_seed: int, frame_index: int, n: int) -> FrameDraws:
        """The frame's draws for its ``n`` vehicles (each as a sender, and each link receiver x sender),
        read-only: the environment keeps them with the frame, for the steps that ask about it again (late
        deliveries, infos, revisits of a pre-rolled episode)."""
        rng = np.random.default_rng([_SEED, int(episode_seed) % 2 ** 63, int(frame_index)])
        metres, degrees = self.pose_noise
        errors = rng.standard_normal((n, 3)) * np.array([metres, metres, degrees]) + 0.0  # no -0.0
        jitter = rng.uniform(*self.latency.jitter_ms, (n, n)) if self.latency is not None else np.zeros((n, n))
        luck = rng.uniform(size=(n, n))
        for array in (errors, jitter, luck):
            array.flags.writeable = False
        return FrameDraws(errors, jitter, luck)

    def latency_ms(self, jitter: np.ndarray, payload_bytes: np.ndarray, link_rate: float) -> np.ndarray:
        """Latency of messages of ``payload_bytes`` with their ``jitter`` draws, at ``link_rate`` bits/s."""
        if self.latency is None:
            return np.zeros(np.shape(payload_bytes))
        airtime = np.asarray(payload_bytes, float) * 8.0 / link_rate * 1000.0
        if not self.latency.transmission:
            airtime = np.zeros_like(airtime)
        return jitter + airtime + self.latency.compute_ms

    def stale_ms(self, latency_ms: float) -> float:
        """How long before the receiver's frame the data of a message ``latency_ms`` late were captured, at
        least (:meth:`Latency.stale_ms`; without a latency model, at least the latency itself, which is 0 unless a
        subclass's :meth:`latency_ms` says otherwise)."""
        return float(latency_ms) if self.latency is None else self.latency.stale_ms(latency_ms)

    def lost(self, luck: np.ndarray, distance: np.ndarray) -> np.ndarray:
        """Which messages are lost, from their ``luck`` draws and link distances."""
        if self.loss is None:
            return np.zeros(np.shape(distance), dtype=bool)
        return luck < self.loss.probability(distance)


@dataclass(frozen=True)
class FrameDraws:
    """One frame's draws: ``pose_errors`` (n, 3) of each sender's report (dx m, dy m, dyaw deg), and per link
    (receiver, sender) the latency ``jitter`` (ms) and the ``luck`` (uniform) that decides a loss."""

    pose_errors: np.ndarray
    jitter: np.ndarray
    luck: np.ndarray

    def reported_poses(self, poses: np.ndarray) -> np.ndarray:
        """(n, 4, 4) the poses the senders report, read-only: each true pose (n, 4, 4) with its error, in its
        own frame (x, y forward / left), all at once."""
        dx, dy, dyaw = self.pose_errors.T
        zero = np.zeros_like(dx)
        reported = np.asarray(poses, dtype=np.float64) @ pose_matrix(dx, dy, zero, zero, zero, np.radians(dyaw))
        reported.flags.writeable = False
        return reported


# V2X-ViT's test settings (its hypes: async_overhead 100 ms, backbone_delay 10 ms; xyz_std 0.2, ryp_std 0.2). Its
# "real" mode's transmission term is data_size / transmission_speed * 1000 = 1.06 / 27 * 1000 ms whatever is sent.
V2X_VIT_TRANSMISSION_MS = 1.06 / 27 * 1000
PRESETS = {
    "ideal": Conditions("ideal"),
    "v2x-vit": Conditions("v2x-vit", (0.2, 0.2), Latency((100.0, 100.0), 0.0, transmission=False,
                                                         staleness="whole-frames")),
    "v2x-vit-real": Conditions("v2x-vit-real", (0.2, 0.2), Latency((0.0, 100.0), 10.0 + V2X_VIT_TRANSMISSION_MS,
                                                                   transmission=False, staleness="whole-frames")),
    "at-least-delay": Conditions("at-least-delay", (0.2, 0.2), Latency()),
    "harsh": Conditions("harsh", (0.5, 0.5), Latency(), Loss()),
}

def make_conditions(conditions: str | Conditions = "v2x-vit", pose_noise=None, latency=None,
                    loss=None) -> Conditions:
    """A preset by name (or a :class:`Conditions`), with any knob overridden (None keeps the preset's):
    ``pose_noise=(metres, degrees)``, ``latency=`` a :class:`Latency`, True (the default model) or False
    (none), ``loss=`` a :class:`Loss`, True or False."""
    if isinstance(conditions, str):
        if conditions not in PRESETS:
            raise ValueError(f"conditions must be one of {sorted(PRESETS)} or a Conditions, got {conditions!r}")
        conditions = PRESETS[conditions]
    elif not isinstance(conditions, Conditions):
        raise ValueError(f"conditions must be one of {sorted(PRESETS)} or a Conditions, got {conditions!r}")
    changes = {}
    if pose_noise is not None:
        changes["pose_noise"] = pose_noise
    if latency is not None:
        changes["latency"] = _model("latency", latency, Latency)
    if loss is not None:
        changes["loss"] = _model("loss", loss, Loss)
    return replace(conditions, name="custom", **changes) if changes else conditions


def _model(name: str, value, kind: type):
    if value is False:
        return None
    if value is True:
        return kind()
    if isinstance(value, kind):
        return value
    raise ValueError(f"{name} must be a coopenv.conditions.{kind.__name__}, True or False, got {value!r}")
