"""How late this machine alone makes a periodic task: the floor under every latency figure we measure.

Prints one JSON line. One process, nothing else of ours running, sleeps 1 ms in a loop for ``--duration`` s
and records each sleep's overshoot. A freeze of the host (a descheduled vCPU: the hypervisor runs something
else) shows as one long overshoot. From them, the share of wall time the host was frozen, and the lateness a
stream of periodic deadlines would suffer from the freezes alone: a freeze of ``o`` ms delays the deadlines
that fall inside it by 0..``o`` ms, so ``max(0, o - x)`` ms of them by more than ``x``. ``implied_p99_ms`` is
the ``x`` that 1 % of such deadlines exceed: no closed loop on this host can have a lower p99, whatever it
does (issue 6 asks for 5 ms at 1 kHz). The baseline, measured in the same run: the loop's own median
overshoot (a healthy wake-up), so ``ratio_p99_to_median`` says how much the freezes, not the sleeps, set p99.

``python benchmarks/bench_host_freeze.py [--duration S]`` (default 20 s).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

PERIOD_S = 1e-3
THRESHOLDS_MS = (1.0, 5.0, 20.0)


def overshoots_ms(duration_s: float) -> tuple[list[float], float]:
    """Each 1 ms sleep's overshoot (ms), and the wall time they cover (ms)."""
    over: list[float] = []
    t0 = time.perf_counter()
    end = t0 + duration_s
    while True:
        t = time.perf_counter()
        if t >= end:
            break
        time.sleep(PERIOD_S)
        over.append((time.perf_counter() - t - PERIOD_S) * 1e3)
    return over, (time.perf_counter() - t0) * 1e3


def late_share(over_ms: list[float], wall_ms: float, x_ms: float) -> float:
    """Share of periodic deadlines the freezes alone delay by more than ``x_ms``."""
    return sum(o - x_ms for o in over_ms if o > x_ms) / wall_ms


def implied_quantile_ms(over_ms: list[float], wall_ms: float, share: float) -> float:
    """The lateness that ``share`` of periodic deadlines exceed (bisection on ``late_share``, 0.01 ms)."""
    lo, hi = 0.0, max(over_ms, default=0.0)
    while hi - lo > 0.01:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if late_share(over_ms, wall_ms, mid) > share else (lo, mid)
    return round(hi, 2)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=20.0, help="seconds measured (default 20)")
    args = p.parse_args()
    if not args.duration >= 0.1:
        p.error(f"--duration {args.duration:g}: expected at least 0.1 s")
    over, wall_ms = overshoots_ms(args.duration)
    median = statistics.median(over)
    p99 = implied_quantile_ms(over, wall_ms, 0.01)
    out: dict[str, object] = {
        "bench": "host_freeze", "duration_s": round(wall_ms / 1e3, 1), "sleeps": len(over),
        "median_overshoot_ms": round(median, 3), "longest_freeze_ms": round(max(over), 1),
        **{f"freezes_over_{x:g}ms": sum(o > x for o in over) for x in THRESHOLDS_MS},
        **{f"frozen_share_over_{x:g}ms": round(sum(o for o in over if o > x) / wall_ms, 4) for x in THRESHOLDS_MS},
        **{f"deadlines_late_over_{x:g}ms": round(late_share(over, wall_ms, x), 4) for x in THRESHOLDS_MS},
        "implied_p99_ms": p99, "implied_p999_ms": implied_quantile_ms(over, wall_ms, 0.001),
        "ratio_p99_to_median": round(p99 / median, 1) if median > 0 else None,
        "target_p99_ms": 5.0, "cpu_count": os.cpu_count(), "load_1min": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
