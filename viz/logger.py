"""The Rerun side of the viz node: ``Batch`` columns → ``send_columns`` on one or more recording streams.

Why columns: ``rr.log`` costs ~20–25 µs per call (40–50 k rows/s), ``send_columns`` sends a whole entity's
rows in one call (~9 M rows/s, STACK.md) — at 1 kHz samples and ~50 entities per sample only the second
keeps up. Why several streams of one recording id: the file and the live viewer are independent
``RecordingStream``s, so a viewer that dies or disconnects is dropped without touching the file's sink
(re-pointing one stream's sinks would re-open the file). Both get identical data.
"""

from __future__ import annotations

import contextlib
import json
import math
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from magrehab.viz.decimate import LIVE_AS_IS, LIVE_PLOTS, live_entity
from magrehab.viz.mapping import Batch, Columns, DisplayLimits, RailFrame, RailGeometry, TextRows
from magrehab.viz.recordings import CLOSED_ENTITY

APP_ID = "magrehab"
SAMPLE_TIMELINE = "sample"
DEVICE_TIMELINE = "device_time"
NS_PER_US = 1000
BATCHER_FLUSH_TICK = timedelta(milliseconds=250)
"""The file stream's chunk batcher (the few ``rr.log`` calls: static setup, markers): 250 ms, like its writes."""
LIVE_BATCHER_FLUSH_TICK = timedelta(milliseconds=20)
"""The live stream's: what it gets from ``rr.log`` goes out within 20 ms (the columns go out as sent)."""
BATCHER_FLUSH_ROWS = 4096
BATCHER_FLUSH_BYTES = 1 << 20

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
    if values.dtype.kind == "O":  # the raw messages (msgpack bytes)
        return pa.array(values.tolist(), type=pa.binary())
    return pa.array(values)


def set_frame_time(rec: rr.RecordingStream, seq: int, device_time_us: int) -> None:
    """Stamp the next ``rec.log`` calls (exact ns: an int ``duration`` would mean seconds)."""
    rec.set_time(SAMPLE_TIMELINE, sequence=seq)
    rec.set_time(DEVICE_TIMELINE, duration=np.timedelta64(device_time_us * NS_PER_US, "ns"))


def open_stream(recording_id: str, sink: rr.FileSink | rr.GrpcSink,
                blueprint: rrb.Blueprint | None = None, live: bool = False) -> rr.RecordingStream:
    """A recording stream of the session's recording id, writing to one sink (``live``: the viewer's)."""
    config = rr.ChunkBatcherConfig(flush_tick=LIVE_BATCHER_FLUSH_TICK if live else BATCHER_FLUSH_TICK,
                                   flush_num_rows=BATCHER_FLUSH_ROWS, flush_num_bytes=BATCHER_FLUSH_BYTES)
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id, batcher_config=config)
    rec.set_sinks(sink, default_blueprint=blueprint)
    return rec


def file_sink(path: Path, footer: bool = True) -> rr.FileSink:
    """``footer=False``: no RRD footer, so no in-memory manifest entry per chunk until the end (flat memory in
    long sessions; the viz node's docstring); Rerun warns once about it on stderr: expected."""
    return rr.FileSink(str(path)) if footer else rr.FileSink(str(path), write_footer=False)


def log_closed(rec: rr.RecordingStream, last_seq: int, counts: dict[str, int], timeout_s: float) -> None:
    """``CLOSED_ENTITY``, flushed: everything before it in the file is the whole session."""
    text = json.dumps({"closed_utc": datetime.now(UTC).isoformat(timespec="seconds"), "last_seq": last_seq,
                       "counts": dict(counts)})
    with contextlib.suppress(Exception):
        rec.log(CLOSED_ENTITY, rr.TextDocument(text, media_type="text/plain"), static=True)
        rec.flush(timeout_sec=timeout_s)


def grpc_sink(url: str) -> rr.GrpcSink:
    return rr.GrpcSink(url)


