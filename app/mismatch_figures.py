"""Figures per mismatch family (``evaluate`` of the sweep, drivers/sim/scenario_gen.py): pure.

A scenario belongs to a family by its name, ``<prefix>-<family>-NN`` (the sweep's), else to "other". Per
family: true detachments, those confirmed within ``CONFIRM_BUDGET_S`` of the true crossing, the late ones,
those not confirmed in time but with a fault latched in time while the laser was blocked (``outcome``), the
missed ones, the false detections, the worst confirmation latency, and per filter
the worst coupled x2 RMSE as a ratio of the x2 = x1 follow baseline (the bar is 0.6).
"""

from __future__ import annotations

from magrehab.app.metrics import FILTERS

CONFIRM_BUDGET_S = 0.050


def family_of(name: str) -> str:
    parts = name.rsplit("-", 2)
    return parts[1] if len(parts) == 3 and parts[2].isdigit() else "other"


def outcome(d: dict) -> str:
    """One true detachment's outcome: confirmed within the budget; else, with the laser blocked, a fault latched
    within the budget (the motor stopped: the issue's safe outcome when the top position is not known well
    enough); else confirmed late; else missed."""
    def in_budget(t_s: float | None) -> bool:
        return t_s is not None and t_s - d["true_s"] <= CONFIRM_BUDGET_S + 1e-9

    if in_budget(d["detected_s"]):
        return "confirmed_in_budget"
    if d["laser_blocked"] and in_budget(d.get("fault_s")):
        return "safe_fault"
    return "missed" if d["detected_s"] is None else "late"


def family_table(results: list[dict]) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for r in results:
        fam = out.setdefault(family_of(r["name"]), {
            "scenarios": 0, "detachments": 0, "confirmed_in_budget": 0, "late": 0, "safe_fault": 0, "missed": 0,
            "false_detachments": 0, "worst_latency_s": None, **{f"worst_{f}_x2_ratio": None for f in FILTERS}})
        fam["scenarios"] += 1
        fam["false_detachments"] += r["false_detachments"]
        for d in r["detachments"]:
            fam["detachments"] += 1
            fam[outcome(d)] += 1
            if d["detected_s"] is not None:
                latency = d["detected_s"] - d["true_s"]
                if fam["worst_latency_s"] is None or latency > fam["worst_latency_s"]:
                    fam["worst_latency_s"] = round(latency, 6)
        base = r["rmse_coupled_m"]["follow_baseline"]["x2"]
        for f in FILTERS:
            x2 = r["rmse_coupled_m"][f]["x2"]
            if base and x2 is not None:
                key = f"worst_{f}_x2_ratio"
                fam[key] = max(fam[key] or 0.0, x2 / base)
    return dict(sorted(out.items()))


def family_markdown(table: dict[str, dict]) -> str:
    """The table as docs/detection.md shows it."""
    rows = ["| family | scenarios | detachments | ≤ 50 ms | late | safe fault | missed | false | worst latency (ms) "
            "| x2 / follow: sensor | sensorless | fused |", "|---|" + "---:|" * 11]
    for name, f in table.items():
        lat = "–" if f["worst_latency_s"] is None else f"{f['worst_latency_s'] * 1000:.0f}"
        ratios = [("–" if f[f"worst_{x}_x2_ratio"] is None else f"{f[f'worst_{x}_x2_ratio']:.2f}") for x in FILTERS]
        counts = [f[k] for k in ("scenarios", "detachments", "confirmed_in_budget", "late", "safe_fault", "missed",
                                 "false_detachments")]
        rows.append("| " + " | ".join([name, *map(str, counts), lat, *ratios]) + " |")
    return "\n".join(rows) + "\n"
