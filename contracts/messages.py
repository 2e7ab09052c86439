"""Typed bus messages: one frozen msgspec Struct per topic, msgpack on the wire.

Why this shape: every node decodes with the *expected* type for the key it subscribed to, so a payload
of the wrong kind (a tag mismatch), garbage bytes or a schema violation becomes ``None`` — counted and
dropped by the node runtime — and never an exception inside a node (DESIGN §3.7).

Time: every message derived from a device sample carries the sample's ``seq`` and ``device_time_us``
(integer microseconds of the device clock: exact, no float rounding between live and replay, §3.2).
``device_time_s`` is a convenience property. Wall-clock fields (``*_ns``) are for latency and liveness
only and never drive estimation, detection or control.
"""

from __future__ import annotations

from typing import Any, Generic, Literal, TypeVar

import msgspec

__all__ = [
    "MESSAGE_TYPES",
    "NO_DEVICE_TIME_US",
    "Codec",
    "Command",
    "Control",
    "DeviceEvent",
    "Estimate",
    "Event",
    "FilterState",
    "Inject",
    "LinkStatus",
    "Message",
    "Sample",
    "Setpoint",
    "SupervisorState",
    "Truth",
    "decode",
    "decode_any",
    "encode",
]

NO_DEVICE_TIME_US = -1
"""``device_time_us`` of an :class:`Event` that is not tied to a device sample."""


class _Timed(msgspec.Struct, frozen=True, kw_only=True, gc=False):
    """Base for messages stamped with device time."""

    device_time_us: int

    @property
    def device_time_s(self) -> float:
        return self.device_time_us * 1e-6


class Sample(_Timed, frozen=True, kw_only=True, gc=False, tag="sample"):
    """One device sample as decoded and converted to SI by the driver."""

    seq: int
    host_rx_ns: int
    """Host wall clock when the frame was received (latency measurement only)."""
    x1_m: float
    encoder_counts: int
    laser_range_m: float
    laser_status: int
    laser_valid: bool
    laser_seq: int
    interrupters: int
    """Bitmask: bit i set = photo-interrupter i (from the rail's start) is blocked."""
    motor_force_n: float
    flags: int
    """Device flags word (see docs/protocol.md)."""
    command_seq: int
    """Seq of the last host command the device applied."""


DeviceEventKind = Literal["hello", "end_stop_hit", "timeout_stop", "reset_done", "command_rejected"]


class DeviceEvent(_Timed, frozen=True, kw_only=True, gc=False, tag="device_event"):
    """Something the device (firmware) reported outside the sample stream."""

    kind: DeviceEventKind
    detail: str = ""
    values: dict[str, float | int | str] = {}


class LinkStatus(msgspec.Struct, frozen=True, kw_only=True, gc=False, tag="link_status"):
    """Serial link health, published by the driver about once a second."""

    frames: int
    crc_errors: int
    bad_frames: int
    resyncs: int
    seq_gaps: int
    rate_hz: float
    port: str
    connected: bool
    commands_sent: int
    commands_rejected: int
    stale_stops: int
    loop_latency_us: list[int] = []
    """Closed-loop latencies since the previous status: a sample's ``host_rx_ns`` → the COMMAND frame with
    ``source_seq`` == its seq written to the port (µs, accepted commands only; benchmarks/bench_closed_loop.py)."""
    supervisor_losses: int = 0
    """How often the supervisor's liveliness token went away while this driver ran. A supervisor that finds it
    above 0 at its start is a restart, and latches ``supervisor_restarted`` until an operator reset."""


class FilterState(msgspec.Struct, frozen=True, kw_only=True, gc=False):
    """One filter's state; ``sigma``, ``innovation``, ``test_ratio`` are per state / per measurement."""

    x1_m: float
    v1_mps: float
    x2_m: float
    v2_mps: float
    disturbance_n: float
    sigma: list[float]
    innovation: list[float]
    test_ratio: list[float]


LaserHealth = Literal["ok", "stale", "rejected", "failed", "invalid"]


class Estimate(_Timed, frozen=True, kw_only=True, gc=False, tag="estimate"):
    """The estimator's output for one sample: both filters, the fused view, the offset and coupling."""

    seq: int
    mode: Literal["sensor", "sensorless"]
    sensor: FilterState
    sensorless: FilterState
    fused: FilterState
    laser_health: LaserHealth
    offset_m: float
    """Fused x1 − x2."""
    offset_sigma_m: float
    coupling_force_n: float
    peak_force_n: float = 0.0
    """The coupling's peak force as the estimator has adapted it (0: not known, the model's applies); the
    watchdog's limits follow it down, never above the model's."""
    travel_scale: float = 1.0
    """The encoder's travel per revolution as adapted, relative to the believed platform file's."""


class Setpoint(_Timed, frozen=True, kw_only=True, gc=False, tag="setpoint"):
    """The scheduler's wish for the bottom magnet; only the supervisor turns it into a command."""

    seq: int
    velocity_mps: float
    target_m: float
    step_index: int
    phase: str
    done: bool


class Command(_Timed, frozen=True, kw_only=True, gc=False, tag="command"):
    """A motor command. Only the supervisor publishes these (DESIGN §3.4)."""

    seq: int
    """The supervisor's command counter (the driver checks it increases)."""
    source_seq: int
    """Seq of the sample this command derives from."""
    velocity_mps: float
    enable: bool


