"""The viz node: every bus message of the session → the .rrd recording (always) and a live viewer (optional).

A thin shell (DESIGN §3.1): ``magrehab.viz.mapping.VizMapper`` decides what to log, ``magrehab.viz.logger.RerunLogger``
sends it. Two streams (docs/viewer.md): the file gets every message at full rate, written and flushed to the OS
every ``--file-flush-period`` (0.5 s), so a SIGKILL of this node loses at most ~0.5 s (the file then has no
footer: ``magrehab recover FILE``); the live viewer gets them min/max-decimated (``magrehab.viz.decimate``),
one entity per plot, every ``--viewer-period`` (0.5 s), events at once. The viewer is a separate stream of the
same recording: if it dies or
disconnects, a warning Event goes on the bus and into the recording's event log, the viewer stream is
dropped, and the recording goes on (docs/recordings.md).

Run: ``python -m magrehab.nodes.viz --session S --record PATH [--viewer auto|spawn|web|none|connect=URL]
[--bind 127.0.0.1] [--participant NAME] [--protocol FILE] [--scenario FILE] [--critical-offset-m ...]``.
Stdout lines: ``magrehab-viz: recording PATH`` then ``magrehab-viz: viewer MODE [pid N] [url URL]``.

``--no-file-footer`` (the session launcher passes it): the file is written without Rerun's RRD footer. A
footer-writing ``FileSink`` keeps an in-memory manifest entry for every chunk until it closes; the file gets
~30 chunks (one per entity) every ``--file-flush-period``, ~7 000 a minute whatever the sample rate, and that
manifest grew the node by 55-93 MiB/min (docs/performance.md). Without it the node's memory is flat; a clean
stop then ends the file with the static ``/meta/closed`` entity instead (``magrehab.viz.recordings.closed_cleanly``),
and ``magrehab recover FILE`` adds a footer when one is wanted.
"""

from __future__ import annotations

import contextlib
import json
import math
import subprocess
import threading
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from magrehab.contracts.config import default_platform_path
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.keys import check_name
from magrehab.contracts.messages import (
    NO_DEVICE_TIME_US,
    Command,
    Control,
    DeviceEvent,
    Estimate,
    Event,
    Inject,
    LinkStatus,
    Sample,
    Setpoint,
    SupervisorState,
    Truth,
)
from magrehab.contracts.node_args import node_main, node_parser, open_node, parse_node_args
from magrehab.contracts.node_status import final_status_line, report_status_every
from magrehab.viz.blueprint import session_blueprint
from magrehab.viz.decimate import LiveDecimator
from magrehab.viz.logger import RerunLogger, file_sink, grpc_sink, open_stream
from magrehab.viz.mapping import DisplayLimits, VizMapper, concat_batches, rail_geometry
from magrehab.viz.recordings import CLOSED_ENTITY
from magrehab.viz.viewer import (
    DEFAULT_MEMORY_LIMIT,
    ViewerProcess,
    ViewerSpec,
    check_bind,
    has_display,
    reachable,
)

NODE_NAME = "viz"
LINE_PREFIX = "magrehab-viz: "
FILE_FLUSH_PERIOD_S = 0.5
"""Write and flush the file every 500 ms (the batches since the last write, full rate, as one chunk per entity):
a killed node loses ≤ ~0.5 s; fewer, larger chunks cost less CPU, load faster and take less room (each chunk
costs ~1-2 kB of schema: at 250 ms they were most of the file)."""
VIEWER_PERIOD_S = 0.5
"""Send the live viewer's decimated batches every 500 ms (events at once): each send is ~10 messages, and a
web viewer rendering in software takes in only ~10 messages a second here (docs/viewer.md; at 250 ms it fell
further behind); ≤ 0.5 s of the 1 s lag budget is this batching."""
LAG_PROBE_PERIOD_S = 1.0
"""How often the viewer's lag is measured (a blocking flush of the viewer stream, off the handler thread)."""
LAG_PROBE_TIMEOUT_S = 5.0
FILE_FLUSH_TIMEOUT_S = 2.0
VIEWER_CHECK_PERIOD_S = 1.0
FINAL_FLUSH_TIMEOUT_S = 10.0
META_SCHEMA = 1
"""Version of the ``/meta`` JSON layout (docs/recordings.md)."""


