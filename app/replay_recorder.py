"""A composed replay's recorder: the viz node's cores writing OUT, in a process of their own at ``--speed max``.

Why a process of its own: ``import rerun`` (~0.45 s), the mapping of every message to columns (``VizMapper`` →
``StreamBatcher``, ~20 µs a sample) and the column writes take no part in the replay's decisions, and were half
of a composed replay's time. In a second process (started first, so its imports overlap the reading and the
estimator's numba load) they run beside the loop, on a second core when there is one. The loop hands over the
messages themselves: every ``put`` is one append, and every ``SEND_MESSAGES`` of them go down a pipe as one
msgpack array (bit-exact; the messages are tagged). ``FileWriter``'s child maps them in the same order with
the same ``VizMapper``, ``StreamBatcher`` and ``RerunLogger`` as the inline recorder, and writes the file when
the loop says (its cadence, so the same batches): the same entities, columns and ``/raw`` rows
(docs/recordings.md). The child ignores SIGINT, SIGTERM and SIGHUP: the replay's end (or death) closes the pipe,
and the child then finishes the file. A live viewer (a paced replay, for a person): all inline.
"""

from __future__ import annotations

import contextlib
import gc
import json
import math
import os
import pickle
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

FILE_WRITE_PERIOD_S = 0.5
"""Wall seconds between file writes of a paced replay (the viz node's ``--file-flush-period``): a killed replay
loses ≤ ~0.5 s (at ``--speed max``: ≤ ``MAX_SPEED_WRITE_SAMPLES``)."""
MAX_SPEED_WRITE_SAMPLES = 2048
"""At ``--speed max``, samples between two file writes, not wall seconds: each write costs a ``send_columns`` per
entity and a flush, so on a loaded machine (slower in wall time) writes every 0.5 s cost more than the replay;
and a write's batch sets the limit lines' rows (two per batch), so the file is the same in every replay."""
VIEWER_PERIOD_S = 0.5
"""Wall seconds between sends to a live viewer (the viz node's ``--viewer-period``)."""
VIEWER_CHECK_PERIOD_S = 1.0
"""A viewer gone away is dropped, a ``connect=URL`` one back is attached again (``LiveViewer.watch``)."""
FINAL_FLUSH_TIMEOUT_S = 10.0
FILE_FLUSH_TIMEOUT_S = 2.0
SESSION_PREFIX = "magrehab-session: "
SEND_MESSAGES = 1024
"""Messages the loop gathers before it sends them to the writer process (one pipe write, one msgpack array)."""
QUEUED_REQUESTS = 64
"""Requests the writer process holds unread (~18 MB of messages at most): it takes them while it imports, and a
long replay that outruns it waits for it (the pipe fills), as without the queue."""
PIPE_SIZE_BYTES = 1 << 20
"""The pipe's buffer (Linux ``F_SETPIPE_SZ``, when allowed): the loop rarely waits for the writer."""
_LENGTH = struct.Struct("<I")
"""A request on the pipe: its length, then the pickled ``(verb, *args)``."""


def _say(text: str) -> None:
    print(SESSION_PREFIX + text, flush=True)


def viewer_mode(viewer: str) -> str:
    """``none``, ``web``, ``spawn`` or ``connect`` for ``--viewer`` (a bad value: UserInputError, one line)."""
    from magrehab.viz.viewer import ViewerSpec, has_display

    return ViewerSpec.parse(viewer, has_display=has_display()).mode


def _viz_namespace(opts: Any) -> Any:
    """What the bus replay's viz node would have been given (``app.viz_launch.viz_args``): its ``/meta`` and viewer."""
    import argparse

    from magrehab.viz.viewer import DEFAULT_MEMORY_LIMIT

    return argparse.Namespace(participant=opts.participant, protocol=opts.protocol, scenario=opts.scenario,
                              sim=opts.sim, platform=opts.platform, calibration=opts.calibration, bind=opts.bind,
                              viewer_port=0, web_viewer_port=0, memory_limit=DEFAULT_MEMORY_LIMIT,
                              viewer_log=opts.run_dir / "viewer.log" if opts.run_dir else None)


