"""The live viewer's stream: a full-rate ``Batch`` thinned for people, without hiding a spike (pure core).

Why: the recording keeps every sample and field; a person watching cannot see more than a few tens of points
per second per curve, and every extra point and every extra entity costs the viewer (ingestion, memory,
redraw) and the viz node (one ``send_columns`` each) until the view falls behind. So:

- **Min/max decimation.** Per ``LIVE_BUCKET_US`` bucket of device time each plotted series keeps its
  minimum and its maximum, in the order they occurred (as oscilloscopes do): at most 2 points per 100 ms =
  20 per second per series (a software-rendered web viewer fell behind at 50). A one-sample spike is the
  extreme of its bucket, so it is always drawn.
- **One entity per plot.** The series of one plot (``LIVE_PLOTS``: x1 from the encoder, the three filters,
  the target and the truth…) go out as one multi-series entity ``<plot>/live`` on a shared grid of two rows
  per bucket (stamped at the bucket's first and last sample): ~10 sends per batch instead of ~30. Per
  series the two rows hold its minimum and its maximum in the bucket (in that order: within 100 ms the order
  is invisible in a 20 s window, the extremes are what matter); a series with nothing in a bucket holds its
  last value for up to ``HOLD_US`` (set-points, limit lines arrive less often), then NaN.
- Event texts, state markers and the latest rail frame go through; ``/raw/*`` (for replay, not for eyes) and
  unplotted series (laser-valid flag, link rate) are not sent live.

The recording is unaffected: it gets the full-rate batches (``nodes/viz.py``).
"""

from __future__ import annotations

import numpy as np
from magrehab.viz.mapping import Batch, Columns

LIVE_BUCKET_US = 100_000
"""10 buckets per second of device time × (min, max) = at most 20 points per second per plotted series."""
HOLD_US = 500_000
"""A series with no value in a bucket repeats its last one for up to 0.5 s of device time (then a gap)."""
LIVE_SUFFIX = "/live"

LIVE_PLOTS: dict[str, tuple[tuple[str, int], ...]] = {
    "/position/x1": (("/position/x1/encoder", 1), ("/position/x1/estimate", 3), ("/position/x1/target", 1),
                     ("/position/x1/truth", 1)),
    "/position/x2": (("/position/x2/estimate", 3), ("/position/x2/sigma_band", 6), ("/position/x2/truth", 1)),
    "/offset": (("/offset/estimate", 5), ("/offset/truth", 1), ("/offset/limits", 4)),
    "/force": (("/force/coupling", 1), ("/force/motor", 1), ("/force/hand_truth", 1), ("/force/limits", 4),
               ("/force/peak_adapted", 2)),
    "/innovation": (("/innovation/test_ratio", 4), ("/innovation/limits", 2)),
    "/command": (("/command/command", 2), ("/command/setpoint", 1)),
}
"""Live plot → its source entities (full-rate, as the recording has them) and their series counts, in order."""
LIVE_AS_IS = ("/position/x2/laser", "/safety/state", "/offset/detached", "/offset/reattached")
"""Sent on their own (decimated): points, not lines (laser), or one series (state, markers)."""


def live_entity(plot: str) -> str:
    return plot + LIVE_SUFFIX


def _bucket_bounds(t_us: np.ndarray, bucket_us: int) -> tuple[np.ndarray, np.ndarray]:
    b = t_us // bucket_us
    starts = np.flatnonzero(np.concatenate(([True], b[1:] != b[:-1])))
    ends = np.concatenate((starts[1:], [len(t_us)]))
    return starts, ends


def minmax_decimate(c: Columns, bucket_us: int = LIVE_BUCKET_US) -> Columns:
    """``c`` (one ``"value"`` column, 1-D or rows × series) with at most two rows per bucket of device time."""
    t = c.device_time_us
    v = c.values["value"]
    n = len(t)
    if n <= 2:
        return c
    starts, ends = _bucket_bounds(t, bucket_us)
    if len(starts) * 2 >= n:
        return c  # already sparse enough (slow series: set-points, link status)
    if v.ndim == 1:
        rows: list[int] = []
        for s, e in zip(starts.tolist(), ends.tolist(), strict=True):
            if e - s <= 2:
                rows.extend(range(s, e))
                continue
            seg = v[s:e]
            i, j = s + int(np.argmin(seg)), s + int(np.argmax(seg))
            rows.extend((i,) if i == j else (i, j) if i < j else (j, i))
        idx = np.asarray(rows, dtype=np.int64)
        return Columns(c.seq[idx], c.device_time_us[idx], {"value": v[idx]})
    stamp: list[int] = []
    out: list[np.ndarray] = []
    for s, e in zip(starts.tolist(), ends.tolist(), strict=True):
        if e - s <= 2:
            stamp.extend(range(s, e))
            out.extend(v[s:e])
            continue
        first, second = _extremes(v[s:e])
        stamp.extend((s, e - 1))
        out += [first, second]
    idx = np.asarray(stamp, dtype=np.int64)
    return Columns(c.seq[idx], c.device_time_us[idx], {"value": np.asarray(out, dtype=np.float64)})


