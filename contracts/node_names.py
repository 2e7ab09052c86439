"""The session's node names and the module each runs as (``python -m <module>``): launcher and CLI agree here.

Derived from the graph (contracts/graph.py), which declares every node once; kept as its own module for the
launcher, ``magrehab node NAME`` and the tests that import it. The simulator has no module entry of its own:
it is the ``sim`` command of the CLI module.
"""

from __future__ import annotations

from magrehab.contracts.graph import COMPOSED, NODE_MODULES

__all__ = ["CLI_NODE", "COMPOSED", "NODE_MODULES"]

CLI_NODE = "cli"
"""The launcher's own liveliness name (it watches the others and sends operator Controls)."""
