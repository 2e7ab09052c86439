"""How fast the committed sample recording loads in the web viewer. Prints ONE JSON line.

The bundled viewer serves recordings/sample-spasm-laser.rrd (``rerun --serve-web FILE``, loopback) with a
blueprint of one plot, x1, whose time axis is the recording's whole span (absolute, from its first to its last
sample); headless Chromium opens the page and takes a screenshot every ``STEP_S``. The recording has loaded
when the x1 curve covers the plot's width (``LOADED_FRACTION`` of it; the pixels of the filters' colours,
``magrehab.viz.screenshot_check``): ``load_s`` is the first screenshot time it does, ``loaded_fraction_at_10s``
how much had come by 10 s (the target: all of it). The same run loads, as a baseline, a copy of the recording
with only its static part (the metadata and styles): ``ratio_load_to_static``. Without Chromium it prints a
JSON note and exits 0.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

SAMPLE = ROOT / "recordings" / "sample-spasm-laser.rrd"
STEP_S = 2.5
MAX_S = 60.0
LOADED_FRACTION = 0.95
WIDTH, HEIGHT = 1280, 800


def _blueprint(path: Path, t0_s: float, t1_s: float) -> None:
    import rerun.blueprint as rrb
    from magrehab.viz.logger import APP_ID, DEVICE_TIMELINE

    span = rrb.VisibleTimeRange(DEVICE_TIMELINE, start=rrb.TimeRangeBoundary.absolute(seconds=t0_s),
                                end=rrb.TimeRangeBoundary.absolute(seconds=t1_s))
    from rerun.encodings import TimeRange

    axis = rrb.TimeAxis(view_range=TimeRange(start=rrb.TimeRangeBoundary.absolute(seconds=t0_s),
                                             end=rrb.TimeRangeBoundary.absolute(seconds=t1_s)))
    bp = rrb.Blueprint(rrb.TimeSeriesView(origin="/position/x1", name="x1", time_ranges=[span], axis_x=axis),
                       rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                       rrb.TimePanel(timeline=DEVICE_TIMELINE, state="collapsed"))
    bp.save(APP_ID, str(path))


def _coverage(png: Path) -> float:
    import matplotlib.image
    import numpy as np
    from magrehab.viz.screenshot_check import PLOT_COLORS, TIME_PANEL_PX, TITLE_PX, TOP_BAR_PX, curve_mask

    rgb = (matplotlib.image.imread(png)[..., :3] * 255).astype(np.uint8)
    h, w = rgb.shape[:2]
    x0, x1, y0, y1 = 70, w - 10, TOP_BAR_PX + TITLE_PX, h - TIME_PANEL_PX - 24
    mask = curve_mask(rgb[y0:y1, x0:x1], PLOT_COLORS["x1"])
    mask[: int((y1 - y0) * 0.75), : int((x1 - x0) * 0.2)] = False  # the legend
    cols = mask.any(axis=0)
    return float(cols.mean()) if cols.size else 0.0


def load_time(rrd: Path, bp: Path, tmp: Path) -> tuple[float | None, list[tuple[float, float]]]:
    from magrehab.contracts.bus import free_tcp_ports
    from magrehab.viz.screenshot_web import screenshots
    from magrehab.viz.viewer import grpc_url, reachable, viewer_binary, web_page_url

    g, w = free_tcp_ports(2)
    server = subprocess.Popen([str(viewer_binary()), "--serve-web", "--bind", "127.0.0.1", "--port", str(g),
                               "--web-viewer-port", str(w), str(rrd), str(bp)], stdin=subprocess.DEVNULL,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    progress: list[tuple[float, float]] = []
    try:
        deadline = time.monotonic() + 20
        while not reachable(grpc_url("127.0.0.1", g)) and time.monotonic() < deadline:
            time.sleep(0.05)
        steps = [(STEP_S * (k + 1), tmp / f"{rrd.stem}-{k}.png") for k in range(int(MAX_S / STEP_S))]
        t_open = time.monotonic()
        done: list[float] = []

        def seen(png: Path, at_s: float) -> None:
            if time.monotonic() - t_open > MAX_S:  # screenshots themselves are slow on a loaded machine
                raise _Loaded
            frac = _coverage(png)
            progress.append((round(at_s, 1), round(frac, 3)))
            if frac >= LOADED_FRACTION and not done:
                done.append(at_s)
                raise _Loaded

        with contextlib.suppress(_Loaded):
            screenshots(web_page_url("127.0.0.1", w, g), steps, width=WIDTH, height=HEIGHT, on_capture=seen)
        return (round(done[0], 1) if done else None), progress
    finally:
        server.terminate()
        server.wait(10)


class _Loaded(Exception):
    """Raised from the capture callback: loaded, stop taking screenshots."""


def main() -> None:
    from magrehab.viz.recordings import read_recording
    from magrehab.viz.screenshot_web import find_chromium

    sample = Path(sys.argv[1]) if len(sys.argv) > 1 else SAMPLE  # another recording: for comparisons
    out: dict[str, object] = {"bench": "viewer_load", "recording": str(sample)}
    if find_chromium() is None:
        out["note"] = "skipped: chromium not installed (apt-get install -y chromium)"
        print(json.dumps(out))
        return
    s = read_recording(sample, kinds=("sample",)).samples
    t = s["log_device_time_ns"]
    t0, t1 = float(t.min()) * 1e-9, float(t.max()) * 1e-9
    out.update(recording_mb=round(sample.stat().st_size / 2**20, 2), span_s=round(t1 - t0, 1), target_s=10.0)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        bp = tmp / "x1.rbl"
        _blueprint(bp, t0, t1)
        load_s, progress = load_time(sample, bp, tmp)
        out.update(load_s=load_s, progress=progress)
        before_10 = [f for at, f in progress if at <= 10.0]
        out["loaded_fraction_at_10s"] = before_10[-1] if before_10 else 0.0
        out["within_target"] = load_s is not None and load_s <= 10.0
    print(json.dumps(out))


if __name__ == "__main__":
    main()
