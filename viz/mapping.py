"""Bus message → what to log: the pure core of the viz node (no Rerun, no I/O, no clock).

Why a core of its own: the live node, replay and the tests must log exactly the same thing for the same
messages, and at 1 kHz the per-message work must be a few list appends. ``VizMapper`` turns each message
into rows of named columns grouped by entity (docs/recordings.md is the layout); ``take()`` hands over
everything gathered since the last call as numpy columns, which the Rerun shell (``viz/logger.py``) sends
with one ``send_columns`` per entity.

Every row is stamped with two timelines: ``sample`` (the sample's seq) and ``device_time`` (the device
clock, integer µs → ns in the shell). Messages that are not tied to a sample (operator actions, link
status, ``Event.device_time_us == -1``) are stamped with the latest sample's seq and device time, and
their own fields keep what they said. Raw entities (``/raw/*``) keep every field of every message
bit-exactly, for replay; the plot entities are derived from them.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np
from magrehab.contracts.messages import (
    NO_DEVICE_TIME_US,
    Command,
    Control,
    DeviceEvent,
    Estimate,
    Event,
    FilterState,
    Inject,
    LinkStatus,
    Sample,
    Setpoint,
    SupervisorState,
    Truth,
)

FILTERS = ("sensor", "sensorless", "fused")
MEASUREMENTS = ("encoder", "laser")
"""Order of ``FilterState.innovation`` / ``test_ratio`` (estimation/estimator.py)."""
X2_STATE = 2
"""Index of x2 in ``FilterState.sigma`` (state order x1, v1, x2, v2, disturbance)."""
TEST_RATIO_LIMITS = (0.5, 1.0)
"""Innovation test ratio: < 0.5 normal, > 1 rejected (DESIGN §5)."""
RAIL_PERIOD_US = 33_333
"""The 2-D rail view is a picture for the operator: ~30 frames per second of device time are plenty."""
TEXT_LEVELS = {"info": "INFO", "warning": "WARN", "error": "ERROR"}
"""Our Event levels → Rerun TextLog levels."""
STATE_CODES = {"idle": 0, "running": 1, "warning": 2, "paused": 3, "recovering": 4, "fault": 5, "estop": 6,
               "done": 7, "stopped": 8}
"""Safety state → number for the state plot (the text goes to the event log); unknown states plot as -1."""
UNKNOWN_STATE_CODE = -1
MARKER_ENTITIES = {"detached": "/offset/detached", "reattached": "/offset/reattached"}
"""Supervisor transition trigger → the marker series on the offset plot (docs/viewer.md)."""
DETACHED_STATES = ("recovering", "fault", "estop")
QUIET_EVENT_KINDS = frozenset({"node_status"})
"""Periodic housekeeping events: kept in ``/raw/event`` and ``/events/status``, not in the operator's log."""


@dataclass(frozen=True)
class DisplayLimits:
    """The model's derived limits (computed by the launcher from magrehab.estimation.model, like the supervisor's)."""

    critical_offset_m: float
    warning_offset_m: float
    peak_force_n: float
    prealarm_force_n: float


def coupling_status(state: str, offset_m: float, limits: DisplayLimits) -> str:
    """``detached`` (the supervisor says so, or the offset is past the critical one), ``warning`` (its warning
    state, or the offset past the warning one), else ``coupled``."""
    off = abs(offset_m) if math.isfinite(offset_m) else 0.0
    if state in DETACHED_STATES or (math.isfinite(limits.critical_offset_m) and off >= limits.critical_offset_m):
        return "detached"
    if state == "warning" or (math.isfinite(limits.warning_offset_m) and off >= limits.warning_offset_m):
        return "warning"
    return "coupled"


@dataclass(frozen=True)
class RailGeometry:
    """What the 2-D rail view draws that never changes (platform parameters)."""

    length_m: float
    interrupters_m: tuple[float, ...]
    end_stops_m: tuple[float, float]
    laser_position_m: float
    soft_limits_m: tuple[float, float] = (math.nan, math.nan)
    magnet_radius_m: float = 0.0762
    magnet_thickness_m: float = 0.0127
    magnet_separation_m: float = 0.007
    interrupter_half_width_m: float = 0.003


