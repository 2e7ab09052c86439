"""The serial driver's decisions as a pure core: bytes in → bus messages out, bus commands in → frames out.

No I/O, no Zenoh, no clock of its own: the shell (nodes/driver.py) passes the host's monotonic time
(``now_s``) and receive stamps (``host_rx_ns``) in, and moves the bytes. That makes every safety rule of the
driver (DESIGN.md §3.3, docs/architecture.md) testable to the microsecond without a port or a bus:

* **Validation.** A bus ``Command`` is forwarded only if the supervisor is alive, its ``seq`` increases, its
  velocity is finite and within ``limits.max_speed_mps``, and it does not drive beyond the travel soft limits
  (``rail.soft_limits_m``) from the last x1 (away from a limit is allowed). Anything else is **rejected** —
  not clamped: the supervisor computes its commands from the same limits, so a bad one is a fault to expose,
  and the driver answers it with a STOP. The travel rule is also enforced on every sample: a forwarded
  command that carries x1 past a soft limit is replaced by a STOP at once.
* **Staleness.** No valid command for ``command_stale_s`` (default 0.1 s), or the supervisor's liveliness
  token gone → the driver sends a STOP itself, then keeps sending STOP heartbeats every ``stop_heartbeat_s``
  until valid commands return. An explicit stop beats silence: the firmware's own 250 ms timeout stays the
  layer below for when the host itself is gone.
* **Link statistics.** Sequence gaps (u32 wrap-aware), rate from device time, decoder counters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from magrehab.contracts import messages as bus
from magrehab.contracts.config import PlatformParams
from magrehab.contracts.units import encoder_x1_m
from magrehab.drivers import protocol as proto

U32_MODULO = 1 << 32
SEQ_RESTART_THRESHOLD = 1 << 31
"""A backwards (or duplicate) seq reads as a forward jump above this: the device restarted, not a gap."""
MM_PER_M = 1000
SPEED_TOLERANCE = 1e-6
"""Relative slack on the speed limit, so a command computed exactly at the limit is not lost to rounding."""
DEFAULT_COMMAND_STALE_S = 0.100
DEFAULT_STOP_HEARTBEAT_S = 0.050
"""STOP heartbeat period while stale: 5x inside the firmware's 250 ms command timeout."""
INITIAL_BACKOFF_S = 0.050
MAX_BACKOFF_S = 1.0
LOOP_LATENCY_RING = 256
"""Receive stamps of the last 256 samples kept for the closed-loop latency (≥ 0.25 s at 1 kHz: any later
command is not "caused" by that sample any more)."""
LOOP_LATENCY_MAX_KEPT = 10_000
"""Latencies kept between two LinkStatus reports at most (10 s of 1 kHz commands if nobody asks)."""

State = Literal["idle", "active", "stopped"]
"""idle: no valid command yet; active: forwarding the supervisor's commands; stopped: the driver stopped it."""

RejectReason = Literal["supervisor_absent", "seq_not_increasing", "velocity_not_finite", "over_speed",
                       "beyond_travel", "no_position"]

_EVENT_KINDS: dict[int, bus.DeviceEventKind] = {
    proto.EVENT_END_STOP_HIT: "end_stop_hit",
    proto.EVENT_TIMEOUT_STOP: "timeout_stop",
    proto.EVENT_RESET_DONE: "reset_done",
    proto.EVENT_COMMAND_REJECTED: "command_rejected",
}
_REJECT_REASONS = {proto.REJECT_VELOCITY_NOT_FINITE: "velocity not finite",
                   proto.REJECT_STOP_LATCHED: "stop latched (end stop or timeout): RESET first"}


def seq_gap(previous: int, seq: int) -> int:
    """Samples lost between ``previous`` and ``seq`` (u32, wrapping): 0 when ``seq`` follows directly."""
    return (seq - previous - 1) % U32_MODULO


