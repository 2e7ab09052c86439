"""``magrehab report --plots DIR``: the paper's figures from a recording (matplotlib, Agg backend: no display).

Fig. 7 → ``positions.png`` (x1 and x2: measured, both filters, truth), Fig. 8 → ``rmse_over_time.png``
(x2 error RMS over a sliding window, per filter and the x2 = x1 baseline; needs truth), Fig. 9 →
``detachment_<i>.png`` (offset around each detected or true detachment: truth, sensor, sensorless,
with the critical offset). Returns the files written.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from magrehab.viz.recordings import Recording

RMSE_WINDOW_S = 1.0
DETACHMENT_BEFORE_S = 1.0
DETACHMENT_AFTER_S = 3.0
MM = 1000.0


def _truth_by_seq(rec: Recording, seqs: np.ndarray) -> dict[str, np.ndarray] | None:
    t = rec.raw.get("truth")
    if not t or not len(t.get("seq", ())):
        return None
    order = np.argsort(t["seq"], kind="stable")
    tseq = t["seq"][order]
    pos = np.clip(np.searchsorted(tseq, seqs), 0, len(tseq) - 1)
    ok = tseq[pos] == seqs
    return {k: np.where(ok, t[k][order][pos], np.nan) for k in ("x1_m", "x2_m")}


def write_plots(rec: Recording, report: dict, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    s, e = rec.samples, rec.estimates
    ts, te = s["device_time_us"] * 1e-6, e["device_time_us"] * 1e-6
    truth = _truth_by_seq(rec, e["seq"])
    files: list[Path] = []

    fig, axes = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    ax = axes[0]
    ax.plot(ts, s["x1_m"] * MM, "k-", lw=0.8, label="encoder")
    for f, c in (("sensor", "tab:blue"), ("sensorless", "tab:orange")):
        ax.plot(te, e[f"{f}.x1_m"] * MM, color=c, lw=0.8, label=f"{f} EKF")
    if truth is not None:
        ax.plot(te, truth["x1_m"] * MM, "g--", lw=0.8, label="truth")
    ax.set_ylabel("x1 bottom magnet (mm)")
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[1]
    laser_ok = s["laser_valid"].astype(bool)
    laser_pos = _laser_position(rec)
    ax.plot(ts[laser_ok], (laser_pos + s["laser_range_m"][laser_ok]) * MM, ".", ms=2, color="0.5", label="laser")
    for f, c in (("sensor", "tab:blue"), ("sensorless", "tab:orange")):
        ax.plot(te, e[f"{f}.x2_m"] * MM, color=c, lw=0.8, label=f"{f} EKF")
    if truth is not None:
        ax.plot(te, truth["x2_m"] * MM, "g--", lw=0.8, label="truth")
    ax.set_ylabel("x2 top magnet (mm)")
    ax.set_xlabel("device time (s)")
    ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(f"Positions, measured and estimated — {report.get('participant', '')} {report.get('name', '')}")
    files.append(_save(fig, out_dir / "positions.png", plt))

    if truth is not None:
        fig, ax = plt.subplots(figsize=(11, 4))
        period = report.get("sample_period_s") or 0.005
        w = max(1, round(RMSE_WINDOW_S / period))
        for name, x2, c in (("sensor", e["sensor.x2_m"], "tab:blue"),
                            ("sensorless", e["sensorless.x2_m"], "tab:orange"),
                            ("fused", e["fused.x2_m"], "tab:purple"),
                            ("x2 = x1 baseline", _x1_at(s, e["seq"]), "0.5")):
            err2 = np.nan_to_num((x2 - truth["x2_m"]) ** 2)
            ax.semilogy(te, np.sqrt(np.convolve(err2, np.ones(w) / w, mode="same")) * MM, color=c, lw=0.9,
                        label=name)
        ax.set_ylabel(f"x2 RMSE over {RMSE_WINDOW_S:g} s (mm)")
        ax.set_xlabel("device time (s)")
        ax.legend(fontsize=8)
        ax.set_title("Estimation error over time (top magnet)")
        files.append(_save(fig, out_dir / "rmse_over_time.png", plt))

    critical_mm = float((rec.meta.get("limits") or {}).get("critical_offset_m") or math.nan) * MM
    for i, row in enumerate(report.get("detachments") or []):
        t0 = row["true_s"] if row.get("true_s") is not None else row["detected_s"]
        m = (te >= t0 - DETACHMENT_BEFORE_S) & (te <= t0 + DETACHMENT_AFTER_S)
        fig, ax = plt.subplots(figsize=(8, 4))
        if truth is not None:
            ax.plot(te[m], (truth["x1_m"] - truth["x2_m"])[m] * MM, "g--", lw=1, label="truth")
        for f, c in (("sensor", "tab:blue"), ("sensorless", "tab:orange")):
            ax.plot(te[m], (e[f"{f}.x1_m"] - e[f"{f}.x2_m"])[m] * MM, color=c, lw=0.9, label=f"{f} EKF")
        if math.isfinite(critical_mm):
            for y in (critical_mm, -critical_mm):
                ax.axhline(y, color="r", lw=0.6, ls=":")
        for key, style in (("detected_s", "r"), ("reattached_s", "g")):
            if row.get(key) is not None:
                ax.axvline(row[key], color=style, lw=0.8, label=key.replace("_s", ""))
        ax.set_xlabel("device time (s)")
        ax.set_ylabel("offset x1 − x2 (mm)")
        ax.set_title(f"Offset recovery around detachment {i + 1}")
        ax.legend(fontsize=8)
        files.append(_save(fig, out_dir / f"detachment_{i + 1}.png", plt))
    return files


def _x1_at(s: dict[str, np.ndarray], seqs: np.ndarray) -> np.ndarray:
    pos = np.clip(np.searchsorted(s["seq"], seqs), 0, len(s["seq"]) - 1)
    return s["x1_m"][pos]


def _laser_position(rec: Recording) -> float:
    """``laser.position_m`` of the recorded platform file (the laser range is measured from there)."""
    import tomllib

    text = (rec.meta.get("platform") or {}).get("toml") or ""
    try:
        v = tomllib.loads(text)["laser"]["position_m"]
        return float(v["value"] if isinstance(v, dict) else v)
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError):
        return 0.0


def _save(fig, path: Path, plt) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