def rail_geometry(params: Any) -> RailGeometry:
    """The rail view's geometry from the platform parameters (``contracts.config.PlatformParams``)."""
    r = params.rail
    return RailGeometry(length_m=r.length_m, interrupters_m=tuple(r.photo_interrupters_m), end_stops_m=r.end_stops_m,
                        laser_position_m=params.laser.position_m, soft_limits_m=tuple(r.soft_limits_m),
                        magnet_radius_m=params.magnet.radius_m, magnet_thickness_m=params.magnet.thickness_m,
                        magnet_separation_m=params.magnet.separation_m,
                        interrupter_half_width_m=r.interrupter_half_width_m)


@dataclass
class Columns:
    """Rows of one message kind: shared index columns plus named value columns of equal length."""

    seq: np.ndarray
    device_time_us: np.ndarray
    values: dict[str, np.ndarray]


@dataclass
class TextRows:
    """TextLog rows of one entity."""

    seq: np.ndarray
    device_time_us: np.ndarray
    text: list[str]
    level: list[str]


@dataclass(frozen=True)
class RailFrame:
    """One picture of the rail: where the magnets, the target and the truth are (NaN = not known)."""

    seq: int
    device_time_us: int
    x1_m: float
    x2_m: float
    x2_sigma_m: float
    x2_laser_m: float
    target_m: float
    x2_truth_m: float
    state: str
    offset_m: float = math.nan
    """The fused offset x1 − x2."""
    status: str = "coupled"
    """``coupled`` | ``warning`` | ``detached`` (``coupling_status``): the colour of the magnets."""


@dataclass
class Batch:
    """Everything to log since the last ``take()``: ``raw``/``scalars`` keyed by entity path."""

    raw: dict[str, Columns] = field(default_factory=dict)
    scalars: dict[str, Columns] = field(default_factory=dict)
    """entity → Columns with one value column ``"value"`` (NaN rows already dropped)."""
    texts: dict[str, TextRows] = field(default_factory=dict)
    rail: list[RailFrame] = field(default_factory=list)

    @property
    def empty(self) -> bool:
        return not (self.raw or self.scalars or self.texts or self.rail)

    @property
    def rows(self) -> int:
        """Logged rows in this batch (for benchmarks: cost per row)."""
        return (sum(len(c.seq) * len(c.values) for c in self.raw.values()) + sum(len(c.seq) for c in
                self.scalars.values()) + sum(len(t.seq) for t in self.texts.values()) + len(self.rail))


class _Table:
    """Rows of one dict shape as tuples (one append per row); columns only when taken.

    Why: a per-field append loop cost ~10 µs per estimate (≈70 fields); rows of the same keys in the same
    order (every message of a kind, almost always) are one ``tuple(values)`` each, transposed once per batch.
    A row with other keys (variable-length filter vectors) widens the table, padding what a row lacks.
    """

    __slots__ = ("keys", "rows")

    def __init__(self) -> None:
        self.keys: tuple[str, ...] | None = None
        self.rows: list[tuple[Any, ...]] = []

    def add(self, row: dict[str, Any]) -> None:
        keys = tuple(row)
        if keys == self.keys:
            self.rows.append(tuple(row.values()))
        elif self.keys is None:
            self.keys = keys
            self.rows.append(tuple(row.values()))
        else:
            self._widen(row)

    def _widen(self, row: dict[str, Any]) -> None:
        old = self.keys or ()
        keys = old + tuple(k for k in row if k not in old)
        examples = dict(zip(old, self.rows[0], strict=True)) if self.rows else {}
        examples.update(row)
        pad = tuple(_missing(examples[k]) for k in keys[len(old):])
        self.rows = [r + pad for r in self.rows]
        self.keys = keys
        self.rows.append(tuple(row[k] if k in row else _missing(examples[k]) for k in keys))

    def columns(self) -> dict[str, list[Any]]:
        if not self.rows or not self.keys:
            return {}
        return dict(zip(self.keys, (list(c) for c in zip(*self.rows, strict=True)), strict=True))