def _say(text: str) -> None:
    print(LINE_PREFIX + text, flush=True)


def software_version() -> dict[str, str]:
    """The package version and, when run from a git checkout, the commit (for the recording's metadata)."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"magrehab": "unknown", "git_commit": "", "rerun_sdk": ""}
    with contextlib.suppress(PackageNotFoundError):
        out["magrehab"] = version("magrehab")
    with contextlib.suppress(PackageNotFoundError):
        out["rerun_sdk"] = version("rerun-sdk")
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        r = subprocess.run(["git", "-C", str(Path(__file__).resolve().parent), "rev-parse", "HEAD"],
                           capture_output=True, text=True, timeout=5, check=False)
        if r.returncode == 0:
            out["git_commit"] = r.stdout.strip()
    return out


def _file_text(path: Path | None) -> str:
    if path is None:
        return ""
    try:
        return path.read_text(encoding="utf-8")
    except OSError as e:
        raise UserInputError(f"{path}: cannot read it: {e.strerror}") from None


def calibration_metadata(path: Path | None) -> dict[str, Any]:
    """The calibration file's path, text and overrides (``{"section.key": value}``) as the session applied it."""
    from magrehab.contracts.calibration import load_calibration

    if path is None:
        return {"path": "", "toml": "", "overrides": {}}
    return {"path": str(path), "toml": _file_text(path), "overrides": load_calibration(path)}


def session_metadata(ns: Any, session: str, recording_id: str, limits: DisplayLimits) -> dict[str, Any]:
    """Everything a replay or report needs to know about the session besides the messages."""
    platform_path = ns.platform or default_platform_path()
    return {
        "schema": META_SCHEMA, "session": session, "recording_id": recording_id, "participant": ns.participant,
        "started_utc": datetime.now(UTC).isoformat(timespec="seconds"), "sim": bool(ns.sim),
        "protocol": {"path": str(ns.protocol or ""), "toml": _file_text(ns.protocol)},
        "scenario": {"path": str(ns.scenario or ""), "toml": _file_text(ns.scenario)},
        "platform": {"path": str(platform_path), "toml": _file_text(platform_path)},
        # The calibration magrehab believed (overrides of the platform file's keys; empty when none).
        "calibration": calibration_metadata(getattr(ns, "calibration", None)),
        "limits": {"critical_offset_m": limits.critical_offset_m, "warning_offset_m": limits.warning_offset_m,
                   "peak_force_n": limits.peak_force_n, "prealarm_force_n": limits.prealarm_force_n},
        "software": software_version(),
        "timelines": {"sample": "sample seq", "device_time": "device clock, ns (µs × 1000)"},
    }


