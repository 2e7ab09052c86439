"""``magrehab replay`` composed (the default): the recording through the estimator and supervisor in this process.

Why not the bus (``--isolate`` keeps it, app/replay_session.py): a replay is open loop and reads a file, so
nothing needs another process — four processes, Zenoh and the flow control that keeps them deterministic cost
seconds of start-up and most of the CPU. Here one thread runs ``nodes.replay_cycle.ReplayCycle`` over the
schedule (``viz.replay.build_schedule``) and hands every message, the replayed ones and the recomputed ones, to
the viz node's own cores: ``VizMapper`` → ``StreamBatcher`` → ``RerunLogger`` (columns, full rate to the file every
``FILE_WRITE_PERIOD_S``; decimated to a live viewer when there is one). OUT gets what the viz node would have
recorded on the bus, so ``report`` cannot tell; no Zenoh, typer or pydantic is imported.

Stdout: ``magrehab-session: replaying …``, ``progress`` lines for the bar, then
``magrehab-replay: done samples=… speed_x=… drained=True`` (as the bus replay says it). Exit 0 when every
sample was estimated and commanded; a bad file or flag: one line, exit 2 (raised before anything is written).
"""

from __future__ import annotations

import gc
import math
import signal
import sys
import time
from typing import TYPE_CHECKING, Any

from magrehab.app.replay_plan import REPLAY_INPUT_STALE_S, REPLAY_PAIR_WAIT_S, REPLAY_PENDING_MAX, ReplayPlan

if TYPE_CHECKING:
    from magrehab.app.replay_recorder import FileWriter

CLOCK_EVERY = 64
"""Schedule items between two readings of the wall clock at ``--speed max`` (writes, progress, signals)."""
PROGRESS_PERIOD_S = 0.2
PACE_SLEEP_S = 0.005
"""Longest sleep while a paced replay waits for the next sample's due time (the viewer and file keep going)."""
SESSION_PREFIX = "magrehab-session: "
REPLAY_PREFIX = "magrehab-replay: "


def _say(text: str) -> None:
    print(SESSION_PREFIX + text, flush=True)


class _Stop:
    """SIGINT / SIGTERM / SIGHUP: finish the file and leave (the loop checks ``asked`` between items)."""

    def __init__(self) -> None:
        self.asked = 0
        self.previous: dict[int, Any] = {}

    def __enter__(self) -> _Stop:
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            self.previous[s] = signal.signal(s, self._on)
        return self

    def _on(self, _signum: int, _frame: Any) -> None:
        self.asked += 1

    def __exit__(self, *_exc: object) -> None:
        for s, h in self.previous.items():
            signal.signal(s, h)


