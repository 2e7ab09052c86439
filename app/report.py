"""``magrehab report``: a recorded session's figures, from the recording alone (pure: Recording → dict).

Why these definitions: the keys shared with ``magrehab evaluate --json`` (``rmse_m``, ``rmse_coupled_m``,
``detachments``, ``false_detachments``, ``end_stop_hits``, ``faults``, ``final_state``, …) are computed with the
same helpers (app/metrics.py), so a simulated session's report and an in-process evaluation of the
same scenario can be compared number for number. RMSE and true detachments need the ground truth
(``/raw/truth``, simulated sessions only); without it those keys are None and detections are listed as
they happened. Everything else comes from the bus messages the session recorded (docs/replay.md).
"""

from __future__ import annotations

import json
import math
import tomllib
from typing import Any

import numpy as np
from magrehab.app.metrics import FILTERS, CoupledTracker, RmseAccumulator, match_detachments
from magrehab.viz.recordings import Recording

REVERSAL_HYSTERESIS_M = 0.005
"""Without set-points, a direction reversal of x1 counts once it has moved back this far (encoder noise)."""


def _toml_name(meta: dict[str, Any], section: str) -> str:
    text = (meta.get(section) or {}).get("toml") or ""
    try:
        return str(tomllib.loads(text).get("name", "")) if text else ""
    except tomllib.TOMLDecodeError:
        return ""


def distance_travelled_m(x1_m: np.ndarray) -> float:
    """Σ|Δx1| of the bottom magnet (encoder)."""
    return float(np.abs(np.diff(x1_m)).sum()) if len(x1_m) > 1 else 0.0


def repetitions_from_targets(targets_m: list[float]) -> int:
    """Out-and-back repetitions from the set-points' targets: two target changes (moves) per repetition."""
    moves = [t for i, t in enumerate(targets_m) if i == 0 or t != targets_m[i - 1]]
    return (len(moves) + 1) // 2


def reversals(x1_m: np.ndarray, hysteresis_m: float = REVERSAL_HYSTERESIS_M) -> int:
    """Direction reversals of x1 with hysteresis (the fallback when no set-points were recorded)."""
    n, direction = 0, 0
    extreme = float(x1_m[0]) if len(x1_m) else 0.0
    for x in map(float, x1_m):
        if direction == 0:
            if abs(x - extreme) > hysteresis_m:
                direction, extreme = (1 if x > extreme else -1), x
        elif (x - extreme) * direction > 0:
            extreme = x  # still going the same way
        elif abs(x - extreme) > hysteresis_m:
            n += 1
            direction, extreme = -direction, x
    return n


def _windows(t_s: np.ndarray, flag: np.ndarray) -> list[tuple[float, float, int, int]]:
    """Contiguous runs of ``flag``: (start s, end s, first index, end index exclusive)."""
    out = []
    i = 0
    n = len(flag)
    while i < n:
        if flag[i]:
            j = i
            while j < n and flag[j]:
                j += 1
            out.append((float(t_s[i]), float(t_s[j - 1]), i, j))
            i = j
        else:
            i += 1
    return out


