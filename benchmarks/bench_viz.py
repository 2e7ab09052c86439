"""Cost of the viz node. Prints ONE JSON line.

1. The real viz node process (``python -m magrehab.nodes.viz``), its recording and a live viewer stream (to a Rerun
   gRPC server, ``rerun --serve-grpc``, as a viewer would get it), fed by this process over the bus with one
   sample + estimate + set-point + command + truth per tick at 200 Hz and 1 kHz for ``RUN_S`` seconds: its CPU
   share (utime+stime from /proc over wall time), the recording's size per second, and every published sample
   read back from the recording and counted. The same run measures the logging path of ``LEGACY_COMMIT``
   (every field a column, the viewer sent everything: the node before the live decimation) exactly so,
   extracted with ``git archive``: ``legacy_*`` keys and ``ratio_cpu_new_to_legacy_*`` (skipped with a note
   when git or the commit is absent), and the bus's own floor: a process subscribed to the same keys that does
   nothing with the messages, subscribed as the viz node is (``bus_floor_*``; what is left over it is the
   logging's).
2. In-process, the logging cost per sample: our path (``VizMapper`` + ``RerunLogger`` into a FileSink, batches of
   100 samples) against Rerun's own batched path (``send_columns`` of prebuilt numpy columns for the same
   entities and values) and against ``rr.log`` per value, all in the same run (ratios are what to compare).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from magrehab.contracts.bus import BusConfig, Node, free_tcp_ports  # noqa: E402
from magrehab.contracts.keys import SessionKeys  # noqa: E402
from magrehab.contracts.messages import Command, Estimate, FilterState, Sample, Setpoint, Truth  # noqa: E402

LEGACY_COMMIT = "d3da600"
"""The viz node before the two streams (full-rate recording + decimated live view)."""
RUN_S = 6.0
WARMUP_S = 1.5
N_INPROC = 20_000
BATCH = 100
CLK_TCK = os.sysconf("SC_CLK_TCK")


def _filter(x1: float, x2: float) -> FilterState:
    return FilterState(x1_m=x1, v1_mps=0.02, x2_m=x2, v2_mps=0.02, disturbance_n=0.1,
                       sigma=[1e-5, 1e-3, 3e-4, 1e-3, 0.5], innovation=[1e-6, 2e-4], test_ratio=[0.1, 0.7])


def messages(i: int, period_us: int) -> tuple[Sample, Estimate, Setpoint, Command, Truth]:
    t = i * period_us
    x1 = 0.3 + 1e-5 * i
    s = Sample(seq=i, device_time_us=t, host_rx_ns=time.time_ns(), x1_m=x1, encoder_counts=i, laser_range_m=0.35,
               laser_status=0, laser_valid=i % 30 == 0, laser_seq=i // 30, interrupters=0, motor_force_n=1.0, flags=1,
               command_seq=i)
    e = Estimate(seq=i, device_time_us=t, mode="sensor", sensor=_filter(x1, x1 - 2e-4),
                 sensorless=_filter(x1, x1 - 1e-4), fused=_filter(x1, x1 - 2e-4), laser_health="ok", offset_m=2e-4,
                 offset_sigma_m=3e-4, coupling_force_n=1.2)
    sp = Setpoint(seq=i, device_time_us=t, velocity_mps=0.02, target_m=0.6, step_index=0, phase="move", done=False)
    c = Command(seq=i, source_seq=i, device_time_us=t, velocity_mps=0.02, enable=True)
    tr = Truth(seq=i, device_time_us=t, x1_m=x1, v1_mps=0.02, x2_m=x1 - 2e-4, v2_mps=0.02, hand_force_n=0.0,
               motor_force_n=1.0, laser_blocked=False)
    return s, e, sp, c, tr


def _size(path: Path) -> int:
    return path.stat().st_size if path.exists() else 0


def _cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / CLK_TCK


def legacy_tree(tmp: Path) -> Path | None:
    """``LEGACY_COMMIT``'s contracts/viz/nodes as an importable ``magrehab`` (PYTHONPATH), or None."""
    root = tmp / "legacy"
    (root / "magrehab").mkdir(parents=True)
    try:
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", LEGACY_COMMIT, "contracts", "viz", "nodes"],
                                 capture_output=True, check=True, timeout=60).stdout
        subprocess.run(["tar", "-x", "-C", str(root / "magrehab")], input=archive, check=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return None
    return root


def grpc_server(tmp: Path) -> tuple[subprocess.Popen, str]:
    """A Rerun gRPC server without a viewer: what the live stream is sent to."""
    from magrehab.viz.viewer import grpc_url, reachable, viewer_binary

    (port,) = free_tcp_ports(1)
    proc = subprocess.Popen([str(viewer_binary()), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port),
                             "--server-memory-limit", "256MiB"], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    url = grpc_url("127.0.0.1", port)
    deadline = time.monotonic() + 20
    while not reachable(url) and time.monotonic() < deadline:
        time.sleep(0.05)
    return proc, url


def node_cpu(rate_hz: int, tmp: Path, viewer_url: str, legacy: Path | None = None) -> dict[str, float]:
    name = "legacy" if legacy else "new"
    session = f"bench-viz-{name}-{rate_hz}"
    keys = SessionKeys(session)
    p_viz, p_me = free_tcp_ports(2)
    record = tmp / f"bench-{name}-{rate_hz}-{time.monotonic_ns()}.rrd"
    env = dict(os.environ)
    if legacy is not None:
        env["PYTHONPATH"] = str(legacy)
    viz = subprocess.Popen([sys.executable, "-m", "magrehab.nodes.viz", "--session", session,
                            f"--listen=tcp/127.0.0.1:{p_viz}", f"--connect=tcp/127.0.0.1:{p_me}",
                            f"--record={record}", f"--viewer=connect={viewer_url}"],
                           cwd=tmp, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    me = Node(BusConfig(listen=(f"tcp/127.0.0.1:{p_me}",), connect=(f"tcp/127.0.0.1:{p_viz}",)), keys, "bench")
    alive: set[str] = set()
    period_us = round(1e6 / rate_hz)
    try:
        me.open()
        me.watch_liveliness(lambda n, up: alive.add(n) if up else alive.discard(n))
        deadline = time.monotonic() + 30
        while "viz" not in alive and time.monotonic() < deadline:
            me.poll(0.05)
        i = 0
        t0 = time.monotonic()
        cpu0 = wall0 = size0 = None
        while True:
            now = time.monotonic() - t0
            if cpu0 is None and now >= WARMUP_S:
                cpu0, wall0, size0 = _cpu_s(viz.pid), time.monotonic(), _size(record)
            if now >= WARMUP_S + RUN_S:
                break
            due = int(now * rate_hz)
            while i < due:
                for key, msg in zip((keys.sample, keys.estimate, keys.setpoint, keys.command, keys.truth),
                                    messages(i, period_us), strict=True):
                    me.publish(key, msg)
                i += 1
            time.sleep(0.001)
        cpu = _cpu_s(viz.pid) - cpu0
        wall = time.monotonic() - wall0
        size = _size(record) - size0
        time.sleep(0.5)  # the last messages reach the node before it stops
    finally:
        me.close()
        viz.send_signal(signal.SIGINT)
        try:
            viz.wait(20)
        except subprocess.TimeoutExpired:
            viz.kill()
            viz.wait()
    prefix = "legacy_" if legacy else ""
    out = {f"{prefix}viz_node_cpu_fraction_{rate_hz}hz": round(cpu / wall, 4),
           f"{prefix}recording_bytes_per_s_{rate_hz}hz": round(size / wall)}
    if legacy is None:
        from magrehab.viz.recordings import read_recording

        recorded = len(read_recording(record, kinds=("sample",)).samples.get("seq", ()))
        out[f"samples_published_{rate_hz}hz"] = i
        out[f"samples_recorded_{rate_hz}hz"] = recorded
    return out


def logging_cost(tmp: Path) -> dict[str, float]:
    import rerun as rr
    from magrehab.contracts.config import load_platform
    from magrehab.viz.logger import RerunLogger, _arrow, file_sink, open_stream
    from magrehab.viz.mapping import DisplayLimits, VizMapper, rail_geometry

    params = load_platform()
    rail = rail_geometry(params)
    mapper = VizMapper(DisplayLimits(0.0035, 0.002, 13.8, 9.7), rail)
    logger = RerunLogger(rail)
    logger.attach("file", open_stream("bench-ours", file_sink(tmp / "ours.rrd")), "{}", "bench")
    msgs = [messages(i, 1000) for i in range(N_INPROC)]
    t0 = time.perf_counter()
    rows = 0
    for i, (s, e, sp, c, tr) in enumerate(msgs):
        mapper.on_sample(s)
        mapper.on_estimate(e)
        mapper.on_setpoint(sp)
        mapper.on_command(c)
        mapper.on_truth(tr)
        if (i + 1) % BATCH == 0:
            b = mapper.take()
            rows += b.rows
            logger.write(b)
    logger.flush("file", 30)
    ours_s = time.perf_counter() - t0

    # Rerun's own batched path: the same entities, values already in numpy columns, one send per entity+batch.
    b = VizMapper(DisplayLimits(0.0035, 0.002, 13.8, 9.7), rail)
    for s, e, sp, c, tr in msgs[:BATCH]:
        b.on_sample(s)
        b.on_estimate(e)
        b.on_setpoint(sp)
        b.on_command(c)
        b.on_truth(tr)
    template = b.take()
    rec = open_stream("bench-raw", file_sink(tmp / "raw.rrd"))
    seq = np.arange(BATCH, dtype=np.int64)
    prebuilt = []
    for entity, col in list(template.raw.items()) + list(template.scalars.items()):
        cols = (rr.AnyValues.columns(**{k: _arrow(v) for k, v in col.values.items()}) if entity.startswith("/raw/")
                else rr.Scalars.columns(scalars=col.values["value"]))
        prebuilt.append((entity, cols, len(col.seq)))
    t0 = time.perf_counter()
    for k in range(N_INPROC // BATCH):
        base = k * BATCH
        for entity, cols, n in prebuilt:
            idx = [rr.TimeColumn("sample", sequence=seq[:n] + base),
                   rr.TimeColumn("device_time", duration=((seq[:n] + base) * 1_000_000).astype("timedelta64[ns]"))]
            rr.send_columns(entity, indexes=idx, columns=cols, recording=rec)
    rec.flush(timeout_sec=30)
    raw_s = time.perf_counter() - t0

    # rr.log per value (what a naive logger would do), on a slice.
    rec2 = open_stream("bench-log", file_sink(tmp / "log.rrd"))
    n_log = 2000
    t0 = time.perf_counter()
    for i in range(n_log):
        rec2.set_time("sample", sequence=i)
        rec2.log("/position/x1/encoder", rr.Scalars(0.3 + i * 1e-6))
    rec2.flush(timeout_sec=30)
    log_s = time.perf_counter() - t0

    per_sample_ours = ours_s / N_INPROC * 1e6
    per_sample_raw = raw_s / N_INPROC * 1e6
    return {"logged_rows_per_sample": round(rows / N_INPROC, 1),
            "ours_us_per_sample": round(per_sample_ours, 2),
            "send_columns_prebuilt_us_per_sample": round(per_sample_raw, 2),
            "ratio_ours_to_send_columns": round(per_sample_ours / per_sample_raw, 2),
            "rr_log_us_per_row": round(log_s / n_log * 1e6, 2),
            "ours_us_per_row": round(ours_s / rows * 1e6, 3)}


def bus_floor_node(argv: list[str]) -> None:
    """``--bus-floor-node SESSION LISTEN CONNECT``: a node named ``viz`` subscribed to what the viz node
    subscribes to, doing nothing with it: the bus's own cost of delivering the messages (the floor)."""
    from magrehab.contracts import messages as m

    session, listen, connect = argv
    keys = SessionKeys(session)
    node = Node(BusConfig(listen=(listen,), connect=(connect,)), keys, "viz")
    node.install_signal_handlers()
    node.open()
    for key, type_ in ((keys.sample, m.Sample), (keys.estimate, m.Estimate), (keys.setpoint, m.Setpoint),
                       (keys.command, m.Command), (keys.truth, m.Truth), (keys.events, m.Event)):
        node.subscribe(key, type_, lambda _msg, _payload: None, bundled=True, deferred=key != keys.events,
                       with_payload=True)
    node.every(0.5, lambda: None)  # the viz node's wake-ups (viewer sends, file writes)
    node.run()
    node.close()


def floor_cpu(rate_hz: int, tmp: Path) -> dict[str, float]:
    """``node_cpu`` of the bus-floor node instead of the viz node."""
    orig = subprocess.Popen

    def popen(args: list[str], **kw: object) -> subprocess.Popen:
        if args[1:3] == ["-m", "magrehab.nodes.viz"]:
            opt = {a.split("=", 1)[0]: a.split("=", 1)[1] for a in args if a.startswith("--") and "=" in a}
            args = [args[0], str(Path(__file__).resolve()), "--bus-floor-node", args[4], opt["--listen"],
                    opt["--connect"]]
        return orig(args, **kw)

    subprocess.Popen = popen  # type: ignore[misc]
    try:
        out = node_cpu(rate_hz, tmp, "", legacy=tmp)  # legacy=…: no read-back of a recording that is not written
    finally:
        subprocess.Popen = orig  # type: ignore[misc]
    return {f"bus_floor_cpu_fraction_{rate_hz}hz": out[f"legacy_viz_node_cpu_fraction_{rate_hz}hz"]}


def main() -> None:
    if sys.argv[1:2] == ["--bus-floor-node"]:
        bus_floor_node(sys.argv[2:])
        return
    result: dict[str, object] = {"bench": "viz"}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        result.update(logging_cost(tmp))
        legacy = legacy_tree(tmp)
        server, url = grpc_server(tmp)
        try:
            for rate in (200, 1000):
                result.update(node_cpu(rate, tmp, url))
                result.update(floor_cpu(rate, tmp))
                if legacy is not None:
                    result.update(node_cpu(rate, tmp, url, legacy))
                    result[f"ratio_cpu_new_to_legacy_{rate}hz"] = round(
                        result[f"viz_node_cpu_fraction_{rate}hz"] / result[f"legacy_viz_node_cpu_fraction_{rate}hz"], 3)
        finally:
            server.terminate()
            server.wait(10)
        if legacy is None:
            result["note"] = f"legacy path not measured: git archive {LEGACY_COMMIT} failed"
        result["every_sample_recorded"] = all(result[f"samples_recorded_{r}hz"] == result[f"samples_published_{r}hz"]
                                              for r in (200, 1000))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
