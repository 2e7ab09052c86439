"""The human-readable table of ``magrehab evaluate`` (the paper's Table II layout, in millimetres)."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

ESTIMATES = ("sensor", "sensorless", "fused", "follow_baseline")


def _mm(v: float | None) -> str:
    return "—" if v is None else f"{v * 1000:.3f}"


def render_evaluation(result: dict, console: Console | None = None) -> None:
    console = console or Console()
    table = Table(title="RMSE while coupled (mm): bottom x1 / top x2")
    table.add_column("scenario")
    table.add_column("s", justify="right")
    for name in ESTIMATES:
        table.add_column(name, justify="right")
    for r in result["scenarios"]:
        cells = [f"{_mm(r['rmse_coupled_m'][n].get('x1'))} / {_mm(r['rmse_coupled_m'][n]['x2'])}" for n in ESTIMATES]
        table.add_row(r["name"], f"{r['duration_s']:.0f}", *cells)
    s = result["summary"]["rmse_coupled_m"]
    table.add_row("[b]mean[/b]", "", *[f"{_mm(s[n].get('x1'))} / {_mm(s[n]['x2'])}" for n in ESTIMATES])
    console.print(table)
    families = result["summary"].get("families", {})
    if set(families) - {"other"}:  # the mismatch sweep: figures per family
        from magrehab.app.mismatch_figures import family_markdown

        console.print(family_markdown(families), markup=False)
