"""The human-readable ``magrehab report`` (RMSE in the paper's Table II layout, millimetres)."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

ESTIMATES = ("sensor", "sensorless", "fused", "follow_baseline")


def _mm(v: float | None) -> str:
    return "—" if v is None else f"{v * 1000:.3f}"


def render_report(r: dict, console: Console | None = None) -> None:
    c = console or Console()
    c.print(f"[b]{r['participant']}[/b] session {r['session']} · protocol {r['protocol'] or '-'} · "
            f"scenario {r['name']} · {r['duration_s']:.1f} s · {r['samples']} samples")
    c.print(f"distance travelled {r['distance_travelled_m']:.3f} m · repetitions {r['repetitions']} "
            f"(from {r['repetitions_from']}) · final state {r['final_state']} · end-stop hits {r['end_stop_hits']}")
    cal = r.get("calibration") or {}
    c.print(f"calibration {r.get('calibration_path') or '-'}" + "".join(f" · {k} = {v:.6g}" for k, v in cal.items())
            if cal else "calibration: none (the platform file as it is)")
    for table_key, title in (("rmse_m", "RMSE, whole session (mm)"), ("rmse_coupled_m", "RMSE while coupled (mm)")):
        if r.get(table_key) is None:
            continue
        t = Table(title=title)
        t.add_column("")
        for name in ESTIMATES:
            t.add_column(name, justify="right")
        for axis in ("x1", "x2"):
            t.add_row(axis, *[_mm(r[table_key][n].get(axis)) for n in ESTIMATES])
        c.print(t)
    t = Table(title="Detachments (device time, s)")
    for col in ("true", "detected", "latency ms", "reattached", "recovery s"):
        t.add_column(col, justify="right")
    for d in r["detachments"]:
        lat = "—" if d["true_s"] is None or d["detected_s"] is None else f"{(d['detected_s'] - d['true_s']) * 1e3:.0f}"
        rec = "—" if d["reattached_s"] is None or d["detected_s"] is None else \
            f"{d['reattached_s'] - d['detected_s']:.2f}"
        t.add_row(*[("—" if d[k] is None else f"{d[k]:.3f}") for k in ("true_s", "detected_s")], lat,
                  "—" if d["reattached_s"] is None else f"{d['reattached_s']:.3f}", rec)
    c.print(t)
    c.print(f"false detachments {r['false_detachments']} · faults {r['faults'] or 'none'}")
    for w in r.get("laser_blocked_windows") or []:
        c.print(f"laser blocked {w['start_s']:.2f}–{w['end_s']:.2f} s: sensorless {w['sensorless_fraction']:.0%}")
    if r.get("injections"):
        c.print(f"injections: {r['injections']}")
    if r.get("operator_actions"):
        c.print("operator: " + ", ".join(f"{a['action']} at {a['device_time_s']:.2f} s" for a in r["operator_actions"]))
    if r.get("link"):
        lk = r["link"]
        c.print(f"link: {lk['frames']} frames, {lk['crc_errors']} CRC errors, {lk['seq_gaps']} seq gaps, "
                f"{lk['rate_hz']:.0f} Hz, loop latency median {lk['loop_latency_us_median']} µs")
    for p in r.get("plots") or []:
        c.print(f"plot {p}")
