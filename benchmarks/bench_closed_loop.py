"""Closed-loop latency of a live session, composed and isolated, beside the host's floor and a raw Zenoh round trip.

Prints one JSON line. First the host floor (benchmarks/bench_host_freeze.py's measurement, ``--floor`` s: how
late this machine alone makes periodic deadlines). Then for each SAMPLE rate (200 Hz, 1 kHz) whole simulated
sessions run (``magrehab session start --sim --rate R``, the viz node recording): the **composed** deployment
(one control loop, the default) and the **isolated** one (``--isolate``: one process per component), and where
the host permits it the composed one under SCHED_FIFO (``--loop-fifo``: the host's other processes no longer
delay the loop; its tail at 1 kHz is theirs, docs/control-loop.md). All
measure, for every accepted command, the time from its sample's bytes being read (``Sample.host_rx_ns``) to the
COMMAND frame with ``source_seq`` == that sample's seq being written to the port (``LinkStatus.loop_latency_us``,
the loop's own clock): in the composed loop a function call chain, in the isolated one driver → estimator →
supervisor → driver, 3 bus hops. Beside the isolated session a ping goes round a chain of 3 processes with plain
Zenoh callbacks on the same transport configuration: the transport's share. CPU: the session's processes (the
launcher, viz, the control process or the four nodes) over the measured window, the simulated platform excluded,
in cores; apart from it the web viewer's server (viz streams to it) and the viewer client attached to it: the
viewer binary pulling the live stream headless (``rerun URL --save``: what a browser's viewer receives, without
the rendering, whose cost is the browser's and not the session's).

``python benchmarks/bench_closed_loop.py [--duration S] [--floor S]`` (default 20 s per session, 10 s floor).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from urllib.parse import parse_qs, unquote, urlparse

import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from magrehab.contracts.bus import BusConfig, Node, free_tcp_ports  # noqa: E402
from magrehab.contracts.keys import SessionKeys  # noqa: E402
from magrehab.contracts.messages import LinkStatus  # noqa: E402
from magrehab.contracts.session_credentials import join_auth  # noqa: E402
from magrehab.viz.viewer import disable_analytics, viewer_binary  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_host_freeze import implied_quantile_ms, overshoots_ms  # noqa: E402

MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"
RATES_HZ = (200.0, 1000.0)
SETTLE_S = 2.0
"""Skip the first seconds after all nodes are up (protocol start, first status windows)."""
PROTOCOL = """name = "bench: long strokes"
repeat = 20
start_m = 0.30

[[step]]
kind = "move"
to_m = 0.55
speed_mps = 0.03

