"""Bundles (contracts/bundle.py): the pure writer and rules, then real Zenoh processes on loopback.

The integration test stands in for a replay: this process is the replay node (liveliness ``driver``, bundles
as ``replay``), ``tests/support/bus_peer.py relay`` an estimator answering each sample with an estimate.
"""

from __future__ import annotations

import msgspec
import pytest
from magrehab.contracts.bundle import BUNDLERS, BundleWriter, admitted, decode_bundle, encode_bundle, sender_of
from magrehab.contracts.bus import BusConfig, Node, free_tcp_ports
from magrehab.contracts.messages import Estimate, Event, encode
from test_bus import _sample, _session, _spawn, _terminate, _wait


def test_writer_cuts_by_size_and_keeps_order() -> None:
    w = BundleWriter(max_bytes=1000)
    assert w.empty and w.take() == []
    payloads = [bytes([i]) * 300 for i in range(7)]
    for i, p in enumerate(payloads):
        w.add("sample", p)
        assert not w.empty, i
    bundles = w.take()
    assert w.empty
    assert len(bundles) == 3  # ~3 per 1000 bytes
    items = [it for b in bundles for it in decode_bundle(b)]
    assert items == [("sample", p) for p in payloads]
    assert all(len(b) <= 1000 + 64 for b in bundles)


def test_a_lone_oversized_message_still_goes() -> None:
    w = BundleWriter(max_bytes=100)
    w.add("estimate", b"x" * 500)
    (b,) = w.take()
    assert decode_bundle(b) == [("estimate", b"x" * 500)]


@pytest.mark.parametrize("payload", [b"", b"\x00\xff", encode_bundle([("sample", b"ok")])[:-1],
                                     msgspec.msgpack.encode({"items": "nope"}), msgspec.msgpack.encode([[1, 2]]),
                                     encode(Event(device_time_us=-1, wall_ns=0, source="x", kind="y", level="info",
                                                  text=""))])
def test_garbage_is_not_a_bundle(payload: bytes) -> None:
    assert decode_bundle(payload) is None


def test_who_may_bundle_what() -> None:
    assert admitted("sample", "replay") and admitted("estimate", "estimator") and admitted("command", "supervisor")
    assert not admitted("command", "replay")  # only the supervisor's bundles carry commands
    assert not admitted("sample", "estimator")
    assert not admitted("control", "replay") and not admitted("events", "supervisor")  # never bundled
    assert set(BUNDLERS) == {"sample", "setpoint", "truth", "estimate", "command"}
    assert sender_of("magrehab/s/bundle/replay") == "replay"


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_bundles_arrive_in_order_and_answers_come_bundled() -> None:
    keys = _session()
    ports = dict(zip(["driver", "estimator"], free_tcp_ports(2), strict=True))
    peer = _spawn("relay", keys, "estimator", f"tcp/127.0.0.1:{ports['estimator']}",
                  f"tcp/127.0.0.1:{ports['driver']}")
    node = Node(BusConfig.loopback_mesh(ports, "driver"), keys, "driver")
    try:
        node.open()
        node.bundle_as("replay")
        reports: list[dict] = []
        estimates: list[int] = []
        node.subscribe(keys.events, Event, lambda e: reports.append(dict(e.data)) if e.kind == "report" else None)
        node.subscribe(keys.estimate, Estimate, lambda e: estimates.append(e.seq), bundled=True)
        pub = node.publisher(keys.sample, type(_sample(0)))
        _wait(node, lambda: pub.matching_status.matching and reports, 10)

        n, seq = 200, 0
        node.start_bundle()
        while seq < n:
            for _ in range(16):
                node.publish(keys.sample, _sample(seq))
                seq += 1
            if seq % 48 == 0:  # now and then a single put between bundles: it must not overtake them
                node.flush_bundle(keep_bundling=False)
                node.publish(keys.sample, _sample(seq))
                seq += 1
                node.start_bundle()
            else:
                node.flush_bundle()
        node.flush_bundle(keep_bundling=False)
        # Garbage on the bundle key, and a bundle whose sample item is garbage: both counted, nothing else lost.
        node.publish_raw(keys.bundle("replay"), b"\x00garbage")
        node.publish_raw(keys.bundle("replay"), encode_bundle([("sample", b"\x93junk"), ("command", b"")]))
        _wait(node, lambda: len(estimates) >= seq and reports[-1]["malformed_bundles"] >= 1
              and reports[-1]["malformed"] >= 1, 20)
        last = reports[-1]
        assert last["received"] == seq and last["in_order"], last
        assert last["malformed_bundles"] == 1 and last["malformed"] == 1, last  # the command item: not taken
        assert 10 <= last["bundles"] <= 20, last  # 16 samples a bundle
        assert estimates == list(range(seq))  # one per sample, in order
        assert 10 <= node.received["bundle"] <= 20  # answered as bundles, one per bundle taken
        assert node.received[keys.estimate] == seq
    finally:
        code = _terminate(peer)
        node.close()
    assert code == 0, peer.stderr.read()


def test_the_acl_guards_the_bundle_keys_like_their_topics() -> None:
    from magrehab.contracts.bus_security import AccessPolicy
    from magrehab.contracts.keys import SessionKeys

    keys = SessionKeys("s")
    rules = {r["id"]: r["key_exprs"] for r in AccessPolicy(keys).to_json()["rules"] if "key_exprs" in r}
    assert keys.bundle("estimator") in rules["puts-in"]  # anyone, like estimates
    assert keys.bundle("supervisor") not in rules["puts-in"] and keys.bundle("replay") not in rules["puts-in"]
    assert keys.bundle("supervisor") in rules["puts-in-supervisor"]  # it carries commands
    assert keys.bundle("replay") in rules["puts-in-replay"]
    assert keys.bundle("supervisor") not in rules["puts-in-replay"]
    opened = AccessPolicy(keys, open_bundles=("estimator", "supervisor")).to_json()["rules"]
    assert keys.bundle("supervisor") in next(r for r in opened if r["id"] == "puts-in")["key_exprs"]
