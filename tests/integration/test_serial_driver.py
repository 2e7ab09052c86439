"""The serial driver end to end: a real `magrehab sim` behind a real pty, the real driver process, real Zenoh.

The test process plays the supervisor (a Node named ``supervisor`` publishing commands at 50 Hz) and an
observer (``probe``). Stop latencies are measured in device time, from the samples. Port loss and reconnect
use a pty the test owns behind a symlink that is re-pointed to a new pty, as udev names real devices.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
import tty
from collections.abc import Callable
from pathlib import Path

import pytest
from magrehab.contracts import messages as bus
from magrehab.contracts.bus import BusConfig, Node, free_tcp_ports
from magrehab.contracts.keys import SessionKeys
from magrehab.drivers import protocol as proto
from support import PYTHON, ROOT, wait_for

pytestmark = pytest.mark.integration


MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"
COMMAND_PERIOD_S = 0.02
HOST_STALL_S = 0.15
"""One freeze of a process on this VM (up to ~130 ms seen): slack for bounds in device time."""
STALE_S = 0.100
STOP_MARGIN_S = 0.05
"""Tick (10 ms), bus latency and the probe's view of device time lagging the device's."""
START_TIMEOUT_S = 15.0
SPEED_MPS = 0.03


def start_driver(session: str, port: str, ports: dict[str, int], *extra: str) -> subprocess.Popen:
    cfg = BusConfig.loopback_mesh(ports, "driver")
    proc = subprocess.Popen([str(PYTHON), "-m", "magrehab.nodes.driver", "--session", session, "--port", port,
                             "--listen", cfg.listen[0], "--connect", ",".join(cfg.connect), *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    assert line.startswith("magrehab-driver: ready"), (line, proc.stderr.read() if proc.poll() is not None else "")
    return proc


def stop_process(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait(5)


class Probe:
    """An observer node collecting everything the driver publishes, on a background handler thread."""

    def __init__(self, ports: dict[str, int], keys: SessionKeys) -> None:
        self.node = Node(BusConfig.loopback_mesh(ports, "probe"), keys, "probe").open()
        self.samples: list[bus.Sample] = []
        self.events: list[bus.Event] = []
        self.device_events: list[bus.DeviceEvent] = []
        self.status: list[bus.LinkStatus] = []
        self.node.subscribe(keys.sample, bus.Sample, self.samples.append)
        self.node.subscribe(keys.events, bus.Event, self.events.append)
        self.node.subscribe(keys.device_event, bus.DeviceEvent, self.device_events.append)
        self.node.subscribe(keys.link_status, bus.LinkStatus, self.status.append)
        self._thread = threading.Thread(target=self.node.run, daemon=True)
        self._thread.start()

    def event(self, kind: str, after: int = 0) -> bus.Event | None:
        return next((e for e in self.events[after:] if e.kind == kind), None)

    def close(self) -> None:
        self.node.stop()
        self._thread.join(5)
        self.node.close()


class Supervisor:
    """A stand-in supervisor: a Node named ``supervisor`` sending ``velocity()`` at 50 Hz from a thread."""

    def __init__(self, ports: dict[str, int], keys: SessionKeys, probe: Probe) -> None:
        self.keys, self.probe = keys, probe
        self.node = Node(BusConfig.loopback_mesh(ports, "supervisor"), keys, "supervisor").open()
        self.node.publisher(keys.command, bus.Command)
        self.seq = 0
        self.velocity: Callable[[], float] | None = None
        self.last_sent_device_us: int | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def send(self, velocity_mps: float, enable: bool = True) -> None:
        self.seq += 1
        last = self.probe.samples[-1] if self.probe.samples else None
        self.node.publish(self.keys.command, bus.Command(
            seq=self.seq, source_seq=last.seq if last else 0, device_time_us=last.device_time_us if last else 0,
            velocity_mps=velocity_mps, enable=enable))
        self.last_sent_device_us = last.device_time_us if last else None

    def _loop(self) -> None:
        nxt = time.monotonic()
        while not self._stop.is_set():
            fn = self.velocity
            if fn is not None:
                self.send(fn())
            nxt += COMMAND_PERIOD_S
            self._stop.wait(max(0.0, nxt - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.node.close()


def first_disabled_after(samples: list[bus.Sample], t_us: int) -> bus.Sample | None:
    return next((s for s in samples if s.device_time_us > t_us and not s.flags & proto.FLAG_MOTOR_ENABLED), None)


@pytest.fixture(scope="module")
def rig():
    session = f"drv{os.getpid()}"
    keys = SessionKeys(session)
    ports = dict(zip(("driver", "probe", "supervisor"), free_tcp_ports(3), strict=True))
    sim = subprocess.Popen([str(MAGREHAB), "sim", "--rate", "1000"], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    device = sim.stdout.readline().split("device ", 1)[1].strip()
    driver = start_driver(session, device, ports)
    probe = Probe(ports, keys)
    sup = Supervisor(ports, keys, probe)
    wait_for(lambda: probe.event("supervisor_alive") and probe.samples, START_TIMEOUT_S, "driver up")
    state = {"keys": keys, "ports": ports, "sim": sim, "driver": driver, "probe": probe, "sup": sup}
    yield state
    state["sup"].close()
    probe.close()
    assert stop_process(driver) == 0
    stop_process(sim)


def test_samples_at_1khz_without_gaps_motion_and_stale_stop(rig) -> None:
    probe, sup = rig["probe"], rig["sup"]
    i0 = len(probe.samples)
    time.sleep(1.0)
    x_start = probe.samples[-1].x1_m
    sup.velocity = lambda: SPEED_MPS
    time.sleep(2.0)
    x_high = probe.samples[-1].x1_m
    sup.velocity = lambda: -SPEED_MPS
    time.sleep(2.0)
    sup.velocity = None
    time.sleep(0.05)  # let the sending thread finish its last command
    t_last_us = sup.last_sent_device_us
    time.sleep(5.0)
    window = probe.samples[i0:]
    seqs = [s.seq for s in window]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "sequence gap on the bus"
    span_s = (window[-1].device_time_us - window[0].device_time_us) / 1e6
    assert span_s > 9.5 and len(window) / span_s == pytest.approx(1000, rel=0.01)
    assert x_high - x_start > 0.8 * SPEED_MPS * 2.0, (x_start, x_high)  # the driver forwarded the commands
    stopped = first_disabled_after(window, t_last_us)
    assert stopped is not None
    delay_s = (stopped.device_time_us - t_last_us) / 1e6
    # The driver counts staleness in awake time, device time runs on through a host stall of the driver
    # (docs/performance.md "Host stalls"; 160 ms seen once in CI): one stall of slack above.
    assert STALE_S - 0.03 < delay_s < STALE_S + STOP_MARGIN_S + HOST_STALL_S, delay_s
    settle = [s.encoder_counts for s in window if stopped.device_time_us + 100_000 < s.device_time_us
              < stopped.device_time_us + 300_000]
    assert max(settle) - min(settle) <= 1, "motor still moving after the stop"
    assert not any(s.flags & proto.FLAG_TIMEOUT_STOP for s in window), "the firmware had to time out"
    assert probe.event("stale_stop") is not None
    st = wait_for(lambda: [s for s in probe.status if s.connected and s.rate_hz > 0], 3, "status")[-1]
    assert st.seq_gaps == 0 and st.rate_hz == pytest.approx(1000, rel=0.01) and st.stale_stops >= 1


def test_garbage_and_out_of_limit_commands_rejected_and_stopped(rig) -> None:
    probe, sup, keys = rig["probe"], rig["sup"], rig["keys"]
    ev0 = len(probe.events)
    rejected0 = probe.status[-1].commands_rejected
    direction = 1.0 if probe.samples[-1].x1_m < 0.35 else -1.0
    sup.velocity = lambda: direction * 0.02
    wait_for(lambda: probe.samples[-1].flags & proto.FLAG_MOTOR_ENABLED, 2, "motor enabled")
    sup.velocity = None
    time.sleep(0.03)
    for payload in (b"\x00garbage", b"", bus.encode(bus.Event(device_time_us=0, wall_ns=0, source="x", kind="k",
                                                             level="info", text=""))):
        sup.node.publish_raw(keys.command, payload)
    sup.send(10.0)  # over speed
    t_bad_us = sup.last_sent_device_us
    sup.send(float("nan"))
    wait_for(lambda: probe.event("command_rejected", ev0), 2, "command_rejected event")
    stopped = wait_for(lambda: first_disabled_after(probe.samples, t_bad_us), 2, "stop after a bad command")
    # The rejection stopped it, not staleness: no stale stop before the stopped sample arrived. By device time,
    # within STALE_S / 2 of the bad command — plus a host stall (this VM freezes processes for up to ~130 ms,
    # docs/performance.md "Host stalls"; seen once in CI: 137 ms).
    stale = probe.event("stale_stop", ev0)
    assert stale is None or stale.wall_ns > stopped.host_rx_ns, stale
    assert (stopped.device_time_us - t_bad_us) / 1e6 < STALE_S / 2 + HOST_STALL_S
    st = wait_for(lambda: [s for s in probe.status if s.commands_rejected >= rejected0 + 5], 3, "counted")[-1]
    assert st.connected
    # The supervisor's next valid command is accepted again (rejected ones never advance the seq).
    sup.velocity = lambda: direction * 0.02
    t0 = probe.samples[-1].device_time_us
    wait_for(lambda: any(s.device_time_us > t0 and s.flags & proto.FLAG_MOTOR_ENABLED for s in probe.samples[-200:]),
             2, "motor enabled again")
    sup.velocity = None
    time.sleep(0.3)


def test_supervisor_token_gone_stops_at_once(rig) -> None:
    probe, sup, keys, ports = rig["probe"], rig["sup"], rig["keys"], rig["ports"]
    ev0 = len(probe.events)
    direction = 1.0 if probe.samples[-1].x1_m < 0.35 else -1.0
    sup.velocity = lambda: direction * 0.02
    wait_for(lambda: probe.samples[-1].flags & proto.FLAG_MOTOR_ENABLED, 2, "motor enabled")
    time.sleep(0.2)
    t_close_us = probe.samples[-1].device_time_us
    sup.close()  # the token vanishes at once (undeclared); the last command was < 20 ms ago
    ev = wait_for(lambda: probe.event("supervisor_lost", ev0), 2, "supervisor_lost")
    assert "stopped" in ev.text
    stopped = wait_for(lambda: first_disabled_after(probe.samples, t_close_us), 2, "stop")
    # The token's loss stopped it, not staleness: no stale stop before the stopped sample arrived (told by the
    # driver's event, not by timing alone: a host stall of the driver once made the stop 141 ms late in CI).
    stale = probe.event("stale_stop", ev0)
    assert stale is None or stale.wall_ns > stopped.host_rx_ns, stale
    assert (stopped.device_time_us - t_close_us) / 1e6 < STALE_S - 0.02 + HOST_STALL_S
    rig["sup"] = Supervisor(ports, keys, probe)  # back for the fixture's teardown
    wait_for(lambda: probe.event("supervisor_alive", ev0), 5, "supervisor back")


def test_sim_killed_is_a_link_fault(rig) -> None:
    probe = rig["probe"]
    ev0 = len(probe.events)
    rig["sim"].kill()
    rig["sim"].wait(5)
    ev = wait_for(lambda: probe.event("link_fault", ev0), 3, "link_fault")
    assert ev.level == "error"
    wait_for(lambda: not probe.status[-1].connected, 3, "LinkStatus connected=False")
    assert rig["driver"].poll() is None  # still running, retrying with backoff


# ---- reconnect through a symlink re-pointed at a new pty --------------------------------------------------

class FakeDevice:
    """A pty pair the test owns: frames written to the master reach the driver on the slave."""

    def __init__(self) -> None:
        self.master, self._slave = os.openpty()
        tty.setraw(self.master)
        tty.setraw(self._slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)
        self.decoder = proto.FrameDecoder()

    def send(self, *msgs: proto.Message) -> None:
        os.write(self.master, b"".join(proto.encode(m) for m in msgs))

    def received(self) -> list[proto.Message]:
        out: list[proto.Message] = []
        with contextlib.suppress(BlockingIOError, OSError):
            while True:
                data = os.read(self.master, 4096)
                if not data:
                    break
                out.extend(self.decoder.feed(data))
        return out

    def unplug(self) -> None:
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


def point(link: Path, target: str) -> None:
    tmp = link.with_suffix(".new")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    tmp.symlink_to(target)
    os.replace(tmp, link)


def sample(seq: int) -> proto.Sample:
    return proto.Sample(seq * 1000, seq, 9545, 385, 0, 0, 0, 0.0, proto.FLAG_SIMULATED, 0)


def test_bad_arguments_are_one_line_exit_2() -> None:
    for args in (["--port", "loop://"], ["--session", "a/b", "--port", "loop://"],
                 ["--session", "s", "--port", "nope://x"], ["--session", "s", "--port", "loop://", "--listen", "x"]):
        r = subprocess.run([str(PYTHON), "-m", "magrehab.nodes.driver", *args], cwd=ROOT, capture_output=True,
                           text=True, timeout=30)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, (args, r.stderr)


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-v"]))
