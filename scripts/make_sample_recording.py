"""Regenerate recordings/sample-spasm-laser.rrd (``make sample-recording``): a short simulated session.

A ~25 s session at 200 Hz on scenarios/sample-session.toml (a spasm at 6 s that detaches the magnets, the
laser blocked 13-17 s) with protocols/sample-session.toml, no viewer. A live session on a loaded machine can
fault on wall-clock staleness (the supervisor's 100 ms rule); the recording is only kept when its report
shows what the replay tests rely on — one detachment detected and recovered, the laser-blocked window
sensorless, no fault before ``LATEST_FAULT_S`` — else it is retried (``ATTEMPTS``). If every attempt faulted, the
last complete live recording is re-processed by ``magrehab replay --speed max`` (open loop; the replay's
supervisor ignores wall-clock staleness) and that is kept: the samples, truth and set-points are the live
session's, the estimates bit-identical to its live ones, the decisions those of a supervisor that did not
stall. Prints which one it kept.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "recordings" / "sample-spasm-laser.rrd"
ATTEMPTS = 2
START_WITHIN_S = 0.25
"""The live supervisor's start at most this long after the first recorded sample."""
LATEST_FAULT_S = 17.5
"""A wall-clock staleness fault (busy machine) is tolerated only after the laser block has ended: the
detachment, its recovery and the sensorless window must be in the recording as the supervisor saw them."""


def _acceptable(path: Path) -> tuple[bool, str]:
    sys.path.insert(0, str(ROOT))
    from magrehab.app.report import report
    from magrehab.viz.recordings import read_recording

    r = report(read_recording(path))
    det = r["detachments"]
    faults = [t for t in r["transition_log"] if t["to"] == "fault"]
    late = all(t["device_time_s"] > LATEST_FAULT_S for t in faults)
    # The protocol must have finished before the operator's stop that ends the session: when the stop wins
    # that race the replay (no wall clock) finishes first and its decisions differ from the live ones.
    finished = any(t["trigger"] == "finished" for t in r["transition_log"])
    # ... and the supervisor must have started with the first recorded samples (a recorder that joined before
    # the supervisor was up records samples a replay's supervisor starts on, earlier than the live one did)
    rec = read_recording(path, kinds=("sample",))
    first_s = float(rec.samples["device_time_us"][0]) * 1e-6 if len(rec.samples.get("device_time_us", ())) else 0.0
    starts = [t["device_time_s"] for t in r["transition_log"] if t["trigger"] == "start"]
    finished = finished and bool(starts) and starts[0] - first_s < START_WITHIN_S
    ok = (len(det) == 1 and det[0]["detected_s"] is not None and det[0]["reattached_s"] is not None and late
          and r["false_detachments"] == 0 and finished
          and any(w["sensorless_fraction"] > 0.9 for w in r["laser_blocked_windows"]))
    return ok, (f"detachments {det}, faults {faults}, false detachments {r['false_detachments']}, "
                f"protocol finished and supervisor started with the recording {finished}, "
                f"laser windows {r['laser_blocked_windows']}")


def main() -> int:
    magrehab = ROOT / ".venv" / "bin" / "magrehab"
    fallback: Path | None = None
    for attempt in range(1, ATTEMPTS + 1):
        with tempfile.TemporaryDirectory() as tmp:
            rec = Path(tmp) / "sample.rrd"
            env = dict(os.environ, HOME=tmp)  # the viewer binary's config stays out of the user's home
            # --isolate: the isolated supervisor acts on the launcher's closing stop as it arrives, where the
            # recorder sees it; the composed loop drains it at its next cycle, which a replay cannot place exactly.
            code = subprocess.call(
                [str(magrehab), "session", "start", "--isolate", "--sim", "--scenario", "scenarios/sample-session.toml",
                 "--protocol", "protocols/sample-session.toml", "--viewer", "none", "--no-status",
                 "--participant", "SAMPLE", "--session", "sample-spasm-laser", "--record", str(rec),
                 "--run-dir", str(Path(tmp) / "run")], cwd=ROOT, env=env, stdout=subprocess.DEVNULL)
            ok, why = _acceptable(rec) if code == 0 and rec.exists() else (False, f"session exit code {code}")
            print(f"attempt {attempt}: {'ok' if ok else 'rejected'}: {why}", flush=True)
            if ok:
                return _keep(rec, "live session")
            if code == 0 and rec.exists():
                fallback = Path(tempfile.mkdtemp()) / "live.rrd"
                rec.replace(fallback)
    if fallback is None:
        return 1
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "replayed.rrd"
        code = subprocess.call([str(magrehab), "replay", str(fallback), "--speed", "max", "--record", str(out),
                                "--no-progress", "--run-dir", str(Path(tmp) / "run")], cwd=ROOT,
                               env=dict(os.environ, HOME=tmp), stdout=subprocess.DEVNULL)
        ok, why = _acceptable(out) if code == 0 and out.exists() else (False, f"replay exit code {code}")
        print(f"replay of the last live attempt: {'ok' if ok else 'rejected'}: {why}", flush=True)
        return _keep(out, "replay of a live session") if ok else 1


def _keep(path: Path, what: str) -> int:
    OUT.unlink(missing_ok=True)
    path.replace(OUT)
    print(f"wrote {OUT} ({what}, {OUT.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