def report(rec: Recording) -> dict[str, Any]:
    """The session's figures (``evaluate --json`` per-scenario keys plus report-only ones)."""
    meta = rec.meta
    s = rec.samples
    if not len(s.get("seq", ())):
        raise ValueError("the recording holds no samples")
    e = rec.estimates
    t_us = s["device_time_us"]
    period_s = float(np.median(np.diff(t_us))) * 1e-6 if len(t_us) > 1 else 0.0
    limits = meta.get("limits") or {}
    critical_m = float(limits.get("critical_offset_m") or math.nan)
    transitions = [ev for ev in rec.events if ev["source"] == "supervisor" and ev["kind"] == "transition"]
    detections = [ev["device_time_us"] * 1e-6 for ev in transitions if ev["data"].get("trigger") == "detached"]
    reattach = [ev["device_time_us"] * 1e-6 for ev in transitions if ev["data"].get("trigger") == "reattached"]
    faults_s = [ev["device_time_us"] * 1e-6 for ev in transitions
                if ev["data"].get("to") == "fault" and ev["data"].get("from") != "fault"]
    out: dict[str, Any] = {
        "name": _toml_name(meta, "scenario") or meta.get("session", ""),
        "path": (meta.get("scenario") or {}).get("path", ""),
        "protocol": _toml_name(meta, "protocol"),
        "duration_s": round(float(t_us[-1] - t_us[0]) * 1e-6 + period_s, 6),
        "samples": len(t_us),
        "sample_period_s": period_s,
        # report-only
        "recording": str(rec.path), "finished": rec.finished, "participant": meta.get("participant", ""),
        "session": meta.get("session", ""), "started_utc": meta.get("started_utc", ""),
        "protocol_path": (meta.get("protocol") or {}).get("path", ""),
        "calibration": (meta.get("calibration") or {}).get("overrides") or {},
        "calibration_path": (meta.get("calibration") or {}).get("path", ""),
        "distance_travelled_m": distance_travelled_m(s["x1_m"]),
        "laser_resets": None,  # the estimator's internal counter is not on the bus
    }
    out["repetitions"], out["repetitions_from"] = _repetitions(rec, s["x1_m"])
    out.update(_estimation(rec, s, e, critical_m, detections, reattach, faults_s))
    faults = [ev["text"] for ev in transitions if ev["data"].get("to") == "fault" and ev["data"].get("from") != "fault"]
    states = rec.messages("supervisor_state")
    out.update({
        "faults": faults, "transitions": len(transitions),
        "end_stop_hits": sum(1 for d in rec.messages("device_event") if d["kind"] == "end_stop_hit"),
        "final_state": states[-1]["state"] if states else (transitions[-1]["data"].get("to") if transitions else ""),
        "transition_log": [{"device_time_s": round(ev["device_time_us"] * 1e-6, 6), "from": ev["data"].get("from"),
                            "trigger": ev["data"].get("trigger"), "to": ev["data"].get("to"), "reason": ev["text"]}
                           for ev in transitions],
        "injections": _injections(rec),
        "operator_actions": [{"action": c["action"], "device_time_s": c["log_device_time_ns"] * 1e-9}
                             for c in rec.messages("control") if c["origin"] == "operator"],
        "link": _link(rec),
    })
    return out


def _repetitions(rec: Recording, x1_m: np.ndarray) -> tuple[int, str]:
    targets = [float(sp["target_m"]) for sp in rec.messages("setpoint")]
    if targets:
        return repetitions_from_targets(targets), "setpoints"
    return (reversals(x1_m) + 1) // 2, "reversals"