class SupervisorState(_Timed, frozen=True, kw_only=True, gc=False, tag="supervisor_state"):
    """The safety state machine's current state and why it is there."""

    seq: int
    state: str
    reason: str
    faults: dict[str, str] = {}
    """Fault causes still active (key → why): a reset is refused while any is."""
    barriers_applied: int = 0
    """Operator controls and driver link events the supervisor has acted on so far: a replay publishes the
    next sample only once its barrier is counted here (docs/replay.md)."""


EventLevel = Literal["info", "warning", "error"]


class Event(_Timed, frozen=True, kw_only=True, gc=False, tag="event"):
    """A line for the timeline's text log, from any node."""

    wall_ns: int
    source: str
    kind: str
    level: EventLevel
    text: str
    data: dict[str, str | int | float | bool] = {}


InjectKind = Literal["block_laser", "unblock_laser", "spasm", "unplug_serial", "kill"]


class Inject(msgspec.Struct, frozen=True, kw_only=True, gc=False, tag="inject"):
    """A fault-injection request from the CLI to the simulated platform / driver."""

    kind: InjectKind
    duration_s: float | None = None
    force_n: float | None = None
    target: str | None = None
    wall_ns: int


class Truth(_Timed, frozen=True, kw_only=True, gc=False, tag="truth"):
    """Ground truth from the simulated platform (simulation-only key)."""

    seq: int
    x1_m: float
    v1_mps: float
    x2_m: float
    v2_mps: float
    hand_force_n: float
    motor_force_n: float
    laser_blocked: bool


ControlAction = Literal["pause", "resume", "stop", "reset", "replan", "start"]


class Control(msgspec.Struct, frozen=True, kw_only=True, gc=False, tag="control"):
    """An operator action from the CLI to the supervisor / scheduler."""

    action: ControlAction
    from_m: float | None = None
    wall_ns: int
    origin: str = "operator"
    """Who sent it: ``operator`` (CLI, launcher) or ``supervisor`` (its orders to the scheduler). The supervisor
    acts on operator Controls only; the scheduler obeys the supervisor's only (one authority over motion)."""


Message = (
    Sample | DeviceEvent | LinkStatus | Estimate | Setpoint | Command | SupervisorState | Event | Inject
    | Truth | Control
)
MESSAGE_TYPES: tuple[type[msgspec.Struct], ...] = (
    Sample, DeviceEvent, LinkStatus, Estimate, Setpoint, Command, SupervisorState, Event, Inject, Truth,
    Control,
)

M = TypeVar("M", bound=msgspec.Struct)


class Codec(Generic[M]):
    """Encoder + decoder for one message type, reused for speed. ``decode`` never raises."""

    __slots__ = ("_dec", "_enc", "type")

    def __init__(self, type_: type[M]) -> None:
        self.type = type_
        self._enc = msgspec.msgpack.Encoder()
        self._dec = msgspec.msgpack.Decoder(type_)

    def encode(self, msg: M) -> bytes:
        if not isinstance(msg, self.type):
            raise TypeError(f"expected {self.type.__name__}, got {type(msg).__name__}")
        return self._enc.encode(msg)

    def decode(self, payload: bytes | bytearray | memoryview) -> M | None:
        """The message, or ``None`` for garbage, a schema violation or another type's tag."""
        try:
            return self._dec.decode(payload)
        except _DECODE_ERRORS:
            return None
        except BufferError:  # a non-contiguous memoryview: decode a contiguous copy
            return _safe_decode(self._dec, bytes(payload))


_DECODE_ERRORS = (msgspec.DecodeError, msgspec.ValidationError, TypeError, ValueError, RecursionError)
"""What a malformed payload can make msgspec raise; RecursionError: a value nested ~1000 deep under an
unknown key (msgspec skips it recursively)."""

_ENCODER = msgspec.msgpack.Encoder()
_CODECS: dict[type, Codec] = {t: Codec(t) for t in MESSAGE_TYPES}
_ANY = msgspec.msgpack.Decoder(Message)


def encode(msg: msgspec.Struct) -> bytes:
    """msgpack bytes of any bus message (the tag travels with it)."""
    return _ENCODER.encode(msg)


def decode(payload: bytes | bytearray | memoryview, type_: type[M]) -> M | None:
    """Decode ``payload`` as ``type_``; ``None`` if it is malformed or a different message. Never raises."""
    codec = _CODECS.get(type_)
    if codec is None:
        codec = _CODECS[type_] = Codec(type_)
    return codec.decode(payload)


def decode_any(payload: bytes | bytearray | memoryview) -> Message | None:
    """Decode a payload of any known message type (recorders, viz); ``None`` if malformed."""
    return _safe_decode(_ANY, payload)


def _safe_decode(dec: msgspec.msgpack.Decoder, payload: bytes | bytearray | memoryview) -> Any:
    """``dec.decode(payload)``, or ``None`` whatever is wrong with the payload.

    A non-contiguous memoryview (BufferError in msgspec) is decoded from a contiguous copy.
    """
    try:
        return dec.decode(payload)
    except _DECODE_ERRORS:
        return None
    except BufferError:
        return _safe_decode(dec, bytes(payload))
