"""64-byte ping-pong round trip between two processes over Zenoh on loopback: our BusConfig vs defaults.

Prints one JSON line. Both variants run in the same invocation on fresh free ports, with the same
publisher QoS as the command path (BLOCK, express); "default" is Zenoh's default config with only what
isolation needs (explicit loopback endpoints, multicast scouting off). The ratio (default / ours) is the
figure to compare across machines. ``node_runtime_*`` is the same round trip through two full Node
runtimes (msgspec encode/decode, queue hop, handler thread): what a node actually sees.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from magrehab.contracts.bus import BusConfig, Node, free_tcp_ports  # noqa: E402
from magrehab.contracts.keys import SessionKeys  # noqa: E402
from magrehab.contracts.messages import Control, Event  # noqa: E402
from ping_pong import p50_p99_us, round_trips_ns, wait_matched  # noqa: E402

N_WARMUP = 500
N_ROUNDS = 5000
PAYLOAD = bytes(64)


def _config(variant: str, listen: int, connect: int) -> zenoh.Config:
    if variant == "ours":
        return BusConfig(listen=(f"tcp/127.0.0.1:{listen}",), connect=(f"tcp/127.0.0.1:{connect}",)) \
            .to_zenoh_config()
    c = zenoh.Config()
    c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{listen}"]))
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{connect}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    return c


def _pub(s: zenoh.Session, key: str) -> zenoh.Publisher:
    return s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK, express=True)


def echo(variant: str, listen: int, connect: int, prefix: str) -> None:
    """The pong side: put every ping straight back."""
    s = zenoh.open(_config(variant, listen, connect))
    pong = _pub(s, f"{prefix}/pong")
    sub = s.declare_subscriber(f"{prefix}/ping", lambda smp: pong.put(smp.payload))
    print("ready", flush=True)
    sys.stdin.read()  # until the parent closes our stdin
    sub.undeclare()
    pong.undeclare()
    s.close()


def measure(variant: str) -> dict[str, float]:
    a, b = free_tcp_ports(2)
    prefix = f"bench/{os.getpid()}/{variant}"
    child = subprocess.Popen([sys.executable, __file__, "--echo", variant, str(b), str(a), prefix],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        s = zenoh.open(_config(variant, a, b))
        got = threading.Event()
        sub = s.declare_subscriber(f"{prefix}/pong", lambda _smp: got.set())
        ping = _pub(s, f"{prefix}/ping")
        wait_matched(ping)
        rtts = round_trips_ns(ping, got, PAYLOAD, N_WARMUP, N_ROUNDS, variant)
        sub.undeclare()
        ping.undeclare()
        s.close()
    finally:
        child.stdin.close()
        child.wait(timeout=10)
    return p50_p99_us(rtts)


def measure_node_runtime() -> dict[str, float]:
    """Control -> Event round trip through two full Node runtimes (encode, queue, decode, handler)."""
    a, b = free_tcp_ports(2)
    keys = SessionKeys(f"bench{os.getpid()}")
    child = subprocess.Popen(
        [sys.executable, str(ROOT / "tests" / "support" / "bus_peer.py"), "echo", keys.session, "echo",
         f"tcp/127.0.0.1:{b}", f"tcp/127.0.0.1:{a}"],
        stdout=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    try:
        assert child.stdout.readline().strip() == "ready"
        node = Node(BusConfig.loopback_mesh({"bench": a, "echo": b}, "bench"), keys, "bench").open()
        pongs: list[int] = []
        node.subscribe(keys.events, Event, lambda e: pongs.append(e.wall_ns))
        pub = node.publisher(keys.control, Control)
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        rtts = []
        for i in range(N_WARMUP + N_ROUNDS):
            t0 = time.perf_counter_ns()
            node.publish(keys.control, Control(action="pause", wall_ns=i))
            while not pongs:
                node.poll(2.0)
            pongs.clear()
            if i >= N_WARMUP:
                rtts.append(time.perf_counter_ns() - t0)
        node.close()
    finally:
        child.terminate()
        child.wait(timeout=10)
    rtts.sort()
    return {"p50_us": rtts[len(rtts) // 2] / 1e3, "p99_us": rtts[int(len(rtts) * 0.99)] / 1e3}


def main() -> None:
    ours = measure("ours")
    default = measure("default")
    node = measure_node_runtime()
    print(json.dumps({
        "bench": "bus_pingpong_64B", "rounds": N_ROUNDS,
        "ours_p50_us": round(ours["p50_us"], 1), "ours_p99_us": round(ours["p99_us"], 1),
        "default_p50_us": round(default["p50_us"], 1), "default_p99_us": round(default["p99_us"], 1),
        "ratio_p50": round(default["p50_us"] / ours["p50_us"], 2),
        "ratio_p99": round(default["p99_us"] / ours["p99_us"], 2),
        "node_runtime_p50_us": round(node["p50_us"], 1), "node_runtime_p99_us": round(node["p99_us"], 1),
    }))


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--echo":
        echo(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5])
    else:
        main()