class _Group:
    """Rows of one message kind under construction: index lists, the messages as bytes, derived scalars.

    A kind with a fixed ``layout`` ((entity, width) in order: the per-sample streams) adds each row as one flat
    tuple of floats, made one (rows × width) array per batch: a dict per message cost more than the message."""

    __slots__ = ("_flat", "_scalars", "layout", "payloads", "seq", "t_us")

    def __init__(self, layout: tuple[tuple[str, int], ...] | None = None) -> None:
        self.seq: list[int] = []
        self.t_us: list[int] = []
        self.payloads: list[bytes] = []
        self._scalars = _Table()
        self._flat: list[tuple[float, ...]] = []
        self.layout = layout

    def add(self, seq: int, t_us: int, payload: bytes | None, scalars: dict[str, Any]) -> None:
        self.seq.append(seq)
        self.t_us.append(t_us)
        if payload is not None:
            self.payloads.append(payload)
        self._scalars.add(scalars)

    def add_flat(self, seq: int, t_us: int, payload: bytes, values: tuple[float, ...]) -> None:
        self.seq.append(seq)
        self.t_us.append(t_us)
        self.payloads.append(payload)
        self._flat.append(values)

    def arrays(self) -> dict[str, np.ndarray]:
        """entity → float64 values (1-D, or rows × series)."""
        if self.layout is None:
            return {e: np.asarray(v, dtype=np.float64) for e, v in self._scalars.columns().items()}
        if not self._flat:
            return {}
        m = np.array(self._flat, dtype=np.float64)
        out: dict[str, np.ndarray] = {}
        col = 0
        for entity, width in self.layout:
            out[entity] = m[:, col].copy() if width == 1 else np.ascontiguousarray(m[:, col:col + width])
            col += width
        return out

    def __len__(self) -> int:
        return len(self.seq)


SAMPLE_LAYOUT = (("/position/x1/encoder", 1), ("/position/x2/laser", 1), ("/sensors/laser_valid", 1),
                 ("/force/motor", 1))
ESTIMATE_LAYOUT = (("/position/x1/estimate", 3), ("/position/x2/estimate", 3), ("/position/x2/sigma_band", 6),
                   ("/offset/estimate", 5), ("/innovation/test_ratio", 4), ("/force/coupling", 1),
                   ("/force/peak_adapted", 2))
SETPOINT_LAYOUT = (("/command/setpoint", 1), ("/position/x1/target", 1))
COMMAND_LAYOUT = (("/command/command", 2),)
TRUTH_LAYOUT = (("/position/x1/truth", 1), ("/position/x2/truth", 1), ("/offset/truth", 1), ("/force/hand_truth", 1))
"""The per-sample kinds' plotted series, in the order ``VizMapper``'s ``on_<kind>`` fills them."""
_NAN = math.nan


def _missing(example: Any) -> Any:
    if isinstance(example, tuple):
        return (math.nan,) * len(example)
    if isinstance(example, bool):
        return False
    if isinstance(example, int):
        return -1
    if isinstance(example, str):
        return ""
    return math.nan


def _array(values: list[Any]) -> np.ndarray:
    first = values[0]
    if isinstance(first, bool):
        return np.asarray(values, dtype=np.bool_)
    if isinstance(first, int):
        return np.asarray(values, dtype=np.int64)
    if isinstance(first, float):
        return np.asarray(values, dtype=np.float64)
    return np.asarray([str(v) for v in values], dtype=np.str_)