class RerunLogger:
    """Writes batches to every attached stream; ``setup`` logs the static part (metadata, styles, rail)."""

    def __init__(self, rail: RailGeometry, limits: DisplayLimits | None = None) -> None:
        self.rail = rail
        self.limits = limits
        self.streams: dict[str, rr.RecordingStream] = {}
        self.rows_sent = 0

    def attach(self, name: str, rec: rr.RecordingStream, meta_json: str, recording_name: str,
               live: bool = False) -> None:
        """Add a stream (``file`` / ``viewer``) and log the static entities to it, once. ``live``: the
        stream gets ``magrehab.viz.decimate``'s batches (one entity per plot)."""
        self.streams[name] = rec
        rec.send_recording_name(recording_name)
        rec.log("/meta", rr.TextDocument(meta_json, media_type="text/plain"), static=True)
        for entity, style in _series_styles(live).items():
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
            critical = self.limits.critical_offset_m if self.limits is not None else math.nan
            sends += _rail_columns(batch.rail, self.rail, self._gauge_center(), critical)
        for rec in targets:
            for entity, idx, cols in sends:
                rr.send_columns(entity, indexes=idx, columns=cols, recording=rec)
        self.rows_sent += batch.rows

    def close(self, timeout_s: float, closed: tuple[int, dict[str, int]] | None = None) -> None:
        """Flush both streams and end the file: ``closed`` (last seq, message counts) logs ``CLOSED_ENTITY`` as
        its last message (a footerless file: how a clean stop is told from a kill); the file's sink is then
        disconnected (with a footer: ``rerun rrd verify`` accepts the file). The viewer's is left to the caller."""
        for stream in ("viewer", "file"):
            with contextlib.suppress(Exception):
                self.flush(stream, timeout_s if stream == "file" else 1.0)
        file_rec = self.detach("file")
        if file_rec is not None:
            if closed is not None:
                log_closed(file_rec, closed[0], closed[1], timeout_s)
            file_rec.disconnect()

    def flush(self, name: str, timeout_s: float) -> None:
        """Push what the stream holds to its sink (for the file: into the OS, so a SIGKILL cannot lose it)."""
        rec = self.streams.get(name)
        if rec is not None:
            rec.flush(timeout_sec=timeout_s)

    # -- the 2-D rail view -----------------------------------------------------------------------------
    def _static_rail(self, rec: rr.RecordingStream) -> None:
        """What never moves, to scale (metres; image-like 2-D space, y grows downwards, the top magnet and
        the armrest above the plate): the track, the end stops, the soft limits, the interrupters, the laser,
        and the offset gauge's scale (± the critical offset)."""
        g = self.rail
        y = _rail_y(g)
        rec.log("/rail/track", rr.LineStrips2D([[(0.0, 0.0), (g.length_m, 0.0)]], colors=[(120, 120, 120)],
                                                radii=0.0008), static=True)
        rec.log("/rail/end_stops", rr.Boxes2D(centers=[(x, 0.0) for x in g.end_stops_m],
                                              half_sizes=[(0.003, y["stop"])] * len(g.end_stops_m),
                                              colors=[_COLORS["critical"]], labels=["end stop"] * len(g.end_stops_m),
                                              show_labels=False), static=True)
        soft = [x for x in g.soft_limits_m if math.isfinite(x)]
        if soft:
            rec.log("/rail/soft_limits", rr.LineStrips2D([[(x, -y["stop"]), (x, y["stop"])] for x in soft],
                                                         colors=[_COLORS["warning"]], radii=0.0015,
                                                         labels=["soft limit"] * len(soft), show_labels=False),
                    static=True)
        rec.log("/rail/interrupters", rr.Boxes2D(
            centers=[(x, y["interrupter"]) for x in g.interrupters_m],
            half_sizes=[(g.interrupter_half_width_m, 0.004)] * len(g.interrupters_m), colors=[(90, 90, 90)],
            labels=[f"PI{i + 1}" for i in range(len(g.interrupters_m))], show_labels=False), static=True)
        rec.log("/rail/laser_sensor", rr.Points2D([(g.laser_position_m, y["top"])], radii=0.006,
                                                  colors=[_COLORS["laser"]], labels=["laser"]), static=True)
        half = OFFSET_GAUGE_HALF_WIDTH_M
        c = self._gauge_center()
        lim = self.limits
        ticks = [(c, "0")]
        if lim is not None and math.isfinite(lim.warning_offset_m) and math.isfinite(lim.critical_offset_m) \
                and lim.critical_offset_m > 0:
            w = half * lim.warning_offset_m / lim.critical_offset_m
            ticks += [(c - w, "warning"), (c + w, "warning")]
        rec.log("/rail/offset_scale", rr.Boxes2D(centers=[(c, y["gauge"])], half_sizes=[(half, 0.008)],
                                                 colors=[_COLORS["critical"]],
                                                 labels=["offset gauge: the box is ± the critical offset"]),
                static=True)
        rec.log("/rail/offset_ticks", rr.LineStrips2D([[(x, y["gauge"] - 0.01), (x, y["gauge"] + 0.01)]
                                                       for x, _ in ticks],
                                                      colors=[(90, 90, 90)] + [_COLORS["warning"]] * (len(ticks) - 1),
                                                      radii=0.001), static=True)

        rec.log("/rail/magnets", rr.Boxes2D.from_fields(labels=["bottom magnet (x1)", "top magnet (x2)", "armrest"],
                                                        show_labels=True), static=True)
        rec.log("/rail/offset", rr.Boxes2D.from_fields(labels=["offset x1 − x2"], show_labels=True), static=True)

    def _gauge_center(self) -> float:
        return self.rail.length_m / 2