def sample_to_bus(params: PlatformParams, s: proto.Sample, host_rx_ns: int, laser_masked: bool = False
                  ) -> bus.Sample:
    """A device SAMPLE in SI units for the bus.

    ``laser_range_m`` is ``range_mm / 1000`` (correctly rounded), so ``round(laser_range_m * 1000)`` gives the
    exact integer back — consumers that need bit-exact parity with the in-process evaluation recover the mm
    and call ``magrehab.estimation.estimator.laser_x2_m``. A masked laser (fault injection) reads as SIGNAL_FAIL.
    """
    status = proto.LASER_SIGNAL_FAIL if laser_masked else s.laser_status
    return bus.Sample(
        seq=s.seq, device_time_us=s.device_time_us, host_rx_ns=host_rx_ns,
        x1_m=encoder_x1_m(params, s.encoder_counts), encoder_counts=s.encoder_counts,
        laser_range_m=s.laser_range_mm / MM_PER_M, laser_status=status, laser_valid=status == proto.LASER_VALID,
        laser_seq=s.laser_seq, interrupters=s.interrupters, motor_force_n=s.motor_force_n, flags=s.flags,
        command_seq=s.command_seq)


def hello_to_bus(h: proto.Hello) -> bus.DeviceEvent:
    return bus.DeviceEvent(
        device_time_us=h.device_time_us, kind="hello",
        detail=f"firmware {h.firmware_major}.{h.firmware_minor}.{h.firmware_patch}, protocol {h.protocol_version}",
        values={"protocol_version": h.protocol_version,
                "firmware": f"{h.firmware_major}.{h.firmware_minor}.{h.firmware_patch}",
                "sample_rate_hz": h.sample_rate_hz, "command_timeout_ms": h.command_timeout_ms,
                "counts_per_rev": h.counts_per_rev})


def event_to_bus(e: proto.Event) -> bus.DeviceEvent | None:
    """A device EVENT for the bus, or None for a code this driver does not know (counted by the caller)."""
    kind = _EVENT_KINDS.get(e.code)
    if kind is None:
        return None
    if kind == "end_stop_hit":
        detail, values = f"end stop {e.arg0} hit", {"interrupter": e.arg0, "encoder_counts": e.arg1}
    elif kind == "timeout_stop":
        detail, values = f"no command for {e.arg0} ms", {"silence_ms": e.arg0, "command_seq": e.arg1}
    elif kind == "reset_done":
        detail, values = "latches cleared", {"reset_seq": e.arg0}
    else:
        detail = _REJECT_REASONS.get(e.arg0, f"reason {e.arg0}")
        values = {"reason": e.arg0, "command_seq": e.arg1}
    return bus.DeviceEvent(device_time_us=e.device_time_us, kind=kind, detail=detail, values=values)


@dataclass(frozen=True)
class DriverLimits:
    """What the driver enforces on commands, from the platform file plus its timing options."""

    max_speed_mps: float
    soft_low_m: float
    soft_high_m: float
    command_stale_s: float = DEFAULT_COMMAND_STALE_S
    stop_heartbeat_s: float = DEFAULT_STOP_HEARTBEAT_S

    @classmethod
    def from_params(cls, params: PlatformParams, command_stale_s: float = DEFAULT_COMMAND_STALE_S,
                    stop_heartbeat_s: float = DEFAULT_STOP_HEARTBEAT_S) -> DriverLimits:
        lo, hi = params.rail.soft_limits_m
        return cls(params.limits.max_speed_mps, lo, hi, command_stale_s, stop_heartbeat_s)


@dataclass(frozen=True)
class Verdict:
    """The outcome of one bus command: what to write (always one frame) and, if rejected, why."""

    frame: proto.Command
    reason: RejectReason | None = None

    @property
    def accepted(self) -> bool:
        return self.reason is None