class Recorder:
    """The viz node's cores: every message mapped, the file written every ``FILE_WRITE_PERIOD_S`` (full rate,
    columns), a live viewer (when asked for) sent to every ``VIEWER_PERIOD_S``, decimated."""

    def __init__(self, opts: Any, writer: FileWriter | None = None) -> None:
        """``writer``: the file's Rerun side in a process of its own (no live viewer then); None: all inline."""
        from magrehab.app.viz_launch import display_limits
        from magrehab.contracts.calibration import load_believed
        from magrehab.contracts.config import load_platform
        from magrehab.viz.batching import VIZ_INPUTS, StreamBatcher
        from magrehab.viz.mapping import DisplayLimits, VizMapper, rail_geometry
        from magrehab.viz.session_meta import session_metadata
        from magrehab.viz.viewer import ViewerSpec, has_display

        assert opts.record is not None  # prepare_replay gives one
        self.path = opts.record
        self.path.parent.mkdir(parents=True, exist_ok=True)
        rail = rail_geometry(load_believed(load_platform(opts.platform), opts.calibration))
        display = DisplayLimits(**display_limits(load_platform(opts.platform)))
        ns = _viz_namespace(opts)
        recording_id = str(uuid.uuid4())
        meta = json.dumps(session_metadata(ns, opts.session, recording_id, display), indent=1, allow_nan=True)
        name = f"{opts.participant} {opts.session}"
        self.writer = writer
        self.pending: list[Any] = []
        """The messages not yet sent to the writer process, in ``put`` order."""
        self.write_min_samples = 0 if math.isfinite(opts.speed) else MAX_SPEED_WRITE_SAMPLES
        self.flush_timeouts = 0
        """File writes whose flush to the OS outlasted ``FILE_FLUSH_TIMEOUT_S`` (the replay goes on)."""
        self._samples_written = 0
        now = time.monotonic()
        self._next_file = now + FILE_WRITE_PERIOD_S
        self.viewer_line = "none"
        if writer is not None:  # the mapping and the file in the writer process: put only gathers
            writer.open(self.path, recording_id, meta, name, rail, display)
            self.put = self._put_to_writer  # type: ignore[method-assign]
            return
        from magrehab.viz.blueprint import session_blueprint
        from magrehab.viz.logger import RerunLogger, file_sink, grpc_sink, open_stream

        self.mapper = VizMapper(display, rail)
        blueprint = session_blueprint()
        self.logger = RerunLogger(rail, display)
        self.logger.attach("file", open_stream(recording_id, file_sink(self.path, footer=True), blueprint),
                           meta, name)
        self.batcher = StreamBatcher(self.mapper, self.logger)
        self.handlers = {topic: getattr(self.mapper, method) for topic, _t, method, _u in VIZ_INPUTS}
        self.viewer = None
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
        self._next_live = now + VIEWER_PERIOD_S
        self._next_watch = now + VIEWER_CHECK_PERIOD_S

    def put(self, topic: str, msg: Any) -> None:
        self.handlers[topic](msg)

    def _put_to_writer(self, _topic: str, msg: Any) -> None:
        self.pending.append(msg)  # tagged: the writer process maps each by its type, as ``put`` by its topic

    def tick(self, now: float, samples: int) -> None:
        """Between items (``samples`` fed so far): what is due to the viewer and to the file."""
        if self.writer is not None:
            self._tick_writer(now, samples)
            return
        if self.attach_viewer is not None and now >= self._next_watch:  # the viz node's viewer watch
            self._next_watch = now + VIEWER_CHECK_PERIOD_S
            self.viewer.watch(self.logger, self.attach_viewer, self._warn, self.path)  # type: ignore[union-attr]
        if "viewer" in self.logger.streams and now >= self._next_live:
            self._next_live = now + VIEWER_PERIOD_S
            self.batcher.send_live()
        if self._file_write_due(now, samples):
            try:
                self.batcher.write_file(FILE_FLUSH_TIMEOUT_S)
            except RuntimeError:  # "Flush timed out" (a loaded machine): written, on its way; close() flushes
                self.flush_timeouts += 1
            gc.collect(0)  # a safe point: the young objects only (the inputs were frozen at the start)

    def _file_write_due(self, now: float, samples: int) -> bool:
        """Paced: every ``FILE_WRITE_PERIOD_S``; at ``--speed max``: every ``MAX_SPEED_WRITE_SAMPLES`` samples,
        whatever the wall clock (so the same batches, and the same limit-line rows, in every replay)."""
        due = samples - self._samples_written >= self.write_min_samples if self.write_min_samples else \
            now >= self._next_file
        if due:
            self._next_file = now + FILE_WRITE_PERIOD_S
            self._samples_written = samples
        return due

    def _tick_writer(self, now: float, samples: int) -> None:
        """The gathered messages to the writer process, and a file write when one is due (``_file_write_due``)."""
        if len(self.pending) >= SEND_MESSAGES:
            self.writer.send(self.pending)  # type: ignore[union-attr]
            self.pending = []
        if self._file_write_due(now, samples):
            if self.pending:
                self.writer.send(self.pending)  # type: ignore[union-attr]
                self.pending = []
            self.writer.write_file(FILE_FLUSH_TIMEOUT_S)  # type: ignore[union-attr]
            gc.collect(0)

    def _warn(self, _kind: str, text: str) -> None:
        self.mapper.note(text)
        _say("warning: " + text)

    def close(self) -> None:
        """The rest to the file, then ``/meta/closed`` (a clean end, as the viz node marks it)."""
        if self.writer is not None:
            if self.pending:
                self.writer.send(self.pending)
                self.pending = []
            self.writer.close(FINAL_FLUSH_TIMEOUT_S, FILE_FLUSH_TIMEOUT_S)
            self.flush_timeouts += self.writer.flush_timeouts  # the writer process's own count
            return
        try:
            self.batcher.write_file(FILE_FLUSH_TIMEOUT_S)
        except RuntimeError:  # as in tick: written; the close below flushes
            self.flush_timeouts += 1
        self.logger.close(FINAL_FLUSH_TIMEOUT_S, (self.mapper.last_seq, self.mapper.counts))
        if self.viewer is not None and self.viewer.proc is not None:
            self.viewer.proc.stop()