ARMREST_HALF_HEIGHT_M = 0.008
OFFSET_GAUGE_HALF_WIDTH_M = 0.2
"""On the rail view the offset gauge spans ± this many metres for ± the critical offset (a magnified scale)."""
STATUS_COLORS = {"coupled": (20, 160, 80), "warning": (240, 170, 0), "detached": (220, 30, 30)}


def _rail_y(g: RailGeometry) -> dict[str, float]:
    """Vertical layout of the rail view (m, y downwards): the plate at 0, the bottom magnet under it."""
    h, sep = g.magnet_thickness_m, g.magnet_separation_m
    return {"bottom": sep / 2 + h / 2, "top": -(sep / 2 + h / 2), "armrest": -(sep / 2 + h + ARMREST_HALF_HEIGHT_M),
            "interrupter": sep / 2 + h + 0.008, "stop": sep / 2 + h + 0.02, "target": sep / 2 + h + 0.022,
            "gauge": sep / 2 + h + 0.06}


def _rail_columns(frames: list[RailFrame], g: RailGeometry, gauge_center_m: float, critical_m: float
                  ) -> list[tuple[str, list[rr.TimeColumn], object]]:
    """The rail frames of a batch as columns: the magnets and the armrest (coloured by coupling status), the
    laser hit / target / truth markers, and the offset bar of the gauge; one row per frame and entity. No
    per-frame text: the labels are static (``RAIL_LABELS``), strings cost ~1 ms per column."""
    y = _rail_y(g)
    n = len(frames)
    seq = np.fromiter((f.seq for f in frames), dtype=np.int64, count=n)
    t_us = np.fromiter((f.device_time_us for f in frames), dtype=np.int64, count=n)
    x1 = np.fromiter((f.x1_m for f in frames), dtype=np.float64, count=n)
    x2 = np.fromiter((f.x2_m for f in frames), dtype=np.float64, count=n)
    off = np.fromiter((f.offset_m for f in frames), dtype=np.float64, count=n)
    status = np.asarray([_STATUS_INDEX.get(f.status, 0) for f in frames], dtype=np.int64)
    color = _STATUS_RGBA[status]
    idx = _new_time_columns(seq, t_us)
    r, hh = g.magnet_radius_m, g.magnet_thickness_m / 2
    has_x2 = np.isfinite(x2)
    lengths = np.where(has_x2, 3, 1)
    centers = np.zeros((int(lengths.sum()), 2))
    halves = np.zeros_like(centers)
    colors = np.zeros(len(centers), dtype=np.uint32)
    starts = np.concatenate(([0], np.cumsum(lengths)[:-1]))
    centers[starts] = np.stack([x1, np.full(n, y["bottom"])], 1)
    halves[starts] = (r, hh)
    colors[starts] = _rgba(_COLORS["sensor"])
    k = starts[has_x2]
    centers[k + 1] = np.stack([x2[has_x2], np.full(len(k), y["top"])], 1)
    centers[k + 2] = np.stack([x2[has_x2], np.full(len(k), y["armrest"])], 1)
    halves[k + 1] = (r, hh)
    halves[k + 2] = (r * 0.8, ARMREST_HALF_HEIGHT_M)
    colors[k + 1] = color[has_x2]
    colors[k + 2] = color[has_x2]
    scale = OFFSET_GAUGE_HALF_WIDTH_M / critical_m if math.isfinite(critical_m) and critical_m > 0 else 0.0
    w = np.clip(np.nan_to_num(off) * scale, -1.2 * OFFSET_GAUGE_HALF_WIDTH_M, 1.2 * OFFSET_GAUGE_HALF_WIDTH_M)
    out: list[tuple[str, list[rr.TimeColumn], object]] = [
        ("/rail/magnets", idx, rr.Boxes2D.columns(centers=centers, half_sizes=halves, colors=colors
                                                  ).partition(lengths)),
        ("/rail/offset", idx, rr.Boxes2D.columns(
            centers=np.stack([gauge_center_m + w / 2, np.full(n, y["gauge"])], 1),
            half_sizes=np.stack([np.maximum(np.abs(w) / 2, 0.001), np.full(n, 0.006)], 1), colors=color
        ).partition(np.ones(n, dtype=np.int64)))]
    pos: list[tuple[float, float]] = []
    cols: list[int] = []
    m_len = np.zeros(n, dtype=np.int64)
    for i, f in enumerate(frames):
        for x, yy, c in ((f.x2_laser_m, y["top"], _COLORS["laser"]), (f.target_m, y["target"], _COLORS["target"]),
                         (f.x2_truth_m, y["armrest"], _COLORS["truth"])):
            if math.isfinite(x):
                pos.append((x, yy))
                cols.append(_rgba(c))
                m_len[i] += 1
    if pos:
        out.append(("/rail/markers", idx, rr.Points2D.columns(
            positions=np.asarray(pos), colors=np.asarray(cols, dtype=np.uint32),
            radii=np.full(len(pos), 0.004)).partition(m_len)))
    return out


