"""Every node's self-report: a periodic ``node_status`` Event with its message counters, and a last log line.

Why: a node drops malformed payloads silently by design (counted in ``Node.dropped_malformed``); the counts
are only useful if someone can see them. The status Event (``kind="node_status"`` on ``keys.events``,
about once a second) lets the launcher's panel, recorders and tests read them live; the final stderr line
keeps them in the node's log after it exits.
"""

from __future__ import annotations

import contextlib
import sys
import time

from magrehab.contracts.bus import Node
from magrehab.contracts.messages import NO_DEVICE_TIME_US, Event

STATUS_PERIOD_S = 1.0
STATUS_KIND = "node_status"


def status_data(node: Node) -> dict[str, int]:
    """Flat counters: ``received.<topic>``, ``malformed.<topic>``, ``handler_errors.<what>``, the node's own."""
    topic_of = {v: k for k, v in node.keys.topics().items()}
    data: dict[str, int] = {}
    for key, n in node.received.items():
        data[f"received.{topic_of.get(key, key)}"] = n
    for key, n in node.dropped_malformed.items():
        data[f"malformed.{topic_of.get(key, key)}"] = n
    for what, n in node.handler_errors.items():
        data[f"handler_errors.{topic_of.get(what, what)}"] = n
    data.update(node.counters)
    return data


def publish_status(node: Node) -> None:
    """Publish one ``node_status`` Event now."""
    node.publish(node.keys.events, Event(
        device_time_us=NO_DEVICE_TIME_US, wall_ns=time.time_ns(), source=node.name, kind=STATUS_KIND,
        level="info", text="", data=dict(status_data(node))))


def report_status_every(node: Node, period_s: float = STATUS_PERIOD_S) -> None:
    """Publish the status Event about every ``period_s`` from the node's handler thread."""
    node.every(period_s, lambda: publish_status(node))


def final_status_line(node: Node) -> None:
    """One stderr line with the counters, written as the node exits, and the same counters once more on the
    bus (best effort): the launcher's end line then has the final counts, not the last periodic ones (a fast
    replay ends between two)."""
    counters = " ".join(f"{k}={v}" for k, v in sorted(status_data(node).items()))
    sys.stderr.write(f"{node.name}: stopped; {counters}\n")
    sys.stderr.flush()
    with contextlib.suppress(Exception):  # the bus may be gone or broken: the log line above is the record
        publish_status(node)
