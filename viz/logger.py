"""The Rerun side of the viz node: ``Batch`` columns → ``send_columns`` on one or more recording streams.

Why columns: ``rr.log`` costs ~20–25 µs per call (40–50 k rows/s), ``send_columns`` sends a whole entity's
rows in one call (~9 M rows/s, STACK.md) — at 1 kHz samples and ~50 entities per sample only the second
keeps up. Why several streams of one recording id: the file and the live viewer are independent
``RecordingStream``s, so a viewer that dies or disconnects is dropped without touching the file's sink
(re-pointing one stream's sinks would re-open the file). Both get identical data.
"""

from __future__ import annotations

from datetime import timedelta
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from magrehab.viz.mapping import Batch, Columns, RailFrame, RailGeometry, TextRows

APP_ID = "magrehab"
SAMPLE_TIMELINE = "sample"
DEVICE_TIMELINE = "device_time"
NS_PER_US = 1000
BATCHER_FLUSH_TICK = timedelta(milliseconds=50)
"""For the few ``rr.log`` calls (static setup, rail frames): the SDK's batcher sends them within 50 ms."""

# Colours (RGB): one per source, the same in every plot.
_COLORS = {"encoder": (90, 90, 90), "laser": (230, 120, 20), "sensor": (30, 120, 220), "sensorless": (160, 60, 200),
           "fused": (20, 160, 80), "truth": (0, 0, 0), "target": (200, 200, 0), "critical": (220, 30, 30),
           "warning": (240, 170, 0), "motor": (90, 90, 90), "coupling": (20, 160, 80), "velocity": (30, 120, 220),
           "enable": (120, 120, 120), "setpoint": (200, 200, 0)}


def _new_time_columns(seq: np.ndarray, device_time_us: np.ndarray) -> list[rr.TimeColumn]:
    return [rr.TimeColumn(SAMPLE_TIMELINE, sequence=seq),
            rr.TimeColumn(DEVICE_TIMELINE, duration=(device_time_us * NS_PER_US).astype("timedelta64[ns]"))]


def _arrow(values: np.ndarray) -> pa.Array:
    """A column as Arrow, for ``AnyValues.columns``: given numpy, Rerun turns a 1-D array into a Python list
    of one-element lists first (~25 µs per 100-row column; Arrow: ~2 µs)."""
    if values.dtype.kind == "U":
        return pa.array(values.tolist(), type=pa.string())
    return pa.array(values)


def set_frame_time(rec: rr.RecordingStream, seq: int, device_time_us: int) -> None:
    """Stamp the next ``rec.log`` calls (exact ns: an int ``duration`` would mean seconds)."""
    rec.set_time(SAMPLE_TIMELINE, sequence=seq)
    rec.set_time(DEVICE_TIMELINE, duration=np.timedelta64(device_time_us * NS_PER_US, "ns"))


def open_stream(recording_id: str, sink: rr.FileSink | rr.GrpcSink,
                blueprint: rrb.Blueprint | None = None) -> rr.RecordingStream:
    """A recording stream of the session's recording id, writing to one sink."""
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id,
                             batcher_config=rr.ChunkBatcherConfig(flush_tick=BATCHER_FLUSH_TICK))
    rec.set_sinks(sink, default_blueprint=blueprint)
    return rec


def file_sink(path: Path) -> rr.FileSink:
    return rr.FileSink(str(path))


def grpc_sink(url: str) -> rr.GrpcSink:
    return rr.GrpcSink(url)