def _estimation(rec: Recording, s: dict[str, np.ndarray], e: dict[str, np.ndarray], critical_m: float,
                detections: list[float], reattach: list[float], faults_s: list[float]) -> dict[str, Any]:
    truth = rec.raw.get("truth", {})
    out: dict[str, Any] = {}
    n_est = len(e.get("seq", ()))
    modes = e.get("mode", np.array([]))
    out["mode_switches"] = int(np.count_nonzero(modes[1:] != modes[:-1])) if n_est > 1 else 0
    out["sensorless_windows"] = [{"start_s": a, "end_s": b} for a, b, _i, _j in
                                 _windows(e["device_time_us"] * 1e-6, modes == "sensorless")] if n_est else []
    if not truth or not n_est or not math.isfinite(critical_m):
        out.update({"coupled_fraction": None, "rmse_m": None, "rmse_coupled_m": None,
                    "max_switch_jump_sigma": None, "laser_blocked_windows": [],
                    "detachments": [{"true_s": None, "detected_s": round(d, 6),
                                     "reattached_s": next((round(r, 6) for r in reattach if r >= d), None),
                                     "laser_blocked": None} for d in detections],
                    "false_detachments": None, "false_detections_s": None})
        return out
    t_seq = truth["seq"]
    order = np.argsort(t_seq, kind="stable")
    t_seq = t_seq[order]
    pos = np.searchsorted(t_seq, e["seq"])
    pos = np.clip(pos, 0, max(len(t_seq) - 1, 0))
    has = t_seq[pos] == e["seq"]
    s_pos = np.searchsorted(s["seq"], e["seq"])
    s_pos = np.clip(s_pos, 0, len(s["seq"]) - 1)
    tx1, tx2 = truth["x1_m"][order][pos], truth["x2_m"][order][pos]
    blocked = truth["laser_blocked"][order][pos]
    enc_x1 = s["x1_m"][s_pos]
    t_s = e["device_time_us"] * 1e-6
    tracker = CoupledTracker(critical_m, reattachments_s=list(reattach))
    whole, coupled = RmseAccumulator(), RmseAccumulator()
    coupled_mask = np.zeros(n_est, dtype=bool)
    cols = {f"{f}.{a}": e[f"{f}.{a}_m"] for f in FILTERS for a in ("x1", "x2")}
    max_jump = 0.0
    for i in np.flatnonzero(has):
        is_coupled = tracker.step(float(t_s[i]), float(tx1[i] - tx2[i]), bool(blocked[i]))
        coupled_mask[i] = is_coupled
        for acc in (whole, coupled) if is_coupled else (whole,):
            acc.n += 1
            for f in FILTERS:
                acc.add(f"{f}.x1", float(cols[f"{f}.x1"][i] - tx1[i]))
                acc.add(f"{f}.x2", float(cols[f"{f}.x2"][i] - tx2[i]))
            acc.add("follow_baseline.x2", float(enc_x1[i] - tx2[i]))
        if i > 0 and modes[i] != modes[i - 1] and is_coupled:
            jump = abs(e["sensor.x2_m"][i] - e["sensorless.x2_m"][i]) / max(e["fused.sigma.2"][i], 1e-9)
            max_jump = max(max_jump, float(jump))
    out["coupled_fraction"] = coupled.n / whole.n if whole.n else 0.0
    out["rmse_m"], out["rmse_coupled_m"] = whole.table(), coupled.table()
    out["max_switch_jump_sigma"] = max_jump
    out.update(match_detachments(tracker.episodes, detections, reattach, faults_s))
    sensorless = modes == "sensorless"
    out["laser_blocked_windows"] = [
        {"start_s": a, "end_s": b, "sensorless_fraction": float(sensorless[i:j].mean())}
        for a, b, i, j in _windows(t_s, blocked & has)]
    return out


def _injections(rec: Recording) -> list[dict[str, Any]]:
    rows = [{"kind": i["kind"], "device_time_s": i["log_device_time_ns"] * 1e-9,
             "force_n": None if math.isnan(i["force_n"]) else i["force_n"],
             "duration_s": None if math.isnan(i["duration_s"]) else i["duration_s"]} for i in rec.messages("inject")]
    if rows:
        return rows
    return [{"kind": ev["data"].get("kind", ""), "device_time_s": None, "text": ev["text"]}
            for ev in rec.events if ev["kind"] == "injection"]


def _link(rec: Recording) -> dict[str, Any] | None:
    rows = rec.messages("link_status")
    if not rows:
        return None
    last = dict(rows[-1])
    last.pop("loop_latency_us", None)
    for k in ("log_sample", "log_device_time_ns"):
        last.pop(k, None)
    lat = [v for r in rows for v in (json.loads(r["loop_latency_us"]) if isinstance(r.get("loop_latency_us"), str)
                                     else list(r.get("loop_latency_us") or []))]  # every status: the whole session
    last["loop_latency_us_median"] = float(np.median(lat)) if lat else None
    last["loop_latency_us"] = None if not lat else {
        "p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
        "p999": float(np.percentile(lat, 99.9)), "max": float(max(lat)), "n": len(lat)}
    return last