def _parser() -> Any:
    p = node_parser("magrehab.nodes.viz", "The viz node: recording (.rrd) and live Rerun viewer of a session.")
    p.add_argument("--record", type=Path, required=True, metavar="PATH", help="Recording file (.rrd) to write.")
    p.add_argument("--viewer", default="none", help="auto | spawn | web | none | connect=URL (default none).")
    p.add_argument("--bind", default="127.0.0.1", help="Address the viewer's servers bind (default loopback).")
    p.add_argument("--viewer-port", type=int, default=0, help="Viewer gRPC port (default: a free one).")
    p.add_argument("--web-viewer-port", type=int, default=0, help="Web viewer page port (default: a free one).")
    p.add_argument("--memory-limit", default=DEFAULT_MEMORY_LIMIT, help="Viewer memory cap (e.g. 2GiB, 50%%).")
    p.add_argument("--viewer-log", type=Path, default=None, help="Where the viewer binary's output goes.")
    p.add_argument("--participant", default="anonymous")
    p.add_argument("--protocol", type=Path, default=None)
    p.add_argument("--scenario", type=Path, default=None)
    p.add_argument("--sim", action="store_true", help="The session runs on the simulated platform.")
    p.add_argument("--viewer-period", type=float, default=VIEWER_PERIOD_S,
                   help="Seconds between sends to the live viewer (events go at once; docs/viewer.md).")
    p.add_argument("--file-flush-period", type=float, default=FILE_FLUSH_PERIOD_S,
                   help="Seconds between file writes+flushes (≤ 0.5: crash safety).")
    p.add_argument("--no-file-footer", dest="file_footer", action="store_false",
                   help="Write the file without an RRD footer: flat memory in long sessions (its per-chunk "
                        "manifest is held in memory until the end); a clean stop logs /meta/closed instead.")
    for flag in ("--critical-offset-m", "--warning-offset-m", "--peak-force-n", "--prealarm-force-n"):
        p.add_argument(flag, type=float, default=math.nan, help="Model limit drawn as a line (launcher computes).")
    return p


class _Viewer:
    """The live viewer side: its process (if ours), its stream, and what to do when it goes away."""

    def __init__(self, spec: ViewerSpec, ns: Any) -> None:
        self.spec = spec
        self.proc: ViewerProcess | None = None
        self.url = spec.url
        self.page = ""
        self.lost_reported = False
        if spec.mode in ("web", "spawn"):
            from magrehab.contracts.bus import free_tcp_ports

            grpc_port, web_port = free_tcp_ports(2)
            grpc_port = ns.viewer_port or grpc_port
            web_port = ns.web_viewer_port or web_port
            if spec.mode == "web":
                self.proc = ViewerProcess.web(ns.bind, grpc_port, web_port, ns.memory_limit, ns.viewer_log)
            else:
                self.proc = ViewerProcess.native(ns.bind, grpc_port, ns.memory_limit, ns.viewer_log)
            self.url, self.page = self.proc.grpc, self.proc.page

    def describe(self) -> str:
        if self.spec.mode == "none":
            return "none"
        parts = [self.spec.mode]
        if self.proc is not None:
            parts.append(f"pid {self.proc.pid}")
        parts.append(f"url {self.page or self.url}")
        return " ".join(parts)

    def gone_reason(self) -> str | None:
        """Why the viewer cannot receive any more, or None while it can."""
        if self.proc is not None:
            code = self.proc.returncode
            return None if code is None else f"viewer process {self.proc.pid} exited (code {code})"
        if self.spec.mode == "connect" and not reachable(self.url):
            return f"viewer at {self.url} unreachable"
        return None


def _footerless_file_sink(path: Path) -> Any:
    """A FileSink without footer (module docstring); Rerun warns once about it on stderr: expected."""
    import rerun as rr

    return rr.FileSink(str(path), write_footer=False)


def _log_closed(rec: Any, mapper: VizMapper) -> None:
    """``CLOSED_ENTITY``, flushed: everything before it in the file is the whole session."""
    import rerun as rr

    text = json.dumps({"closed_utc": datetime.now(UTC).isoformat(timespec="seconds"), "last_seq": mapper.last_seq,
                       "counts": dict(mapper.counts)})
    with contextlib.suppress(Exception):
        rec.log(CLOSED_ENTITY, rr.TextDocument(text, media_type="text/plain"), static=True)
        rec.flush(timeout_sec=FINAL_FLUSH_TIMEOUT_S)


def _close_quietly(rec: Any) -> None:
    """Drop a viewer stream off the handler thread: disconnecting from a dead server may wait on timeouts."""
    def run() -> None:
        with contextlib.suppress(Exception):
            rec.flush(timeout_sec=0.5)
        with contextlib.suppress(Exception):
            rec.disconnect()
    threading.Thread(target=run, daemon=True, name="viewer-close").start()


