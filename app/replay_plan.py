"""``magrehab replay``: what to replay and how (flags and recording checked, read once), then which deployment.

Composed (the default): app/replay_composed.py, everything in this process. ``--isolate``: the bus path,
app/replay_session.py (a replay node, the estimator and supervisor nodes, the viz node). Nothing here imports
the bus (zenoh) or the session launcher: a composed replay's start-up is part of its speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from magrehab.contracts.errors import UserInputError

REPLAY_INPUT_STALE_S = 3600.0
REPLAY_PAIR_WAIT_S = 60.0
REPLAY_PENDING_MAX = 256
"""Estimates the replay's supervisor lets wait for their set-points: more than the replay node's window (128
samples in flight) can ever hold, so only the set-point itself or an ``inputs_through`` watermark ends a wait —
never how far the estimates got ahead under load (a full-suite run paired 95 estimates differently)."""


@dataclass(frozen=True)
class ReplayPlan:
    """``magrehab replay`` flags; ``protocol``/``platform``/``scenario``/``calibration`` come from the recording."""

    session: str
    recording: Path
    record: Path
    protocol: Path
    sim: bool = False
    scenario: Path | None = None
    platform: Path | None = None
    calibration: Path | None = None
    speed: float = 1.0
    from_s: float = 0.0
    to_s: float = math.inf
    loop: bool = False
    span_s: float = 0.0
    """Device time the replay covers (for the progress bar)."""
    viewer: str = "none"
    bind: str = "127.0.0.1"
    run_dir: Path | None = None
    status_panel: bool = True
    participant: str = "anonymous"
    isolate: bool = False
    """The bus path (one process per node) instead of this process."""
    rec: Any = field(default=None, compare=False, repr=False)
    """The recording as ``prepare_replay`` read it (composed: every replayed kind, read once)."""


def default_replay_path(folder: Path, recording: Path, now: datetime | None = None) -> Path:
    stamp = (now or datetime.now(UTC)).strftime("%Y%m%dT%H%M%SZ")
    return folder / f"{recording.stem}-replay-{stamp}.rrd"


def prepare_replay(recording: Path, *, session: str, speed: float, from_s: float, to_s: float, loop: bool,
                   record: Path | None, viewer: str, bind: str, run_dir: Path | None, status_panel: bool,
                   recordings_dir: Path, isolate: bool = False) -> ReplayPlan:
    """Read the recording (bad file: UserInputError, exit 2), write its files to the run dir, check flags.
    Composed (not ``isolate``): every replayed kind is read now, once (the bus path's replay node reads them)."""
    from magrehab.app.viz_launch import check_recording_options
    from magrehab.viz.recordings import read_recording
    from magrehab.viz.replay import REPLAYED_KINDS, window_span_s

    if not (from_s >= 0 and to_s > from_s):
        raise UserInputError(f"--from {from_s:g} --to {to_s:g}: expected 0 ≤ from < to")
    if loop and math.isinf(speed):
        raise UserInputError("--loop with --speed max: a loop must be paced (give --speed X)")
    if isolate:
        rec: Any = read_recording(recording, kinds=("sample",))  # the replay node reads the rest
        device_times_us = rec.samples.get("device_time_us", ()).tolist()
    else:
        from magrehab.viz.replay_inputs import read_replay_inputs

        rec = read_replay_inputs(recording, REPLAYED_KINDS)
        device_times_us = [s.device_time_us for s in rec.sample_messages()]
    try:
        span_s = window_span_s(device_times_us, from_s, to_s)
    except ValueError as e:
        raise UserInputError(f"{recording}: {e}") from None
    meta = rec.meta
    participant = str(meta.get("participant") or "anonymous")
    record = record or default_replay_path(recordings_dir, recording)
    check_recording_options(record, participant, viewer, bind)
    if record.resolve() == recording.resolve():
        raise UserInputError(f"--record {record}: must differ from the recording replayed")
    run = run_dir or recordings_dir / session
    run.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path | None] = {}
    for name in ("platform", "protocol", "scenario", "calibration"):
        text = (meta.get(name) or {}).get("toml") or ""
        files[name] = None
        if text:
            files[name] = run / f"recorded-{name}.toml"
            files[name].write_text(text, encoding="utf-8")
    from magrehab.contracts.config import load_platform
    from magrehab.contracts.paths import DEFAULT_PROTOCOL

    load_platform(files["platform"])
    return ReplayPlan(
        session=session, protocol=files["protocol"] or DEFAULT_PROTOCOL, sim=bool(meta.get("sim")),
        scenario=files["scenario"], platform=files["platform"], status_panel=status_panel, run_dir=run,
        viewer=viewer, bind=bind, record=record, participant=participant, recording=recording, speed=speed,
        from_s=from_s, to_s=to_s, loop=loop, span_s=span_s, calibration=files["calibration"], isolate=isolate,
        rec=None if isolate else rec)


def run_replay(plan: ReplayPlan, writer: Any = None) -> int:
    """The exit code: 0 when every sample was estimated and commanded. ``writer``: a composed replay's
    ``FileWriter`` process (app/replay_recorder.py), started early; None: its recorder writes inline."""
    if plan.isolate:
        from magrehab.app.replay_session import run_isolated_replay

        return run_isolated_replay(plan)
    from magrehab.app.replay_composed import run_composed_replay

    return run_composed_replay(plan, writer)
