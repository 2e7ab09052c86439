"""What "a replay is deterministic" compares: estimates by seq, and the supervisor's decisions.

Why these and not whole files: wall-clock fields (``host_rx_ns``, ``wall_ns``), the periodic status events,
the recording id and the start time differ on every run by design; what must not differ is what the
estimator and the supervisor computed from the same samples (DESIGN §3.2):

* every field of every ``Estimate``, bit for bit (NaN == NaN), by seq;
* the commands by ``source_seq`` (velocity, enable), from the first sample on (before it the supervisor
  sends wall-clock-paced stop heartbeats with ``source_seq = -1``);
* the supervisor's transitions (device time, from, trigger, to, reason).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from magrehab.viz.recordings import Recording

_LOG = ("log_sample", "log_device_time_ns")


def estimate_columns(rec: Recording) -> dict[str, np.ndarray]:
    """Every estimate field by seq (the viz node's own stamping columns left out)."""
    return {k: v for k, v in rec.estimates.items() if k not in _LOG}


def decisions(rec: Recording) -> dict[str, Any]:
    """The supervisor's commands (by source_seq, in order) and transitions, as plain comparable lists."""
    first = int(rec.samples["seq"][0]) if len(rec.samples.get("seq", ())) else 0
    commands = [(c["source_seq"], c["velocity_mps"], c["enable"]) for c in rec.messages("command")
                if c["source_seq"] >= first]
    transitions = [(e["device_time_us"], e["data"].get("from"), e["data"].get("trigger"), e["data"].get("to"),
                    e["text"]) for e in rec.events if e["source"] == "supervisor" and e["kind"] == "transition"]
    return {"commands": sorted(commands, key=lambda c: c[0]), "transitions": transitions}


def estimate_differences(a: Recording, b: Recording) -> list[str]:
    """Empty when both recordings hold the same estimates (same seqs, every field bit-identical)."""
    ea, eb = estimate_columns(a), estimate_columns(b)
    out: list[str] = []
    if set(ea) != set(eb):
        out.append(f"fields differ: {sorted(set(ea) ^ set(eb))}")
    sa, sb = ea.get("seq", np.array([])), eb.get("seq", np.array([]))
    if not np.array_equal(sa, sb):
        out.append(f"seqs differ: {len(sa)} vs {len(sb)} estimates")
        return out
    for k in sorted(set(ea) & set(eb)):
        x, y = ea[k], eb[k]
        same = np.array_equal(x, y, equal_nan=True) if x.dtype.kind == "f" else np.array_equal(x, y)
        if not same:
            bad = np.flatnonzero(~((x == y) | (np.isnan(x) & np.isnan(y)) if x.dtype.kind == "f" else x != y))
            out.append(f"{k}: {len(bad)} estimates differ (first seq {int(sa[bad[0]]) if len(bad) else '?'})")
    return out


def decision_differences(a: Recording, b: Recording) -> list[str]:
    """Empty when both recordings hold the same commands (by source_seq) and the same transitions."""
    da, db = decisions(a), decisions(b)
    out = []
    if da["commands"] != db["commands"]:
        diff = next((i for i, (x, y) in enumerate(zip(da["commands"], db["commands"], strict=False)) if x != y),
                    min(len(da["commands"]), len(db["commands"])))
        out.append(f"commands differ from #{diff} ({len(da['commands'])} vs {len(db['commands'])})")
    if da["transitions"] != db["transitions"]:
        out.append(f"transitions differ: {da['transitions']} vs {db['transitions']}")
    return out