class _LagProbe:
    """The live viewer's lag, in the node's status (``viewer_lag_ms``, shown by the session's panel).

    About once a second, off the handler thread: the time a blocking flush of the viewer stream takes (until
    everything sent so far is in the viewer's hands), plus the age of the oldest row of a batch when it was
    sent (one batch period). A viewer that does not keep up makes the flush, and so the lag, grow.
    """

    def __init__(self, node: Any, batch_period_s: float) -> None:
        self.node = node
        self.batch_period_s = batch_period_s
        self.busy = False
        self.next_s = 0.0

    def probe(self, rec: Any) -> None:
        now = time.monotonic()
        if rec is None or self.busy or now < self.next_s:
            return
        self.busy, self.next_s = True, now + LAG_PROBE_PERIOD_S

        def run() -> None:
            t0 = time.monotonic()
            try:
                rec.flush(timeout_sec=LAG_PROBE_TIMEOUT_S)
                lag_s = time.monotonic() - t0 + self.batch_period_s
                self.node.counters["viewer_lag_ms"] = round(lag_s * 1000)
            except Exception:  # a viewer going away: check_viewer reports it
                self.node.counters["viewer_lag_ms"] = round(LAG_PROBE_TIMEOUT_S * 1000)
            finally:
                self.busy = False
        threading.Thread(target=run, daemon=True, name="viewer-lag").start()