class RecorderGone(RuntimeError):
    """The writer process ended before the replay did (its reason is the message)."""


class FileWriter:
    """The viz node's cores and one file stream in a child process: ``open`` the file, ``send`` messages (mapped
    in order), ``write_file`` (everything mapped so far, full rate, flushed), ``close``; each request goes down a
    pipe. Started before the recording is read, so that its imports overlap ours."""

    def __init__(self) -> None:
        results_r, results_w = os.pipe()
        self.proc = subprocess.Popen([sys.executable, "-m", "magrehab.app.replay_recorder", str(results_w)],
                                     stdin=subprocess.PIPE, pass_fds=(results_w,), close_fds=True)
        os.close(results_w)
        self._results = os.fdopen(results_r, "r", encoding="utf-8")
        assert self.proc.stdin is not None
        self._pipe = self.proc.stdin
        with contextlib.suppress(Exception):
            import fcntl

            fcntl.fcntl(self._pipe.fileno(), 1031, PIPE_SIZE_BYTES)  # F_SETPIPE_SZ (Linux)
        self.streams: dict[str, bool] = {}
        self.flush_timeouts = 0
        """The child's flushes to the OS that outlasted their timeout (known once closed)."""
        import msgspec

        self._encode = msgspec.msgpack.Encoder().encode

    def open(self, path: Any, recording_id: str, meta_json: str, recording_name: str, rail: Any, limits: Any) -> None:
        self._send("open", str(path), recording_id, meta_json, recording_name, rail, limits)
        self.streams["file"] = True

    def send(self, messages: list[Any]) -> None:
        """Bus messages (tagged structs), in the order the viz node would have received them."""
        self._send("messages", self._encode(messages))

    def write_file(self, flush_timeout_s: float) -> None:
        self._send("write_file", flush_timeout_s)

    def close(self, timeout_s: float, flush_timeout_s: float) -> None:
        """The rest written, ``/meta/closed`` logged, the file ended and the child gone; RecorderGone when it
        failed."""
        self._send("close", timeout_s, flush_timeout_s)
        self.streams.clear()
        with contextlib.suppress(OSError):
            self._pipe.close()
        result = self._result()
        self.proc.wait()
        self._results.close()
        if "error" in result or self.proc.returncode != 0:
            raise RecorderGone(result.get("error") or f"the writer process exited {self.proc.returncode}")
        self.flush_timeouts = int(result.get("flush_timeouts", 0))

    def abandon(self) -> None:
        """Nothing (more) to write: the child ends now; a file it had opened, it finishes first."""
        if not self.streams:
            self.proc.kill()  # nothing opened (a bad flag or file): no need to wait for its imports
        with contextlib.suppress(OSError):
            self._pipe.close()
        self.proc.wait()
        self._results.close()

    def _send(self, *request: Any) -> None:
        data = pickle.dumps(request, protocol=pickle.HIGHEST_PROTOCOL)
        try:
            self._pipe.write(_LENGTH.pack(len(data)) + data)
            self._pipe.flush()
        except (BrokenPipeError, OSError):
            self.proc.wait()
            raise RecorderGone(self._result().get("error") or f"the writer process exited {self.proc.returncode}"
                               ) from None

    def _result(self) -> dict[str, Any]:
        line = self._results.readline()
        try:
            return json.loads(line) if line else {"error": "the writer process ended without a word"}
        except ValueError:
            return {"error": f"the writer process said {line.strip()!r}"}


