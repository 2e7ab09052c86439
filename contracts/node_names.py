"""The session's node names and the module each runs as (``python -m <module>``): launcher and CLI agree here.

Why a table and not imports: the launcher and ``magrehab node NAME`` start nodes as processes by module name,
so nothing node-specific is imported into the composition root (DESIGN §2a). The simulator has no module
entry of its own: it is the ``sim`` command of the CLI module.
"""

from __future__ import annotations

NODE_MODULES: dict[str, tuple[str, tuple[str, ...]]] = {
    "sim": ("magrehab.app.cli", ("sim",)),
    "control": ("magrehab.nodes.control", ()),
    "driver": ("magrehab.nodes.driver", ()),
    "estimator": ("magrehab.nodes.estimator", ()),
    "scheduler": ("magrehab.nodes.scheduler", ()),
    "supervisor": ("magrehab.nodes.supervisor", ()),
    "viz": ("magrehab.nodes.viz", ()),
    "replay": ("magrehab.nodes.replay", ()),
}
"""Node name → (module, leading arguments)."""

COMPOSED = ("driver", "estimator", "scheduler", "supervisor")
"""The components the ``control`` process hosts in one loop (nodes/control.py); it holds their liveliness tokens."""

CLI_NODE = "cli"
"""The launcher's own liveliness name (it watches the others and sends operator Controls)."""