class VizMapper:
    """``on_<kind>(msg)`` per bus message; ``take()`` → the ``Batch`` gathered since the last call."""

    def __init__(self, limits: DisplayLimits, rail: RailGeometry) -> None:
        self.limits = limits
        self.rail = rail
        self._groups: dict[str, _Group] = {}
        self._texts: dict[str, tuple[list[int], list[int], list[str], list[str]]] = {}
        self._rail: list[RailFrame] = []
        self.last_seq = -1
        self.last_device_time_us = 0
        self._next_rail_us: int | None = None
        self._x2 = (math.nan, math.nan)
        self._x2_laser_m = math.nan
        self._target_m = math.nan
        self._x2_truth_m = math.nan
        self._offset_m = math.nan
        self._state = ""
        self.urgent = False
        """A line for the event log (an event, a state change, an operator action) waits: send it now."""
        self.counts: dict[str, int] = {}

    # -- per message -----------------------------------------------------------------------------------
    def on_sample(self, s: Sample, payload: bytes | None = None) -> None:
        """``payload``: the message's msgpack bytes as received (else encoded here), kept in ``/raw/sample``."""
        self.last_seq, self.last_device_time_us = s.seq, s.device_time_us
        x2_laser = self.rail.laser_position_m + s.laser_range_m if s.laser_valid else _NAN
        self._x2_laser_m = x2_laser
        self._add_flat("sample", SAMPLE_LAYOUT, s.seq, s.device_time_us, payload or _encode(s),
                       (s.x1_m, x2_laser, 1.0 if s.laser_valid else 0.0, s.motor_force_n))
        if self._next_rail_us is None or s.device_time_us >= self._next_rail_us:
            self._next_rail_us = s.device_time_us + RAIL_PERIOD_US
            self._rail.append(RailFrame(seq=s.seq, device_time_us=s.device_time_us, x1_m=s.x1_m,
                                        x2_m=self._x2[0], x2_sigma_m=self._x2[1], x2_laser_m=x2_laser,
                                        target_m=self._target_m, x2_truth_m=self._x2_truth_m, state=self._state,
                                        offset_m=self._offset_m,
                                        status=coupling_status(self._state, self._offset_m, self.limits)))

    def on_estimate(self, e: Estimate, payload: bytes | None = None) -> None:
        se, sl, fu = e.sensor, e.sensorless, e.fused
        s_se, s_sl, s_fu = _x2_sigma(se), _x2_sigma(sl), _x2_sigma(fu)
        r_se, r_sl = se.test_ratio, sl.test_ratio
        off, off_s = e.offset_m, e.offset_sigma_m
        self._x2 = (fu.x2_m, s_fu)
        self._offset_m = off
        self._add_flat("estimate", ESTIMATE_LAYOUT, e.seq, e.device_time_us, payload or _encode(e), (
            se.x1_m, sl.x1_m, fu.x1_m,
            se.x2_m, sl.x2_m, fu.x2_m,
            fu.x2_m + s_fu, fu.x2_m - s_fu, se.x2_m + s_se, se.x2_m - s_se, sl.x2_m + s_sl, sl.x2_m - s_sl,
            se.x1_m - se.x2_m, sl.x1_m - sl.x2_m, off, off + off_s, off - off_s,
            r_se[0] if len(r_se) > 0 else _NAN, r_se[1] if len(r_se) > 1 else _NAN,
            r_sl[0] if len(r_sl) > 0 else _NAN, r_sl[1] if len(r_sl) > 1 else _NAN,
            e.coupling_force_n, e.peak_force_n, -e.peak_force_n))

    def on_setpoint(self, sp: Setpoint, payload: bytes | None = None) -> None:
        self._target_m = sp.target_m
        self._add_flat("setpoint", SETPOINT_LAYOUT, sp.seq, sp.device_time_us, payload or _encode(sp),
                       (sp.velocity_mps, sp.target_m))

    def on_command(self, c: Command, payload: bytes | None = None) -> None:
        self._add_flat("command", COMMAND_LAYOUT, c.source_seq, c.device_time_us, payload or _encode(c),
                       (c.velocity_mps, 1.0 if c.enable else 0.0))

    def on_supervisor_state(self, st: SupervisorState, payload: bytes | None = None) -> None:
        seq, t_us = self._stamp(st.seq, st.device_time_us)
        self._add("supervisor_state", seq, t_us, payload or _encode(st), {
            "/safety/state": float(STATE_CODES.get(st.state, UNKNOWN_STATE_CODE))})
        if st.state != self._state:
            level = "ERROR" if st.state in ("fault", "estop") else "WARN" if st.state in ("warning", "recovering") \
                else "INFO"
            self._text("/events", seq, t_us, f"[supervisor] state {self._state or '-'} → {st.state}: {st.reason}",
                       level)
            self._state = st.state

    def on_truth(self, t: Truth, payload: bytes | None = None) -> None:
        self._x2_truth_m = t.x2_m
        self._add_flat("truth", TRUTH_LAYOUT, t.seq, t.device_time_us, payload or _encode(t),
                       (t.x1_m, t.x2_m, t.x1_m - t.x2_m, t.hand_force_n))

    def on_event(self, ev: Event, payload: bytes | None = None) -> None:
        seq, t_us = self._stamp(None, ev.device_time_us)
        self._add("event", seq, t_us, payload or _encode(ev), self._marker(ev))
        entity = "/events/status" if ev.kind in QUIET_EVENT_KINDS else "/events"
        self._text(entity, seq, t_us, f"[{ev.source}] {ev.kind}: {ev.text}", TEXT_LEVELS.get(ev.level, "INFO"))

    def _marker(self, ev: Event) -> dict[str, float]:
        """A supervisor transition on a detachment or a re-attachment: a point on the offset plot (at the
        critical offset, where the eye looks), beside the event-log line and the state plot's step."""
        if ev.kind != "transition" or ev.source != "supervisor":
            return {}
        entity = MARKER_ENTITIES.get(str(ev.data.get("trigger", "")))
        if entity is None:
            return {}
        c = self.limits.critical_offset_m
        return {entity: c if math.isfinite(c) else 0.0}

    def on_device_event(self, de: DeviceEvent, payload: bytes | None = None) -> None:
        seq, t_us = self._stamp(None, de.device_time_us)
        self._add("device_event", seq, t_us, payload or _encode(de), {})
        level = "INFO" if de.kind in ("hello", "reset_done") else "WARN"
        self._text("/events", seq, t_us, f"[device] {de.kind}: {de.detail}", level)

    def on_link_status(self, ls: LinkStatus, payload: bytes | None = None) -> None:
        seq, t_us = self._stamp(None, NO_DEVICE_TIME_US)
        self._add("link_status", seq, t_us, payload or _encode(ls), {"/link/rate_hz": ls.rate_hz})

    def on_control(self, c: Control, payload: bytes | None = None) -> None:
        seq, t_us = self._stamp(None, NO_DEVICE_TIME_US)
        self._add("control", seq, t_us, payload or _encode(c), {})
        where = f" from {c.from_m:.3f} m" if c.from_m is not None else ""
        self._text("/events", seq, t_us, f"[{c.origin}] {c.action}{where}", "WARN" if c.action == "stop" else "INFO")

    def on_inject(self, i: Inject, payload: bytes | None = None) -> None:
        seq, t_us = self._stamp(None, NO_DEVICE_TIME_US)
        self._add("inject", seq, t_us, payload or _encode(i), {})
        detail = ", ".join(f"{k}={v:g}" for k, v in (("duration_s", i.duration_s), ("force_n", i.force_n))
                           if v is not None)
        self._text("/events", seq, t_us, f"[inject] {i.kind} {detail}".rstrip(), "WARN")

    def note(self, text: str, level: str = "WARN") -> None:
        """A line from the viz node itself (viewer lost, restarted): ``/events``, stamped at the latest sample."""
        seq, t_us = self._stamp(None, NO_DEVICE_TIME_US)
        self._text("/events", seq, t_us, f"[viz] {text}", level)

    # -- hand over -------------------------------------------------------------------------------------
    def take(self) -> Batch:
        """Everything gathered since the last call, as columns; the limit lines span the batch's samples."""
        b = Batch()
        sample = self._groups.get("sample")
        if sample is not None and len(sample):
            self._limit_lines(sample)
        for kind, g in self._groups.items():
            if not len(g):
                continue
            seq = np.asarray(g.seq, dtype=np.int64)
            t_us = np.asarray(g.t_us, dtype=np.int64)
            if g.payloads:
                b.raw[f"/raw/{kind}"] = Columns(seq, t_us, {RAW_COLUMN: _payloads(g.payloads)})
            for entity, v in g.arrays().items():
                ok = np.isfinite(v) if v.ndim == 1 else np.isfinite(v).any(axis=1)
                if ok.all():
                    b.scalars[entity] = Columns(seq, t_us, {"value": v})
                elif ok.any():
                    b.scalars[entity] = Columns(seq[ok], t_us[ok], {"value": v[ok]})
        for entity, (seq_l, t_l, text, level) in self._texts.items():
            if seq_l:
                b.texts[entity] = TextRows(np.asarray(seq_l, dtype=np.int64), np.asarray(t_l, dtype=np.int64),
                                           text, level)
        b.rail = self._rail
        for kind, g in self._groups.items():
            self.counts[kind] = self.counts.get(kind, 0) + len(g)
        self._groups = {}
        self._texts = {}
        self._rail = []
        self.urgent = False
        return b

    # -- helpers ---------------------------------------------------------------------------------------
    def _add(self, kind: str, seq: int, t_us: int, payload: bytes | None, scalars: dict[str, Any]) -> None:
        g = self._groups.get(kind)
        if g is None:
            g = self._groups[kind] = _Group()
        g.add(seq, t_us, payload, scalars)

    def _add_flat(self, kind: str, layout: tuple[tuple[str, int], ...], seq: int, t_us: int, payload: bytes,
                  values: tuple[float, ...]) -> None:
        g = self._groups.get(kind)
        if g is None:
            g = self._groups[kind] = _Group(layout)
        g.add_flat(seq, t_us, payload, values)

    def _text(self, entity: str, seq: int, t_us: int, text: str, level: str) -> None:
        self.urgent = self.urgent or entity != "/events/status"
        rows = self._texts.get(entity)
        if rows is None:
            rows = self._texts[entity] = ([], [], [], [])
        rows[0].append(seq)
        rows[1].append(t_us)
        rows[2].append(text)
        rows[3].append(level)

    def _stamp(self, seq: int | None, device_time_us: int) -> tuple[int, int]:
        """(seq, device time) to log a message at: its own when it has them, else the latest sample's."""
        if device_time_us == NO_DEVICE_TIME_US or device_time_us < 0:
            return self.last_seq, self.last_device_time_us
        return (self.last_seq if seq is None or seq < 0 else seq), device_time_us

    def _limit_lines(self, sample: _Group) -> None:
        """Horizontal limit lines: two points per batch (its first and last sample) per line."""
        lim = self.limits
        lines: dict[str, Any] = {
            "/offset/limits": (lim.critical_offset_m, -lim.critical_offset_m, lim.warning_offset_m,
                               -lim.warning_offset_m),
            "/force/limits": (lim.peak_force_n, -lim.peak_force_n, lim.prealarm_force_n, -lim.prealarm_force_n),
            "/innovation/limits": TEST_RATIO_LIMITS}
        g = self._groups["limits"] = _Group()
        for i in sorted({0, len(sample) - 1}):
            g.add(sample.seq[i], sample.t_us[i], None, lines)