[[step]]
kind = "move"
to_m = 0.30
speed_mps = 0.03
"""
PING_BYTES = 64


def percentiles_us(values: list[int]) -> dict[str, float | int | None]:
    if not values:
        return {"n": 0, "p50_us": None, "p99_us": None, "p99_9_us": None, "max_us": None}
    v = sorted(values)

    def q(p: float) -> float:
        return float(v[min(len(v) - 1, int(p * len(v)))])

    return {"n": len(v), "p50_us": q(0.50), "p99_us": q(0.99), "p99_9_us": q(0.999), "max_us": float(v[-1])}


def _zenoh_config(listen: int, connect: list[int]) -> zenoh.Config:
    return BusConfig(listen=(f"tcp/127.0.0.1:{listen}",),
                     connect=tuple(f"tcp/127.0.0.1:{p}" for p in connect)).to_zenoh_config()


def relay(listen: int, connect: list[int], in_key: str, out_key: str) -> None:
    """One hop of the ping chain: every payload on ``in_key`` straight onto ``out_key`` (Zenoh's thread)."""
    s = zenoh.open(_zenoh_config(listen, connect))
    pub = s.declare_publisher(out_key, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
    sub = s.declare_subscriber(in_key, lambda smp: pub.put(smp.payload))
    print("ready", flush=True)
    sys.stdin.read()
    sub.undeclare()
    pub.undeclare()
    s.close()


def ping_chain(rate_hz: float, duration_s: float, stop: threading.Event) -> list[int]:
    """Round trips (µs) of a paced ping through this process → relay → relay → this process (3 hops)."""
    pa, pb, pc = free_tcp_ports(3)
    prefix = f"bench/{uuid.uuid4().hex[:8]}"
    hops = [f"{prefix}/h{i}" for i in range(3)]
    relays = [subprocess.Popen([sys.executable, __file__, "--relay", str(pb), str(pa), hops[0], hops[1]],
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True),
              subprocess.Popen([sys.executable, __file__, "--relay", str(pc), f"{pa},{pb}", hops[1], hops[2]],
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)]
    for r in relays:
        assert r.stdout.readline().strip() == "ready"
    s = zenoh.open(_zenoh_config(pa, [pb, pc]))
    rtts: list[int] = []
    sent: dict[int, int] = {}

    def on_back(smp: zenoh.Sample) -> None:
        now = time.perf_counter_ns()
        i = int.from_bytes(smp.payload.to_bytes()[:8], "little")
        t0 = sent.pop(i, None)
        if t0 is not None:
            rtts.append((now - t0) // 1000)

    sub = s.declare_subscriber(hops[2], on_back)
    pub = s.declare_publisher(hops[0], congestion_control=zenoh.CongestionControl.BLOCK, express=True)
    time.sleep(1.0)  # the mesh forms, declarations propagate
    period = 1.0 / rate_hz
    i = 0
    next_t = time.perf_counter()
    end = next_t + duration_s
    while time.perf_counter() < end and not stop.is_set():
        sent[i] = time.perf_counter_ns()
        pub.put(i.to_bytes(8, "little") + bytes(PING_BYTES - 8))
        i += 1
        next_t += period
        time.sleep(max(0.0, next_t - time.perf_counter()))
    time.sleep(0.2)
    sub.undeclare()
    pub.undeclare()
    s.close()
    for r in relays:
        r.stdin.close()
        r.wait(10)
    return rtts


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of ``pid`` (0 if gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except (OSError, ValueError):
        return []


VIEWER_LINE = re.compile(r"viewer web pid \d+ url (\S+)")


def attach_viewer_client(page_url: str, tmp: Path) -> tuple[subprocess.Popen, Path]:
    """A viewer client on the web viewer's gRPC stream (the ``?url=`` of its page): the viewer binary saving what it
    receives to the returned path (loopback, a free port for the server it also opens, analytics off in a HOME of
    its own)."""
    grpc = unquote(parse_qs(urlparse(page_url).query)["url"][0])
    binary = viewer_binary()
    env = {**os.environ, "HOME": str(tmp), "XDG_CONFIG_HOME": str(tmp), "XDG_DATA_HOME": str(tmp)}
    disable_analytics(binary, env)
    (port,) = free_tcp_ports(1)
    saved = tmp / f"viewer-client-{uuid.uuid4().hex[:6]}.rrd"
    return subprocess.Popen([str(binary), grpc, "--save", str(saved), "--bind", "127.0.0.1", "--port", str(port)],
                            env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL), saved


def session_loop(rate_hz: float, duration_s: float, tmp: Path, extra: tuple[str, ...],
                 viewer: str = "web") -> tuple[list[int], dict]:
    """Run a simulated session at ``rate_hz``; its closed-loop latencies (µs) over ``duration_s`` and stats
    (CPU of the session's processes, and apart from it of the viewer's server that viz streams to and of the
    viewer client attached to that server)."""
    name = f"bench-{uuid.uuid4().hex[:8]}"
    proto = tmp / "strokes.toml"
    proto.write_text(PROTOCOL)
    run_dir = tmp / name
    proc = subprocess.Popen([str(MAGREHAB), "session", "start", "--sim", "--rate", f"{rate_hz:g}", "--no-status",
                             "--session", name, "--run-dir", str(run_dir), "--protocol", str(proto),
                             "--duration", f"{duration_s + SETTLE_S + 10:g}", "--viewer", viewer,
                             "--record", str(run_dir / "bench.rrd"), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    client, received = None, None
    try:
        first = proc.stdout.readline()
        info = json.loads(Path(first.split(" endpoints ", 1)[1].strip()).read_text())
        while "all nodes up" not in (line := proc.stdout.readline()):
            if proc.poll() is not None:
                raise RuntimeError("the session ended before all nodes were up")
            page = VIEWER_LINE.search(line)
            if page and client is None:
                client, received = attach_viewer_client(page.group(1), run_dir)
        threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
        latencies: list[int] = []
        stats = {"commands_rejected": 0, "stale_stops": 0, "seq_gaps": 0}
        run = Path(first.split(" endpoints ", 1)[1].strip()).parent
        by_name = json.loads((run / "pids.json").read_text())
        pids = [proc.pid, *(p for n, p in by_name.items() if n != "sim")]
        node = Node(BusConfig.joiner(tuple(info["endpoints"].values()),
                                     auth=join_auth(run, SessionKeys(name))), SessionKeys(name), "bench").open()
        collecting = False

        def on_status(m: LinkStatus) -> None:
            if collecting:
                latencies.extend(m.loop_latency_us)
                stats.update(commands_rejected=m.commands_rejected, stale_stops=m.stale_stops, seq_gaps=m.seq_gaps)

        node.subscribe(node.keys.link_status, LinkStatus, on_status)
        end = time.monotonic() + SETTLE_S
        while time.monotonic() < end:
            node.poll(0.05)
        collecting = True
        # the viewer's server is viz's child; the simulator, the launcher's child, is not the session's CPU
        viewers = [c for p in pids for c in _children(p) if c not in pids and c not in by_name.values()]
        clients = [client.pid] if client is not None and client.poll() is None else []
        cpu0, t0 = sum(_cpu_s(p) for p in pids), time.monotonic()
        view0, client0 = sum(_cpu_s(p) for p in viewers), sum(_cpu_s(p) for p in clients)
        end = t0 + duration_s
        while time.monotonic() < end:
            node.poll(0.05)
        window_s = time.monotonic() - t0
        stats["cpu_cores"] = round((sum(_cpu_s(p) for p in pids) - cpu0) / window_s, 3)
        if viewers:
            stats["viewer_server_cpu_cores"] = round((sum(_cpu_s(p) for p in viewers) - view0) / window_s, 3)
        if client is not None:  # attached: still running, and what it received (bytes) grew over the window
            stats["viewer_client_attached"] = client.poll() is None
            stats["viewer_client_received_bytes"] = received.stat().st_size if received.is_file() else 0
        if clients:
            stats["viewer_client_cpu_cores"] = round((sum(_cpu_s(p) for p in clients) - client0) / window_s, 3)
        node.poll(1.1)  # the status that closes the window
        node.close()
        return latencies, stats
    finally:
        proc.terminate()
        proc.wait(30)
        if client is not None:
            client.terminate()
            client.wait(10)


def host_floor(duration_s: float) -> dict:
    """bench_host_freeze's figures for this run: the p99/p99.9 no periodic task here can beat."""
    over, wall_ms = overshoots_ms(duration_s)
    return {"duration_s": duration_s, "implied_p99_ms": implied_quantile_ms(over, wall_ms, 0.01),
            "implied_p999_ms": implied_quantile_ms(over, wall_ms, 0.001),
            "longest_freeze_ms": round(max(over, default=0.0), 1)}


DEPLOYMENTS = {"composed": (), "isolated": ("--isolate",)}
FIFO_PRIORITY = 10
"""``session start --loop-fifo``: the composed loop under SCHED_FIFO, measured too where this host permits it."""


def fifo_permitted() -> bool:
    """Whether this process may use SCHED_FIFO (then the session's control process may too); left as it was."""
    try:
        before = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
        os.sched_setscheduler(0, before[0], before[1])
        return True
    except (OSError, AttributeError):
        return False


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=20.0, help="seconds measured per session (default 20)")
    p.add_argument("--floor", type=float, default=10.0, help="seconds of host-floor measurement (default 10)")
    p.add_argument("--relay", nargs=4, metavar=("LISTEN", "CONNECT", "IN", "OUT"), help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.relay:
        listen, connect, in_key, out_key = a.relay
        relay(int(listen), [int(c) for c in connect.split(",")], in_key, out_key)
        return
    result: dict = {"bench": "closed_loop", "duration_s": a.duration, "hops": 3, "host_floor": host_floor(a.floor)}
    deployments = dict(DEPLOYMENTS)
    if fifo_permitted():
        deployments["composed_fifo"] = ("--loop-fifo", str(FIFO_PRIORITY))
    else:
        result["composed_fifo"] = "not measured: SCHED_FIFO not permitted here"
    with tempfile.TemporaryDirectory() as tmp:
        for rate in RATES_HZ:
            key = f"{rate:g}hz"
            entry: dict = {}
            for deployment, extra in deployments.items():
                out: dict = {}
                raw: list[int] = []
                stop = threading.Event()

                def run_session(r: float = rate, out: dict = out, extra: tuple[str, ...] = extra) -> None:
                    out["lat"], out["stats"] = session_loop(r, a.duration, Path(tmp), extra)

                sess = threading.Thread(target=run_session)
                sess.start()
                chain = None
                if deployment == "isolated":  # the transport's share, beside the deployment that uses it
                    time.sleep(6.0)  # the session's processes are starting: let them settle first
                    chain = threading.Thread(target=lambda r=rate, raw=raw, stop=stop: raw.extend(
                        ping_chain(r, a.duration + SETTLE_S, stop)))
                    chain.start()
                sess.join()
                stop.set()
                if chain is not None:
                    chain.join()
                    entry["raw_zenoh_3hop"] = percentiles_us(raw)
                entry[deployment] = {"closed_loop": percentiles_us(out["lat"]), **out["stats"]}
            comp, iso = entry["composed"]["closed_loop"], entry["isolated"]["closed_loop"]
            entry["closed_loop"] = comp  # the default deployment's
            if comp["p99_us"] and iso["p99_us"]:
                entry["ratio_p99_isolated_to_composed"] = round(iso["p99_us"] / comp["p99_us"], 1)
                floor_us = result["host_floor"]["implied_p99_ms"] * 1000
                entry["composed_p99_beyond_floor_us"] = round(comp["p99_us"] - floor_us, 1)
                fifo = entry.get("composed_fifo", {}).get("closed_loop", {})
                if fifo.get("p99_us"):
                    entry["composed_fifo_p99_beyond_floor_us"] = round(fifo["p99_us"] - floor_us, 1)
            result[key] = entry
    sys.stdout.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