def _extremes(seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per column of ``seg`` (rows × series): (the extreme that came first, the one that came last); NaN-proof."""
    finite = np.isfinite(seg)
    lo_i = np.argmin(np.where(finite, seg, np.inf), axis=0)
    hi_i = np.argmax(np.where(finite, seg, -np.inf), axis=0)
    cols = np.arange(seg.shape[1])
    lo, hi = seg[lo_i, cols], seg[hi_i, cols]
    lo_first = lo_i <= hi_i
    return np.where(lo_first, lo, hi), np.where(lo_first, hi, lo)


class LiveDecimator:
    """Full-rate batches in, the live viewer's batches out (``take``); keeps each series' last value for ``HOLD_US``."""

    def __init__(self, bucket_us: int = LIVE_BUCKET_US, hold_us: int = HOLD_US) -> None:
        self.bucket_us = bucket_us
        self.hold_us = hold_us
        self._last: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        """live plot → per series (device time, value) of its latest real value."""

    def take(self, full: Batch) -> Batch:
        out = Batch(texts=full.texts, rail=full.rail[-1:])
        for plot, sources in LIVE_PLOTS.items():
            c = self._plot(plot, sources, full.scalars)
            if c is not None:
                out.scalars[live_entity(plot)] = c
        for entity in LIVE_AS_IS:
            c = full.scalars.get(entity)
            if c is not None:
                out.scalars[entity] = minmax_decimate(c, self.bucket_us)
        return out

    def _plot(self, plot: str, sources: tuple[tuple[str, int], ...], scalars: dict[str, Columns]) -> Columns | None:
        present = [(scalars.get(e), w) for e, w in sources]
        if all(c is None or not len(c.seq) for c, _ in present):
            return None
        width = sum(w for _, w in sources)
        n = sum(len(c.seq) for c, _ in present if c is not None)
        m = np.full((n, width), np.nan)
        t = np.empty(n, dtype=np.int64)
        seq = np.empty(n, dtype=np.int64)
        row = col = 0
        for c, w in present:
            if c is not None and len(c.seq):
                k = len(c.seq)
                m[row:row + k, col:col + w] = c.values["value"].reshape(k, w)
                t[row:row + k] = c.device_time_us
                seq[row:row + k] = c.seq
                row += k
            col += w
        order = np.argsort(t, kind="stable")
        m, t, seq = m[order], t[order], seq[order]
        starts, ends = _bucket_bounds(t, self.bucket_us)
        finite = np.isfinite(m)
        lo = np.minimum.reduceat(np.where(finite, m, np.inf), starts, axis=0)
        hi = np.maximum.reduceat(np.where(finite, m, -np.inf), starts, axis=0)
        lo[np.isinf(lo)] = np.nan
        hi[np.isinf(hi)] = np.nan
        grid = np.stack([lo, hi], 1).reshape(-1, width)  # per bucket: its minimum, then its maximum
        rows = np.stack([starts, ends - 1], 1).ravel()
        rows_t, rows_seq = t[rows], seq[rows]
        self._hold(plot, grid, rows_t)
        return Columns(rows_seq, rows_t, {"value": grid})

    def _hold(self, plot: str, grid: np.ndarray, rows_t: np.ndarray) -> None:
        """A series with nothing in a bucket repeats its last real value for up to ``hold_us``."""
        last = self._last.get(plot)
        if last is None:
            last = self._last[plot] = (np.full(grid.shape[1], np.iinfo(np.int64).min // 2),
                                       np.full(grid.shape[1], np.nan))
        last_t, last_v = last
        for r in range(len(grid)):
            real = np.isfinite(grid[r])
            if not real.all():
                fill = ~real & (rows_t[r] - last_t <= self.hold_us)
                grid[r, fill] = last_v[fill]
            last_t[real] = rows_t[r]
            last_v[real] = grid[r, real]


__all__ = ["HOLD_US", "LIVE_AS_IS", "LIVE_BUCKET_US", "LIVE_PLOTS", "LiveDecimator", "live_entity",
           "minmax_decimate"]
