"""The minimal supervisor's core: set-points become motor commands, nothing else (no safety logic yet).

It exists so a session can run end to end before the safety state machine lands (that issue replaces it):
it owns the command key — the one command authority of DESIGN §3.4 — and keeps the command stream alive as
the heartbeat the driver and the firmware watch. Pure: the caller passes the host's monotonic time, used
only for the freshness of set-points (a liveness question, never control).
"""

from __future__ import annotations

from supervisor.messages import Command, Control, Setpoint

SETPOINT_STALE_S = 0.1
"""A set-point older than this (host time) no longer moves the motor: the scheduler is gone or stuck."""

RUNNING, PAUSED, STOPPED = "running", "paused", "stopped"


class CommandForwarder:
    """Forwards fresh set-points as enabled commands; otherwise commands zero velocity, motor disabled."""

    def __init__(self) -> None:
        self.state = RUNNING
        self.reason = "started"
        self._seq = 0
        self._last_setpoint: Setpoint | None = None
        self._last_setpoint_s = float("-inf")

    @property
    def last_setpoint(self) -> Setpoint | None:
        return self._last_setpoint

    def on_setpoint(self, sp: Setpoint, now_s: float) -> Command:
        """The command for this set-point: forwarded while running, zero and disabled otherwise."""
        self._last_setpoint, self._last_setpoint_s = sp, now_s
        if self.state != RUNNING:
            return self._command(sp.seq, sp.device_time_us, 0.0, False)
        return self._command(sp.seq, sp.device_time_us, sp.velocity_mps, True)

    def on_control(self, c: Control) -> bool:
        """Apply an operator action; True if the state changed. ``stop`` latches until ``reset``."""
        before = self.state
        if c.action == "stop":
            self.state, self.reason = STOPPED, "operator stop"
        elif c.action == "pause" and self.state == RUNNING:
            self.state, self.reason = PAUSED, "operator pause"
        elif c.action == "resume" and self.state == PAUSED:
            self.state, self.reason = RUNNING, "operator resume"
        elif c.action == "reset" and self.state == STOPPED:
            self.state, self.reason = RUNNING, "operator reset"
        return self.state != before

    def heartbeat(self, now_s: float) -> Command | None:
        """Called periodically: a stop command when no fresh set-point drives the motor, else None."""
        if self.state == RUNNING and now_s - self._last_setpoint_s <= SETPOINT_STALE_S:
            return None
        sp = self._last_setpoint
        return self._command(sp.seq if sp else -1, sp.device_time_us if sp else -1, 0.0, False)

    def _command(self, source_seq: int, device_time_us: int, velocity_mps: float, enable: bool) -> Command:
        self._seq += 1
        return Command(seq=self._seq, source_seq=source_seq, device_time_us=device_time_us,
                       velocity_mps=velocity_mps, enable=enable)
