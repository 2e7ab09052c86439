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

import argparse
import gc
import math
import signal
import sys
import time
import uuid
from typing import Any

from magrehab.app.replay_plan import REPLAY_INPUT_STALE_S, REPLAY_PAIR_WAIT_S, REPLAY_PENDING_MAX, ReplayPlan

FILE_WRITE_PERIOD_S = 0.5
"""Wall seconds between file writes (the viz node's ``--file-flush-period``): a killed replay loses ≤ ~0.5 s."""
MAX_SPEED_WRITE_SAMPLES = 2048
"""At ``--speed max``, samples at least between two file writes as well: each write costs a ``send_columns`` per
entity and a flush, so on a loaded machine (slower in wall time) writes every 0.5 s cost more than the replay."""
VIEWER_PERIOD_S = 0.5
"""Wall seconds between sends to a live viewer (the viz node's ``--viewer-period``)."""
CLOCK_EVERY = 64
"""Schedule items between two readings of the wall clock at ``--speed max`` (writes, progress, signals)."""
VIEWER_CHECK_PERIOD_S = 1.0
"""A viewer gone away is dropped, a ``connect=URL`` one back is attached again (``LiveViewer.watch``)."""
PROGRESS_PERIOD_S = 0.2
PACE_SLEEP_S = 0.005
"""Longest sleep while a paced replay waits for the next sample's due time (the viewer and file keep going)."""
FINAL_FLUSH_TIMEOUT_S = 10.0
FILE_FLUSH_TIMEOUT_S = 2.0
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


def _viz_namespace(opts: ReplayPlan) -> argparse.Namespace:
    """What the bus replay's viz node would have been given (``app.viz_launch.viz_args``): its ``/meta`` and viewer."""
    from magrehab.viz.viewer import DEFAULT_MEMORY_LIMIT

    return argparse.Namespace(participant=opts.participant, protocol=opts.protocol, scenario=opts.scenario,
                              sim=opts.sim, platform=opts.platform, calibration=opts.calibration, bind=opts.bind,
                              viewer_port=0, web_viewer_port=0, memory_limit=DEFAULT_MEMORY_LIMIT,
                              viewer_log=opts.run_dir / "viewer.log" if opts.run_dir else None)


def run_composed_replay(opts: ReplayPlan) -> int:
    """Replay the recording as ``opts`` says; the exit code (0: every sample estimated and commanded)."""
    from magrehab.app.replay_progress import ProgressBar
    from magrehab.app.viz_launch import display_limits
    from magrehab.contracts.calibration import load_believed
    from magrehab.contracts.config import load_platform
    from magrehab.estimation.estimator import DualEstimator
    from magrehab.estimation.model import PlatformModel
    from magrehab.nodes.replay_cycle import ReplayCycle
    from magrehab.supervisor.supervisor_core import SupervisorCore
    from magrehab.supervisor.supervisor_duties import SupervisorDuties
    from magrehab.supervisor.watchdog import SafetyLimits
    from magrehab.viz.replay import REPLAYED_KINDS, build_schedule, due_s
    from magrehab.viz.replay_flow import device_span_s
    from magrehab.viz.replay_inputs import read_replay_inputs

    rec = opts.rec or read_replay_inputs(opts.recording, REPLAYED_KINDS)
    schedule = build_schedule(rec, opts.from_s, opts.to_s)  # prepare_replay checked the window
    gc.freeze()  # the inputs and the schedule never change: no collection scans them again
    params = load_believed(load_platform(opts.platform), opts.calibration)
    model = PlatformModel.from_params(params)
    core = SupervisorCore(params, SafetyLimits(model.peak_force_n, model.critical_offset_m))
    duties = SupervisorDuties(core, input_stale_s=REPLAY_INPUT_STALE_S, pair_wait_s=REPLAY_PAIR_WAIT_S,
                              restart_check=False, pending_max=REPLAY_PENDING_MAX)
    recorder = _Recorder(opts, params, display_limits(load_platform(opts.platform)),
                         0 if math.isfinite(opts.speed) else MAX_SPEED_WRITE_SAMPLES)
    cycle = ReplayCycle(params, DualEstimator(params), duties, recorder.put, time.time_ns)
    speed = opts.speed
    _say(f"recording {recorder.path}; viewer {recorder.viewer_line}")
    _say(f"replaying {opts.recording} at {'max speed' if math.isinf(speed) else f'{speed!r}x'} into "
         f"{recorder.path} (composed: one process)")
    bar = ProgressBar(opts.span_s, opts.status_panel)
    clock = time.monotonic
    paced = math.isfinite(speed)
    stopped = False
    with _Stop() as stop:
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