class RerunLogger:
    """Writes batches to every attached stream; ``setup`` logs the static part (metadata, styles, rail)."""

    def __init__(self, rail: RailGeometry) -> None:
        self.rail = rail
        self.streams: dict[str, rr.RecordingStream] = {}
        self.rows_sent = 0

    def attach(self, name: str, rec: rr.RecordingStream, meta_json: str, recording_name: str) -> None:
        """Add a stream (``file`` / ``viewer``) and log the static entities to it."""
        self.streams[name] = rec
        rec.send_recording_name(recording_name)
        rec.log("/meta", rr.TextDocument(meta_json, media_type="text/plain"), static=True)
        for entity, style in _series_styles().items():
            rec.log(entity, style, static=True)
        self._static_rail(rec)

    def detach(self, name: str) -> rr.RecordingStream | None:
        """Stop sending to a stream (its sink is left to the caller to close)."""
        return self.streams.pop(name, None)

    def write(self, batch: Batch, names: tuple[str, ...] | None = None) -> None:
        """One ``send_columns`` per entity to each stream in ``names`` (default all); rail frames as ``log``s."""
        targets = [rec for n, rec in self.streams.items() if names is None or n in names]
        if batch.empty or not targets:
            return
        sends: list[tuple[str, list[rr.TimeColumn], object]] = []
        times: dict[tuple[int, int], list[rr.TimeColumn]] = {}

        def _time_columns(seq: np.ndarray, t_us: np.ndarray) -> list[rr.TimeColumn]:
            """Entities of one message kind share their index arrays: their time columns are built once."""
            key = (id(seq), id(t_us))
            cols = times.get(key)
            if cols is None:
                cols = times[key] = _new_time_columns(seq, t_us)
            return cols

        for entity, c in batch.raw.items():
            sends.append((entity, _time_columns(c.seq, c.device_time_us),
                          rr.AnyValues.columns(**{k: _arrow(v) for k, v in c.values.items()})))
        for entity, c in batch.scalars.items():
            sends.append((entity, _time_columns(c.seq, c.device_time_us),
                          rr.Scalars.columns(scalars=c.values["value"])))
        for entity, t in batch.texts.items():
            sends.append((entity, _time_columns(t.seq, t.device_time_us),
                          rr.TextLog.columns(text=t.text, level=t.level)))
        if batch.rail:
            sends += _rail_columns(batch.rail)
        for rec in targets:
            for entity, idx, cols in sends:
                rr.send_columns(entity, indexes=idx, columns=cols, recording=rec)
        self.rows_sent += batch.rows

    def flush(self, name: str, timeout_s: float) -> None:
        """Push what the stream holds to its sink (for the file: into the OS, so a SIGKILL cannot lose it)."""
        rec = self.streams.get(name)
        if rec is not None:
            rec.flush(timeout_sec=timeout_s)

    # -- the 2-D rail view -----------------------------------------------------------------------------
    def _static_rail(self, rec: rr.RecordingStream) -> None:
        g = self.rail
        rec.log("/rail/track", rr.LineStrips2D([[(0.0, 0.0), (g.length_m, 0.0)]], colors=[(120, 120, 120)],
                                                radii=0.001), static=True)
        rec.log("/rail/interrupters", rr.Points2D([(x, 0.0) for x in g.interrupters_m], radii=0.003,
                                                  colors=[(90, 90, 90)]), static=True)
        rec.log("/rail/end_stops", rr.Boxes2D(centers=[(x, 0.0) for x in g.end_stops_m], half_sizes=[(0.002, 0.03)],
                                              colors=[_COLORS["critical"]], labels=["end stop", "end stop"]),
                static=True)
        # Image-like 2-D space: y grows downwards, so the armrest (above the plate) has negative y.
        rec.log("/rail/bottom_magnet", rr.Boxes2D(half_sizes=[(0.0127, 0.006)], colors=[_COLORS["sensor"]],
                                                  labels=["bottom magnet"]), static=True)
        rec.log("/rail/laser", rr.Points2D([], radii=0.002, colors=[_COLORS["laser"]]), static=True)
        rec.log("/rail/target", rr.Points2D([], radii=0.003, colors=[_COLORS["target"]], labels=["target"]),
                static=True)
        rec.log("/rail/truth", rr.Points2D([], radii=0.0015, colors=[_COLORS["truth"]]), static=True)


ARMREST_HALF_HEIGHT_M = 0.004
ARMREST_MIN_HALF_WIDTH_M = 0.002
"""The armrest ("turtle cursor") is drawn as wide as ±σ of the fused x2, at least 2 mm."""
DETACHED_STATES = ("recovering", "fault", "estop")


def _rail_columns(frames: list[RailFrame]) -> list[tuple[str, list[rr.TimeColumn], object]]:
    """The rail frames of a batch as columns: one row (one instance) per frame and entity."""
    seq = np.asarray([f.seq for f in frames], dtype=np.int64)
    t_us = np.asarray([f.device_time_us for f in frames], dtype=np.int64)
    x1 = np.asarray([f.x1_m for f in frames])
    x2 = np.asarray([f.x2_m for f in frames])
    sigma = np.asarray([f.x2_sigma_m for f in frames])
    out: list[tuple[str, list[rr.TimeColumn], object]] = []

    def put(entity: str, ok: np.ndarray, cols: object) -> None:
        out.append((entity, _new_time_columns(seq[ok], t_us[ok]), cols))

    every = np.ones(len(frames), dtype=bool)
    n = len(frames)
    put("/rail/bottom_magnet", every, rr.Boxes2D.columns(centers=np.stack([x1, np.full(n, 0.012)], 1)
                                                        ).partition([1] * n))
    ok = np.isfinite(x2)
    if ok.any():
        k = int(ok.sum())
        half_w = np.where(np.isfinite(sigma[ok]), np.maximum(sigma[ok], ARMREST_MIN_HALF_WIDTH_M),
                          ARMREST_MIN_HALF_WIDTH_M)
        colors = [_COLORS["critical"] if f.state in DETACHED_STATES else _COLORS["fused"]
                  for f, good in zip(frames, ok, strict=True) if good]
        labels = [f"armrest {f.state}".strip() for f, good in zip(frames, ok, strict=True) if good]
        put("/rail/armrest", ok, rr.Boxes2D.columns(
            centers=np.stack([x2[ok], np.full(k, -0.02)], 1),
            half_sizes=np.stack([half_w, np.full(k, ARMREST_HALF_HEIGHT_M)], 1),
            colors=colors, labels=labels).partition([1] * k))
    for entity, values, y in (("/rail/laser", [f.x2_laser_m for f in frames], -0.03),
                              ("/rail/target", [f.target_m for f in frames], 0.025),
                              ("/rail/truth", [f.x2_truth_m for f in frames], -0.012)):
        v = np.asarray(values)
        ok = np.isfinite(v)
        if ok.any():
            put(entity, ok, rr.Points2D.columns(positions=np.stack([v[ok], np.full(int(ok.sum()), y)], 1)
                                                ).partition([1] * int(ok.sum())))
    return out