def _read_requests(stream: Any, into: queue.Queue[bytes | None]) -> None:
    """Every request's bytes as they come, then None (EOF, or the replay died mid-request): a thread, so that
    the pipe is drained while this process imports and the loop does not wait for a full pipe."""
    try:
        while len(head := stream.read(_LENGTH.size)) == _LENGTH.size:
            size = _LENGTH.unpack(head)[0]
            data = stream.read(size)
            if len(data) < size:
                break
            into.put(data)
    finally:
        into.put(None)


def _serve(requests: queue.Queue[bytes | None]) -> dict[str, Any]:
    """The child: the messages through one ``VizMapper`` → ``StreamBatcher`` → ``RerunLogger``; at EOF without
    ``close`` (the replay died), what was mapped is written and the file ended without ``/meta/closed``, as a
    killed viz node leaves it."""
    from magrehab.app.replay_cli import without_pandas

    without_pandas()
    import msgspec
    from magrehab.contracts.messages import Message
    from magrehab.viz.batching import VIZ_INPUTS, StreamBatcher
    from magrehab.viz.blueprint import session_blueprint  # at once: what the replay's process does not wait for
    from magrehab.viz.logger import RerunLogger, file_sink, open_stream
    from magrehab.viz.mapping import VizMapper

    blueprint = session_blueprint()
    split = msgspec.msgpack.Decoder(list[msgspec.Raw]).decode  # each element: one message's own msgpack
    decode = msgspec.msgpack.Decoder(Message).decode  # type: ignore[arg-type]
    logger: RerunLogger | None = None
    batcher: StreamBatcher | None = None
    handlers: dict[type, Any] = {}
    timeouts = 0

    def write_file(timeout_s: float) -> int:
        """The inline recorder's write (``Recorder.tick``): 1 when its flush timed out (counted, not fatal)."""
        assert batcher is not None
        try:
            batcher.write_file(timeout_s)
        except RuntimeError:  # "Flush timed out" (a loaded machine): on its way; close flushes
            return 1
        finally:
            gc.collect(0)
        return 0

    while (data := requests.get()) is not None:
        verb, *args = pickle.loads(data)
        if verb == "open":
            path, recording_id, meta_json, recording_name, rail, limits = args
            logger = RerunLogger(rail, limits)
            logger.attach("file", open_stream(recording_id, file_sink(Path(path), footer=True), blueprint), meta_json,
                          recording_name)
            mapper = VizMapper(limits, rail)
            batcher = StreamBatcher(mapper, logger)
            handlers = {type_: getattr(mapper, method) for _topic, type_, method, _u in VIZ_INPUTS}
        elif logger is None or batcher is None:
            raise RuntimeError(f"{verb} before open")
        elif verb == "messages":
            for raw in split(args[0]):
                msg = decode(raw)
                handlers[type(msg)](msg, bytes(raw))  # the bytes the inline mapper would encode (/raw rows)
        elif verb == "write_file":
            timeouts += write_file(args[0])
        elif verb == "close":
            timeouts += write_file(args[1])
            logger.close(args[0], (batcher.mapper.last_seq, batcher.mapper.counts))
            return {"flush_timeouts": timeouts}
    if logger is not None and batcher is not None:
        with contextlib.suppress(RuntimeError):
            batcher.write_file(FILE_FLUSH_TIMEOUT_S)
        logger.close(FINAL_FLUSH_TIMEOUT_S)
    return {"flush_timeouts": timeouts}


def main() -> None:
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, signal.SIG_IGN)  # the replay ends this process by closing the pipe
    gc.disable()  # collected after each flush
    results = os.fdopen(int(sys.argv[1]), "w", encoding="utf-8")
    requests: queue.Queue[bytes | None] = queue.Queue(maxsize=QUEUED_REQUESTS)
    threading.Thread(target=_read_requests, args=(sys.stdin.buffer, requests), daemon=True).start()
    try:
        out = _serve(requests)
        code = 0
    except Exception as e:  # one line to the replay, which says it and exits 1
        out, code = {"error": f"{type(e).__name__}: {e}"}, 1
    with contextlib.suppress(Exception):
        results.write(json.dumps(out) + "\n")
        results.flush()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # the file is closed (its sink disconnected): no 0.4 s of interpreter and Rerun teardown


if __name__ == "__main__":
    main()