RAW_COLUMN = "msgpack"
"""The one column of a ``/raw/<kind>`` entity: each row is the whole message, msgpack-encoded (bit-exact)."""
KIND_TYPES: dict[str, type[msgspec.Struct]] = {
    "sample": Sample, "estimate": Estimate, "setpoint": Setpoint, "command": Command,
    "supervisor_state": SupervisorState, "truth": Truth, "event": Event, "device_event": DeviceEvent,
    "link_status": LinkStatus, "control": Control, "inject": Inject}
"""``/raw/<kind>`` → the message type its rows decode to."""
_encode = msgspec.msgpack.Encoder().encode


def _payloads(values: list[bytes]) -> np.ndarray:
    out = np.empty(len(values), dtype=object)
    out[:] = values
    return out


def raw_fields(kind: str, msg: Any) -> dict[str, Any]:
    """A message as one flat row (what ``Recording.raw[kind]`` columns hold): scalars as they are, lists and
    dicts as JSON text, the filters of an Estimate flattened (``fused.x2_m``, ``sensor.sigma.2``…), ``None``
    as NaN (an optional float) or ``""`` (``Inject.target``)."""
    if kind == "estimate":
        fields: dict[str, Any] = {"seq": msg.seq, "device_time_us": msg.device_time_us, "mode": msg.mode,
                                  "laser_health": msg.laser_health, "offset_m": msg.offset_m,
                                  "offset_sigma_m": msg.offset_sigma_m, "coupling_force_n": msg.coupling_force_n,
                                  "peak_force_n": msg.peak_force_n, "travel_scale": msg.travel_scale}
        for name, f in zip(FILTERS, (msg.sensor, msg.sensorless, msg.fused), strict=True):
            _filter_fields(fields, name, f)
        return fields
    out = _fields(msg)
    if kind == "control":
        out["from_m"] = _opt(msg.from_m)
    elif kind == "inject":
        out.update(duration_s=_opt(msg.duration_s), force_n=_opt(msg.force_n), target=msg.target or "")
    return out


