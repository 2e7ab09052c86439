"""A small bus node run as a separate process by tests/integration/test_bus.py and benchmarks/bench_bus.py.

Usage: python tests/support/bus_peer.py ROLE SESSION NODE LISTEN CONNECT[,CONNECT...] [lowlatency|default]

Roles:
  sink  count Samples on the sample key (checking seq order); publish a report Event every 0.1 s.
  idle  only hold the liveliness token.
  echo  republish every Control received on the control key as an Event (ping-pong benchmark).
  relay an estimator stand-in (name it ``estimator``): an Estimate per Sample, Samples also out of bundles
        (contracts/bundle.py); a report Event every 0.1 s like ``sink``.
Prints "ready" once its subscriptions are declared; exits 0 on SIGTERM after closing cleanly.
"""

from __future__ import annotations

import sys
import time

from magrehab.contracts.bus import BusConfig, Node, endpoints
from magrehab.contracts.keys import SessionKeys
from magrehab.contracts.messages import Control, Estimate, Event, FilterState, Sample


def estimate_of(s: Sample) -> Estimate:
    f = FilterState(x1_m=s.x1_m, v1_mps=0.0, x2_m=s.x1_m, v2_mps=0.0, disturbance_n=0.0, sigma=[0.0] * 5,
                    innovation=[], test_ratio=[])
    return Estimate(seq=s.seq, device_time_us=s.device_time_us, mode="sensor", sensor=f, sensorless=f, fused=f,
                    laser_health="ok", offset_m=0.0, offset_sigma_m=0.0, coupling_force_n=0.0)


def main(argv: list[str]) -> int:
    role, session, name, listen, connect = argv[:5]
    lowlatency = (argv[5] if len(argv) > 5 else "lowlatency") == "lowlatency"
    keys = SessionKeys(session)
    cfg = BusConfig(listen=endpoints([listen]), connect=endpoints([connect]), lowlatency=lowlatency)
    node = Node(cfg, keys, name)
    node.install_signal_handlers()
    node.open()
    state = {"received": 0, "in_order": True, "last_seq": -1}

    if role in ("sink", "relay"):
        def on_sample(s: Sample) -> None:
            if s.seq != state["last_seq"] + 1:
                state["in_order"] = False
            state["last_seq"] = s.seq
            state["received"] += 1
            if role == "relay":
                node.publish(keys.estimate, estimate_of(s))

        def report() -> None:
            node.publish(keys.events, Event(
                device_time_us=-1, wall_ns=time.time_ns(), source=name, kind="report", level="info",
                text="", data={"received": state["received"], "in_order": state["in_order"],
                               "malformed": node.dropped_malformed[keys.sample],
                               "malformed_bundles": node.dropped_malformed.get("bundle", 0),
                               "bundles": node.received.get("bundle", 0)}))

        node.subscribe(keys.sample, Sample, on_sample, bundled=role == "relay")
        node.every(0.1, report)
    elif role == "echo":
        def on_control(c: Control) -> None:
            node.publish(keys.events, Event(device_time_us=-1, wall_ns=c.wall_ns, source=name, kind="pong",
                                            level="info", text=""))

        node.subscribe(keys.control, Control, on_control)
    print("ready", flush=True)
    node.run()
    node.close()
    print("closed", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
