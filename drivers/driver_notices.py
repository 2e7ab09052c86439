"""Every Event the serial driver publishes, in one place: kind, level, text and data of each.

A ``Notice`` is an Event without its wall-clock stamp and source (the shell adds both when it publishes), so
the pure cores can say what happened and tests can read it. ``RejectPacer`` keeps a flood of rejected
commands to one ``command_rejected`` notice a second, with the count.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from magrehab.contracts import messages as bus

REJECT_NOTICE_PERIOD_S = 1.0
"""At most one ``command_rejected`` notice per second (with the count), so a rogue flood cannot flood events."""


@dataclass(frozen=True)
class Notice:
    kind: str
    level: bus.EventLevel
    text: str
    data: dict[str, Any] = field(default_factory=dict)
    device_time_us: int = bus.NO_DEVICE_TIME_US

    def event(self, source: str, wall_ns: int) -> bus.Event:
        return bus.Event(device_time_us=self.device_time_us, wall_ns=wall_ns, source=source, kind=self.kind,
                         level=self.level, text=self.text, data=dict(self.data))


def link_open(url: str, outage_s: float | None, attempts: int) -> Notice:
    """The port is open: for the first time (``outage_s`` None), or again after an outage."""
    return Notice("link_open" if outage_s is None else "link_restored", "info", f"port {url} open",
                  {"outage_s": 0.0 if outage_s is None else round(outage_s, 3), "attempts": attempts})


def link_fault(text: str) -> Notice:
    return Notice("link_fault", "error", text)


def travel_stop(x1_m: float | None) -> Notice:
    return Notice("travel_stop", "warning", "x1 reached a soft travel limit: driver stopped the motor",
                  {"x1_m": x1_m or 0.0})


def config_mismatch(platform_counts_per_rev: int) -> Notice:
    return Notice("config_mismatch", "error", "firmware counts_per_rev differs from the platform file: x1 is wrong",
                  {"platform_counts_per_rev": platform_counts_per_rev})


def stale_stop(command_stale_s: float) -> Notice:
    return Notice("stale_stop", "warning",
                  f"no valid command for {command_stale_s * 1000:.0f} ms: driver stopped the motor")


def reset(sent: bool) -> Notice:
    return Notice("reset_sent", "info", "RESET sent to the device") if sent else \
        Notice("reset_not_sent", "warning", "RESET not sent: port down")


def inject_refused(kind: str, permit: str = "start the driver with --allow-inject") -> Notice:
    """``permit``: how to allow it (the composed loop's session says its own flag)."""
    return Notice("inject_refused", "warning", f"inject {kind} refused: real hardware ({permit} to permit it)")


def inject_outcome(kind: str, applied: bool) -> Notice:
    return Notice("inject_applied" if applied else "inject_ignored", "info" if applied else "warning",
                  f"inject {kind} {'applied' if applied else 'not supported by the driver'}")


def supervisor_token(alive: bool, stopped: bool) -> Notice:
    return Notice("supervisor_alive" if alive else "supervisor_lost", "info" if alive else "warning",
                  f"supervisor token {'up' if alive else 'gone'}" + (": motor stopped" if stopped else ""))


class RejectPacer:
    """Rejected commands → at most one ``command_rejected`` notice per ``period_s`` (host seconds), counting the
    rejections since the last one."""

    def __init__(self, period_s: float = REJECT_NOTICE_PERIOD_S) -> None:
        self.period_s = period_s
        self.pending = 0
        self._last_s = -1e9

    def rejected(self, cmd: bus.Command, reason: str | None, now_s: float) -> Notice | None:
        self.pending += 1
        if now_s - self._last_s < self.period_s:
            return None
        notice = Notice("command_rejected", "warning", f"command rejected ({reason}): motor stopped",
                        {"reason": reason or "", "seq": cmd.seq, "velocity_mps": cmd.velocity_mps,
                         "count": self.pending}, cmd.device_time_us)
        self.pending, self._last_s = 0, now_s
        return notice