def unpack_raw(kind: str, payloads: list[bytes], fields: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """``/raw/<kind>`` rows (msgpack) → field name → numpy column (``raw_fields`` of each message).

    ``fields``: only these top-level scalar fields (e.g. ``("seq",)``), decoded into a struct that has just them
    (msgpack maps: the rest is skipped) — reading the seqs of a 30-minute 1 kHz recording takes seconds, not
    the minutes a full decode of 1.8 M messages takes."""
    if fields is not None:
        return _unpack_fields(KIND_TYPES[kind], payloads, fields)
    decoder = msgspec.msgpack.Decoder(KIND_TYPES[kind])
    table = _Table()
    for p in payloads:
        table.add(raw_fields(kind, decoder.decode(p)))
    return {k: _array(v) for k, v in table.columns().items()}


def _unpack_fields(full: type[msgspec.Struct], payloads: list[bytes], fields: tuple[str, ...]) -> dict[str, np.ndarray]:
    info = msgspec.inspect.type_info(full)
    types = {f.name: f.type for f in info.fields}  # type: ignore[attr-defined]
    unknown = [f for f in fields if f not in types]
    if unknown:
        raise ValueError(f"{full.__name__} has no field {', '.join(unknown)}")
    part = msgspec.defstruct(f"{full.__name__}Fields", [(f, Any) for f in fields], kw_only=True,
                             tag=info.tag, tag_field=info.tag_field)  # type: ignore[attr-defined]
    decoder = msgspec.msgpack.Decoder(part)
    rows = [msgspec.structs.astuple(decoder.decode(p)) for p in payloads]
    return {f: np.asarray([r[i] for r in rows]) for i, f in enumerate(fields)}


def _fields(msg: Any) -> dict[str, Any]:
    """Every field of a message struct: scalars bit-exact, lists/dicts/None as JSON text (one column each)."""
    names = msg.__struct_fields__
    out = dict(zip(names, msgspec.structs.astuple(msg), strict=True))
    for name, v in out.items():
        if not isinstance(v, int | float | str):
            out[name] = json.dumps(v, sort_keys=True)
    return out


def concat_batches(batches: list[Batch]) -> Batch:
    """One batch of several consecutive ones (the file gets fewer, larger chunks than the live viewer)."""
    if len(batches) == 1:
        return batches[0]
    raw: dict[str, list[Columns]] = {}
    scalars: dict[str, list[Columns]] = {}
    texts: dict[str, list[TextRows]] = {}
    out = Batch()
    for b in batches:
        for store, src in ((raw, b.raw), (scalars, b.scalars)):
            for entity, c in src.items():
                store.setdefault(entity, []).append(c)
        for entity, t in b.texts.items():
            texts.setdefault(entity, []).append(t)
        out.rail.extend(b.rail)
    out.raw = {e: _concat_columns(parts) for e, parts in raw.items()}
    out.scalars = {e: _concat_columns(parts) for e, parts in scalars.items()}
    out.texts = {e: TextRows(np.concatenate([t.seq for t in parts]), np.concatenate([t.device_time_us for t in parts]),
                             [x for t in parts for x in t.text], [x for t in parts for x in t.level])
                 for e, parts in texts.items()}
    return out


def _concat_columns(parts: list[Columns]) -> Columns:
    """Rows of consecutive batches; a field some batch lacks is filled like a missing row (NaN, -1, "")."""
    if len(parts) == 1:
        return parts[0]
    like: dict[str, np.ndarray] = {}
    for c in parts:
        for k, v in c.values.items():
            like.setdefault(k, v)
    values = {k: np.concatenate([c.values[k] if k in c.values else
                                 np.full(len(c.seq), _missing(ex[:1].tolist()[0]), dtype=ex.dtype) for c in parts])
              for k, ex in like.items()}
    return Columns(np.concatenate([c.seq for c in parts]), np.concatenate([c.device_time_us for c in parts]), values)


def _x2_sigma(f: FilterState) -> float:
    sigma = f.sigma
    return sigma[X2_STATE] if len(sigma) > X2_STATE else _NAN


def _opt(value: float | None) -> float:
    return math.nan if value is None else float(value)


def _filter_fields(out: dict[str, Any], name: str, f: FilterState) -> None:
    out[f"{name}.x1_m"] = f.x1_m
    out[f"{name}.v1_mps"] = f.v1_mps
    out[f"{name}.x2_m"] = f.x2_m
    out[f"{name}.v2_mps"] = f.v2_mps
    out[f"{name}.disturbance_n"] = f.disturbance_n
    for vec in ("sigma", "innovation", "test_ratio"):
        for i, v in enumerate(getattr(f, vec)):
            out[f"{name}.{vec}.{i}"] = float(v)
