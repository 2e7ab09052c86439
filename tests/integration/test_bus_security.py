"""The secured bus on real processes and real Zenoh on loopback (free ports only).

* a real ``magrehab session start --sim`` (a long dwell: the legitimate supervisor holds the motor still) is
  attacked by same-machine Zenoh processes flooding the command key with valid-looking Commands whose seq
  outruns the supervisor's — had one arrived, the driver would accept it, reject the supervisor's next ones
  (seq not increasing) and move the motor: (a) no credentials, peer and client mode, (b) wrong password,
  (c) authenticated as ``cli`` (connected and receiving samples: only the ACL stops it). Evidence: x1 still,
  the motor never enabled by it, the driver's rejected count unchanged; and no password anywhere outside
  the 0600 credentials files (argv, environment, logs, endpoints/session/pids json, the recording);
* (d) sim + driver alone: the same flood moves the motor with the ``supervisor`` identity, not with ``cli``'s;
* (e) with the bus open, the driver's own checks still reject: no supervisor token, over speed, stale seq.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh
from magrehab.contracts import messages as bus
from magrehab.contracts.bus import BusConfig, Node, free_tcp_ports
from magrehab.contracts.bus_security import BusAuth, BusTls
from magrehab.contracts.keys import SessionKeys
from magrehab.contracts.session_credentials import credentials_dir, generate, identity_file, join_auth, load_auth
from magrehab.drivers.protocol import FLAG_MOTOR_ENABLED
from support import PYTHON, ROOT, wait_for

pytestmark = pytest.mark.integration


MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"
START_TIMEOUT_S = 40.0
TOKEN_TIMEOUT_S = 15.0
"""A joiner's token reaching the driver: ~0.2 s idle; seen over 5 s once with two sessions on the 2 cores."""
FLOOD_S = 0.6
FLOOD_MPS = 0.03
STILL_SPAN_M = 5e-4
MOVED_M = 3e-3
DWELL = """name = "security: hold still"
repeat = 1
start_m = 0.30

[[step]]
kind = "dwell"
duration_s = 600
"""


class Watch:
    """A node recording samples, link status and events on a background handler thread."""

    def __init__(self, cfg: BusConfig, keys: SessionKeys, name: str = "observer") -> None:
        self.node = Node(cfg, keys, name).open()
        self.samples: list[bus.Sample] = []
        self.link: list[bus.LinkStatus] = []
        self.events: list[bus.Event] = []
        self.node.subscribe(keys.sample, bus.Sample, self.samples.append)
        self.node.subscribe(keys.link_status, bus.LinkStatus, self.link.append)
        self.node.subscribe(keys.events, bus.Event, self.events.append)
        self._thread = threading.Thread(target=self.node.run, daemon=True)
        self._thread.start()

    def fresh_link(self) -> bus.LinkStatus:
        """The first LinkStatus published from now on (1 Hz)."""
        n = len(self.link)
        return wait_for(lambda: self.link[n:] and self.link[-1], 3.0, "a fresh LinkStatus")

    def window(self, t0_ns: int) -> list[bus.Sample]:
        return [s for s in self.samples if s.host_rx_ns >= t0_ns]

    def close(self) -> None:
        self.node.stop()
        self._thread.join(5)
        self.node.close()


def flood(node: Node, keys: SessionKeys, seq0: int = 10**9, velocity: float = FLOOD_MPS) -> None:
    """Valid-looking Commands at 200 Hz whose seq outruns any real supervisor's."""
    end = time.monotonic() + FLOOD_S
    i = 0
    while time.monotonic() < end:
        node.publish(keys.command, bus.Command(seq=seq0 + i, source_seq=0, device_time_us=0, velocity_mps=velocity,
                                               enable=True))
        i += 1
        time.sleep(0.005)


def x1_span(samples: list[bus.Sample]) -> float:
    xs = [s.x1_m for s in samples]
    return max(xs) - min(xs)


