"""The timed part of a Zenoh ping-pong benchmark: wait for a match, then time N round trips (shared by the bus
benchmarks, so the plain and the secured bus are measured the same way)."""

from __future__ import annotations

import threading
import time

import zenoh


def wait_matched(ping: zenoh.Publisher, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not ping.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)


def round_trips_ns(ping: zenoh.Publisher, got: threading.Event, payload: bytes, warmup: int, rounds: int,
                   what: str) -> list[int]:
    """Sorted round-trip times (ns) of ``rounds`` pings after ``warmup``; ``got`` is set by the pong handler."""
    rtts = []
    for i in range(warmup + rounds):
        got.clear()
        t0 = time.perf_counter_ns()
        ping.put(payload)
        if not got.wait(2.0):
            raise RuntimeError(f"{what}: no pong for ping {i}")
        if i >= warmup:
            rtts.append(time.perf_counter_ns() - t0)
    rtts.sort()
    return rtts


def p50_p99_us(rtts_ns: list[int]) -> dict[str, float]:
    return {"p50_us": rtts_ns[len(rtts_ns) // 2] / 1e3, "p99_us": rtts_ns[int(len(rtts_ns) * 0.99)] / 1e3}
