"""Finding a running session from the files its launcher writes: ``endpoints.json``, ``session.json``, ``pids.json``.

Why files: the operator's commands (``magrehab session pause``, ``magrehab inject``) run as separate short
processes, possibly while several sessions share the machine; each must address exactly one session, join its
bus (the endpoints), know whether it is simulated or real hardware (fault injection is refused on hardware
unless allowed) and, for ``inject kill``, the node's pid. "Running" = the launcher's pid is alive.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from magrehab.contracts.errors import UserInputError


@dataclass(frozen=True)
class RunningSession:
    session: str
    run_dir: Path
    endpoints: dict[str, str]
    mode: str
    """``sim`` or ``hardware``."""
    allow_fault_injection: bool
    pids: dict[str, int]


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _read_json(path: Path) -> dict:
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserInputError(f"{path}: not found (is the session running?)") from None
    except (OSError, json.JSONDecodeError) as e:
        raise UserInputError(f"{path}: unreadable: {e}") from None
    if not isinstance(obj, dict):
        raise UserInputError(f"{path}: expected a JSON object")
    return obj


def load_run_dir(endpoints_file: Path) -> RunningSession:
    """The session whose launcher wrote ``endpoints_file`` (its siblings hold the mode and the pids)."""
    ep = _read_json(endpoints_file)
    run_dir = endpoints_file.parent
    meta_file = run_dir / "session.json"
    meta = _read_json(meta_file) if meta_file.exists() else {}
    pids_file = run_dir / "pids.json"
    pids = _read_json(pids_file) if pids_file.exists() else {}
    endpoints = ep.get("endpoints")
    if not isinstance(ep.get("session"), str) or not isinstance(endpoints, dict) or not endpoints:
        raise UserInputError(f"{endpoints_file}: expected 'session' and 'endpoints' (written by the launcher)")
    return RunningSession(
        session=ep["session"], run_dir=run_dir, endpoints={str(k): str(v) for k, v in endpoints.items()},
        mode=str(meta.get("mode", "hardware")),  # unknown: assume the cautious case
        allow_fault_injection=bool(meta.get("allow_fault_injection", False)),
        pids={str(k): int(v) for k, v in pids.items() if isinstance(v, int)})


def is_running(run_dir: Path) -> bool:
    meta_file = run_dir / "session.json"
    if not meta_file.exists():
        return False
    try:
        pid = json.loads(meta_file.read_text()).get("launcher_pid")
    except (OSError, json.JSONDecodeError, AttributeError):
        return False
    return isinstance(pid, int) and pid_alive(pid)


def find_session(recordings: Path, session: str | None, endpoints_file: Path | None) -> RunningSession:
    """``--endpoints FILE`` wins; else ``--session NAME`` under ``recordings``; else the only running one."""
    if endpoints_file is not None:
        return load_run_dir(endpoints_file)
    if session is not None:
        return load_run_dir(recordings / session / "endpoints.json")
    running = sorted(d for d in recordings.glob("*") if (d / "endpoints.json").exists() and is_running(d))
    if not running:
        raise UserInputError(f"no running session found in {recordings} (give --session NAME or --endpoints FILE)")
    if len(running) > 1:
        names = ", ".join(d.name for d in running)
        raise UserInputError(f"{len(running)} sessions are running ({names}): choose one with --session NAME")
    return load_run_dir(running[0] / "endpoints.json")
