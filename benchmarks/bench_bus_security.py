"""64-byte ping-pong round trip between two processes on loopback: open bus vs user/password + ACL.

Prints one JSON line. All variants run in the same invocation on fresh free ports with the command path's
publisher QoS (BLOCK, express) and our ``BusConfig``. ``open``: no security; ``auth``: ``usrpwd`` only;
``auth_acl``: ``usrpwd`` and the
session's ``AccessPolicy`` on both sides, ping on an open key (catch-all subject); ``auth_acl_command``: the
ping is a put on the restricted command key by user ``supervisor`` (its username subject). Why: STACK.md
expected the ACL to cost < 10 µs per message; this checks it with our policy (several rules, subjects).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from magrehab.contracts.bus import BusConfig, free_tcp_ports  # noqa: E402
from magrehab.contracts.keys import SessionKeys  # noqa: E402
from magrehab.contracts.session_credentials import generate, identity_file, load_auth  # noqa: E402
from ping_pong import p50_p99_us, round_trips_ns, wait_matched  # noqa: E402

N_WARMUP = 500
N_ROUNDS = 5000
PAYLOAD = bytes(64)
KEYS = SessionKeys("benchsec")
PING = {"open": KEYS.sample, "auth": KEYS.sample, "auth_acl": KEYS.sample, "auth_acl_command": KEYS.command}


def _config(variant: str, creds: Path, user: str, listen: int, connect: int) -> zenoh.Config:
    auth = None if variant == "open" else load_auth(identity_file(creds, user), KEYS, acl=variant != "auth")
    return BusConfig(listen=(f"tcp/127.0.0.1:{listen}",), connect=(f"tcp/127.0.0.1:{connect}",) if connect else (),
                     auth=auth).to_zenoh_config()


def _pub(s: zenoh.Session, key: str) -> zenoh.Publisher:
    return s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK, express=True)


def echo(variant: str, creds: Path, listen: int) -> None:
    """The pong side (identity ``driver``, accepting the ping side's link): put every ping straight back."""
    s = zenoh.open(_config(variant, creds, "driver", listen, 0))
    pong = _pub(s, KEYS.estimate)
    sub = s.declare_subscriber(PING[variant], lambda smp: pong.put(smp.payload))
    print("ready", flush=True)
    sys.stdin.read()
    sub.undeclare()
    pong.undeclare()
    s.close()


def measure(variant: str, creds: Path) -> dict[str, float]:
    a, b = free_tcp_ports(2)
    child = subprocess.Popen([sys.executable, __file__, "--echo", variant, str(creds), str(b)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        s = zenoh.open(_config(variant, creds, "supervisor", a, b))  # dials the echo: the echo knows who it is
        got = threading.Event()
        sub = s.declare_subscriber(KEYS.estimate, lambda _smp: got.set())
        ping = _pub(s, PING[variant])
        wait_matched(ping)
        time.sleep(0.2)
        rtts = round_trips_ns(ping, got, PAYLOAD, N_WARMUP, N_ROUNDS, variant)
        sub.undeclare()
        ping.undeclare()
        s.close()
    finally:
        child.stdin.close()
        child.wait(timeout=10)
    return p50_p99_us(rtts)


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        creds = generate(Path(tmp) / "credentials", ["driver", "supervisor"])
        out: dict[str, float] = {}
        for variant in PING:
            for k, v in measure(variant, creds).items():
                out[f"{variant}_{k}"] = round(v, 1)
    print(json.dumps({"bench": "bus_security", "rounds": N_ROUNDS, "payload_bytes": len(PAYLOAD), **out}))


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--echo":
        echo(sys.argv[2], Path(sys.argv[3]), int(sys.argv[4]))
    else:
        main()
