"""What the operator sees during a session: the latest bus messages folded into one status, as a panel or a line.

Pure bookkeeping (no bus, no clock of its own): the launcher feeds it every message it receives and the host's
monotonic time, and asks for a rich table (``render``, the live panel at ~4 Hz) or one text line
(``line``, once a second when stdout is not a terminal). Rates are messages per second of host time over the
last ``RATE_WINDOW_S``: they are about the pipeline's health, not about the device's clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from magrehab.contracts.device import FLAG_END_STOP_LATCHED, FLAG_MOTOR_ENABLED, FLAG_TIMEOUT_STOP
from magrehab.contracts.messages import Estimate, Event, LinkStatus, Sample, Setpoint, SupervisorState

if TYPE_CHECKING:
    from rich.table import Table

RATE_WINDOW_S = 1.0
MM_PER_M = 1000.0


class RateMeter:
    """Messages per second over the last completed window of ``RATE_WINDOW_S``.

    Counted by seq when given: the launcher sees the high-rate streams downsampled (session.LAUNCHER_VIEW_HZ),
    so a message that advances seq by 10 stands for 10 messages.
    """

    def __init__(self, window_s: float = RATE_WINDOW_S) -> None:
        self.window_s = window_s
        self.count = 0
        self.rate_hz = 0.0
        self._window_start_s: float | None = None
        self._window_count = 0
        self._last_seq: int | None = None

    def add(self, now_s: float, seq: int | None = None) -> None:
        n = 1
        if seq is not None:
            last, self._last_seq = self._last_seq, seq
            n = seq - last if last is not None and seq > last else 1
        self.count += n
        self.update(now_s)
        self._window_count += n

    def update(self, now_s: float) -> None:
        if self._window_start_s is None:
            self._window_start_s = now_s
            return
        elapsed = now_s - self._window_start_s
        if elapsed >= self.window_s:
            self.rate_hz = self._window_count / elapsed
            self._window_start_s, self._window_count = now_s, 0


@dataclass
class SessionStatus:
    """The session as the launcher last heard it."""

    session: str
    expected_nodes: tuple[str, ...]
    alive: dict[str, bool] = field(default_factory=dict)
    samples: RateMeter = field(default_factory=RateMeter)
    estimates: RateMeter = field(default_factory=RateMeter)
    setpoints: RateMeter = field(default_factory=RateMeter)
    sample: Sample | None = None
    estimate: Estimate | None = None
    setpoint: Setpoint | None = None
    supervisor: SupervisorState | None = None
    link: LinkStatus | None = None
    last_event: Event | None = None
    malformed: dict[str, int] = field(default_factory=dict)
    protocol_done: bool = False
    started_s: float | None = None
    viewer_lag_ms: int | None = None
    """The live viewer's lag as the viz node measures it (its status ``viewer_lag_ms``; None: no viewer)."""

    # -- feeding ---------------------------------------------------------------------------------------
    def on_alive(self, node: str, alive: bool) -> None:
        self.alive[node] = alive

    def on_sample(self, s: Sample, now_s: float) -> None:
        self.sample = s
        self.samples.add(now_s, s.seq)

    def on_estimate(self, e: Estimate, now_s: float) -> None:
        self.estimate = e
        self.estimates.add(now_s, e.seq)

    def on_setpoint(self, sp: Setpoint, now_s: float) -> None:
        self.setpoint = sp
        self.setpoints.add(now_s, sp.seq)
        if sp.done:
            self.protocol_done = True

    def on_event(self, ev: Event) -> None:
        if ev.kind == "node_status":
            self.malformed[ev.source] = sum(v for k, v in ev.data.items()
                                            if k.startswith("malformed.") and isinstance(v, int))
            if ev.source == "viz" and isinstance(ev.data.get("viewer_lag_ms"), int):
                self.viewer_lag_ms = ev.data["viewer_lag_ms"]
        elif ev.kind == "protocol_done":
            self.protocol_done = True
            self.last_event = ev
        else:
            self.last_event = ev

    def tick(self, now_s: float) -> None:
        """Close the rate windows even when nothing arrives (a silent stream shows 0 Hz)."""
        for meter in (self.samples, self.estimates, self.setpoints):
            meter.update(now_s)

    # -- reading ---------------------------------------------------------------------------------------
    @property
    def all_alive(self) -> bool:
        return all(self.alive.get(n, False) for n in self.expected_nodes)

    def nodes_text(self) -> str:
        return " ".join(f"{n}:{'up' if self.alive.get(n) else 'DOWN'}" for n in self.expected_nodes)

    def viewer_lag_text(self) -> str:
        return "-" if self.viewer_lag_ms is None else f"{self.viewer_lag_ms / 1000:.2f} s"

    def line(self, now_s: float) -> str:
        """One plain line (non-interactive runs)."""
        t = 0.0 if self.started_s is None else now_s - self.started_s
        s, e, sp = self.sample, self.estimate, self.setpoint
        parts = [f"t={t:6.1f}s", f"samples {self.samples.rate_hz:5.1f} Hz",
                 f"estimates {self.estimates.rate_hz:5.1f} Hz",
                 f"x1 {_mm(s.x1_m if s else None)}", f"x2 {_mm(e.fused.x2_m if e else None)}",
                 f"offset {_mm(e.offset_m if e else None)}±{_mm(e.offset_sigma_m if e else None, 2)}",
                 f"laser {e.laser_health if e else '-'}", f"mode {e.mode if e else '-'}",
                 f"setpoint {_mm(sp.velocity_mps if sp else None)}/s step {sp.step_index if sp else '-'} "
                 f"{sp.phase if sp else '-'}",
                 f"supervisor {self.supervisor.state if self.supervisor else '-'}",
                 f"motor {_motor(s.flags) if s else '-'}", f"viewer lag {self.viewer_lag_text()}",
                 f"nodes {self.nodes_text()}"]
        return " | ".join(parts)

    def render(self, now_s: float) -> Table:
        """The live panel."""
        from rich.table import Table  # here: `session status` (a line of text) answers faster without rich

        t = 0.0 if self.started_s is None else now_s - self.started_s
        s, e, sp, link = self.sample, self.estimate, self.setpoint, self.link
        table = Table(title=f"magrehab session {self.session}  t = {t:.1f} s", show_header=False, expand=False)
        table.add_column("what", style="bold")
        table.add_column("value")
        table.add_row("nodes", " ".join(
            f"[green]{n}[/]" if self.alive.get(n) else f"[red]{n} DOWN[/]" for n in self.expected_nodes))
        table.add_row("rates", f"samples {self.samples.rate_hz:.1f} Hz, estimates {self.estimates.rate_hz:.1f} Hz, "
                               f"set-points {self.setpoints.rate_hz:.1f} Hz")
        table.add_row("bottom x1", f"{_mm(s.x1_m if s else None)}   motor {_motor(s.flags) if s else '-'}")
        table.add_row("top x2 (fused)", _mm(e.fused.x2_m if e else None))
        table.add_row("offset", f"{_mm(e.offset_m if e else None, 2)} ± {_mm(e.offset_sigma_m if e else None, 2)}"
                                f"   coupling {e.coupling_force_n:+.2f} N" if e else "-")
        table.add_row("laser / mode", f"{e.laser_health} / {e.mode}" if e else "-")
        table.add_row("set-point", f"{_mm(sp.velocity_mps)}/s → target {_mm(sp.target_m)}" if sp else "-")
        table.add_row("protocol", f"step {sp.step_index} {sp.phase}{'  DONE' if sp.done else ''}" if sp else "-")
        table.add_row("supervisor", f"{self.supervisor.state} ({self.supervisor.reason})" if self.supervisor else "-")
        table.add_row("link", f"{'connected' if link.connected else 'DISCONNECTED'} {link.port}: {link.frames} frames, "
                              f"{link.rate_hz:.0f} Hz, {link.crc_errors} CRC errors, {link.seq_gaps} lost, "
                              f"{link.commands_sent} commands, {link.commands_rejected} rejected, "
                              f"{link.stale_stops} stale stops" if link else "-")
        lag = self.viewer_lag_text()
        table.add_row("viewer lag", f"[red]{lag}[/]" if (self.viewer_lag_ms or 0) > 1000 else lag)
        bad = sum(self.malformed.values())
        table.add_row("malformed", f"{bad} dropped" + (f" ({self.malformed})" if bad else ""))
        ev = self.last_event
        table.add_row("last event", f"[{ev.level}] {ev.source}: {ev.kind} {ev.text}" if ev else "-")
        return table


def _mm(x_m: float | None, digits: int = 1) -> str:
    if x_m is None or not math.isfinite(x_m):
        return "-"
    return f"{x_m * MM_PER_M:.{digits}f} mm"


def _motor(flags: int) -> str:
    words = ["enabled" if flags & FLAG_MOTOR_ENABLED else "off"]
    if flags & FLAG_END_STOP_LATCHED:
        words.append("END-STOP")
    if flags & FLAG_TIMEOUT_STOP:
        words.append("TIMEOUT")
    return " ".join(words)
