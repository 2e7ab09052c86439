"""A PNG of the Rerun web viewer showing a live simulated session, taken in headless Chromium.

What it shows an engineer (or a check on a machine without a display): the session's web viewer really comes
up with the blueprint's timelines and the rail view while the nodes run. Steps:

1. ``magrehab session start --sim --viewer web --duration S`` (recording to the run dir);
2. the viewer URL from the launcher's ``viewer web … url`` line;
3. ``magrehab.viz.screenshot_web`` (headless Chromium over DevTools) after ``--wait`` seconds on the page;
4. Ctrl-C to the launcher (motor stopped, nodes stopped, recording finished), as an operator would.

It exits 1 if the picture is still the viewer's loading page: that page is one flat colour with a spinner, so
fewer than ``MIN_COLOURS`` distinct colours (a loaded viewer with its panels, plot axes and text has
thousands). Exit 2 with one line when Chromium is missing or the session does not come up.

    .venv/bin/python scripts/screenshot_live_session.py --out viewer.png [--wait 15] [--session-s 60]
"""

from __future__ import annotations

import argparse
import re
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from magrehab.viz.screenshot_web import find_chromium, screenshot  # noqa: E402

MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"
URL_LINE = re.compile(r"viewer web .*url (\S+)")
MIN_COLOURS = 500
"""Distinct RGB colours below which the page is taken for the loading splash (measured: a loaded viewer 2 000+)."""
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 30.0


def distinct_colours(png: Path) -> int:
    import matplotlib.image
    import numpy as np

    rgb = (matplotlib.image.imread(png)[..., :3] * 255).astype(np.uint8).reshape(-1, 3)
    return len(np.unique(rgb, axis=0))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="PNG to write.")
    p.add_argument("--wait", type=float, default=15.0, help="Seconds on the page before the screenshot.")
    p.add_argument("--session-s", type=float, default=60.0, help="The session's --duration (it is stopped after).")
    p.add_argument("--run-dir", type=Path, default=None, help="Run dir of the session (default: a temporary one).")
    def one_line_error(message: str) -> None:  # argparse's usage block would bury the one line that matters
        sys.stderr.write(f"screenshot_live_session: error: {message} (see --help)\n")
        raise SystemExit(2)

    p.error = one_line_error  # type: ignore[method-assign]
    ns = p.parse_args(argv)
    if find_chromium() is None:
        sys.stderr.write("screenshot_live_session: error: chromium not found (Debian: apt-get install -y chromium)\n")
        return 2
    run = ns.run_dir or Path(tempfile.mkdtemp(prefix="magrehab-screenshot-"))
    cmd = [str(MAGREHAB), "session", "start", "--sim", "--viewer", "web", "--no-status",
           "--duration", f"{ns.session_s:g}", "--run-dir", str(run / "run"), "--record", str(run / "session.rrd")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    url: list[str] = []
    got_url = threading.Event()

    def pump() -> None:
        for line in proc.stdout:
            lines.append(line.rstrip())
            m = URL_LINE.search(line)
            if m and not url:
                url.append(m.group(1))
                got_url.set()

    threading.Thread(target=pump, daemon=True).start()
    try:
        if not got_url.wait(START_TIMEOUT_S):
            sys.stderr.write(f"screenshot_live_session: error: no web viewer URL from the session: {lines[-3:]}\n")
            return 2
        print(f"viewer {url[0]}; screenshot in {ns.wait:g} s", flush=True)
        screenshot(url[0], ns.out, wait_s=ns.wait)
    except (TimeoutError, ConnectionError, RuntimeError, OSError) as e:
        sys.stderr.write(f"screenshot_live_session: error: {e}\n")
        return 2
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    colours = distinct_colours(ns.out)
    print(f"{ns.out}: {colours} distinct colours; session exit {proc.returncode}; recording {run / 'session.rrd'}")
    if colours < MIN_COLOURS:
        sys.stderr.write(f"screenshot_live_session: error: {ns.out} looks like the loading page ({colours} colours)\n")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