class _Recorder:
    """The viz node's cores in this process: every message mapped, the file written every ``FILE_WRITE_PERIOD_S``
    (full rate, columns), a live viewer (when asked for) sent to every ``VIEWER_PERIOD_S``, decimated."""

    def __init__(self, opts: ReplayPlan, params: Any, limits: dict[str, float], write_min_samples: int) -> None:
        import json

        from magrehab.viz.batching import VIZ_INPUTS, StreamBatcher
        from magrehab.viz.blueprint import session_blueprint
        from magrehab.viz.logger import RerunLogger, file_sink, grpc_sink, open_stream
        from magrehab.viz.mapping import DisplayLimits, VizMapper, rail_geometry
        from magrehab.viz.session_meta import session_metadata
        from magrehab.viz.viewer import ViewerSpec, has_display

        assert opts.record is not None  # prepare_replay gives one
        self.path = opts.record
        self.path.parent.mkdir(parents=True, exist_ok=True)
        rail = rail_geometry(params)
        display = DisplayLimits(**limits)
        ns = _viz_namespace(opts)
        recording_id = str(uuid.uuid4())
        meta = json.dumps(session_metadata(ns, opts.session, recording_id, display), indent=1, allow_nan=True)
        name = f"{opts.participant} {opts.session}"
        blueprint = session_blueprint()
        self.mapper = VizMapper(display, rail)
        self.logger = RerunLogger(rail, display)
        self.logger.attach("file", open_stream(recording_id, file_sink(self.path, footer=True), blueprint), meta,
                           name)
        self.batcher = StreamBatcher(self.mapper, self.logger)
        self.handlers = {topic: getattr(self.mapper, method) for topic, _t, method, _u in VIZ_INPUTS}
        self.viewer = None
        self.viewer_line = "none"
        self.attach_viewer: Any = None
        spec = ViewerSpec.parse(opts.viewer, has_display=has_display())
        if spec.mode != "none":
            from magrehab.viz.live_viewer import LiveViewer

            self.viewer = LiveViewer(spec, ns)
            if self.viewer.proc is not None and not self.viewer.proc.wait_ready():
                self.mapper.note(f"viewer did not start ({self.viewer.describe()}); the recording has everything")
                self.viewer_line = f"did not start ({self.viewer.describe()}); recording only"
            else:
                self.attach_viewer = lambda: self.logger.attach(
                    "viewer", open_stream(recording_id, grpc_sink(self.viewer.url), blueprint, live=True), meta, name,
                    live=True)
                self.attach_viewer()
                self.viewer_line = self.viewer.describe()
        self.write_min_samples = write_min_samples
        self.flush_timeouts = 0
        """File writes whose flush to the OS outlasted ``FILE_FLUSH_TIMEOUT_S`` (the replay goes on)."""
        self._samples_written = 0
        now = time.monotonic()
        self._next_file = now + FILE_WRITE_PERIOD_S
        self._next_live = now + VIEWER_PERIOD_S
        self._next_watch = now + VIEWER_CHECK_PERIOD_S

    def put(self, topic: str, msg: Any) -> None:
        self.handlers[topic](msg)

    def tick(self, now: float, samples: int) -> None:
        """Between items (``samples`` fed so far): what is due to the viewer and to the file."""
        if self.attach_viewer is not None and now >= self._next_watch:  # the viz node's viewer watch
            self._next_watch = now + VIEWER_CHECK_PERIOD_S
            self.viewer.watch(self.logger, self.attach_viewer, self._warn, self.path)  # type: ignore[union-attr]
        if "viewer" in self.logger.streams and now >= self._next_live:
            self._next_live = now + VIEWER_PERIOD_S
            self.batcher.send_live()
        if now >= self._next_file and samples - self._samples_written >= self.write_min_samples:
            self._next_file = now + FILE_WRITE_PERIOD_S
            self._samples_written = samples
            try:
                self.batcher.write_file(FILE_FLUSH_TIMEOUT_S)
            except RuntimeError:  # "Flush timed out" (a loaded machine): written, on its way; close() flushes
                self.flush_timeouts += 1
            gc.collect(0)  # a safe point: the young objects only (the inputs were frozen at the start)

    def _warn(self, _kind: str, text: str) -> None:
        self.mapper.note(text)
        _say("warning: " + text)

    def close(self) -> None:
        """The rest to the file, then ``/meta/closed`` (a clean end, as the viz node marks it)."""
        self.batcher.write_file(FILE_FLUSH_TIMEOUT_S)
        self.logger.close(FINAL_FLUSH_TIMEOUT_S, (self.mapper.last_seq, self.mapper.counts))
        if self.viewer is not None and self.viewer.proc is not None:
            self.viewer.proc.stop()
