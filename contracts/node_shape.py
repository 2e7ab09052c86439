"""One node shape: a small class that declares its inputs (topic → handler), outputs, timers and start/stop;
``run_node`` is the runtime that drives it on the bus (contracts/bus.py ``Node``).

A shell written this way has no Zenoh in it: it is handed an ``emit(topic, message)`` and its handlers are
plain methods, so it can be driven by a test, by the bus runtime, or called directly by a composed process.
Topics are ``SessionKeys`` attribute names (contracts/graph.py).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgspec

Emit = Callable[[str, msgspec.Struct], None]


@dataclass(frozen=True)
class Input:
    type_: type[msgspec.Struct]
    handler: Callable[[Any], None]
    bundled: bool = False
    """Also take this topic's messages out of other nodes' bundles (contracts/bundle.py)."""


class NodeShape:
    """Subclass, set ``name``, fill ``inputs`` / ``outputs`` / ``timers`` in ``__init__``; ``emit`` is set by
    the runtime before ``start``."""

    name = "node"
    inputs: dict[str, Input]
    outputs: dict[str, type[msgspec.Struct]]
    timers: list[tuple[float, Callable[[], None]]]

    def __init__(self) -> None:
        self.inputs, self.outputs, self.timers = {}, {}, []
        self.emit: Emit = lambda _topic, _msg: None
        self.on_liveliness: Callable[[str, bool], None] | None = None
        """Called with (node, alive) for every token of the session, those present first."""
        self.counters: dict[str, int] = {}
        """The node's own counters for its ``node_status`` (contracts/node_status.py)."""
        self.malformed: Callable[[str], int] = lambda _topic: 0
        """Payloads of an input topic the runtime dropped as undecodable (set by the runtime)."""

    def start(self) -> None:
        """After the outputs are declared and the inputs subscribed."""

    def ready(self) -> None:
        """After ``start``, as the node begins handling messages (say so to a launcher that waits for it)."""

    def stop(self) -> None:
        """Before the node leaves the bus."""


def run_node(prog: str, description: str, make: Callable[[Any], NodeShape],
             add_flags: Callable[[argparse.ArgumentParser], None] | None = None,
             argv: list[str] | None = None) -> int:
    """The runtime every ``NodeShape`` node runs under: common flags, bus, declarations, status, run, stop.

    ``make(args)`` builds the shape from the parsed ``NodeArgs``."""
    from magrehab.contracts.node_args import node_parser, open_node, parse_node_args
    from magrehab.contracts.node_status import final_status_line

    parser = node_parser(prog, description)
    if add_flags is not None:
        add_flags(parser)
    args = parse_node_args(parser, argv)
    shape = make(args)
    node = open_node(args, shape.name)
    try:
        drive_node(node, shape)
    finally:
        final_status_line(node)
        node.close()
    return 0


def drive_node(node: Any, shape: NodeShape, ready: Callable[[], None] | None = None) -> None:
    """Declare ``shape``'s outputs on ``node`` (a contracts.bus ``Node``, open), subscribe its inputs, start its
    timers and status, ``start()``, handle messages until the node is stopped, ``stop()``."""
    from magrehab.contracts.node_status import report_status_every

    node.counters = shape.counters
    keys = node.keys
    for topic, type_ in shape.outputs.items():
        node.publisher(getattr(keys, topic), type_)
    shape.emit = lambda topic, msg: node.publish(getattr(keys, topic), msg)
    shape.malformed = lambda topic: node.dropped_malformed.get(getattr(keys, topic), 0)
    for topic, inp in shape.inputs.items():
        node.subscribe(getattr(keys, topic), inp.type_, inp.handler, bundled=inp.bundled)
    if shape.on_liveliness is not None:
        node.watch_liveliness(shape.on_liveliness)
    for period_s, fn in shape.timers:
        node.every(period_s, fn)
    report_status_every(node)
    shape.start()
    try:
        shape.ready()
        if ready is not None:
            ready()
        node.run()
    finally:
        shape.stop()
