"""One node as a child process of the session launcher: started by module name, its output kept, its end known.

Why a class of its own: the launcher must tell an *unexpected* death (report the node, its exit code and the
last line it wrote to stderr) from the stop it asked for, and must never hang on a node that ignores SIGTERM
(SIGKILL after a timeout). Each node's stdout and stderr go to ``<run dir>/<node>.log`` through reader
threads (a full pipe would block the child); the latest stdout lines are kept for the launcher (the
simulator announces its pty there) and the last stderr line for the error report.
"""

from __future__ import annotations

import collections
import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO

STDOUT_LINES_KEPT = 50


class NodeProcess:
    """``python -m <module> <args>`` with its output logged; ``stop()`` = SIGTERM, then SIGKILL."""

    def __init__(self, name: str, module: str, args: Sequence[str], log_path: Path) -> None:
        self.name = name
        self.module = module
        self.argv = [sys.executable, "-m", module, *args]
        self.log_path = log_path
        self.stop_requested = False
        self.killed = False
        self.last_stderr_line = ""
        self._stdout_lines: collections.deque[str] = collections.deque(maxlen=STDOUT_LINES_KEPT)
        self._stdout_cv = threading.Condition()
        self._log = open(log_path, "a", encoding="utf-8", buffering=1)  # noqa: SIM115 — closed in close()
        self._log_lock = threading.Lock()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.started_s = time.monotonic()
        self.proc = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
        self._readers = [threading.Thread(target=self._pump, args=(self.proc.stdout, False), daemon=True),
                         threading.Thread(target=self._pump, args=(self.proc.stderr, True), daemon=True)]
        for t in self._readers:
            t.start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    @property
    def died_unexpectedly(self) -> bool:
        return self.returncode is not None and not self.stop_requested

    def wait_stdout_line(self, prefix: str, timeout_s: float) -> str | None:
        """The first stdout line starting with ``prefix`` (waiting up to ``timeout_s``), or None."""
        deadline = time.monotonic() + timeout_s
        with self._stdout_cv:
            while True:
                for line in self._stdout_lines:
                    if line.startswith(prefix):
                        return line
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._readers[0].is_alive()):
                    return None
                self._stdout_cv.wait(min(left, 0.05))

    def last_stdout_line(self, prefix: str) -> str | None:
        """The latest stdout line starting with ``prefix`` (progress reports), or None."""
        with self._stdout_cv:
            return next((ln for ln in reversed(self._stdout_lines) if ln.startswith(prefix)), None)

    def respawn(self) -> NodeProcess:
        """The same node started again (same arguments, same log), for a launch that hung."""
        return NodeProcess(self.name, self.module, self.argv[3:], self.log_path)

    def dump_stacks(self, settle_s: float = 0.3) -> None:
        """SIGUSR1: a node prints its threads' Python stacks to its log (``bus.Node.open`` registers it)."""
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.proc.pid, signal.SIGUSR1)
        time.sleep(settle_s)

    def terminate(self) -> None:
        """Ask the node to stop (SIGTERM); its exit is then expected."""
        self.stop_requested = True
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)

    def wait_or_kill(self, timeout_s: float) -> int:
        """Wait up to ``timeout_s`` for the exit, SIGKILL (the whole process group) after it; the exit code."""
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.killed = True
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)  # its own group (start_new_session): only our child
            return self.proc.wait()

    def close(self) -> None:
        for t in self._readers:
            t.join(timeout=1.0)
        self._log.close()

    def _pump(self, stream: IO[str], is_stderr: bool) -> None:
        for raw in stream:
            line = raw.rstrip("\n")
            with self._log_lock:
                self._log.write(("" if is_stderr else "[stdout] ") + line + "\n")
            if is_stderr:
                if line.strip():
                    self.last_stderr_line = line
            else:
                with self._stdout_cv:
                    self._stdout_lines.append(line)
                    self._stdout_cv.notify_all()
        stream.close()
        if not is_stderr:
            with self._stdout_cv:
                self._stdout_cv.notify_all()
