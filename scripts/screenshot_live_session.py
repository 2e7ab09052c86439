"""A PNG of the Rerun web viewer showing a live simulated 200 Hz session, taken in headless Chromium, and checked.

Steps: a web viewer (the bundled binary, loopback) and headless Chromium on its page, given ``--warmup`` seconds
(the viewer's wasm compiles slowly here); the screenshot layout (``--layout plots``, the default:
``magrehab.viz.blueprint.screenshot_blueprint``, the three checked plots with a time window ``WINDOW_MARGIN_S``
wider than ``--at``; ``session`` keeps the whole layout), sent as the session's active blueprint as soon as its
recording has its ``/meta`` (before most data: later, it queued behind the viewer's backlog); the session is
``magrehab session start --sim --viewer connect=<that viewer>`` (recording to a run dir); a screenshot
``--at`` seconds after the session's start (default 30 s, at least 20), and one 10 s earlier
(``<out>-early.png``: is the viewer catching up or falling behind?); Ctrl-C to the launcher, as an operator
would. Then the checks:

- **data on screen**: the x1, x2 and offset plots each show at least ``--min-curve-s`` (10) seconds of curve,
  measured in their plot areas (``magrehab.viz.screenshot_check``: pixels of the filters' colours);
- **lag**: what is on screen is at most ``--max-lag-s`` (1 s) behind the session. Measured on the picture:
  the window is wider than the session, so the x1 curve runs from the first sample to the last one the
  viewer has drawn, and its length on the plot's time axis is the device time on screen; the session's span
  when the picture was in hand (from the recording) minus it is the lag. The viz node's own figure (its
  ``viewer_lag_ms`` status: delivery to the viewer's server, not the browser's backlog) must also be ≤ 1 s.

It prints one JSON line: the figures, and where the browser's time went between the two captures (frames
drawn per second, CPU its threads used and the time they waited for a CPU: the machine's other load). It
exits 1 when a check fails (the picture is still written), 2 with one line when Chromium is missing or the
session does not come up. ``--annotate OUT``: a copy with the checked areas and the figures drawn on it
(docs/viewer.png).

    .venv/bin/python scripts/screenshot_live_session.py --out viewer.png [--at 30] [--annotate docs/viewer.png]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from magrehab.viz.blueprint import PLOT_ROW_SHARES, PLOTS_COLUMN_SHARE, SCREENSHOT_ROW_SHARES  # noqa: E402
from magrehab.viz.screenshot_check import TIME_PANEL_PX, check_plots  # noqa: E402
from magrehab.viz.screenshot_web import Browser, find_chromium  # noqa: E402

MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"
UP_LINE = "all nodes up"
START_TIMEOUT_S = 90.0
STOP_TIMEOUT_S = 30.0
WIDTH, HEIGHT = 960, 600
"""Fewer pixels for the software rasterizer (docs/viewer.md); at 640×400 the x1 legend is cut (the check needs
its three filters) and the frame rate was the same."""
WINDOW_MARGIN_S = 20.0
"""The screenshot layout's time window is ``--at`` + this: the first sample stays in view even when the capture
itself takes seconds (it waits for the browser's next frame)."""


def show_plots_only(grpc: str, record: Path, window_s: float, timeout_s: float = 30.0) -> bool:
    """Make the viewer show ``magrehab.viz.blueprint.screenshot_blueprint`` (the three checked plots): sent to the
    viewer's gRPC server as the session's recording (its id from the file's ``/meta``), the active blueprint."""
    import rerun as rr
    from magrehab.viz.blueprint import screenshot_blueprint
    from magrehab.viz.logger import APP_ID
    from magrehab.viz.recordings import read_recording

    deadline = time.monotonic() + timeout_s
    recording_id = ""
    while not recording_id and time.monotonic() < deadline:
        with contextlib.suppress(Exception):  # not written yet
            recording_id = read_recording(record, kinds=()).meta.get("recording_id", "")
        if not recording_id:
            time.sleep(0.2)
    if not recording_id:
        return False
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    rec.connect_grpc(grpc)
    rr.send_blueprint(screenshot_blueprint(window_s), make_active=True, make_default=True, recording=rec)
    rec.flush(timeout_sec=10)
    rec.disconnect()
    return True


def _rgb(png: Path):
    import matplotlib.image
    import numpy as np

    return (matplotlib.image.imread(png)[..., :3] * 255).astype(np.uint8)


def viewer_lag_s(record: Path, at_wall_ns: int) -> float | None:
    """The viz node's ``viewer_lag_ms`` status nearest before ``at_wall_ns``, in seconds (None: not there)."""
    from magrehab.viz.recordings import read_recording

    try:
        rec = read_recording(record, kinds=("event",))
    except Exception:
        return None
    lags = [(e["wall_ns"], e["data"]["viewer_lag_ms"]) for e in rec.events
            if e["source"] == "viz" and e["kind"] == "node_status" and "viewer_lag_ms" in e["data"]]
    before = [lag for t, lag in lags if t <= at_wall_ns] or [lag for _, lag in lags]
    return before[-1] / 1000 if before else None


def session_span_s(record: Path, at_wall_ns: int) -> float | None:
    """Device time from the session's first recorded sample to the last one received by ``at_wall_ns``."""
    from magrehab.viz.recordings import read_recording

    try:
        s = read_recording(record, kinds=("sample",)).samples
    except Exception:
        return None
    if not len(s.get("seq", ())):
        return None
    seen = s["device_time_us"][s["host_rx_ns"] <= at_wall_ns]
    return float(seen[-1] - s["device_time_us"][0]) * 1e-6 if len(seen) else 0.0


def on_screen_lag_s(span_s: float | None, on_screen_s: float, window_s: float) -> float | None:
    """How far behind the session the picture is: while the plots' window still shows the first sample, the x1
    curve's length (``PlotCheck.span_s``) is the device time on screen since that sample; the session's span at
    the capture minus it is the lag. None when not measurable (no curve, or the window is full)."""
    if span_s is None or not math.isfinite(on_screen_s) or on_screen_s <= 0 or on_screen_s >= window_s - 0.5:
        return None
    return max(0.0, span_s - on_screen_s)


def browser_use(b0: tuple[dict, dict, float], b1: tuple[dict, dict, float]) -> dict[str, float]:
    """Where the browser's time went between two (frames, cpu, monotonic s) readings: frames drawn per second,
    CPU cores its threads used, and cores' worth of time they waited for a CPU."""
    dt = max(1e-9, b1[2] - b0[2])
    return {"frames_per_s": round((b1[0].get("drawn", 0) - b0[0].get("drawn", 0)) / dt, 2),
            "cpu_cores": round((b1[1]["run_s"] - b0[1]["run_s"]) / dt, 2),
            "waiting_for_cpu_cores": round((b1[1]["wait_s"] - b0[1]["wait_s"]) / dt, 2),
            "load_average": round(os.getloadavg()[0], 1)}


def reading(browser: Browser) -> tuple[dict, dict, float]:
    try:
        frames = browser.frames()
    except (RuntimeError, ConnectionError, OSError):
        frames = {}
    return frames, browser.cpu(), time.monotonic()


PLOT_NOTES = {"x1": "encoder (grey), the three filters, target (yellow), truth (black)",
              "x2": "the filters ± σ, valid laser readings (orange dots), truth",
              "offset": "x1 − x2 of each filter and the truth vs ± warning (amber) and critical (red) offsets"}


def annotate(src: Path, out: Path, checks: list, lag_s: float | None, at_s: float,
             screen_lag_s: float | None = None, layout: str = "session") -> None:
    """The screenshot with the checked plot areas and a caption per panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.patches as patches
    import matplotlib.pyplot as plt

    img = _rgb(src)
    h, w = img.shape[:2]
    fig = plt.figure(figsize=(w / 100, h / 100), dpi=100)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.imshow(img)
    ax.axis("off")
    for c in checks:
        x0, y0, x1, y1 = c.box
        ok = c.seconds >= 10
        ax.add_patch(patches.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=1.5, ls="--",
                                       ec="lime" if ok else "red"))
        ax.text(x1 - 4, y0 + 14, f"checked: {c.seconds:.1f} s of curve", ha="right", color="white", fontsize=9,
                bbox={"facecolor": "green" if ok else "red", "alpha": 0.8, "pad": 2})
        if layout == "plots":
            ax.text(x0 + (x1 - x0) * 0.3, y1 - 6, PLOT_NOTES[c.name], color="black", fontsize=8,
                    bbox={"facecolor": "yellow", "alpha": 0.85, "pad": 2})
    side = int(w * 0.6)
    notes = [(side + 10, 130, "rail to scale: end stops (red), soft limits (amber),\ninterrupters, bottom magnet "
                              "(blue), top magnet + armrest\n(green coupled / amber warning / red detached), "
                              "offset gauge\n(box = ± critical offset)"),
             (side + 10, 330, "event log: supervisor transitions, injections,\noperator actions, device events"),
             (side + 10, 690, "session metadata / node status (tabs)"),
             (20, h - 50, "tabs: forces | safety state | test ratios | command")]
    if layout == "plots":
        notes = []
    for x, y, text in notes:
        ax.text(x, y, text, color="black", fontsize=8, bbox={"facecolor": "yellow", "alpha": 0.85, "pad": 3})
    lag = "n/a" if lag_s is None else f"{lag_s:.2f} s"
    behind = "not measured" if screen_lag_s is None else f"{screen_lag_s:.1f} s behind the session"
    ok = screen_lag_s is not None and screen_lag_s <= 1.0
    ax.text(w - 10, h - 10, f"{at_s:.0f} s into a 200 Hz session: on screen {behind} (≤ 1 s checked); "
                            f"viz node's lag {lag}", ha="right", color="black", fontsize=9,
            bbox={"facecolor": "white" if ok else "salmon", "alpha": 0.9, "pad": 3})
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="PNG to write.")
    p.add_argument("--at", type=float, default=30.0, help="Seconds into the session of the screenshot (≥ 20).")
    p.add_argument("--min-curve-s", type=float, default=10.0, help="Seconds of curve each checked plot must show.")
    p.add_argument("--max-lag-s", type=float, default=1.0, help="Largest viewer lag accepted.")
    p.add_argument("--rate-hz", type=int, default=200, help="The simulated platform's sample rate.")
    p.add_argument("--annotate", type=Path, default=None, help="Also write an annotated copy here.")
    p.add_argument("--run-dir", type=Path, default=None, help="Run dir of the session (default: a temporary one).")
    p.add_argument("--warmup", type=float, default=30.0,
                   help="Seconds the browser loads the viewer before the session starts (its wasm compiles slowly).")
    p.add_argument("--layout", choices=("plots", "session"), default="plots",
                   help="plots: only the three checked plots (default; a software rasterizer keeps up with them); "
                        "session: the session's whole layout.")

    def one_line_error(message: str) -> None:  # argparse's usage block would bury the one line that matters
        sys.stderr.write(f"screenshot_live_session: error: {message} (see --help)\n")
        raise SystemExit(2)

    p.error = one_line_error  # type: ignore[method-assign]
    ns = p.parse_args(argv)
    if ns.at < 20:
        one_line_error(f"--at {ns.at:g}: expected at least 20 s into the session")
    if find_chromium() is None:
        sys.stderr.write("screenshot_live_session: error: chromium not found (Debian: apt-get install -y chromium)\n")
        return 2
    run = ns.run_dir or Path(tempfile.mkdtemp(prefix="magrehab-screenshot-"))
    run.mkdir(parents=True, exist_ok=True)
    record = run / "session.rrd"
    from magrehab.contracts.bus import free_tcp_ports
    from magrehab.viz.viewer import ViewerProcess

    # The web viewer first, and Chromium on its page: the viewer's ~43 MB wasm compiles before the session starts
    # (tens of seconds here), then the session streams to it (--viewer connect=...) as to any running viewer.
    g_port, w_port = free_tcp_ports(2)
    viewer = ViewerProcess.web("127.0.0.1", g_port, w_port, "1GiB", run / "viewer.log")
    from magrehab.viz.blueprint import WINDOW_S

    window_s = ns.at + WINDOW_MARGIN_S if ns.layout == "plots" else WINDOW_S
    shot_wall_ns: list[int] = []
    use: dict[str, float] = {}
    proc: subprocess.Popen | None = None
    lines: list[str] = []
    try:
        if not viewer.wait_ready():
            sys.stderr.write("screenshot_live_session: error: the web viewer did not start\n")
            return 2
        with Browser(viewer.page, width=WIDTH, height=HEIGHT, count_frames=True) as browser:
            time.sleep(max(0.0, ns.warmup - (time.monotonic() - browser.opened_s)))
            cmd = [str(MAGREHAB), "session", "start", "--sim", "--viewer", f"connect={viewer.grpc}", "--no-status",
                   "--rate", str(ns.rate_hz), "--duration", f"{ns.at + 60:g}", "--run-dir", str(run / "run"),
                   "--record", str(record)]
            t_start = time.monotonic()
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            up = threading.Event()

            def pump() -> None:
                for line in proc.stdout:
                    lines.append(line.rstrip())
                    if UP_LINE in line:
                        up.set()

            threading.Thread(target=pump, daemon=True).start()
            # The layout as soon as the recording's /meta is in the file, before most of the data: sent after
            # the session is up (~20 s here), it queued behind the backlog and the whole layout was drawn.
            layout_sent: list[bool] = []
            layout = threading.Thread(target=lambda: layout_sent.append(
                show_plots_only(viewer.grpc, record, window_s, START_TIMEOUT_S)), daemon=True)
            if ns.layout == "plots":
                layout.start()
            if not up.wait(START_TIMEOUT_S):
                sys.stderr.write(f"screenshot_live_session: error: the session did not come up: {lines[-3:]}\n")
                return 2
            if ns.layout == "plots":
                layout.join(START_TIMEOUT_S)
            if ns.layout == "plots" and not any(layout_sent):
                sys.stderr.write("screenshot_live_session: error: the session's recording has no /meta\n")
                return 2
            print(f"viewer {viewer.page} (session up after {time.monotonic() - t_start:.1f} s); screenshot "
                  f"{ns.at:g} s into it", flush=True)
            early = ns.out.with_name(ns.out.stem + "-early.png")  # 10 s before: is the viewer catching up?
            time.sleep(max(0.0, ns.at - 10 - (time.monotonic() - t_start)))
            browser.capture(early)
            early_wall_ns = time.time_ns()
            b0 = reading(browser)
            time.sleep(max(0.0, ns.at - (time.monotonic() - t_start)))
            use = browser_use(b0, reading(browser))
            asked_s = time.monotonic() - t_start
            browser.capture(ns.out)  # waits for the browser's next frame: seconds, when it is starved
            shot_wall_ns.append(time.time_ns())  # the picture is in hand: the lag is counted to here
            at_s = time.monotonic() - t_start
    except (TimeoutError, ConnectionError, RuntimeError, OSError) as e:
        sys.stderr.write(f"screenshot_live_session: error: {e}\n")
        return 2
    finally:
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        if proc is not None:
            try:
                proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        viewer.stop()
    shares = (SCREENSHOT_ROW_SHARES, 1.0, 0) if ns.layout == "plots" else (PLOT_ROW_SHARES, PLOTS_COLUMN_SHARE,
                                                                            TIME_PANEL_PX)
    checks = check_plots(_rgb(ns.out), window_s, *shares)
    lag = viewer_lag_s(record, shot_wall_ns[0]) if shot_wall_ns else None
    span = session_span_s(record, shot_wall_ns[0]) if shot_wall_ns else None
    x1 = next(c for c in checks if c.name == "x1")
    screen_lag = on_screen_lag_s(span, x1.span_s, window_s)
    early_x1 = check_plots(_rgb(early), window_s, *shares)[0]
    early_lag = on_screen_lag_s(session_span_s(record, early_wall_ns), early_x1.span_s, window_s)
    result = {"png": str(ns.out), "seconds_into_session": round(at_s, 1),
              "capture_took_s": round(at_s - asked_s, 1), "rate_hz": ns.rate_hz, "window_s": window_s,
              "curve_s": {c.name: round(c.seconds, 1) for c in checks},
              "session_span_s": None if span is None else round(span, 2),
              "on_screen_s": round(x1.span_s, 2) if math.isfinite(x1.span_s) else None,
              "on_screen_lag_s": None if screen_lag is None else round(screen_lag, 2),
              "on_screen_lag_10s_before_s": None if early_lag is None else round(early_lag, 2),
              "viz_node_viewer_lag_s": lag, "browser": use,
              "recording": str(record), "session_exit": proc.returncode if proc is not None else None}
    print(json.dumps(result))
    if ns.annotate is not None:
        annotate(ns.out, ns.annotate, checks, lag, at_s, screen_lag, ns.layout)
    failed = [f"{c.name} plot shows {c.seconds:.1f} s of curve (< {ns.min_curve_s:g})" for c in checks
              if c.seconds < ns.min_curve_s]
    if lag is None or lag > ns.max_lag_s:
        failed.append(f"viewer lag {lag} s (> {ns.max_lag_s:g} s or not measured)")
    if screen_lag is None:
        failed.append("the picture's lag could not be measured (no x1 curve, or its first sample out of view)")
    elif screen_lag > ns.max_lag_s:
        failed.append(f"the picture is {screen_lag:.1f} s behind the session (> {ns.max_lag_s:g} s)")
    if failed:
        sys.stderr.write(f"screenshot_live_session: error: {ns.out}: {'; '.join(failed)}\n")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
