"""Garbage on every key a node subscribes to is counted and dropped; the node keeps running and publishing.

The estimator, scheduler, safety supervisor and the simulated platform's bus node run as real processes
(by module name, as the launcher starts them); the test node feeds them garbage, then good input, and reads
their ``node_status`` Events (``malformed.<topic>`` counters) and their outputs.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import msgspec
import pytest
from magrehab.contracts.bus import BusConfig, Node, free_tcp_ports
from magrehab.contracts.keys import SessionKeys
from magrehab.contracts.messages import Command, Control, Estimate, Event, Sample, Setpoint, Truth, encode

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
NODES = {  # name -> (module argv, topics it subscribes to)
    "estimator": (["magrehab.nodes.estimator"], ("sample",)),
    "scheduler": (["magrehab.nodes.scheduler"], ("sample", "control")),
    "supervisor": (["magrehab.nodes.supervisor", "--peak-force-n", "13.78", "--critical-offset-m", "0.00352",
                    "--expect", ","], ("sample", "estimate", "setpoint", "control")),
    "sim": (["magrehab.app.cli", "sim"], ("inject",)),
}
GOOD_SAMPLES = 20
TIMEOUT_S = 20.0


def garbage_payloads() -> list[bytes]:
    """Not a message, empty, truncated, another type's tag, the right tag with wrong field types."""
    good = encode(Control(action="stop", wall_ns=1))
    return [b"\x00\xffgarbage\x13", b"", good[: len(good) // 2],
            encode(Event(device_time_us=-1, wall_ns=0, source="x", kind="y", level="info", text="")),
            msgspec.msgpack.encode({"type": "sample", "seq": "not a number"})]


def sample(seq: int) -> Sample:
    return Sample(seq=seq, device_time_us=seq * 5000, host_rx_ns=0, x1_m=0.35, encoder_counts=0,
                  laser_range_m=0.1, laser_status=0, laser_valid=True, laser_seq=seq // 6, interrupters=0,
                  motor_force_n=0.0, flags=0, command_seq=0)


def setpoint(seq: int) -> Setpoint:
    return Setpoint(seq=seq, device_time_us=seq * 5000, velocity_mps=0.01, target_m=0.4, step_index=0,
                    phase="move", done=False)


def test_garbage_is_counted_and_nodes_keep_running(tmp_path: Path) -> None:
    session = f"garbage-{uuid.uuid4().hex[:8]}"
    keys = SessionKeys(session)
    ports = free_tcp_ports(len(NODES) + 1)
    test_ep = f"tcp/127.0.0.1:{ports[0]}"
    procs: dict[str, subprocess.Popen[str]] = {}
    node_eps = [f"tcp/127.0.0.1:{p}" for p in ports[1:]]
    for (name, (module, _)), ep in zip(NODES.items(), node_eps, strict=True):
        # Every node dials the tester and every other node (as a session's loopback mesh does): left to gossip,
        # a link between two nodes could come up late on a stalling host, and the estimates never reached the
        # supervisor within the timeout (seen once in CI: only its heartbeat stops came out).
        dial = [f"--connect={e}" for e in (test_ep, *node_eps) if e != ep]
        procs[name] = subprocess.Popen(
            [sys.executable, "-m", *module, "--session", session, f"--listen={ep}", *dial],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    status: dict[str, dict] = {}
    outputs: dict[str, list] = {"estimate": [], "setpoint": [], "command": [], "truth": []}
    alive: set[str] = set()
    node = Node(BusConfig(listen=(test_ep,), connect=tuple(node_eps)), keys, "tester")
    try:
        with node:
            node.watch_liveliness(lambda n, up: alive.add(n) if up else alive.discard(n))
            node.subscribe(keys.events, Event,
                           lambda e: status.__setitem__(e.source, e.data) if e.kind == "node_status" else None)
            node.subscribe(keys.estimate, Estimate, outputs["estimate"].append)
            node.subscribe(keys.setpoint, Setpoint, outputs["setpoint"].append)
            node.subscribe(keys.command, Command, outputs["command"].append)
            node.subscribe(keys.truth, Truth, outputs["truth"].append)
            _poll_until(node, lambda: set(NODES) <= alive, "all nodes alive")
            _poll_until(node, lambda: set(NODES) <= set(status), "first status events")  # subscriptions are up
            junk = garbage_payloads()
            topics = sorted({t for _, ts in NODES.values() for t in ts})
            for topic in topics:
                for payload in junk:
                    node.publish_raw(getattr(keys, topic), payload)
            truth_before = len(outputs["truth"])
            for seq in range(GOOD_SAMPLES):
                node.publish(keys.sample, sample(seq))
            for seq in range(GOOD_SAMPLES):
                node.publish(keys.setpoint, setpoint(seq))

            def counted() -> bool:
                return all(status.get(n, {}).get(f"malformed.{t}") == len(junk)
                           for n, (_, ts) in NODES.items() for t in ts)
            _poll_until(node, counted, f"malformed counts in status events: {status}")
            _poll_until(node, lambda: len(outputs["estimate"]) >= GOOD_SAMPLES
                        and len(outputs["truth"]) > truth_before + 10
                        and len({c.source_seq for c in outputs["command"]} & set(range(GOOD_SAMPLES))) == GOOD_SAMPLES
                        and len(outputs["setpoint"]) >= 2 * GOOD_SAMPLES,
                        lambda: "outputs after the garbage: " + str({k: len(v) for k, v in outputs.items()})
                        + f" command seqs {sorted({c.source_seq for c in outputs['command']})[:30]}")
            assert [e.seq for e in outputs["estimate"][:GOOD_SAMPLES]] == list(range(GOOD_SAMPLES))
            assert all(p.poll() is None for p in procs.values())
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        codes = {n: p.wait(timeout=10) for n, p in procs.items()}
    errs = {n: p.stderr.read() for n, p in procs.items()}
    assert codes == dict.fromkeys(NODES, 0), errs
    for name, (_, topics) in NODES.items():
        for t in topics:
            assert f"malformed.{t}={len(garbage_payloads())}" in errs[name], errs[name]
        assert "Traceback" not in errs[name], errs[name]


def _poll_until(node: Node, cond, what) -> None:
    deadline = time.monotonic() + TIMEOUT_S
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what() if callable(what) else what}"
        node.poll(0.05)
