"""The live viewer side of the viz node: its process (when the node starts it), its address, whether it is still
there, and how its stream is dropped (docs/viewer.md: the recording goes on without it)."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from magrehab.viz.viewer import ViewerProcess, ViewerSpec, reachable


class LiveViewer:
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

    def watch(self, logger: Any, attach: Callable[[], None], warn: Callable[[str, str], None], record: Path) -> None:
        """Once a second: drop the stream of a viewer that went away and say so (``warn(kind, text)``); attach
        (``attach()``) a ``connect=URL`` viewer that is reachable again. ``logger``: the ``RerunLogger``."""
        if self.spec.mode == "none":
            return
        attached = "viewer" in logger.streams
        reason = self.gone_reason()
        if reason is not None and attached:
            close_quietly(logger.detach("viewer"))
            warn("viewer_lost", f"{reason}: live view stopped; the recording continues in {record} "
                                f"(open it with `rerun {record}`)")
        elif reason is None and not attached and self.spec.mode == "connect":
            attach()
            warn("viewer_back", f"viewer at {self.url} reachable again: live from now on, earlier data "
                                f"only in {record}")


def close_quietly(rec: Any) -> None:
    """Drop a viewer stream off the handler thread: disconnecting from a dead server may wait on timeouts."""
    def run() -> None:
        with contextlib.suppress(Exception):
            rec.flush(timeout_sec=0.5)
        with contextlib.suppress(Exception):
            rec.disconnect()
    threading.Thread(target=run, daemon=True, name="viewer-close").start()
