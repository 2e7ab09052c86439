"""A PNG of the live web viewer, taken by headless Chromium over the DevTools protocol (for docs, CI, checks).

Why DevTools and not ``chromium --screenshot``: the one-shot screenshot catches the loading splash (the viewer's
~43 MB wasm is still compiling); navigating, waiting, then ``Page.captureScreenshot`` works (STACK.md). The
WebSocket client below is the few lines of RFC 6455 the protocol needs (no extra dependency).

Usage (a session started with ``--viewer web`` prints the page URL)::

    python -m magrehab.viz.screenshot_web --url 'http://127.0.0.1:W/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3AP%2Fproxy' \
        --out viewer.png [--wait 10] [--size 1600x1000] [--chromium /usr/bin/chromium]

Needs Debian's ``chromium`` (``apt-get install -y chromium``); exit code 2 with one line if it is missing.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

CHROMIUM_FLAGS = ("--headless=new", "--no-sandbox", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--hide-scrollbars",
                  "--disable-renderer-backgrounding", "--disable-background-timer-throttling",
                  "--disable-backgrounding-occluded-windows")
"""Flags that rendered the viewer here (WebGL2 on SwiftShader); WebGPU stays off (it crashes the viewer). A
headless page counts as hidden: the last three keep Chromium from throttling and deprioritising it."""
FRAME_COUNTER_JS = """(() => {
  console.debug = () => {}; console.log = () => {};  // the viewer's debug logging: ~8 % of its main thread here
  const frames = window.__magrehabFrames = {callbacks: 0, drawn: 0, busy_ms: 0};
  const raf = window.requestAnimationFrame.bind(window);
  window.requestAnimationFrame = (cb) => raf((t) => {
    const t0 = performance.now(); cb(t); const ms = performance.now() - t0;
    frames.callbacks++; frames.busy_ms += ms; if (ms >= 1) frames.drawn++;
  });
})();"""
"""Counts the page's animation frames (``Browser.frames``): an idle viewer's callbacks return at once, a frame
it draws takes ≥ 1 ms (``drawn``); and silences its console logging."""
DEVTOOLS_TIMEOUT_S = 20.0


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


class _WebSocket:
    """Minimal text-frame WebSocket client (masked frames out, unfragmented frames in)."""

    def __init__(self, url: str, timeout_s: float) -> None:
        u = urlparse(url)
        self.sock = socket.create_connection((u.hostname, u.port), timeout=timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET {u.path} HTTP/1.1\r\nHost: {u.hostname}:{u.port}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
                           ).encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("DevTools closed the connection during the handshake")
            head += chunk
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise ConnectionError(f"DevTools refused the WebSocket: {head[:80]!r}")
        self.buf = head.split(b"\r\n\r\n", 1)[1]

    def send(self, text: str) -> None:
        data = text.encode()
        mask = os.urandom(4)
        n = len(data)
        header = bytes([0x81]) + (bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n)
                                  if n < 65536 else bytes([0x80 | 127]) + struct.pack(">Q", n))
        self.sock.sendall(header + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def _read(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("DevTools closed the connection")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def recv(self) -> str:
        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._read(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._read(8))[0]
        payload = self._read(n)
        return payload.decode("utf-8", "replace") if b0 & 0x0F == 1 else ""


class DevTools:
    """One page target of a Chromium started with ``--remote-debugging-port``."""

    def __init__(self, port: int, timeout_s: float = DEVTOOLS_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                    pages = [t for t in json.load(r) if t.get("type") == "page"]
                if pages:
                    break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError("Chromium's DevTools endpoint did not come up")
            time.sleep(0.2)
        self.ws = _WebSocket(pages[0]["webSocketDebuggerUrl"], timeout_s=60)
        self._id = 0
        self.events: list[dict[str, Any]] = []
        """Notifications received while waiting for replies (console messages, once ``Runtime.enable``)."""

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv() or "{}")
            if "method" in msg and len(self.events) < 10_000:
                self.events.append(msg)
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})


def screenshot(url: str, out: Path, *, wait_s: float = 10.0, width: int = 1600, height: int = 1000,
               chromium: str | None = None) -> Path:
    """Open ``url`` in headless Chromium, wait ``wait_s`` for the viewer to load and render, save a PNG."""
    screenshots(url, [(wait_s, out)], width=width, height=height, chromium=chromium)
    return out


class Browser:
    """Headless Chromium on one page, driven over DevTools: ``capture(path)`` saves what it shows now."""

    def __init__(self, url: str, *, width: int = 1600, height: int = 1000, chromium: str | None = None,
                 count_frames: bool = False) -> None:
        exe = chromium or find_chromium()
        if exe is None:
            raise FileNotFoundError("chromium not found (Debian: apt-get install -y chromium)")
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self._profile = tempfile.TemporaryDirectory(prefix="magrehab-chromium-")
        self.proc = subprocess.Popen([exe, *CHROMIUM_FLAGS, f"--remote-debugging-port={port}",
                                      "--remote-debugging-address=127.0.0.1", f"--user-data-dir={self._profile.name}",
                                      f"--window-size={width},{height}", "about:blank"],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                     start_new_session=True)
        try:
            self.dt = DevTools(port)
            self.dt.call("Page.enable")
            self.dt.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1,
                         mobile=False)
            if count_frames:
                self.dt.call("Page.addScriptToEvaluateOnNewDocument", source=FRAME_COUNTER_JS)
            self.dt.call("Page.navigate", url=url)
        except BaseException:
            self.close()
            raise
        self.opened_s = time.monotonic()

    def capture(self, out: Path) -> Path:
        data = self.dt.call("Page.captureScreenshot", format="png")["data"]
        out.write_bytes(base64.b64decode(data))
        return out

    def frames(self) -> dict[str, float]:
        """The page's frame counters so far (``count_frames=True``): callbacks, drawn, busy_ms."""
        r = self.dt.call("Runtime.evaluate", expression="window.__magrehabFrames", returnByValue=True)
        return dict(r.get("result", {}).get("value") or {})

    def cpu(self) -> dict[str, float]:
        """Seconds all of Chromium's threads have run on a CPU, and waited for one (runnable, not running:
        the machine's other load), so far (Linux ``/proc/*/task/*/schedstat``)."""
        run_ns = wait_ns = 0
        for pid in os.listdir("/proc"):
            if not pid.isdigit():
                continue
            try:
                if os.getpgid(int(pid)) != self.proc.pid:
                    continue
                for tid in os.listdir(f"/proc/{pid}/task"):
                    with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                        ran, waited, _ = f.read().split()
                    run_ns, wait_ns = run_ns + int(ran), wait_ns + int(waited)
            except (OSError, ValueError):
                continue
        return {"run_s": run_ns * 1e-9, "wait_s": wait_ns * 1e-9}

    def close(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        self._profile.cleanup()

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def screenshots(url: str, captures: list[tuple[float, Path]], *, width: int = 1600, height: int = 1000,
                chromium: str | None = None, on_capture: Any = None) -> list[tuple[float, Path]]:
    """Open ``url`` once and save a PNG at each (seconds after opening, path) of ``captures`` (in order);
    ``on_capture(path, seconds)`` runs right after each (e.g. to note the session's time). Returns
    (seconds after opening actually, path) per capture."""
    with Browser(url, width=width, height=height, chromium=chromium) as b:
        taken = []
        for at_s, out in captures:
            time.sleep(max(0.0, at_s - (time.monotonic() - b.opened_s)))
            b.capture(out)
            taken.append((time.monotonic() - b.opened_s, out))
            if on_capture is not None:
                on_capture(out, taken[-1][0])
    return taken


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m magrehab.viz.screenshot_web", description=__doc__.splitlines()[0])
    p.add_argument("--url", required=True, help="The web viewer page (as printed by the session).")
    p.add_argument("--out", type=Path, required=True, help="PNG to write.")
    p.add_argument("--wait", type=float, default=10.0, help="Seconds to let the viewer load and render.")
    p.add_argument("--size", default="1600x1000", help="WIDTHxHEIGHT in CSS pixels.")
    p.add_argument("--chromium", default=None, help="Browser executable (default: chromium on PATH).")
    ns = p.parse_args(argv)
    try:
        width, height = (int(v) for v in ns.size.lower().split("x"))
        path = screenshot(ns.url, ns.out, wait_s=ns.wait, width=width, height=height, chromium=ns.chromium)
    except (FileNotFoundError, TimeoutError, ConnectionError, RuntimeError, ValueError) as e:
        sys.stderr.write(f"screenshot_web: error: {e}\n")
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
