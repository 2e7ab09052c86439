"""The live viewer: which one (``--viewer``), and the bundled viewer binary run as a child we own by pid.

Why not ``rr.spawn`` / ``rr.serve_web_viewer``: they bind 0.0.0.0 (patient data on every interface) and
``rr.spawn`` without a display exits silently, dropping the data (STACK.md). So we run the wheel's own
binary (``site-packages/rerun_cli/rerun``, not the ``bin/rerun`` wrapper whose death would orphan it) with
``--bind`` (loopback by default), a memory limit, analytics off, and keep its pid to watch and stop it.

Modes: ``spawn`` native viewer (needs DISPLAY or WAYLAND_DISPLAY), ``web`` web viewer served on
``--port`` (gRPC) and ``--web-viewer-port`` (page), ``connect=URL`` an already running viewer
(``rerun+http://host:port/proxy``), ``none``; ``auto`` = ``spawn`` with a display, else ``web``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlparse

from magrehab.contracts.errors import UserInputError

VIEWER_MODES = ("auto", "spawn", "web", "none", "connect=URL")
DEFAULT_MEMORY_LIMIT = "2GiB"
"""Viewer memory cap: it drops the oldest data past this (the recording keeps everything)."""
START_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 3.0


@dataclass(frozen=True)
class ViewerSpec:
    """A parsed ``--viewer`` value."""

    mode: str  # "spawn" | "web" | "connect" | "none"
    url: str = ""  # for "connect": the gRPC URL

    @classmethod
    def parse(cls, value: str, *, has_display: bool) -> ViewerSpec:
        v = value.strip()
        if v == "auto":
            return cls("spawn" if has_display else "web")
        if v in ("web", "none"):
            return cls(v)
        if v == "spawn":
            if not has_display:
                raise UserInputError("--viewer spawn: no display (DISPLAY/WAYLAND_DISPLAY unset); "
                                     "use --viewer web and open the printed URL")
            return cls(v)
        if v.startswith("connect="):
            url = v[len("connect="):]
            u = urlparse(url)
            if u.scheme not in ("rerun+http", "rerun+https", "rerun") or not u.hostname or not u.port:
                raise UserInputError(f"--viewer {v!r}: expected connect=rerun+http://HOST:PORT/proxy")
            return cls("connect", url)
        raise UserInputError(f"--viewer {v!r}: expected one of {', '.join(VIEWER_MODES)}")


def check_bind(bind: str) -> str:
    """``--bind``: an IPv4 or IPv6 address the viewer's servers can listen on (else UserInputError, one line)."""
    import ipaddress

    try:
        ipaddress.ip_address(bind.strip("[]"))
    except ValueError:
        raise UserInputError(f"--bind {bind!r}: expected an IP address the viewer can listen on "
                             "(e.g. 127.0.0.1, the default, or 0.0.0.0 for every interface)") from None
    return bind


def has_display(env: dict[str, str] | None = None) -> bool:
    """A native window can open (X11 or Wayland): rr.spawn would otherwise drop everything silently."""
    e = os.environ if env is None else env
    return bool(e.get("DISPLAY") or e.get("WAYLAND_DISPLAY"))


def viewer_binary() -> Path:
    """The wheel's own viewer executable (not the ``bin/rerun`` wrapper script)."""
    import rerun_cli

    return Path(rerun_cli.__file__).resolve().parent / "rerun"


def grpc_url(host: str, port: int) -> str:
    return f"rerun+http://{host}:{port}/proxy"


def web_page_url(host: str, web_port: int, grpc_port: int) -> str:
    """The page to open: the web viewer pointed at our gRPC server (without ``?url=`` it shows a welcome)."""
    return f"http://{host}:{web_port}/?url={quote(grpc_url(host, grpc_port), safe='')}"


def reachable(url: str, timeout_s: float = 0.2) -> bool:
    """Something accepts TCP connections at the URL's host:port."""
    u = urlparse(url)
    try:
        with socket.create_connection((u.hostname or "127.0.0.1", u.port or 0), timeout=timeout_s):
            return True
    except OSError:
        return False


def disable_analytics(binary: Path, env: dict[str, str]) -> None:
    """``rerun analytics disable`` in the environment the viewer will run with (its config lives in HOME/XDG)."""
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        subprocess.run([str(binary), "analytics", "disable"], env=env, stdin=subprocess.DEVNULL,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=10, check=False)


PR_SET_PDEATHSIG = 1


def _die_with_parent() -> Any:
    """A ``preexec_fn``: the child gets SIGTERM when its parent dies, even by SIGKILL (a viz node killed by the
    launcher left its viewer serving, orphaned); None where ``prctl`` is not there."""
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    return lambda: prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


class ViewerProcess:
    """The viewer binary as our child, in its own process group; ``grpc`` is the URL loggers connect to."""

    def __init__(self, argv: list[str], grpc: str, page: str, log_path: Path | None) -> None:
        self.argv = argv
        self.grpc = grpc
        self.page = page
        env = dict(os.environ)
        env.pop("RERUN", None)  # the SDK and viewer read RERUN=on|off (STACK.md)
        disable_analytics(Path(argv[0]), env)
        out = open(log_path, "ab") if log_path is not None else subprocess.DEVNULL  # noqa: SIM115
        try:
            self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=out, env=env,
                                         start_new_session=True, preexec_fn=_die_with_parent())
        finally:
            if out is not subprocess.DEVNULL:
                out.close()

    @classmethod
    def web(cls, bind: str, grpc_port: int, web_port: int, memory_limit: str, log_path: Path | None
            ) -> ViewerProcess:
        host = _client_host(bind)
        argv = [str(viewer_binary()), "--serve-web", "--bind", bind, "--port", str(grpc_port),
                "--web-viewer-port", str(web_port), "--server-memory-limit", memory_limit]
        return cls(argv, grpc_url(host, grpc_port), web_page_url(host, web_port, grpc_port), log_path)

    @classmethod
    def native(cls, bind: str, grpc_port: int, memory_limit: str, log_path: Path | None) -> ViewerProcess:
        argv = [str(viewer_binary()), "--bind", bind, "--port", str(grpc_port), "--memory-limit", memory_limit]
        return cls(argv, grpc_url(_client_host(bind), grpc_port), "", log_path)

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S) -> bool:
        """True once the gRPC port accepts connections; False if the viewer died or never listened."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                return False
            if reachable(self.grpc):
                return True
            time.sleep(0.05)
        return False

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> None:
        """SIGTERM, then SIGKILL of its process group after ``timeout_s``."""
        if self.proc.poll() is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


def _client_host(bind: str) -> str:
    """Where a local client reaches a server bound to ``bind`` (a wildcard bind is reachable on loopback)."""
    return "127.0.0.1" if bind in ("0.0.0.0", "::", "[::]", "") else bind
