"""The viz node: every bus message of the session → the .rrd recording (always) and a live viewer (optional).

A thin shell (DESIGN §3.1): ``magrehab.viz.mapping.VizMapper`` decides what to log, ``magrehab.viz.batching``
when each stream gets it, ``magrehab.viz.logger.RerunLogger`` sends it (``viz.live_viewer``, ``viz.viewer_lag``:
the viewer side; ``viz.session_meta``: the ``/meta`` document). Two streams (docs/viewer.md): the file gets
every message at full rate, written and flushed to the OS
every ``--file-flush-period`` (0.5 s), so a SIGKILL of this node loses at most ~0.5 s (the file then has no
footer: ``magrehab recover FILE``); the live viewer gets them min/max-decimated (``magrehab.viz.decimate``),
one entity per plot, every ``--viewer-period`` (0.5 s), events at once. The viewer is a separate stream of the
same recording: if it dies or
disconnects, a warning Event goes on the bus and into the recording's event log, the viewer stream is
dropped, and the recording goes on (docs/recordings.md).

Run: ``python -m magrehab.nodes.viz --session S --record PATH [--viewer auto|spawn|web|none|connect=URL]
[--bind 127.0.0.1] [--participant NAME] [--protocol FILE] [--scenario FILE] [--critical-offset-m ...]``.
Stdout lines: ``magrehab-viz: recording PATH`` then ``magrehab-viz: viewer MODE [pid N] [url URL]``.

``--no-file-footer`` (the session launcher passes it): no RRD footer, whose per-chunk manifest grows the node by
55-93 MiB/min (docs/performance.md); a clean stop ends the file with the static ``/meta/closed`` entity instead
(``magrehab.viz.recordings.closed_cleanly``); ``magrehab recover FILE`` adds a footer when one is wanted.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
import uuid
from pathlib import Path
from typing import Any

from magrehab.contracts.errors import UserInputError
from magrehab.contracts.keys import check_name
from magrehab.contracts.messages import NO_DEVICE_TIME_US, Event
from magrehab.contracts.node_args import node_main, node_parser, open_node, parse_node_args
from magrehab.contracts.node_status import final_status_line, report_status_every
from magrehab.viz.batching import StreamBatcher
from magrehab.viz.blueprint import session_blueprint
from magrehab.viz.live_viewer import LiveViewer
from magrehab.viz.logger import RerunLogger, file_sink, grpc_sink, open_stream
from magrehab.viz.mapping import DisplayLimits, VizMapper, rail_geometry
from magrehab.viz.session_meta import session_metadata
from magrehab.viz.viewer import DEFAULT_MEMORY_LIMIT, ViewerSpec, check_bind, has_display
from magrehab.viz.viewer_lag import ViewerLagProbe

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
FILE_FLUSH_TIMEOUT_S = 2.0
VIEWER_CHECK_PERIOD_S = 1.0
FINAL_FLUSH_TIMEOUT_S = 10.0


def _say(text: str) -> None:
    print(LINE_PREFIX + text, flush=True)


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
    sink = file_sink(record, footer=ns.file_footer)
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

    lag = ViewerLagProbe(node.counters, ns.viewer_period)
    batcher = StreamBatcher(mapper, logger, lag.probe)

    def attach_viewer() -> None:
        logger.attach("viewer", open_stream(recording_id, grpc_sink(viewer.url), blueprint, live=True), meta, name,
                      live=True)

    viewer: LiveViewer | None = None
    try:
        for topic, type_, handler, deferred in batcher.inputs():
            # thousands of messages a second: handled at the next timer or urgent message, not one wake-up each
            node.subscribe(getattr(keys, topic), type_, handler, bundled=True, deferred=deferred, with_payload=True)
        viewer = LiveViewer(spec, ns)
        if viewer.proc is not None and not viewer.proc.wait_ready():
            _say(f"warning: the viewer did not start ({viewer.describe()}); recording only")
            mapper.note(f"viewer did not start ({viewer.describe()}); the recording has everything")
            viewer.lost_reported = True
        elif spec.mode != "none":
            attach_viewer()
        _say(f"viewer {viewer.describe()}")
        if spec.mode != "none":
            node.every(ns.viewer_period, batcher.send_live)
        node.every(ns.file_flush_period, lambda: batcher.write_file(FILE_FLUSH_TIMEOUT_S))
        node.every(VIEWER_CHECK_PERIOD_S, lambda: viewer.watch(logger, attach_viewer, warn, record))
        report_status_every(node)
        node.run()
    finally:
        node.poll(0.0)  # what arrived before the stop request
        batcher.write_file(FILE_FLUSH_TIMEOUT_S)
        # a footerless file ends with CLOSED_ENTITY: how a clean stop is told from a kill
        logger.close(FINAL_FLUSH_TIMEOUT_S, None if ns.file_footer else (mapper.last_seq, mapper.counts))
        if viewer is not None and viewer.proc is not None:
            viewer.proc.stop()
        final_status_line(node)
        node.close()
    return 0


if __name__ == "__main__":
    node_main(main, "magrehab.nodes.viz")
