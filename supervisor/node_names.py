"""The session's node names and the module each runs as (``python -m <module>``): launcher and CLI agree here.

Why a table and not imports: the launcher and ``magrehab node NAME`` start nodes as processes by module name,
so nothing node-specific is imported into the composition root (DESIGN §2a). The simulator has no module
entry of its own: it is the ``sim`` command of the CLI module.
"""

from __future__ import annotations

NODE_MODULES: dict[str, tuple[str, tuple[str, ...]]] = {
    "sim": ("supervisor.cli", ("sim",)),
    "driver": ("drivers.serial_driver", ()),
    "estimator": ("estimation.node", ()),
    "scheduler": ("supervisor.scheduler_node", ()),
    "supervisor": ("supervisor.supervisor_node", ()),
    "viz": ("viz.node", ()),
    "replay": ("viz.replay_node", ()),
}
"""Node name → (module, leading arguments)."""

CLI_NODE = "cli"
"""The launcher's own liveliness name (it watches the others and sends operator Controls)."""