class SeqTracker:
    """Gaps and restarts of the device's sample sequence, and the sample rate from device time."""

    def __init__(self) -> None:
        self.gaps = 0
        """Samples lost (sum of the gaps' sizes)."""
        self.gap_events = 0
        self.restarts = 0
        """Backwards jumps (device reboot, or a reconnect to a restarted device): baseline re-established."""
        self.samples = 0
        self._last_seq: int | None = None
        self._window_n = 0
        self._window_start_us: int | None = None
        self._last_us: int | None = None

    def observe(self, seq: int, device_time_us: int) -> int:
        """Account for one sample; returns the gap before it (0 = contiguous)."""
        self.samples += 1
        gap = 0
        if self._last_seq is not None:
            gap = seq_gap(self._last_seq, seq)
            if gap >= SEQ_RESTART_THRESHOLD:
                self.restarts += 1
                gap = 0
                self._window_start_us, self._window_n = None, 0
            elif gap:
                self.gaps += gap
                self.gap_events += 1
        self._last_seq = seq
        if self._window_start_us is None:
            self._window_start_us, self._window_n = device_time_us, 0
        else:
            self._window_n += 1
        self._last_us = device_time_us
        return gap

    def forget(self) -> None:
        """The link was lost: the next sample starts a new baseline (the loss is reported as a link fault)."""
        self._last_seq = None
        self._window_start_us, self._window_n = None, 0

    def take_rate_hz(self) -> float:
        """Samples per second of device time since the last call (0.0 if fewer than two samples)."""
        start, last, n = self._window_start_us, self._last_us, self._window_n
        self._window_start_us, self._window_n = last, 0
        if start is None or last is None or last <= start or n == 0:
            return 0.0
        return n * 1e6 / (last - start)


class ReconnectBackoff:
    """Exponential reconnect delays: 50 ms, 100 ms, ... capped at 1 s; ``reset()`` once the port is back."""

    def __init__(self, initial_s: float = INITIAL_BACKOFF_S, max_s: float = MAX_BACKOFF_S) -> None:
        self.initial_s, self.max_s = initial_s, max_s
        self._next_s = initial_s

    def next_delay_s(self) -> float:
        delay = self._next_s
        self._next_s = min(self.max_s, self._next_s * 2.0)
        return delay

    def reset(self) -> None:
        self._next_s = self.initial_s