def main(argv: list[str]) -> int:
    args = parse_node_args(_parser(), argv)
    ns = args.extra
    check_name(ns.participant, "participant")
    for flag, value in (("--file-flush-period", ns.file_flush_period), ("--viewer-period", ns.viewer_period)):
        if not 0 < value <= 0.5:
            raise UserInputError(f"{flag} {value:g}: expected 0 < seconds ≤ 0.5 (crash safety)")
    record: Path = ns.record
    if record.exists():
        raise UserInputError(f"--record {record}: exists already (a recording is never overwritten)")
    try:
        record.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserInputError(f"--record {record}: cannot create its folder: {e.strerror}") from None
    spec = ViewerSpec.parse(ns.viewer, has_display=has_display())
    check_bind(ns.bind)
    params = args.params()
    rail = rail_geometry(params)
    limits = DisplayLimits(critical_offset_m=ns.critical_offset_m, warning_offset_m=ns.warning_offset_m,
                           peak_force_n=ns.peak_force_n, prealarm_force_n=ns.prealarm_force_n)
    recording_id = str(uuid.uuid4())
    meta = json.dumps(session_metadata(ns, args.keys.session, recording_id, limits), indent=1, allow_nan=True)
    name = f"{ns.participant} {args.keys.session}"
    blueprint = session_blueprint()

    mapper = VizMapper(limits, rail)
    logger = RerunLogger(rail, limits)
    sink = file_sink(record) if ns.file_footer else _footerless_file_sink(record)
    logger.attach("file", open_stream(recording_id, sink, blueprint), meta, name)
    logger.flush("file", FILE_FLUSH_TIMEOUT_S)
    _say(f"recording {record}")

    # On the bus and subscribed before the viewer starts (seconds on a loaded machine): the launcher restarts a
    # node that has not joined in time, and messages meanwhile wait in the inbox.
    node = open_node(args, NODE_NAME)
    keys = node.keys

    def warn(kind: str, text: str) -> None:
        mapper.note(text)
        _say("warning: " + text)
        with contextlib.suppress(Exception):
            node.publish(keys.events, Event(device_time_us=NO_DEVICE_TIME_US, wall_ns=time.time_ns(), source=NODE_NAME,
                                            kind=kind, level="warning", text=text))

    pending: list[Any] = []
    lag = _LagProbe(node, ns.viewer_period)
    live = LiveDecimator()

    def flush() -> None:
        """What has come since the last call: decimated to the viewer now, full rate to the file's next write."""
        batch = mapper.take()
        if "viewer" in logger.streams:
            logger.write(live.take(batch), ("viewer",))  # columns go out as sent: no flush needed
            lag.probe(logger.streams.get("viewer"))
        pending.append(batch)

    def at_once(handler: Any) -> Any:
        """Events, state changes, operator actions: to the viewer now, not at the next send."""
        def run(msg: Any, payload: bytes) -> None:
            handler(msg, payload)
            if mapper.urgent:
                flush()
        return run

    def flush_file() -> None:
        flush()
        logger.write(concat_batches(pending), ("file",))
        pending.clear()
        logger.flush("file", FILE_FLUSH_TIMEOUT_S)

    def check_viewer() -> None:
        if spec.mode == "none" or viewer is None:
            return
        attached = "viewer" in logger.streams
        reason = viewer.gone_reason()
        if reason is not None and attached:
            rec = logger.detach("viewer")
            _close_quietly(rec)
            warn("viewer_lost", f"{reason}: live view stopped; the recording continues in {record} "
                                f"(open it with `rerun {record}`)")
        elif reason is None and not attached and spec.mode == "connect":
            logger.attach("viewer", open_stream(recording_id, grpc_sink(viewer.url), blueprint, live=True), meta, name,
                      live=True)
            warn("viewer_back", f"viewer at {viewer.url} reachable again: live from now on, earlier data "
                                f"only in {record}")

    handlers: list[tuple[str, type, Any]] = [
        (keys.sample, Sample, mapper.on_sample), (keys.estimate, Estimate, mapper.on_estimate),
        (keys.setpoint, Setpoint, mapper.on_setpoint), (keys.command, Command, mapper.on_command),
        (keys.supervisor_state, SupervisorState, at_once(mapper.on_supervisor_state)),
        (keys.truth, Truth, mapper.on_truth),
        (keys.events, Event, at_once(mapper.on_event)),
        (keys.device_event, DeviceEvent, at_once(mapper.on_device_event)),
        (keys.link_status, LinkStatus, mapper.on_link_status), (keys.control, Control, at_once(mapper.on_control)),
        (keys.inject, Inject, at_once(mapper.on_inject)),
    ]
    viewer: _Viewer | None = None
    deferred = {keys.sample, keys.estimate, keys.setpoint, keys.command, keys.truth, keys.link_status}
    try:
        for key, type_, handler in handlers:
            # thousands of messages a second: handled at the next timer or urgent message, not one wake-up each
            node.subscribe(key, type_, handler, bundled=True, deferred=key in deferred, with_payload=True)
        viewer = _Viewer(spec, ns)
        if viewer.proc is not None and not viewer.proc.wait_ready():
            _say(f"warning: the viewer did not start ({viewer.describe()}); recording only")
            mapper.note(f"viewer did not start ({viewer.describe()}); the recording has everything")
            viewer.lost_reported = True
        elif spec.mode != "none":
            logger.attach("viewer", open_stream(recording_id, grpc_sink(viewer.url), blueprint, live=True), meta,
                          name, live=True)
        _say(f"viewer {viewer.describe()}")
        if spec.mode != "none":
            node.every(ns.viewer_period, flush)
        node.every(ns.file_flush_period, flush_file)
        node.every(VIEWER_CHECK_PERIOD_S, check_viewer)
        report_status_every(node)
        node.run()
    finally:
        node.poll(0.0)  # what arrived before the stop request
        flush_file()
        for stream in ("viewer", "file"):
            with contextlib.suppress(Exception):
                logger.flush(stream, FINAL_FLUSH_TIMEOUT_S if stream == "file" else 1.0)
        file_rec = logger.detach("file")
        if file_rec is not None:
            if not ns.file_footer:  # the last message of the file: how a clean stop is told from a kill
                _log_closed(file_rec, mapper)
            file_rec.disconnect()  # with a footer: `rerun rrd verify` accepts the file
        if viewer is not None and viewer.proc is not None:
            viewer.proc.stop()
        final_status_line(node)
        node.close()
    return 0


if __name__ == "__main__":
    node_main(main, "magrehab.nodes.viz")
