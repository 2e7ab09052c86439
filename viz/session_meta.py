"""The recording's ``/meta`` document: everything a replay or report needs about the session besides the messages.

Read once at the viz node's start (docs/recordings.md): the protocol, scenario, platform and calibration files'
text as the session used them, the display limits, and the software that wrote the recording.
"""

from __future__ import annotations

import contextlib
import subprocess
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from magrehab.contracts.config import default_platform_path
from magrehab.contracts.errors import UserInputError
from magrehab.viz.mapping import DisplayLimits

META_SCHEMA = 1
"""Version of the ``/meta`` JSON layout (docs/recordings.md)."""


def software_version() -> dict[str, str]:
    """The package version and, when run from a git checkout, the commit (for the recording's metadata)."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"magrehab": "unknown", "git_commit": "", "rerun_sdk": ""}
    with contextlib.suppress(PackageNotFoundError):
        out["magrehab"] = version("magrehab")
    with contextlib.suppress(PackageNotFoundError):
        out["rerun_sdk"] = version("rerun-sdk")
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        r = subprocess.run(["git", "-C", str(Path(__file__).resolve().parent), "rev-parse", "HEAD"],
                           capture_output=True, text=True, timeout=5, check=False)
        if r.returncode == 0:
            out["git_commit"] = r.stdout.strip()
    return out


def _file_text(path: Path | None) -> str:
    if path is None:
        return ""
    try:
        return path.read_text(encoding="utf-8")
    except OSError as e:
        raise UserInputError(f"{path}: cannot read it: {e.strerror}") from None


def calibration_metadata(path: Path | None) -> dict[str, Any]:
    """The calibration file's path, text and overrides (``{"section.key": value}``) as the session applied it."""
    from magrehab.contracts.calibration import load_calibration

    if path is None:
        return {"path": "", "toml": "", "overrides": {}}
    return {"path": str(path), "toml": _file_text(path), "overrides": load_calibration(path)}


def session_metadata(ns: Any, session: str, recording_id: str, limits: DisplayLimits) -> dict[str, Any]:
    """Everything a replay or report needs to know about the session besides the messages."""
    platform_path = ns.platform or default_platform_path()
    return {
        "schema": META_SCHEMA, "session": session, "recording_id": recording_id, "participant": ns.participant,
        "started_utc": datetime.now(UTC).isoformat(timespec="seconds"), "sim": bool(ns.sim),
        "protocol": {"path": str(ns.protocol or ""), "toml": _file_text(ns.protocol)},
        "scenario": {"path": str(ns.scenario or ""), "toml": _file_text(ns.scenario)},
        "platform": {"path": str(platform_path), "toml": _file_text(platform_path)},
        # The calibration magrehab believed (overrides of the platform file's keys; empty when none).
        "calibration": calibration_metadata(getattr(ns, "calibration", None)),
        "limits": {"critical_offset_m": limits.critical_offset_m, "warning_offset_m": limits.warning_offset_m,
                   "peak_force_n": limits.peak_force_n, "prealarm_force_n": limits.prealarm_force_n},
        "software": software_version(),
        "timelines": {"sample": "sample seq", "device_time": "device clock, ns (µs × 1000)"},
    }