class DriverCore:
    """Everything the driver decides. Not thread-safe: the shell serialises calls with one lock."""

    def __init__(self, params: PlatformParams, port: str, limits: DriverLimits | None = None) -> None:
        self.params = params
        self.limits = limits or DriverLimits.from_params(params)
        self.port = port
        self.decoder_base = proto.DecoderStats()
        """Decoder counters of previous connections (a reconnect starts a fresh FrameDecoder)."""
        self.decoder = proto.FrameDecoder()
        self.seqs = SeqTracker()
        self.connected = False
        self.state: State = "idle"
        self.supervisor_alive = False
        self.supervisor_losses = 0
        """Supervisor tokens that went away while this driver ran: > 0 tells a new supervisor it is a restart."""
        self.laser_masked = False
        self._laser_unmask_us: int | None = None
        self.last_x1_m: float | None = None
        self.last_device_time_us: int | None = None
        self.last_flags = 0
        self.commands_sent = 0
        self.commands_rejected = 0
        self.stale_stops = 0
        self.travel_stops = 0
        self.unknown_events = 0
        self.rejects: dict[str, int] = {}
        self._active_velocity_mps = 0.0
        self._last_valid_s: float | None = None
        self._last_stop_s: float | None = None
        self._last_cmd_seq: int | None = None
        self._frame_seq = 0
        self.counts_mismatch = False
        self._rx_ring: list[tuple[int, int]] = [(-1, 0)] * LOOP_LATENCY_RING  # (seq, host_rx_ns) by seq % size
        self._loop_latency_us: list[int] = []

    # ---- device → bus --------------------------------------------------------------------------------

    def feed(self, data: bytes, host_rx_ns: int, now_s: float) -> tuple[list[bus.Sample | bus.DeviceEvent],
                                                                         list[proto.Message]]:
        """Decode received bytes: (bus messages to publish, frames to write now — a travel-limit STOP)."""
        out: list[bus.Sample | bus.DeviceEvent] = []
        writes: list[proto.Message] = []
        for msg in self.decoder.feed(data):
            if isinstance(msg, proto.Sample):
                out.append(self._on_sample(msg, host_rx_ns))
                stop = self._enforce_travel(now_s)
                if stop is not None:
                    writes.append(stop)
            elif isinstance(msg, proto.Event):
                ev = event_to_bus(msg)
                if ev is None:
                    self.unknown_events += 1
                else:
                    out.append(ev)
            elif isinstance(msg, proto.Hello):
                self.counts_mismatch = msg.counts_per_rev != self.params.encoder.counts_per_rev
                out.append(hello_to_bus(msg))
            else:  # a host → device packet echoed back: not ours to publish
                self.unknown_events += 1
        return out, writes

    def _on_sample(self, s: proto.Sample, host_rx_ns: int) -> bus.Sample:
        self.seqs.observe(s.seq, s.device_time_us)
        self._rx_ring[s.seq % LOOP_LATENCY_RING] = (s.seq, host_rx_ns)
        if self._laser_unmask_us is not None and s.device_time_us >= self._laser_unmask_us:
            self.laser_masked, self._laser_unmask_us = False, None
        out = sample_to_bus(self.params, s, host_rx_ns, self.laser_masked)
        self.last_x1_m = out.x1_m
        self.last_device_time_us = s.device_time_us
        self.last_flags = s.flags
        return out

    def _enforce_travel(self, now_s: float) -> proto.Command | None:
        """STOP at once if the command being executed has carried x1 past a soft limit."""
        if self.state == "active" and self._drives_beyond_travel(self._active_velocity_mps):
            self.travel_stops += 1
            self.commands_rejected += 1
            self._count_reject("beyond_travel")
            return self._stop(now_s)
        return None

    # ---- bus → device --------------------------------------------------------------------------------

    def on_command(self, cmd: bus.Command, now_s: float) -> Verdict:
        """Validate the supervisor's command: forward it, or reject it and STOP instead."""
        reason = self._check(cmd)
        if reason is not None:
            self.commands_rejected += 1
            self._count_reject(reason)
            return Verdict(self._stop(now_s), reason)
        self._last_cmd_seq = cmd.seq
        self._last_valid_s = now_s
        velocity = cmd.velocity_mps if cmd.enable else 0.0
        self.state = "active"
        self._active_velocity_mps = velocity
        return Verdict(self._frame(velocity, cmd.enable))

    def record_loop_latency(self, source_seq: int, written_ns: int) -> None:
        """An accepted command's frame for sample ``source_seq`` was written at ``written_ns`` (host wall clock)."""
        seq, rx_ns = self._rx_ring[source_seq % LOOP_LATENCY_RING]
        if seq == source_seq and len(self._loop_latency_us) < LOOP_LATENCY_MAX_KEPT:
            self._loop_latency_us.append((written_ns - rx_ns) // 1000)

    def _check(self, cmd: bus.Command) -> RejectReason | None:
        if not self.supervisor_alive:
            return "supervisor_absent"
        if self._last_cmd_seq is not None and cmd.seq <= self._last_cmd_seq:
            return "seq_not_increasing"
        v = cmd.velocity_mps
        if not math.isfinite(v):
            return "velocity_not_finite"
        if not cmd.enable or v == 0.0:
            return None  # a stop or a hold never drives anywhere
        if abs(v) > self.limits.max_speed_mps * (1.0 + SPEED_TOLERANCE):
            return "over_speed"
        if self.last_x1_m is None:
            return "no_position"
        if self._drives_beyond_travel(v):
            return "beyond_travel"
        return None

    def _drives_beyond_travel(self, velocity_mps: float) -> bool:
        x1 = self.last_x1_m
        if x1 is None or velocity_mps == 0.0:
            return False
        return (velocity_mps > 0.0 and x1 >= self.limits.soft_high_m) or (
            velocity_mps < 0.0 and x1 <= self.limits.soft_low_m)

    def on_supervisor_liveliness(self, alive: bool, now_s: float) -> proto.Command | None:
        """The supervisor's token came or went; gone → STOP now. A new token restarts its command counter."""
        was = self.supervisor_alive
        self.supervisor_alive = alive
        if alive and not was:
            self._last_cmd_seq = None
        if was and not alive:
            self.supervisor_losses += 1
        if not alive and was and self.state == "active":
            self.stale_stops += 1
            return self._stop(now_s)
        return None

    def tick(self, now_s: float) -> proto.Command | None:
        """Called often (~100 Hz): the staleness STOP, then STOP heartbeats while not active."""
        if not self.connected:
            return None
        if self.state == "active":
            if self._last_valid_s is not None and now_s - self._last_valid_s <= self.limits.command_stale_s:
                return None
            self.stale_stops += 1
            return self._stop(now_s)
        if self._last_stop_s is None or now_s - self._last_stop_s >= self.limits.stop_heartbeat_s:
            return self._stop(now_s)
        return None

    def reset_frame(self) -> proto.Reset:
        """RESET for the device (operator's ``Control(action="reset")``): clears latched end/timeout stops."""
        self._frame_seq = (self._frame_seq + 1) % U32_MODULO
        return proto.Reset(self._frame_seq)

    def shutdown_stop(self, now_s: float) -> proto.Command:
        """The last frame before the port closes."""
        return self._stop(now_s)

    def _stop(self, now_s: float) -> proto.Command:
        self.state = "stopped" if self.state != "idle" else "idle"
        self._active_velocity_mps = 0.0
        self._last_stop_s = now_s
        return self._frame(0.0, False)

    def _frame(self, velocity_mps: float, enable: bool) -> proto.Command:
        self._frame_seq = (self._frame_seq + 1) % U32_MODULO
        if self.connected:
            self.commands_sent += 1  # what reaches the port; while disconnected the shell drops the frame
        return proto.Command(self._frame_seq, velocity_mps, enable)

    def _count_reject(self, reason: str) -> None:
        self.rejects[reason] = self.rejects.get(reason, 0) + 1

    # ---- faults and the link -------------------------------------------------------------------------

    def on_inject(self, inject: bus.Inject) -> bool:
        """``block_laser`` / ``unblock_laser`` aimed at the driver; returns whether it applied."""
        if inject.target != "driver":
            return False
        if inject.kind == "block_laser":
            self.laser_masked = True
            self._laser_unmask_us = None
            if inject.duration_s is not None and self.last_device_time_us is not None:
                self._laser_unmask_us = self.last_device_time_us + round(inject.duration_s * 1e6)
            return True
        if inject.kind == "unblock_laser":
            self.laser_masked, self._laser_unmask_us = False, None
            return True
        return False

    def on_connected(self) -> None:
        """The port is (re)open: fresh decoder and seq baseline; commands resume only once valid ones arrive."""
        self._absorb_decoder()
        self.decoder = proto.FrameDecoder()
        self.seqs.forget()
        self.connected = True
        self._last_stop_s = None  # the next tick sends a STOP straight away

    def on_disconnected(self) -> None:
        self.connected = False
        if self.state == "active":
            self.state = "stopped"
            self._active_velocity_mps = 0.0

    def _absorb_decoder(self) -> None:
        st, base = self.decoder.stats, self.decoder_base
        for name in ("frames_ok", "crc_errors", "bad_frames", "overflows", "bytes_discarded", "resyncs"):
            setattr(base, name, getattr(base, name) + getattr(st, name))
        self.decoder.stats = proto.DecoderStats()

    def link_status(self, extra_rejected: int = 0) -> bus.LinkStatus:
        """Link health since start; ``extra_rejected`` adds command payloads the bus runtime could not decode.

        Starts a new rate window and hands over the closed-loop latencies (call it once per status period).
        """
        st, base = self.decoder.stats, self.decoder_base
        latencies, self._loop_latency_us = self._loop_latency_us, []
        return bus.LinkStatus(
            frames=base.frames_ok + st.frames_ok, crc_errors=base.crc_errors + st.crc_errors,
            bad_frames=base.bad_frames + st.bad_frames + base.overflows + st.overflows,
            resyncs=base.resyncs + st.resyncs, seq_gaps=self.seqs.gaps, rate_hz=self.seqs.take_rate_hz(),
            port=self.port, connected=self.connected, commands_sent=self.commands_sent,
            commands_rejected=self.commands_rejected + extra_rejected, stale_stops=self.stale_stops,
            loop_latency_us=latencies, supervisor_losses=self.supervisor_losses)