def _series_styles() -> dict[str, rr.SeriesLines | rr.SeriesPoints]:
    """Static colours and names of every plotted series (so the legend reads as words); one entry per
    series of a multi-scalar entity, in the order ``magrehab.viz.mapping`` fills them (docs/recordings.md)."""
    c = _COLORS

    def lines(*series: tuple[str, str, float]) -> rr.SeriesLines:
        return rr.SeriesLines(colors=[c[k] for k, _, _ in series], names=[n for _, n, _ in series],
                              widths=[w for _, _, w in series])

    filters = ("sensor", "sensorless", "fused")
    return {
        "/position/x1/encoder": lines(("encoder", "x1 encoder", 1.5)),
        "/position/x1/estimate": lines(*((f, f"x1 {f}", 1.5) for f in filters)),
        "/position/x1/target": lines(("target", "target", 1.0)),
        "/position/x1/truth": lines(("truth", "x1 truth", 0.8)),
        "/position/x2/laser": rr.SeriesPoints(colors=[c["laser"]], names=["x2 laser"], marker_sizes=[1.5]),
        "/position/x2/estimate": lines(*((f, f"x2 {f}", 1.5) for f in filters)),
        "/position/x2/sigma_band": lines(*((f, f"x2 {f} {sign}σ", 0.5) for f in ("fused", "sensor", "sensorless")
                                           for sign in ("+", "−"))),
        "/position/x2/truth": lines(("truth", "x2 truth", 0.8)),
        "/offset/estimate": lines(("sensor", "offset sensor", 1.0), ("sensorless", "offset sensorless", 1.0),
                                  ("fused", "offset fused", 2.0), ("fused", "fused +σ", 0.5),
                                  ("fused", "fused −σ", 0.5)),
        "/offset/truth": lines(("truth", "offset truth", 0.8)),
        "/offset/limits": lines(("critical", "critical +", 1.0), ("critical", "critical −", 1.0),
                                ("warning", "warning +", 1.0), ("warning", "warning −", 1.0)),
        "/force/coupling": lines(("coupling", "coupling force", 1.5)),
        "/force/motor": lines(("motor", "motor force", 0.8)),
        "/force/hand_truth": lines(("truth", "hand force truth", 0.8)),
        "/force/limits": lines(("critical", "peak +", 1.0), ("critical", "peak −", 1.0),
                               ("warning", "pre-alarm +", 1.0), ("warning", "pre-alarm −", 1.0)),
        "/innovation/test_ratio": lines(("sensor", "sensor encoder", 1.0), ("sensor", "sensor laser", 1.5),
                                        ("sensorless", "sensorless encoder", 1.0),
                                        ("sensorless", "sensorless laser", 1.5)),
        "/innovation/limits": lines(("warning", "normal < 0.5", 1.0), ("critical", "reject > 1", 1.0)),
        "/command/command": lines(("velocity", "command velocity (m/s)", 1.5), ("enable", "motor enabled", 0.8)),
        "/command/setpoint": lines(("setpoint", "set-point velocity (m/s)", 0.8)),
        "/safety/state": lines(("critical", "safety state (code)", 1.5)),
        "/sensors/laser_valid": lines(("laser", "laser valid", 0.8)),
        "/link/rate_hz": lines(("encoder", "sample rate (Hz)", 1.0)),
    }


__all__ = ["APP_ID", "DEVICE_TIMELINE", "SAMPLE_TIMELINE", "Columns", "RerunLogger", "TextRows", "file_sink",
           "grpc_sink", "open_stream", "set_frame_time"]
