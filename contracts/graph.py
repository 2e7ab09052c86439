"""The session's graph, declared once: each node's module, what it takes and gives, who may send what, who
bundles, and the start/stop order of both deployments.

Derived from it: ``contracts/node_names.py`` (node → module, for the launcher and ``magrehab node NAME``), the
ACL's senders (``contracts/bus_security.SENDERS``), the bundle senders (``contracts/bundle.BUNDLERS``), the
launcher's start/stop order (app/session.py) and the table in docs/architecture.md (``markdown_table``;
tests/unit/test_graph.py fails when the doc's copy is not current). Topics are ``SessionKeys`` attribute names.

Why a table and not imports: the launcher and ``magrehab node NAME`` start nodes as processes by module name,
so nothing node-specific is imported into the composition root (DESIGN §2a).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class NodeSpec:
    name: str
    """Liveliness name and bus identity."""
    module: str
    """``python -m <module> <lead...>``; empty for a node that is not a process of its own."""
    core: str
    """What it is a shell around (the doc table's third column)."""
    subscribes: tuple[str, ...] = ()
    publishes: tuple[str, ...] = ()
    bundles: tuple[str, ...] = ()
    """Topics it may put in bundles (contracts/bundle.py): a receiver takes only these from its bundle key."""
    lead: tuple[str, ...] = ()
    watches: str = ""
    """Liveliness it acts on (the doc's note)."""


RESTRICTED_TOPICS = ("command", "control", "inject")
"""Topics a receiving node accepts only from the identities that declare them in ``publishes``."""

_SUPERVISOR_IN = ("estimate", "sample", "setpoint", "control", "events", "link_status")
_SUPERVISOR_OUT = ("command", "supervisor_state", "events", "control")

NODES: tuple[NodeSpec, ...] = (
    NodeSpec("sim", "magrehab.app.cli", "`drivers/sim/firmware.py` `SimulatedFirmware` (simulation only)",
             subscribes=("inject",), publishes=("truth", "events"), lead=("sim",)),
    NodeSpec("control", "magrehab.nodes.control", "`nodes/control_cycle.py` `ControlCycle` (the four below)",
             subscribes=("control", "inject"),
             publishes=("sample", "device_event", "link_status", "estimate", "setpoint", "command",
                        "supervisor_state", "control", "events")),
    NodeSpec("driver", "magrehab.nodes.driver", "`drivers/driver_duties.py` `DriverDuties`",
             subscribes=("command", "control", "inject"),
             publishes=("sample", "device_event", "link_status", "events"), watches="supervisor"),
    NodeSpec("estimator", "magrehab.nodes.estimator", "`estimation/estimator.py` `DualEstimator`",
             subscribes=("sample",), publishes=("estimate", "events"), bundles=("estimate",)),
    NodeSpec("scheduler", "magrehab.nodes.scheduler", "`scheduler/trajectory.py` `TrajectoryScheduler`",
             subscribes=("sample", "control"), publishes=("setpoint", "events")),
    NodeSpec("supervisor", "magrehab.nodes.supervisor", "`supervisor/supervisor_duties.py` `SupervisorDuties`",
             subscribes=_SUPERVISOR_IN, publishes=_SUPERVISOR_OUT, bundles=("command",), watches="every node"),
    NodeSpec("viz", "magrehab.nodes.viz", "`viz/logger.py` (recording, live viewer)",
             subscribes=("sample", "device_event", "link_status", "estimate", "setpoint", "command",
                         "supervisor_state", "control", "events", "inject", "truth"), publishes=("events",)),
    NodeSpec("replay", "magrehab.nodes.replay", "`viz/replay.py` (a recording's inputs, as the driver did)",
             subscribes=("command", "supervisor_state"),
             publishes=("sample", "device_event", "link_status", "setpoint", "truth", "control", "inject",
                        "events"), bundles=("sample", "setpoint", "truth")),
    NodeSpec("cli", "", "the launcher and the operator commands (`app/session.py`, `app/operator_cli.py`)",
             subscribes=("sample", "estimate", "setpoint", "supervisor_state", "link_status", "events"),
             publishes=("control", "inject", "events"), watches="every node"),
)
BY_NAME = {n.name: n for n in NODES}

COMPOSED = ("driver", "estimator", "scheduler", "supervisor")
"""The components the ``control`` process hosts in one loop; it holds their liveliness tokens."""
START_ORDER_ISOLATED = ("viz", "sim", "estimator", "supervisor", "scheduler", "driver")
"""Launch order (the driver last: every sample finds its consumers, every estimate its set-point)."""
STOP_ORDER_ISOLATED = ("scheduler", "driver", "supervisor", "estimator", "sim", "viz")
"""Stop order (viz last: it records the others' last words; the driver before the supervisor)."""
START_ORDER_COMPOSED = ("viz", "sim", "control")
STOP_ORDER_COMPOSED = ("control", "sim", "viz")

NODE_MODULES: dict[str, tuple[str, tuple[str, ...]]] = {n.name: (n.module, n.lead) for n in NODES if n.module}
"""Node name → (module, leading arguments)."""

SENDERS: dict[str, tuple[str, ...]] = {
    t: tuple(sorted(n.name for n in NODES if t in n.publishes)) for t in RESTRICTED_TOPICS}
"""Restricted topic → the identities whose puts on it a receiving node accepts (contracts/bus_security.py)."""

BUNDLERS: dict[str, tuple[str, ...]] = {
    t: tuple(n.name for n in NODES if t in n.bundles) for t in sorted({t for n in NODES for t in n.bundles})}
"""Topic → the nodes whose bundles may carry it (contracts/bundle.py)."""


def markdown_table() -> str:
    """The docs/architecture.md table of processes (between its ``graph`` markers)."""
    rows = ["| node (liveliness name) | module (`python -m …`) | core | subscribes | publishes |",
            "|---|---|---|---|---|"]
    for n in NODES:
        module = f"`{' '.join((n.module, *n.lead))}`" if n.module else "—"
        subs = ", ".join(f"`{t}`" for t in n.subscribes) + (f"; liveliness of {n.watches}" if n.watches else "")
        pubs = ", ".join(f"`{t}`" + (" (bundled in a replay)" if t in n.bundles else "") for t in n.publishes)
        rows.append(f"| `{n.name}` | {module} | {n.core} | {subs} | {pubs} |")
    return "\n".join(rows) + "\n"