_STATUS_INDEX = {"coupled": 0, "warning": 1, "detached": 2}


def _rgba(rgb: tuple[int, int, int]) -> int:
    """Packed 0xRRGGBBAA: Rerun converts a uint32 colour column ~10x faster than an N×3 uint8 one."""
    r, g, b = rgb
    return (r << 24) | (g << 16) | (b << 8) | 0xFF


_STATUS_RGBA = np.asarray([_rgba(STATUS_COLORS[k]) for k in _STATUS_INDEX], dtype=np.uint32)


_StyleSpec = tuple[tuple[str, str, float], ...]
SERIES: dict[str, _StyleSpec] = {
    "/position/x1/encoder": (("encoder", "x1 encoder", 1.5),),
    "/position/x1/estimate": tuple((f, f"x1 {f}", 1.5) for f in ("sensor", "sensorless", "fused")),
    "/position/x1/target": (("target", "target", 1.0),),
    "/position/x1/truth": (("truth", "x1 truth", 0.8),),
    "/position/x2/estimate": tuple((f, f"x2 {f}", 1.5) for f in ("sensor", "sensorless", "fused")),
    "/position/x2/sigma_band": tuple((f, f"x2 {f} {sign}σ", 0.5) for f in ("fused", "sensor", "sensorless")
                                     for sign in ("+", "−")),
    "/position/x2/truth": (("truth", "x2 truth", 0.8),),
    "/offset/estimate": (("sensor", "offset sensor", 1.0), ("sensorless", "offset sensorless", 1.0),
                         ("fused", "offset fused", 2.0), ("fused", "fused +σ", 0.5), ("fused", "fused −σ", 0.5)),
    "/offset/truth": (("truth", "offset truth", 0.8),),
    "/offset/limits": (("critical", "critical +", 1.0), ("critical", "critical −", 1.0),
                       ("warning", "warning +", 1.0), ("warning", "warning −", 1.0)),
    "/force/coupling": (("coupling", "coupling force", 1.5),),
    "/force/motor": (("motor", "motor force", 0.8),),
    "/force/hand_truth": (("truth", "hand force truth", 0.8),),
    "/force/peak_adapted": (("warning", "adapted peak +", 1.0), ("warning", "adapted peak −", 1.0)),
    "/force/limits": (("critical", "peak +", 1.0), ("critical", "peak −", 1.0),
                      ("warning", "pre-alarm +", 1.0), ("warning", "pre-alarm −", 1.0)),
    "/innovation/test_ratio": (("sensor", "sensor encoder", 1.0), ("sensor", "sensor laser", 1.5),
                               ("sensorless", "sensorless encoder", 1.0), ("sensorless", "sensorless laser", 1.5)),
    "/innovation/limits": (("warning", "normal < 0.5", 1.0), ("critical", "reject > 1", 1.0)),
    "/command/command": (("velocity", "command velocity (m/s)", 1.5), ("enable", "motor enabled", 0.8)),
    "/command/setpoint": (("setpoint", "set-point velocity (m/s)", 0.8),),
    "/safety/state": (("critical", "safety state (code)", 1.5),),
    "/sensors/laser_valid": (("laser", "laser valid", 0.8),),
    "/link/rate_hz": (("encoder", "sample rate (Hz)", 1.0),),
}
"""Colour, legend name and width of every series of every plotted entity, in the order ``magrehab.viz.mapping``
fills them (docs/recordings.md)."""
POINT_SERIES: dict[str, _StyleSpec] = {
    "/position/x2/laser": (("laser", "x2 laser", 1.5),),
    "/offset/detached": (("critical", "DETACHED", 8.0),),
    "/offset/reattached": (("fused", "re-attached", 8.0),),
}


