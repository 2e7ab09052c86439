"""What the session launcher tells the viz node: recording path, viewer, metadata files and the model's limits.

Why here (composition root, beside session.py): the viz node must not reach into ``estimation/`` for the
limits it draws (DESIGN §2a), so the launcher derives them from the model — the same numbers the
supervisor's watchdog uses (``SafetyLimits``, pre-alarm fraction) — and passes them as flags. The
recovery offer for footer-less recordings also runs here, before anything starts.
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

from magrehab.contracts.config import PlatformParams
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.keys import check_name

VIEWER_LINE_PREFIX = "magrehab-viz: viewer "  # nodes/viz.py LINE_PREFIX + "viewer " (not imported: a node)
RECORDING_LINE_PREFIX = "magrehab-viz: recording "


def default_recording_path(folder: Path, participant: str, now: datetime | None = None) -> Path:
    """``<folder>/<participant>-<UTC timestamp>.rrd``."""
    stamp = (now or datetime.now(UTC)).strftime("%Y%m%dT%H%M%SZ")
    return folder / f"{participant}-{stamp}.rrd"


def display_limits(params: PlatformParams) -> dict[str, float]:
    """The offset/force limits drawn in the plots: the model's critical offset and peak force, the watchdog's
    pre-alarm force, and the attached-branch offset at which the model's force reaches that pre-alarm."""
    from magrehab.estimation.model import PlatformModel
    from magrehab.supervisor.watchdog import WatchdogTuning

    model = PlatformModel.from_params(params)
    prealarm_n = WatchdogTuning().prealarm_fraction * model.peak_force_n
    warning_m = model.coupling.offset_for_force(prealarm_n)
    return {"critical_offset_m": model.critical_offset_m,
            "warning_offset_m": float(warning_m if warning_m is not None else model.critical_offset_m),
            "peak_force_n": model.peak_force_n, "prealarm_force_n": prealarm_n}


def viz_args(*, record: Path, viewer: str, bind: str, participant: str, protocol: Path, scenario: Path | None,
             sim: bool, limits: dict[str, float], viewer_log: Path) -> list[str]:
    """The viz node's own flags (the common node flags are added by the launcher)."""
    # --no-file-footer: a footer-writing FileSink holds a manifest entry per chunk in memory until the end (55-93
    # MiB/min at 1 kHz, docs/performance.md); a clean stop marks the file /meta/closed instead.
    args = [f"--record={record}", f"--viewer={viewer}", f"--bind={bind}", f"--participant={participant}",
            f"--protocol={protocol}", f"--viewer-log={viewer_log}", "--no-file-footer"]
    if scenario is not None:
        args.append(f"--scenario={scenario}")
    if sim:
        args.append("--sim")
    args += [f"--{k.replace('_', '-')}={v!r}" for k, v in limits.items()]
    return args


def check_recording_options(record: Path | None, participant: str, viewer: str, bind: str = "127.0.0.1") -> None:
    """Flags of the recording and the viewer, checked before anything starts (one line, exit 2)."""
    from magrehab.viz.viewer import ViewerSpec, check_bind, has_display

    check_name(participant, "--participant")
    ViewerSpec.parse(viewer, has_display=has_display())
    check_bind(bind)
    if record is not None:
        if record.exists():
            raise UserInputError(f"--record {record}: exists already (a recording is never overwritten)")
        if record.suffix != ".rrd":
            raise UserInputError(f"--record {record}: expected a .rrd file name")


def offer_recovery(folder: Path, recover_now: bool, say: Callable[[str], None]) -> None:
    """Footer-less recordings in ``folder`` (a killed viz node): one line each suggesting ``magrehab recover``,
    or, with ``recover_now``, repair them (``<name>.recovered.rrd`` beside the original, which is kept)."""
    from magrehab.viz.recordings import find_unfinished, recover

    for p in find_unfinished(folder):
        repaired = p.with_name(p.stem + ".recovered.rrd")
        if p.name.endswith(".recovered.rrd") or repaired.exists():
            continue
        if not recover_now:
            say(f"unfinished recording {p} (no footer): repair it with `magrehab recover {p}`")
            continue
        try:
            say(f"recovered {p} -> {recover(p, repaired)}")
        except UserInputError as e:
            say(f"warning: could not recover {p}: {e}")