def run_composed_replay(opts: ReplayPlan, writer: FileWriter | None = None) -> int:
    """Replay the recording as ``opts`` says; the exit code (0: every sample estimated and commanded).

    ``writer``: started early by the CLI (app/replay_recorder.py), the process that writes OUT beside the loop;
    None: the recorder writes from this thread."""
    from magrehab.app.replay_progress import ProgressBar
    from magrehab.app.replay_recorder import FILE_FLUSH_TIMEOUT_S, Recorder, RecorderGone
    from magrehab.contracts.calibration import load_believed
    from magrehab.contracts.config import load_platform
    from magrehab.estimation.estimator import DualEstimator
    from magrehab.estimation.model import PlatformModel
    from magrehab.nodes.replay_cycle import ReplayCycle
    from magrehab.supervisor.supervisor_core import SupervisorCore
    from magrehab.supervisor.supervisor_duties import SupervisorDuties
    from magrehab.supervisor.watchdog import SafetyLimits
    from magrehab.viz.replay import REPLAYED_KINDS, build_schedule
    from magrehab.viz.replay_flow import device_span_s
    from magrehab.viz.replay_inputs import read_replay_inputs

    rec = opts.rec or read_replay_inputs(opts.recording, REPLAYED_KINDS)
    schedule = build_schedule(rec, opts.from_s, opts.to_s)  # prepare_replay checked the window
    try:
        recorder = Recorder(opts, writer)  # the writer imports and writes while this process runs the loop
    except RecorderGone as e:
        return _recorder_failed(e, opts.record)
    params = load_believed(load_platform(opts.platform), opts.calibration)
    estimator = DualEstimator(params)  # loads the numba kernels (estimation/jit.py)
    gc.freeze()  # the inputs, the schedule and the kernels' objects never change: no collection scans them again
    model = PlatformModel.from_params(params)
    core = SupervisorCore(params, SafetyLimits(model.peak_force_n, model.critical_offset_m))
    duties = SupervisorDuties(core, input_stale_s=REPLAY_INPUT_STALE_S, pair_wait_s=REPLAY_PAIR_WAIT_S,
                              restart_check=False, pending_max=REPLAY_PENDING_MAX)
    cycle = ReplayCycle(params, estimator, duties, recorder.put, time.time_ns)
    speed = opts.speed
    _say(f"recording {recorder.path}; viewer {recorder.viewer_line}")
    _say(f"replaying {opts.recording} at {'max speed' if math.isinf(speed) else f'{speed!r}x'} into "
         f"{recorder.path} (composed: one loop, {'its file writer beside it' if writer else 'recorder inline'})")
    bar = ProgressBar(opts.span_s, opts.status_panel)
    try:
        with _Stop() as stop:
            stopped, publish_s, wall_s = _run(opts, schedule, cycle, recorder, bar, stop)
    except RecorderGone as e:
        bar.close()
        return _recorder_failed(e, recorder.path)
    bar.close()
    if recorder.flush_timeouts:
        _say(f"warning: {recorder.flush_timeouts} file flushes took over {FILE_FLUSH_TIMEOUT_S:g} s (a loaded "
             "machine); the recording was completed at the end")
    drained = cycle.complete()  # every sample fed was decided (as the bus replay's done line says it)
    device_s = device_span_s(schedule, cycle.samples)
    print(f"{REPLAY_PREFIX}done samples={cycle.samples} decided={cycle.decided} last_seq={cycle.last_seq} "
          f"publish_s={publish_s:.3f} wall_s={wall_s:.3f} device_s={device_s:.3f} speed_x={device_s / wall_s:.2f} "
          f"samples_per_s={cycle.samples / wall_s:.0f} drained={drained}", flush=True)
    reason = "interrupted" if stopped else "replay done" if drained else "not every sample was decided"
    _say(f"{opts.session} ended: {reason}; {cycle.samples} samples, {cycle.decided} decided; recording "
         f"{recorder.path}")
    if drained and (not stopped or opts.loop):  # a loop ends when the operator says so
        return 0
    sys.stderr.write(f"magrehab: error: replay incomplete: {reason}\n")
    return 1


def _recorder_failed(e: Exception, path: Any) -> int:
    sys.stderr.write(f"magrehab: error: the replay's file writer failed ({e}); {path} is incomplete\n")
    return 1


def _run(opts: ReplayPlan, schedule: Any, cycle: Any, recorder: Any, bar: Any, stop: _Stop
         ) -> tuple[bool, float, float]:
    """The loop over the schedule, then the recorder closed: (stopped, publish_s, wall_s)."""
    from magrehab.viz.replay import due_s
    from magrehab.viz.replay_flow import device_span_s

    speed = opts.speed
    clock = time.monotonic
    paced = math.isfinite(speed)
    stopped = False
    t_start = clock()
    next_report = t_start + PROGRESS_PERIOD_S
    cycle.start()
    for n, (_k, item) in enumerate(schedule.passes(opts.loop), 1):
        sample = item.topic == "sample"
        if paced and sample:
            due = t_start + due_s(item.device_time_us, schedule.first_time_us, speed)
            while (now := clock()) < due and not stop.asked:
                recorder.tick(now, cycle.samples)
                time.sleep(min(PACE_SLEEP_S, due - now))
        if stop.asked:
            stopped = True
            break
        cycle.feed(item)
        if n % CLOCK_EVERY and not (paced and sample):
            continue
        now = clock()
        recorder.tick(now, cycle.samples)
        if now >= next_report:
            next_report = now + PROGRESS_PERIOD_S
            bar.update({"samples": str(cycle.samples), "device_s": f"{device_span_s(schedule, cycle.samples)}",
                        "wall_s": f"{now - t_start}"})
    cycle.stop()
    publish_s = clock() - t_start
    recorder.close()
    wall_s = max(clock() - t_start, 1e-9)
    return stopped, publish_s, wall_s
