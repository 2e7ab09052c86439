"""The bus across real processes: real Zenoh on loopback, free ports, no router.

The test process is one node; the others are ``tests/support/bus_peer.py`` subprocesses.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import pytest
from magrehab.contracts.bus import BusConfig, Node, free_tcp_ports
from magrehab.contracts.keys import SessionKeys
from magrehab.contracts.messages import Codec, Event, Sample

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

ROOT = Path(__file__).resolve().parents[2]
PEER = ROOT / "tests" / "support" / "bus_peer.py"


def _session() -> SessionKeys:
    return SessionKeys("t" + uuid.uuid4().hex[:12])


def _spawn(role: str, keys: SessionKeys, name: str, listen: str, connect: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, str(PEER), role, keys.session, name, listen, connect],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    line = p.stdout.readline()
    assert line.strip() == "ready", (line, p.stderr.read() if p.poll() is not None else "")
    return p


def _wait(node: Node, cond: Callable[[], bool], timeout_s: float) -> float:
    """Poll ``node`` until ``cond()``; return the time it took (fail after ``timeout_s``)."""
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout_s, "timed out"
        node.poll(0.01)
    return time.monotonic() - t0


def _terminate(p: subprocess.Popen) -> int:
    p.send_signal(signal.SIGTERM)
    try:
        return p.wait(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()


def _sample(seq: int) -> Sample:
    return Sample(seq=seq, device_time_us=seq * 2000, host_rx_ns=time.time_ns(), x1_m=0.1, encoder_counts=seq,
                  laser_range_m=0.2, laser_status=0, laser_valid=True, laser_seq=seq // 15,
                  interrupters=0, motor_force_n=0.5, flags=0, command_seq=0)


@pytest.fixture
def mesh():
    """Ports for a two-node loopback mesh: ``test`` (this process) and ``peer``."""
    keys = _session()
    ports = dict(zip(["test", "peer"], free_tcp_ports(2), strict=True))
    procs: list[subprocess.Popen] = []
    node = Node(BusConfig.loopback_mesh(ports, "test"), keys, "test")
    yield keys, ports, node, procs
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()
    node.close()


def _peer_args(ports: dict[str, int]) -> tuple[str, str]:
    return f"tcp/127.0.0.1:{ports['peer']}", f"tcp/127.0.0.1:{ports['test']}"


def test_flood_in_order_garbage_counted_and_sigterm_clean(mesh):
    keys, ports, node, procs = mesh
    # The peer starts first and retries its connect until this node listens: start order does not matter.
    procs.append(p := _spawn("sink", keys, "peer", *_peer_args(ports)))
    node.open()
    reports: list[dict] = []
    node.subscribe(keys.events, Event, lambda e: reports.append(dict(e.data)))
    pub = node.publisher(keys.sample, Sample)
    _wait(node, lambda: pub.matching_status.matching and reports, 10)

    n = 10_000
    node.publish_raw(keys.sample, b"\x00garbage")
    for i in range(n):
        node.publish(keys.sample, _sample(i))
    _wait(node, lambda: reports[-1]["received"] >= n, 20)
    last = reports[-1]
    assert {k: last[k] for k in ("received", "in_order", "malformed")} == {"received": n, "in_order": True,
                                                                        "malformed": 1}
    assert p.poll() is None  # still running after the garbage

    assert _terminate(p) == 0
    assert p.stdout.read().strip() == "closed"


def test_liveliness_appears_and_goes_when_killed(mesh):
    keys, ports, node, procs = mesh
    node.open()
    alive: dict[str, bool] = {}
    node.watch_liveliness(lambda name, up: alive.__setitem__(name, up))
    _wait(node, lambda: alive.get("test") is True, 5)  # our own token, from history
    procs.append(p := _spawn("idle", keys, "peer", *_peer_args(ports)))
    _wait(node, lambda: alive.get("peer") is True, 10)
    p.send_signal(signal.SIGKILL)
    p.wait()
    gone_s = _wait(node, lambda: alive.get("peer") is False, 5)
    assert gone_s < 2.0

    # A restarted node (same port) rejoins by itself: the connect retry runs on both sides.
    t0 = time.monotonic()
    procs.append(_spawn("idle", keys, "peer", *_peer_args(ports)))
    _wait(node, lambda: alive.get("peer") is True, 10)
    print(f"token gone after SIGKILL {gone_s * 1e3:.1f} ms, restart to token {time.monotonic() - t0:.2f} s")


def test_frozen_peer_goes_within_lease(mesh):
    keys, ports, node, procs = mesh
    node.open()
    alive: dict[str, bool] = {}
    node.watch_liveliness(lambda name, up: alive.__setitem__(name, up))
    procs.append(p := _spawn("idle", keys, "peer", *_peer_args(ports)))
    _wait(node, lambda: alive.get("peer") is True, 10)
    p.send_signal(signal.SIGSTOP)
    try:
        gone_s = _wait(node, lambda: alive.get("peer") is False, 5)
    finally:
        p.send_signal(signal.SIGCONT)
    assert gone_s < 2.0
    print(f"frozen peer's token gone after {gone_s:.2f} s")


def test_handler_exception_does_not_stop_node(mesh):
    keys, ports, node, _procs = mesh
    node.open()
    other = Node(BusConfig(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/127.0.0.1:{ports['test']}",)),
                 keys, "other").open()
    try:
        seen: list[int] = []

        def handler(s: Sample) -> None:
            seen.append(s.seq)
            if s.seq == 0:
                raise ValueError("boom")

        node.subscribe(keys.sample, Sample, handler)
        pub = other.publisher(keys.sample, Sample)
        _wait(node, lambda: pub.matching_status.matching, 5)
        for i in range(3):
            other.publish(keys.sample, _sample(i))
        _wait(node, lambda: len(seen) == 3, 5)
        assert node.handler_errors == {keys.sample: 1}
    finally:
        other.close()


def test_deferred_messages_wait_for_a_wakeup_and_keep_arrival_order(mesh):
    """A ``deferred`` subscription does not wake the handler thread: its messages are handled at the next
    wake-up, before the message that caused it; ``with_payload`` hands over the bytes as received."""
    keys, ports, node, _procs = mesh
    node.open()
    other = Node(BusConfig(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/127.0.0.1:{ports['test']}",)),
                 keys, "other").open()
    try:
        seen: list[tuple[str, int]] = []
        payloads: list[bytes] = []

        def on_sample(s: Sample, payload: bytes) -> None:
            seen.append(("sample", s.seq))
            payloads.append(payload)

        node.subscribe(keys.sample, Sample, on_sample, deferred=True, with_payload=True)
        node.subscribe(keys.events, Event, lambda e: seen.append(("event", int(e.data["n"]))))
        pub = other.publisher(keys.sample, Sample)
        ev_pub = other.publisher(keys.events, Event)
        _wait(node, lambda: pub.matching_status.matching and ev_pub.matching_status.matching, 5)
        for i in range(5):
            other.publish(keys.sample, _sample(i))
        deadline = time.monotonic() + 5
        while len(node._deferred) < 5 and time.monotonic() < deadline:  # arrived, not handled
            time.sleep(0.01)
        assert seen == []
        other.publish(keys.events, Event(device_time_us=-1, wall_ns=0, source="other", kind="k", level="info",
                                         text="", data={"n": 99}))
        _wait(node, lambda: len(seen) == 6, 5)
        assert seen == [("sample", i) for i in range(5)] + [("event", 99)]
        assert all(isinstance(p, bytes) for p in payloads)
        assert [Codec(Sample).decode(p).seq for p in payloads] == list(range(5))
    finally:
        other.close()