def enabled(samples: list[bus.Sample]) -> int:
    return sum(1 for s in samples if s.flags & FLAG_MOTOR_ENABLED)


def stop(proc: subprocess.Popen, timeout_s: float = 20) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait(5)


# -- a real session under attack -----------------------------------------------------------------------------
def test_secured_session_drops_strangers_commands(tmp_path: Path) -> None:
    name = f"sec-{uuid.uuid4().hex[:8]}"
    run_dir, record = tmp_path / name, tmp_path / "session.rrd"
    protocol = tmp_path / "dwell.toml"
    protocol.write_text(DWELL)
    proc = subprocess.Popen(
        [str(MAGREHAB), "session", "start", "--sim", "--no-status", "--session", name, "--run-dir", str(run_dir),
         "--protocol", str(protocol), "--viewer", "none", "--record", str(record), "--duration", "120"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out: list[str] = []
    err: list[str] = []
    for stream, into in ((proc.stdout, out), (proc.stderr, err)):
        threading.Thread(target=lambda s=stream, i=into: [i.append(x.rstrip("\n")) for x in s], daemon=True).start()
    keys = SessionKeys(name)
    watch = None
    try:
        wait_for(lambda: out, 20, "the endpoints line")
        info = json.loads((run_dir / "endpoints.json").read_text())
        eps = tuple(info["endpoints"].values())
        (port,) = free_tcp_ports(1)
        cli = join_auth(run_dir, keys)
        assert cli is not None and cli.user == "cli"
        watch = Watch(BusConfig(listen=(f"tcp/127.0.0.1:{port}",), connect=eps, auth=cli), keys)
        wait_for(lambda: any("all nodes up" in line for line in out), START_TIMEOUT_S, "all nodes up")
        # The legitimate supervisor holds the magnet still in the dwell: any motion below is the attacker's.
        wait_for(lambda: len(watch.samples) > 100 and x1_span(watch.samples[-60:]) < 1e-5, 10, "x1 still")
        wait_for(lambda: watch.link, 3, "a LinkStatus")

        passwords = [line.split(":", 1)[1] for line in (credentials_dir(run_dir) / "dictionary").read_text().split()]
        pids = json.loads((run_dir / "pids.json").read_text())
        for pid in pids.values():  # what `ps` and /proc show of every node
            for part in ("cmdline", "environ"):
                blob = Path(f"/proc/{pid}/{part}").read_bytes()
                assert not any(p.encode() in blob for p in passwords), f"a password in /proc/{pid}/{part}"

        wrong = BusAuth(user="supervisor", password="not-the-password", dictionary_file=None, policy=None)
        cases: list[tuple[str, BusConfig]] = [
            ("peer, no credentials", BusConfig(connect=eps)),
            ("peer, wrong password", BusConfig(connect=eps, auth=wrong)),
            ("peer, authenticated as cli", BusConfig(connect=eps, auth=load_auth(
                identity_file(credentials_dir(run_dir), "cli"), keys, acl=False))),
        ]
        for label, cfg in cases:
            # A status from now, not the session's first (sent before the driver's start-up settled: a start-up
            # rejection was once counted after it, with no rogue connected at all).
            before = watch.fresh_link()
            t0 = time.time_ns()
            with Node(cfg, keys, "rogue") as rogue:
                got: list[bus.Sample] = []
                rogue.subscribe(keys.sample, bus.Sample, got.append)
                time.sleep(0.5)  # connect, authenticate, declare
                rogue.poll(0.05)
                peers = len(list(rogue.session.info.peers_zid()))
                flood(rogue, keys)
                rogue.poll(0.05)
            time.sleep(0.3)
            after = watch.fresh_link()
            seen = watch.window(t0)
            print(f"{label}: peers {peers}, samples it received {len(got)}, x1 span {x1_span(seen) * 1e3:.3f} mm, "
                  f"rejected {before.commands_rejected}->{after.commands_rejected}, "
                  f"sent {before.commands_sent}->{after.commands_sent}")
            if "as cli" in label:
                assert peers >= 5 and got, "the authenticated rogue must really be in the session"
            else:
                assert peers == 0 and not got
            assert x1_span(seen) < STILL_SPAN_M
            assert after.commands_rejected == before.commands_rejected  # the supervisor's seqs never got outrun
            assert after.commands_sent > before.commands_sent  # ...and it kept commanding (the dwell's zeros)

        # Client mode without credentials: the connection is refused, open() fails (bounded, not forever).
        client = BusConfig(mode="client", connect=eps[:1], extra={"connect/timeout_ms": 2000,
                                                                   "connect/exit_on_failure": True})
        with pytest.raises(zenoh.ZError):
            zenoh.open(client.to_zenoh_config())
        assert proc.poll() is None, "\n".join(out[-5:] + err)
    finally:
        if watch is not None:
            watch.close()
        code = stop(proc, 30)
    assert code == 0, "\n".join(out[-5:] + err)
    secrets_out = [p.encode() for p in passwords]
    for f in [*run_dir.glob("*"), record]:  # logs, endpoints/session/pids json, the recording
        if f.is_file():
            assert not any(p in f.read_bytes() for p in secrets_out), f"a password in {f}"
    assert json.loads((run_dir / "endpoints.json").read_text())["auth"] == "usrpwd"
    cred = credentials_dir(run_dir)
    assert (cred.stat().st_mode & 0o777) == 0o700
    assert all((f.stat().st_mode & 0o777) == 0o600 for f in cred.iterdir())


# -- sim + driver alone ---------------------------------------------------------------------------------------
class Rig:
    """``magrehab sim`` and the serial driver (own port; credentials or an open bus), plus a Watch."""

    def __init__(self, tmp: Path, secured: bool) -> None:
        self.keys = SessionKeys(f"rig-{uuid.uuid4().hex[:8]}")
        self.driver_port, watch_port = free_tcp_ports(2)
        self.driver_ep = f"tcp/127.0.0.1:{self.driver_port}"
        self.creds = generate(tmp / "credentials", ["driver", "supervisor", "cli"]) if secured else None
        self.sim = subprocess.Popen([str(MAGREHAB), "sim"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                    text=True)
        device = self.sim.stdout.readline().split("device ", 1)[1].strip()
        extra = [f"--bus-credentials={identity_file(self.creds, 'driver')}"] if self.creds else []
        self.driver = subprocess.Popen([str(PYTHON), "-m", "magrehab.nodes.driver", "--session", self.keys.session,
                                        "--port", device, "--listen", self.driver_ep, *extra], cwd=ROOT,
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.driver.stdout.readline()
        assert line.startswith("magrehab-driver: ready"), line
        self.watch = Watch(self.config("cli", watch_port), self.keys)
        wait_for(lambda: self.watch.samples and self.watch.link, 10, "samples and a LinkStatus")

    def config(self, identity: str | None, port: int | None = None) -> BusConfig:
        (port,) = (port,) if port else free_tcp_ports(1)
        auth = load_auth(identity_file(self.creds, identity), self.keys) if self.creds and identity else None
        return BusConfig(listen=(f"tcp/127.0.0.1:{port}",), connect=(self.driver_ep,), auth=auth)

    def close(self) -> None:
        self.watch.close()
        assert stop(self.driver) == 0
        stop(self.sim)


def _as_supervisor(rig: Rig, identity: str | None) -> tuple[float, int]:
    """Join as node ``supervisor`` (token included) with ``identity``'s credentials and flood: x1 moved, enabled."""
    with Node(rig.config(identity), rig.keys, "supervisor") as sup:
        n = len(rig.watch.events)
        wait_for(lambda: any(e.kind == "supervisor_alive" for e in rig.watch.events[n:]), TOKEN_TIMEOUT_S,
                 "supervisor token")
        time.sleep(0.2)
        t0 = time.time_ns()
        flood(sup, rig.keys, seq0=int(time.time()))
    time.sleep(0.3)
    seen = rig.watch.window(t0)
    return x1_span(seen), enabled(seen)


def test_supervisor_identity_moves_the_motor_another_does_not(tmp_path: Path) -> None:
    rig = Rig(tmp_path, secured=True)
    try:
        span, on = _as_supervisor(rig, "cli")  # a token named supervisor, but the cli identity
        print(f"as cli: x1 moved {span * 1e3:.3f} mm, {on} samples enabled")
        assert span < STILL_SPAN_M and on == 0
        sent = rig.watch.fresh_link().commands_sent
        span, on = _as_supervisor(rig, "supervisor")
        print(f"as supervisor: x1 moved {span * 1e3:.3f} mm, {on} samples enabled")
        assert span > MOVED_M and on > 0
        assert rig.watch.fresh_link().commands_sent > sent
    finally:
        rig.close()


def test_open_bus_driver_still_checks_commands(tmp_path: Path) -> None:
    rig = Rig(tmp_path, secured=False)
    keys = rig.keys

    def rejected_after(send: Callable[[Node], None], node: Node) -> tuple[int, set[str], int]:
        n_ev, before = len(rig.watch.events), rig.watch.fresh_link().commands_rejected
        t0 = time.time_ns()
        send(node)
        time.sleep(0.3)
        reasons = {str(e.data.get("reason")) for e in rig.watch.events[n_ev:] if e.kind == "command_rejected"}
        return rig.watch.fresh_link().commands_rejected - before, reasons, enabled(rig.watch.window(t0))

    def cmd(seq: int, v: float) -> bus.Command:
        return bus.Command(seq=seq, source_seq=0, device_time_us=0, velocity_mps=v, enable=True)

    try:
        with Node(rig.config(None), keys, "rogue") as rogue:  # no supervisor token on the bus
            time.sleep(0.3)
            n, reasons, on = rejected_after(lambda nd: [nd.publish(keys.command, cmd(i + 1, 0.01)) for i in range(20)],
                                            rogue)
            print(f"no token: {n} rejected {reasons}")
            assert n >= 20 and "supervisor_absent" in reasons and on == 0
        with Node(rig.config(None), keys, "supervisor") as sup:
            wait_for(lambda: any(e.kind == "supervisor_alive" for e in rig.watch.events), TOKEN_TIMEOUT_S,
                     "supervisor token")
            time.sleep(1.0)  # the driver reports at most one command_rejected Event per second
            n, reasons, on = rejected_after(lambda nd: [nd.publish(keys.command, cmd(100 + i, 5.0)) for i in range(20)],
                                            sup)
            print(f"over speed: {n} rejected {reasons}")
            assert n >= 20 and "over_speed" in reasons and on == 0
            time.sleep(1.0)
            sup.publish(keys.command, cmd(1000, 0.0))  # a valid one sets the baseline
            n, reasons, _ = rejected_after(lambda nd: [nd.publish(keys.command, cmd(999 - i, 0.01)) for i in range(20)],
                                           sup)
            print(f"stale seq: {n} rejected {reasons}")
            assert n >= 20 and "seq_not_increasing" in reasons
    finally:
        rig.close()


def test_credentials_files_are_private_and_never_shown(tmp_path: Path) -> None:
    d = generate(tmp_path / "c", ["driver", "supervisor"])
    keys = SessionKeys("unit")
    auth = load_auth(identity_file(d, "driver"), keys)
    assert auth.user == "driver" and len(auth.password) >= 40 and auth.password not in repr(auth)
    assert auth.password not in repr(BusConfig(auth=auth))
    os.chmod(identity_file(d, "supervisor"), 0o644)
    from magrehab.contracts.errors import UserInputError

    with pytest.raises(UserInputError, match="chmod 600") as e:
        load_auth(identity_file(d, "supervisor"), keys)
    assert auth.password not in str(e.value)
    r = subprocess.run([str(PYTHON), "-m", "magrehab.nodes.driver", "--session", "unit", "--port", "loop://",
                        f"--bus-credentials={identity_file(d, 'supervisor')}"], cwd=ROOT, capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 2 and "chmod 600" in r.stderr and len(r.stderr.splitlines()) == 1, r.stderr


# -- mTLS on loopback -----------------------------------------------------------------------------------------
LISTENER = """
import sys, time
from pathlib import Path
from magrehab.contracts.bus import BusConfig, Node
from magrehab.contracts.bus_security import AccessPolicy, BusTls
from magrehab.contracts.keys import SessionKeys
ep, d, session = sys.argv[1], Path(sys.argv[2]), sys.argv[3]
keys = SessionKeys(session)
tls = BusTls(ca=d / "ca.pem", certificate=d / "driver.pem", private_key=d / "driver.key",
             policy=AccessPolicy(keys, by_cert=True))
node = Node(BusConfig(listen=(ep,), tls=tls), keys, "driver").open()
def show(key):
    return lambda s: print(key, s.payload.to_bytes().decode(), flush=True)
subs = [node.session.declare_subscriber(k, show(k)) for k in (keys.command, keys.events)]
print("ready", flush=True)
sys.stdin.read()
node.close()
"""


def make_pki(d: Path) -> Path:
    """A CA, a foreign CA and leaf certificates (CN = node name, SAN 127.0.0.1) made with openssl."""
    d.mkdir()

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    for ca in ("ca", "foreign"):
        run("req", "-x509", *ec, "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-days", "2", "-subj", f"/CN={ca}")
    (d / "san.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    for ca, name in (("ca", "driver"), ("ca", "supervisor"), ("ca", "cli"), ("foreign", "rogue")):
        run("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", "san.ext")
    return d


def test_mtls_message_flows_strangers_refused_and_acl_by_common_name(tmp_path: Path) -> None:
    pki = make_pki(tmp_path / "pki")
    keys = SessionKeys(f"tls-{uuid.uuid4().hex[:8]}")
    (port,) = free_tcp_ports(1)
    ep = f"tls/127.0.0.1:{port}"
    listener = subprocess.Popen([str(PYTHON), "-c", LISTENER, ep, str(pki), keys.session], cwd=ROOT, text=True,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    lines: list[str] = []
    threading.Thread(target=lambda: [lines.append(x.strip()) for x in listener.stdout], daemon=True).start()
    try:
        wait_for(lambda: "ready" in lines, 15, "the TLS listener")

        def attempt(label: str, cfg: BusConfig) -> tuple[int, set[str]]:
            n = len(lines)
            with Node(cfg, keys, label) as node:
                time.sleep(0.5)
                peers = len(list(node.session.info.peers_zid()))
                for _ in range(5):
                    node.publish_raw(keys.command, label.encode())
                    node.publish_raw(keys.events, label.encode())
                    time.sleep(0.02)
                time.sleep(0.3)
            got = {line.split(" ", 1)[0].rsplit("/", 1)[-1] for line in lines[n:] if line.endswith(" " + label)}
            print(f"{label}: peers {peers}, arrived on {sorted(got)}")
            return peers, got

        def leaf(name: str, ca: str = "ca") -> BusConfig:
            return BusConfig(listen=("tcp/127.0.0.1:0",), connect=(ep,), tls=BusTls(
                ca=pki / f"{ca}.pem", certificate=pki / f"{name}.pem", private_key=pki / f"{name}.key"))

        assert attempt("supervisor", leaf("supervisor")) == (1, {"command", "events"})
        assert attempt("cli", leaf("cli")) == (1, {"events"})  # CN cli: its command put is dropped
        assert attempt("rogue", leaf("rogue", ca="foreign")) == (0, set())
        no_cert = BusConfig(listen=("tcp/127.0.0.1:0",), connect=(ep,),
                            extra={"transport/link/tls": {"root_ca_certificate": str(pki / "ca.pem")}})
        assert attempt("nocert", no_cert) == (0, set())
    finally:
        listener.stdin.close()
        listener.wait(10)
