"""``magrehab replay`` from the command line: the flags to a ``ReplayPlan``, then the replay.

Why an argparse fast path beside the typer command (app/cli.py): typer builds a pydantic adapter per parameter
(~0.3 s of imports), a large part of a short composed replay's time. ``--help`` and anything this parser does
not take go back to typer, which calls ``replay`` with the same values.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import sys
from pathlib import Path
from typing import Any


def replay(file: Path, *, speed: str, loop: bool, from_s: float, to_s: float | None, record: Path | None,
           viewer: str, bind: str, session: str | None, run_dir: Path | None, no_progress: bool,
           calibration: Path | None, isolate: bool) -> int:
    """The exit code; a bad file or flag raises UserInputError (one line, exit 2)."""
    writer = None
    if not isolate:
        without_pandas()
        gc.disable()  # the composed replay collects at its own safe points (app/replay_composed.py)
        from magrehab.app.replay_recorder import FileWriter, viewer_mode

        if viewer_mode(viewer) == "none":  # a live viewer: the recorder stays inline (app/replay_recorder.py)
            writer = FileWriter()  # first: its imports (rerun) overlap the reading and the estimator's load
    try:
        return _replay(file, speed=speed, loop=loop, from_s=from_s, to_s=to_s, record=record, viewer=viewer,
                       bind=bind, session=session, run_dir=run_dir, no_progress=no_progress,
                       calibration=calibration, isolate=isolate, writer=writer)
    finally:
        if writer is not None and writer.proc.returncode is None:
            writer.abandon()  # a bad file or flag (or an error) before the replay began or ended


def _replay(file: Path, *, speed: str, loop: bool, from_s: float, to_s: float | None, record: Path | None,
            viewer: str, bind: str, session: str | None, run_dir: Path | None, no_progress: bool,
            calibration: Path | None, isolate: bool, writer: Any) -> int:
    from datetime import UTC, datetime

    from magrehab.app.replay_plan import prepare_replay, run_replay
    from magrehab.contracts.paths import RECORDINGS_DIR
    from magrehab.viz.replay_flow import parse_speed

    name = session or "r-" + datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")  # as session.default_session_name
    plan = prepare_replay(
        file, session=name, speed=parse_speed(speed), from_s=from_s, to_s=math.inf if to_s is None else to_s,
        loop=loop, record=record, viewer=viewer, bind=bind, run_dir=run_dir,
        status_panel=not no_progress and sys.stdout.isatty(), recordings_dir=RECORDINGS_DIR, isolate=isolate)
    if calibration is not None:  # replaces the recorded calibration (the replay applies that one by default)
        import dataclasses

        from magrehab.contracts.calibration import load_believed
        from magrehab.contracts.config import load_platform

        load_believed(load_platform(plan.platform), calibration)  # a bad file: one line, before any launch
        plan = dataclasses.replace(plan, calibration=calibration)
    return run_replay(plan, writer)


class _NoPandas:
    """A ``sys.meta_path`` finder that says pandas is not installed."""

    def find_spec(self, name: str, path: object = None, target: object = None) -> None:
        if name == "pandas" or name.startswith("pandas."):
            raise ModuleNotFoundError(f"No module named {name!r} (a composed replay does without)", name=name)


def without_pandas() -> None:
    """This process does without pandas: pyarrow imports it on its first ``pa.array`` only to ask whether the
    argument is a pandas Series (~40 % of Rerun's own import time), and nothing a replay runs uses it."""
    if not any(isinstance(f, _NoPandas) for f in sys.meta_path) and "pandas" not in sys.modules:
        sys.meta_path.insert(0, _NoPandas())


def replay_fast_path(argv: list[str]) -> None:
    """``magrehab replay FILE [flags]`` parsed with argparse and run (SystemExit with its code); returns (typer
    parses) for ``--help``, a missing file or any argument this parser does not take."""
    p = argparse.ArgumentParser(add_help=False, exit_on_error=False, allow_abbrev=False)
    p.add_argument("file", type=Path)
    p.add_argument("--speed", default="1")
    p.add_argument("--loop", action="store_true")
    p.add_argument("--from", dest="from_s", type=float, default=0.0)
    p.add_argument("--to", dest="to_s", type=float, default=None)
    p.add_argument("--record", type=Path)
    p.add_argument("--viewer", default="none")
    p.add_argument("--bind", default="127.0.0.1")
    p.add_argument("--session")
    p.add_argument("--run-dir", type=Path)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--calibration", type=Path)
    p.add_argument("--isolate", action="store_true")
    if any(a in ("--help", "-h") for a in argv):
        return
    try:
        ns, rest = p.parse_known_args(argv)
    except (argparse.ArgumentError, SystemExit):
        return
    if rest:
        return
    code = replay(**vars(ns))
    if not ns.isolate:  # everything is written and closed: no ~0.2 s of numba's and numpy's teardown
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    raise SystemExit(code)
