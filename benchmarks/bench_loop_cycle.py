"""The composed loop's per-sample work, frame in → command out (``ControlCycle.received``), back to back and paced.

Prints one JSON line. In this process, the simulated firmware (``SimulatedFirmware``, the simulator's C core)
sends its frames straight to a ``ControlCycle`` with the real cores (driver, dual estimator, scheduler,
supervisor), whose commands go straight back; no port, bus or thread. The same samples run **back to back**
(the baseline: caches and branch predictors warm from the sample before) and **paced** at the 200 Hz and 1 kHz
sample periods (a sleep between samples, as in a session: the host's other work runs meanwhile). The ratio is
what the host adds to the loop's own work by the time a sample arrives (docs/performance.md).

``python benchmarks/bench_loop_cycle.py [--samples N]`` (default 2000 per run).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from magrehab.contracts.config import load_platform  # noqa: E402
from magrehab.contracts.keys import SessionKeys  # noqa: E402
from magrehab.contracts.paths import DEFAULT_PROTOCOL  # noqa: E402
from magrehab.drivers.driver_core import DriverCore, DriverLimits  # noqa: E402
from magrehab.drivers.sim.firmware import SimulatedFirmware  # noqa: E402
from magrehab.estimation.estimator import DualEstimator  # noqa: E402
from magrehab.nodes.control_cycle import ControlCycle, LoopClocks  # noqa: E402
from magrehab.scheduler.protocol_file import load_protocol  # noqa: E402
from magrehab.scheduler.trajectory import TrajectoryScheduler  # noqa: E402
from magrehab.supervisor.supervisor_core import SupervisorCore  # noqa: E402
from magrehab.supervisor.watchdog import SafetyLimits  # noqa: E402

PERIODS_S = (0.005, 0.001)
"""Pauses between samples: the 200 Hz and 1 kHz sample periods (the samples themselves are the shipped platform
file's rate)."""
WARMUP_SAMPLES = 300
"""Samples before timing starts: the protocol has begun, the filters have settled."""


class _FirmwarePort:
    """The cycle's port: its frames go to the simulated firmware at once."""

    url = "bench"
    broken: str | None = None

    def __init__(self, fw: SimulatedFirmware) -> None:
        self.fw = fw

    def write(self, frame: bytes) -> bool:
        self.fw.receive(frame)
        return True


def _frames(fw: SimulatedFirmware) -> bytes:
    """Physics steps until the firmware has sent something: its bytes."""
    while True:
        out = b"".join(raw for raw, _ in fw.tick_frames())
        if out:
            return out


def run(params, samples: int, period_s: float) -> list[int]:
    """ns per ``received`` call of ``samples`` samples, ``period_s`` apart (0: back to back)."""
    fw = SimulatedFirmware(params)
    put_count = [0]

    def put(_key: str, _msg: object) -> None:
        put_count[0] += 1

    estimator = DualEstimator(params)
    model = estimator.model
    cycle = ControlCycle(SessionKeys("bench"), params, _FirmwarePort(fw), put,
                         LoopClocks(time.monotonic, time.time_ns),
                         DriverCore(params, "bench", DriverLimits.from_params(params)), estimator,
                         TrajectoryScheduler(load_protocol(DEFAULT_PROTOCOL, params), params),
                         SupervisorCore(params, SafetyLimits(model.peak_force_n, model.critical_offset_m)), "bench")
    cycle.opened(time.monotonic())
    cycle.start()
    for _ in range(WARMUP_SAMPLES):
        cycle.received(_frames(fw))
    out: list[int] = []
    clock, sleep = time.perf_counter_ns, time.sleep
    for _ in range(samples):
        data = _frames(fw)
        if period_s:
            sleep(period_s)
        t0 = clock()
        cycle.received(data)
        out.append(clock() - t0)
    return out


def _us(values: list[int]) -> dict[str, float]:
    v = sorted(values)
    return {"p50_us": round(v[len(v) // 2] / 1e3, 1), "p90_us": round(v[int(0.9 * len(v))] / 1e3, 1),
            "p99_us": round(v[int(0.99 * len(v))] / 1e3, 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=2000, help="samples timed per run (default 2000)")
    a = p.parse_args()
    if a.samples < 100:
        p.error(f"--samples {a.samples}: expected at least 100")
    params = load_platform()
    gc.disable()  # as in the control process (gc.freeze, collections at safe points)
    result: dict = {"bench": "loop_cycle", "samples": a.samples, "load_1min": round(os.getloadavg()[0], 2)}
    hot = _us(run(params, a.samples, 0.0))
    result["back_to_back"] = hot
    for period_s in PERIODS_S:
        paced = _us(run(params, a.samples, period_s))
        result[f"paced_{period_s * 1e3:g}ms"] = {**paced, "ratio_p50_to_back_to_back":
                                                 round(paced["p50_us"] / hot["p50_us"], 2)}
    sys.stdout.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