def _lines(spec: _StyleSpec) -> rr.SeriesLines:
    return rr.SeriesLines(colors=[_COLORS[k] for k, _, _ in spec], names=[n for _, n, _ in spec],
                          widths=[w for _, _, w in spec])


def _points(spec: _StyleSpec) -> rr.SeriesPoints:
    return rr.SeriesPoints(colors=[_COLORS[k] for k, _, _ in spec], names=[n for _, n, _ in spec],
                           marker_sizes=[w for _, _, w in spec])


def _series_styles(live: bool = False) -> dict[str, rr.SeriesLines | rr.SeriesPoints]:
    """Static colours and names of every plotted series (so the legend reads as words). ``live``: the live
    viewer's layout, one entity per plot (``magrehab.viz.decimate.LIVE_PLOTS``)."""
    out: dict[str, rr.SeriesLines | rr.SeriesPoints] = {e: _points(spec) for e, spec in POINT_SERIES.items()}
    if not live:
        out.update({e: _lines(spec) for e, spec in SERIES.items()})
        return out
    for plot, sources in LIVE_PLOTS.items():
        out[live_entity(plot)] = _lines(tuple(x for e, _ in sources for x in SERIES[e]))
    for e in LIVE_AS_IS:
        if e in SERIES:
            out[e] = _lines(SERIES[e])
    return out


__all__ = ["APP_ID", "DEVICE_TIMELINE", "SAMPLE_TIMELINE", "Columns", "RerunLogger", "TextRows", "file_sink",
           "grpc_sink", "open_stream", "set_frame_time"]
