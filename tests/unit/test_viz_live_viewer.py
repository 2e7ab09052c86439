"""The viz node's viewer watch (viz/live_viewer.py): a ``connect=URL`` viewer that goes away is dropped with a
warning and attached again once reachable; the recording's stream is never touched. A real local port, no bus."""

from __future__ import annotations

import socket
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from magrehab.viz.live_viewer import LiveViewer
from magrehab.viz.viewer import ViewerSpec


class _Stream:
    def __init__(self) -> None:
        self.closed = False

    def flush(self, timeout_sec: float) -> None:
        pass

    def disconnect(self) -> None:
        self.closed = True


class _Logger:
    def __init__(self) -> None:
        self.streams: dict[str, Any] = {"file": _Stream(), "viewer": _Stream()}

    def detach(self, name: str) -> Any:
        return self.streams.pop(name, None)


def test_a_connected_viewer_that_goes_away_is_dropped_and_attached_again_when_back(tmp_path: Path) -> None:
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    port = server.getsockname()[1]
    viewer = LiveViewer(ViewerSpec.parse(f"connect=rerun+http://127.0.0.1:{port}/proxy", has_display=False),
                        SimpleNamespace())
    logger, warnings, attached = _Logger(), [], []

    def attach() -> None:
        attached.append(1)
        logger.streams["viewer"] = _Stream()

    def watch() -> None:
        viewer.watch(logger, attach, lambda kind, text: warnings.append((kind, text)), tmp_path / "r.rrd")

    watch()  # nothing listens on the port yet: the viewer is gone
    assert [k for k, _ in warnings] == ["viewer_lost"] and "viewer" not in logger.streams and "file" in logger.streams
    assert "r.rrd" in warnings[0][1]
    watch()  # still gone, already dropped: nothing more
    assert len(warnings) == 1 and attached == []
    server.listen()
    try:
        watch()
        assert [k for k, _ in warnings] == ["viewer_lost", "viewer_back"] and attached == [1]
        watch()  # attached and reachable: nothing to do
        assert len(warnings) == 2
    finally:
        server.close()


def test_no_viewer_is_never_watched(tmp_path: Path) -> None:
    viewer = LiveViewer(ViewerSpec("none"), SimpleNamespace())
    logger = _Logger()
    viewer.watch(logger, lambda: None, lambda kind, text: (_ for _ in ()).throw(AssertionError(kind)), tmp_path)
    assert viewer.describe() == "none" and set(logger.streams) == {"file", "viewer"}
