"""Fault injection on real multi-process sessions: ``magrehab session start --sim`` in a subprocess, faults from
``magrehab inject`` / ``magrehab session ...`` (and SIGSTOP / a rogue publisher from the test), observed by a test
bus node that joins through the run dir's endpoints.json.

Deadlines are measured twice: in device time (the sample stream: from the last sample received before the fault to
the first sample showing the motor disabled) and in wall time (``Sample.host_rx_ns`` against the fault's wall
clock). The deadlines asserted are the safety behaviour itself (DESIGN §3.3): supervisor ≤ 200 ms, driver ≤ 150 ms,
firmware ≤ its 250 ms command timeout + 50 ms.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import signal
import subprocess
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import pytest
from magrehab.contracts.bus import BusConfig, Node
from magrehab.contracts.keys import SessionKeys
from magrehab.contracts.messages import Command, Estimate, Event, LinkStatus, Sample, SupervisorState, Truth
from magrehab.contracts.session_credentials import join_auth
from magrehab.drivers.protocol import FLAG_MOTOR_ENABLED
from support.session_harness import STALL_FAULTS, LaunchLine, slow_strokes

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"
SUPERVISOR_DEADLINE_S = 0.200
DRIVER_DEADLINE_S = 0.150
FIRMWARE_DEADLINE_S = 0.250 + 0.050
MOVING_MPS = 0.010
BRAKING_FRACTION = 0.8
FIRMWARE_SLEW_MPS2 = 1.0  # config/platform.toml firmware max_accel_mps2
STILL_MPS = 1e-3
SPEED_WINDOW = 10  # samples a speed is measured over (9 intervals)
START_TIMEOUT_S = 40.0
PROTOCOL = slow_strokes(10)


def _speed_mps(samples: list) -> float:
    """x1's mean speed from the first to the last of ``samples``, in device time."""
    a, b = samples[0], samples[-1]
    return (b.x1_m - a.x1_m) / ((b.device_time_us - a.device_time_us) * 1e-6)


class LiveSession:
    """One launched session plus an observer node recording everything relevant (wall receive times too)."""

    def __init__(self, tmp: Path, extra_args: tuple[str, ...] = ("--isolate",)) -> None:
        self.composed = "--isolate" not in extra_args
        self.name = f"fi-{uuid.uuid4().hex[:8]}"
        self.run_dir = tmp / self.name
        proto = tmp / "long-strokes.toml"
        proto.write_text(PROTOCOL)
        self.proc = subprocess.Popen(
            [str(MAGREHAB), "session", "start", "--sim", "--no-status", "--session", self.name, "--run-dir",
             str(self.run_dir), "--protocol", str(proto), "--duration", "120", "--viewer", "none",
             "--record", str(self.run_dir / "session.rrd"), *extra_args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        first = self.proc.stdout.readline()
        assert " endpoints " in first, first + self.proc.stderr.read()
        self.out: list[str] = [first]
        self.err: list[str] = []
        for stream, into in ((self.proc.stdout, self.out), (self.proc.stderr, self.err)):
            threading.Thread(target=lambda s=stream, i=into: [i.append(x.rstrip("\n")) for x in s], daemon=True).start()
        self.endpoints = self.run_dir / "endpoints.json"
        info = json.loads(self.endpoints.read_text())
        self.keys = SessionKeys(self.name)
        self.node = Node(BusConfig.joiner(tuple(info["endpoints"].values()),
                                          auth=join_auth(self.run_dir, self.keys)),
                         self.keys, "observer").open()
        self.samples: list[Sample] = []
        self.truth: list[Truth] = []
        self.states: list[tuple[int, SupervisorState]] = []
        self.events: list[Event] = []
        self.estimates: list[Estimate] = []
        self.link: list[LinkStatus] = []
        k = self.keys
        self.node.subscribe(k.sample, Sample, self.samples.append)
        self.node.subscribe(k.truth, Truth, self.truth.append)
        self.node.subscribe(k.supervisor_state, SupervisorState, lambda m: self.states.append((time.time_ns(), m)))
        self.node.subscribe(k.events, Event, lambda e: self.events.append(e) if e.kind != "node_status" else None)
        self.node.subscribe(k.estimate, Estimate, self.estimates.append)
        self.node.subscribe(k.link_status, LinkStatus, self.link.append)
        self._stop = threading.Event()
        self._poller = threading.Thread(target=self._poll, daemon=True)
        self._poller.start()
        self.wait_for(lambda: any("all nodes up" in line for line in self.out), START_TIMEOUT_S, "nodes up")
        self.pids = json.loads((self.run_dir / "pids.json").read_text())

    def _poll(self) -> None:
        while not self._stop.is_set():
            self.node.poll(0.01)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for pid in self.pids.values():  # nothing of ours left behind (a SIGSTOPped node, a killed launcher)
            try:
                os.kill(pid, signal.SIGCONT)
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self._stop.set()
        self._poller.join(2)
        self.node.close()

    # -- helpers ---------------------------------------------------------------------------------------
    def log(self) -> list[str]:
        """The timeline's events (for failure messages)."""
        return [f"{e.source}:{e.kind}:{e.text}" for e in self.events]

    def wait_for(self, cond: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            assert self.proc.poll() is None, f"session ended while waiting for {what}: {self.out[-3:]} {self.err}"
            assert time.monotonic() < deadline, f"timed out waiting for {what}; events {self.log()[-12:]}"
            time.sleep(0.01)

    def speed_mps(self, window: int = SPEED_WINDOW) -> float:
        s = self.samples[-window:]
        return _speed_mps(s) if len(s) == window else 0.0

    def moving(self) -> bool:
        return abs(self.speed_mps()) > MOVING_MPS and bool(self.samples[-1].flags & FLAG_MOTOR_ENABLED) and \
            self.state() is not None and self.state().state == "running"

    def wait_moving(self, attempts: int = 3) -> None:
        """Wait for motion; a fault latched by a stall of this shared 2-core machine (not by the test) is reset."""
        for _ in range(attempts):
            deadline = time.monotonic() + 8.0
            while time.monotonic() < deadline and not self.moving():
                assert self.proc.poll() is None, f"session ended: {self.out[-3:]} {self.err}"
                time.sleep(0.01)
            if self.moving():
                return
            st = self.state()
            if st is not None and st.state == "fault":
                print(f"(pre-injection fault from a machine stall: {st.reason}; resetting)")
                self.cli("session", "reset", expect=None)
        raise AssertionError(f"the motor never moved; events {self.log()[-12:]}")

    def state(self) -> SupervisorState | None:
        return self.states[-1][1] if self.states else None

    def wait_state(self, state: str, timeout_s: float = 3.0) -> SupervisorState:
        self.wait_for(lambda: self.state() is not None and self.state().state == state, timeout_s, f"state {state}")
        return self.state()

    def cli(self, *args: str, expect: int | None = 0) -> str:
        r = self._run_cli(args)
        if r.returncode == 1 and "Timeout (0:00:" in r.stderr and " in join" in r.stderr:
            # Known, not fixed (issue note): about 1 CLI join in 20 hangs inside Zenoh's liveliness-token
            # declaration, before anything is published; the command then exits 1 after its 25 s deadline.
            # This test is about the session's answers, so such a command is run once more.
            r = self._run_cli(args)
        assert expect is None or r.returncode == expect, (args, r.returncode, r.stdout, r.stderr)
        return r.stdout

    def _run_cli(self, args: tuple[str, ...]) -> subprocess.CompletedProcess[str]:
        return subprocess.run([str(MAGREHAB), *args, "--endpoints", str(self.endpoints)], capture_output=True,
                              text=True, timeout=30)

    def kill(self, node: str, sig: int = signal.SIGKILL) -> int:
        """Announce (as ``inject kill`` does, so the launcher keeps the session), then signal; the wall ns."""
        pid = self.pids[node]
        self.node.publish(self.keys.events, Event(
            device_time_us=-1, wall_ns=time.time_ns(), source="test", kind="injection", level="warning",
            text=f"test {signal.Signals(sig).name} {node}", data={"kind": "kill", "node": node, "pid": pid}))
        time.sleep(0.25)
        self.wait_moving()
        t_ns = time.time_ns()
        os.kill(pid, sig)
        return t_ns

    def motor_off_after(self, t_ns: int, timeout_s: float = 2.0) -> tuple[float, float]:
        """(device s, wall s) from the fault at wall ``t_ns`` to the first sample with the motor disabled."""
        self.wait_for(lambda: any(s.host_rx_ns > t_ns and not s.flags & FLAG_MOTOR_ENABLED for s in self.samples),
                      timeout_s, "the motor disabled")
        before = [s for s in self.samples if s.host_rx_ns <= t_ns]
        off = next(s for s in self.samples if s.host_rx_ns > t_ns and not s.flags & FLAG_MOTOR_ENABLED)
        assert before and before[-1].flags & FLAG_MOTOR_ENABLED, f"the motor was not enabled at the fault: {self.log()}"
        return (off.device_time_us - before[-1].device_time_us) * 1e-6, (off.host_rx_ns - t_ns) * 1e-9

    def fault_reason(self, after_ns: int, timeout_s: float = 3.0) -> str:
        self.wait_for(lambda: any(t > after_ns and s.state == "fault" for t, s in self.states), timeout_s, "fault")
        return next(s.reason for t, s in self.states if t > after_ns and s.state == "fault")


@pytest.fixture
def live(tmp_path: Path):
    """The isolated deployment: one process per component (the node-kill tests need the processes)."""
    s = LiveSession(tmp_path)
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def live_any(tmp_path: Path, deployment: tuple[str, tuple[str, ...]]):
    """Either deployment."""
    s = LiveSession(tmp_path, deployment[1])
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def live_composed(tmp_path: Path):
    s = LiveSession(tmp_path, ())
    try:
        yield s
    finally:
        s.close()


def _killed_ns(stdout: str) -> int:
    m = re.search(r"wall_ns=(\d+)", stdout)
    assert m, stdout
    return int(m.group(1))


@pytest.mark.parametrize("node", ["estimator", "scheduler"])
def test_sigkill_of_a_node_stops_the_motor_and_latches_a_fault(live: LiveSession, node: str) -> None:
    live.wait_moving()
    t_ns = live.kill(node)
    device_s, wall_s = live.motor_off_after(t_ns)
    reason = live.fault_reason(t_ns)
    print(f"kill {node}: motor disabled after {device_s * 1000:.1f} ms device, {wall_s * 1000:.1f} ms wall; {reason}")
    assert device_s <= SUPERVISOR_DEADLINE_S and wall_s <= SUPERVISOR_DEADLINE_S
    assert reason.startswith(f"node_{node}:"), reason
    assert any(e.kind == "injection" and e.data.get("node") == node for e in live.events)
    assert live.proc.poll() is None  # an injected kill does not end the session


def test_sigstop_of_the_estimator_stops_the_motor_through_staleness(live: LiveSession) -> None:
    live.wait_moving()
    pid = live.pids["estimator"]
    t_ns = live.kill("estimator", signal.SIGSTOP)
    try:
        device_s, wall_s = live.motor_off_after(t_ns)
        reason = live.fault_reason(t_ns)
    finally:
        os.kill(pid, signal.SIGCONT)
    print(f"SIGSTOP estimator: motor disabled after {device_s * 1000:.1f} ms device, {wall_s * 1000:.1f} ms wall; "
          f"{reason}")
    assert device_s <= SUPERVISOR_DEADLINE_S and wall_s <= SUPERVISOR_DEADLINE_S
    assert reason.startswith("estimates_stale:"), reason


def test_sigkill_of_the_supervisor_the_driver_stops_the_motor(live: LiveSession) -> None:
    live.wait_moving()
    t_ns = live.kill("supervisor")
    device_s, wall_s = live.motor_off_after(t_ns)
    print(f"kill supervisor: motor disabled after {device_s * 1000:.1f} ms device, {wall_s * 1000:.1f} ms wall")
    assert device_s <= DRIVER_DEADLINE_S and wall_s <= DRIVER_DEADLINE_S
    live.wait_for(lambda: any(e.kind == "supervisor_lost" for e in live.events), 2.0, "supervisor_lost")


def test_a_restarted_supervisor_holds_the_motor_until_an_operator_reset(live: LiveSession) -> None:
    """DESIGN §3: faults latch until an operator resets. A supervisor started again mid-session (as a process
    manager would) must not resume the plan on its own: the driver's ``LinkStatus.supervisor_losses`` tells it
    it is not the first, and it latches ``supervisor_restarted``."""
    launch = LaunchLine.of(live.pids["supervisor"])
    t_ns = live.kill("supervisor")
    live.motor_off_after(t_ns)
    off_ns = next(s.host_rx_ns for s in live.samples if s.host_rx_ns > t_ns and not s.flags & FLAG_MOTOR_ENABLED)
    live.wait_for(lambda: any(e.kind == "supervisor_lost" for e in live.events), 2.0, "supervisor_lost")
    n_states, n_events = len(live.states), len(live.events)

    def joined() -> bool:
        return any(e.kind == "supervisor_alive" for e in live.events[n_events:])

    starts = 0

    def keep(p: subprocess.Popen) -> None:  # close() kills them
        nonlocal starts
        starts += 1
        live.pids[f"supervisor (restart {starts})"] = p.pid

    launch.start_until_joined(live.run_dir / "supervisor.log", joined, keep)
    live.wait_for(joined, 5.0, "the restarted supervisor's token")

    def latched() -> bool:
        return any("supervisor_restarted" in st.faults for _, st in live.states[n_states:])

    live.wait_for(latched, 5.0, "supervisor_restarted latched")
    before = list(itertools.takewhile(lambda ts: "supervisor_restarted" not in ts[1].faults, live.states[n_states:]))
    assert all(st.state == "idle" for _, st in before), [(st.state, st.reason) for _, st in before]
    st = next(st for _, st in live.states[n_states:] if "supervisor_restarted" in st.faults)
    assert st.state == "fault", st
    assert max(m.supervisor_losses for m in live.link) == 1
    time.sleep(1.5)  # held: the motor stayed off from the kill's stop to now
    assert not any(s.flags & FLAG_MOTOR_ENABLED for s in live.samples if s.host_rx_ns > off_ns), live.log()[-8:]
    assert live.state().state == "fault" and "supervisor_restarted" in live.state().faults, live.state()
    live.cli("session", "reset")
    live.wait_moving()


def test_sigkill_of_the_driver_the_firmware_stops_the_motor(live: LiveSession) -> None:
    live.wait_moving()
    t_ns = live.kill("driver")
    last = [s for s in live.samples if s.host_rx_ns <= t_ns][-1]
    ref_us = last.device_time_us
    # The device time at the kill: this test may receive samples late (its own stalls), but the driver ran on
    # until ``t_ns``, and a live session's device time runs with the wall clock. The firmware's last command
    # came at most then, so its stop is due by this + its timeout; and at least ``ref_us`` + the timeout.
    kill_us = ref_us + (t_ns - last.host_rx_ns) // 1000
    live.wait_for(lambda: bool(live.truth) and live.truth[-1].device_time_us > ref_us, 2.0, "truth after the kill")
    at_kill = [t for t in live.truth if t.device_time_us <= ref_us][-1]
    assert abs(at_kill.v1_mps) > MOVING_MPS, at_kill
    live.wait_for(lambda: any(t.device_time_us > ref_us and abs(t.v1_mps) < STILL_MPS for t in live.truth), 3.0,
                  "the simulated platform at rest")
    after = [t for t in live.truth if t.device_time_us > ref_us]
    # The firmware's stop is the set-point going to 0: braking starts (the drive then slews at its own limit).
    braking = next(t for t in after if abs(t.v1_mps) < BRAKING_FRACTION * abs(at_kill.v1_mps))
    still = next(t for t in after if abs(t.v1_mps) < STILL_MPS)
    stop_s, rest_s = ((t.device_time_us - kill_us) * 1e-6 for t in (braking, still))
    print(f"kill driver: firmware stop (braking) after {stop_s * 1000:.1f} ms device, at rest after "
          f"{rest_s * 1000:.1f} ms (truth; the test's last sample {(kill_us - ref_us) / 1000:.1f} ms before the kill)")
    # The firmware's timeout: no host layer was left to stop it.
    assert braking.device_time_us - ref_us >= 200_000 and stop_s <= FIRMWARE_DEADLINE_S
    assert rest_s <= stop_s + abs(at_kill.v1_mps) / FIRMWARE_SLEW_MPS2 + 0.030
    assert live.fault_reason(t_ns).startswith("node_driver:")


def test_sigkill_of_the_control_process_ends_the_session(live_composed: LiveSession) -> None:
    """Composed: the loop and its watchdog die together. The launcher ends the session (exit 1, naming the
    process) instead of running on without a control loop; the firmware's command timeout, which stops the motor
    below any host process, is measured by ``test_sigkill_of_the_driver_the_firmware_stops_the_motor``."""
    live = live_composed
    live.wait_moving()
    t0 = time.monotonic()
    os.kill(live.pids["control"], signal.SIGKILL)
    code = live.proc.wait(30)
    out = "\n".join(live.out + live.err)
    print(f"kill control: the launcher ended the session {time.monotonic() - t0:.2f} s later, exit {code}")
    assert code == 1, out[-2000:]
    assert "ended: node control died unexpectedly (exit code -9)" in out, out[-2000:]


def test_unplug_blocklaser_rogue_and_operator_actions_on_one_session(live_any: LiveSession) -> None:
    """Non-destructive faults in sequence on one session (each leaves it running again), in both deployments."""
    live = live_any
    _unplug_then_reset(live)
    _rogue_commands(live)
    _operator_actions(live)
    _block_laser(live)
    if not live.composed:  # composed: no scheduler process (killing the control process: the test above)
        _kill_through_the_cli(live)


def _kill_through_the_cli(live: LiveSession) -> None:
    """``magrehab inject kill``: announced on the timeline, the session stays up, the fault is latched."""
    t_ns = _killed_ns(live.cli("inject", "kill", "scheduler"))
    live.wait_for(lambda: any(t > t_ns and "node_scheduler" in st.faults for t, st in live.states), 3.0,
                  "node_scheduler fault")
    # Announced before the kill: the launcher takes the death as expected and says so. (This test's observer,
    # another ad-hoc joiner, hears the CLI's Event only once gossip has linked the two: not always in 0.2 s.)
    live.wait_for(lambda: any("scheduler killed by fault injection" in line for line in live.out), 3.0,
                  "the launcher's line for an expected kill")
    time.sleep(0.3)
    assert live.proc.poll() is None


def _unplug_then_reset(live: LiveSession) -> None:
    live.wait_moving()
    t_ns = time.time_ns()
    live.cli("inject", "unplug-serial", "--for", "1")
    reason = live.fault_reason(t_ns)
    # The driver sees a closed pty when a read fails or a write times out (100 ms): the supervisor's estimate
    # staleness (also 100 ms) may latch first. Either way the link fault must be among the active causes.
    live.wait_for(lambda: any(t > t_ns and "link" in st.faults for t, st in live.states), 3.0, "the link fault")
    live.wait_for(lambda: any(e.kind == "link_restored" for e in live.events), 5.0, "link_restored")
    live.wait_for(lambda: live.state() is not None and not ({"link", *STALL_FAULTS} & set(live.state().faults)),
                  3.0, "the causes cleared")
    out = live.cli("session", "reset")
    assert "→ running" in out, out
    live.wait_moving()
    print(f"unplug: {reason}; reset → running, moving at {live.speed_mps() * 1000:.1f} mm/s")


STALL_FAULT_TEXTS = tuple(f"{key}:" for key in STALL_FAULTS)
"""Transition texts of the faults a stall of this shared machine can latch (real, but not what a step of the
test injected)."""


def _only_stalls(transitions: list[Event]) -> bool:
    return bool(transitions) and all(e.text.startswith(STALL_FAULT_TEXTS) or e.data.get("trigger") == "reset"
                                     for e in transitions)


def _block_laser(live: LiveSession, attempts: int = 2) -> None:
    for _ in range(attempts):
        live.wait_moving()
        n_est, n_ev = len(live.estimates), len(live.events)
        live.cli("inject", "block-laser", "--for", "3")
        time.sleep(3.5)
        modes = {e.mode for e in live.estimates[n_est:]}
        transitions = [e for e in live.events[n_ev:] if e.kind == "transition"]
        assert "sensorless" in modes, modes
        if _only_stalls(transitions):
            print(f"(block-laser: a machine stall latched {transitions[0].text}; again)")
            live.cli("session", "reset", expect=None)
            continue
        assert not transitions, [(e.text, e.data) for e in transitions]  # no detachment, no false one, no fault
        assert live.state().state == "running"
        print(f"block-laser: modes {sorted(modes)}, no transition, still running")
        return
    raise AssertionError("block-laser: machine stalls on every attempt")


def _rogue_commands(live: LiveSession) -> None:
    live.wait_moving()
    live.wait_for(lambda: bool(live.link), 3.0, "a LinkStatus")
    before = live.link[-1].commands_rejected
    n_links, n_samples, n_ev = len(live.link), len(live.samples), len(live.events)
    info = json.loads(live.endpoints.read_text())
    # With the supervisor's own credentials (a stranger's commands never reach the driver: test_bus_security),
    # so what stops these is the driver's own checks.
    rogue = Node(BusConfig.joiner(tuple(info["endpoints"].values()),
                                  auth=join_auth(live.run_dir, live.keys, "supervisor")),
                 live.keys, "rogue").open()
    sent = 0
    try:
        seen: set[str] = set()
        rogue.watch_liveliness(lambda n, a: seen.add(n) if a else None)
        deadline = time.monotonic() + 5
        while "driver" not in seen and time.monotonic() < deadline:
            rogue.poll(0.02)
        rogue.poll(0.1)
        for i in range(20):
            rogue.publish_raw(live.keys.command, os.urandom(24))
            for cmd in (Command(seq=10**9 + i, source_seq=0, device_time_us=0, velocity_mps=1.0, enable=True),
                        Command(seq=10**9 + i, source_seq=0, device_time_us=0, velocity_mps=math.nan, enable=True),
                        Command(seq=1 + i, source_seq=0, device_time_us=0, velocity_mps=-0.04, enable=True)):
                rogue.publish(live.keys.command, cmd)
            sent += 4
            time.sleep(0.01)
        rogue.poll(0.2)
    finally:
        rogue.close()
    live.wait_for(lambda: len(live.link) >= n_links + 2, 4.0, "two more LinkStatus")
    rejected = live.link[-1].commands_rejected - before
    window = live.samples[n_samples:]
    fastest = max(abs(b.x1_m - a.x1_m) / ((b.device_time_us - a.device_time_us) * 1e-6)
                  for a, b in zip(window, window[10:], strict=False))
    print(f"rogue: {sent} sent, {rejected} rejected, fastest x1 {fastest * 1000:.1f} mm/s")
    # Isolated: the driver's checks reject them. Composed: the loop takes no command from the bus at all.
    assert rejected == 0 if live.composed else rejected >= sent
    assert fastest < 0.05 * 1.05  # never faster than the speed limit: the 1 m/s commands did not drive it
    transitions = [e for e in live.events[n_ev:] if e.kind == "transition"]
    if _only_stalls(transitions):
        print(f"(rogue: a machine stall latched {transitions[0].text}; resetting)")
        live.cli("session", "reset", expect=None)
    else:
        assert not transitions, [e.text for e in transitions]  # the supervisor never lost control
    live.wait_moving()


def _operator_actions(live: LiveSession) -> None:
    live.wait_for(lambda: abs(live.speed_mps()) > 0.02, 20.0, "the motor at speed")
    v0 = abs(live.speed_mps())
    n_ev = len(live.events)
    assert "→ paused" in live.cli("session", "pause")
    pause = next(e for e in live.events[n_ev:] if e.kind == "transition" and e.data.get("trigger") == "pause")
    live.wait_for(lambda: abs(live.speed_mps()) < STILL_MPS and live.samples[-1].device_time_us >
                  pause.device_time_us + 200_000, 3.0, "rest after pause")
    ramp = [s for s in live.samples if s.device_time_us >= pause.device_time_us]
    # The same window as the wait's: a wider one can stay above the threshold while the armrest slows down.
    first_still = next(i for i in range(SPEED_WINDOW - 1, len(ramp))
                       if abs(_speed_mps(ramp[i - SPEED_WINDOW + 1:i + 1])) < STILL_MPS)
    ramp_s = (ramp[first_still].device_time_us - ramp[0].device_time_us) * 1e-6
    disabled = sum(1 for s in ramp[:first_still] if not s.flags & FLAG_MOTOR_ENABLED)
    print(f"pause: from {v0 * 1000:.1f} mm/s to rest in {ramp_s * 1000:.0f} ms device "
          f"({disabled} samples with the motor disabled during the ramp)")
    # Ramped at the 0.2 m/s² limit, not dropped (an emergency stop brakes at the drive's 1 m/s² in ~30 ms).
    assert ramp_s >= 0.5 * v0 / 0.2
    assert live.state().state == "paused"
    assert "→ running" in live.cli("session", "resume")
    live.wait_moving()
    t_ns = time.time_ns()
    assert "→ estop" in live.cli("session", "stop")
    device_s, wall_s = live.motor_off_after(t_ns)
    print(f"stop: motor disabled after {device_s * 1000:.1f} ms device (CLI start-up included), {wall_s:.2f} s wall")
    assert live.state().state == "estop"
    assert "→ paused" in live.cli("session", "reset")
    assert live.cli("session", "status").splitlines()[1].split()[1] == "paused"
    assert "refused" in live.cli("session", "reset", expect=1)  # nothing to reset in paused
    assert "→ running" in live.cli("session", "resume")  # the steps after this one start from motion


def test_injection_refused_on_real_hardware_unless_allowed(tmp_path: Path) -> None:
    run = tmp_path / "hw"
    run.mkdir()
    (run / "endpoints.json").write_text(json.dumps({"session": "hw", "endpoints": {"cli": "tcp/127.0.0.1:9"}}))
    (run / "session.json").write_text(json.dumps({"session": "hw", "mode": "hardware",
                                                  "allow_fault_injection": False, "launcher_pid": os.getpid()}))
    r = subprocess.run([str(MAGREHAB), "inject", "block-laser", "--endpoints", str(run / "endpoints.json")],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "real hardware" in r.stderr
    (run / "session.json").write_text(json.dumps({"session": "hw", "mode": "hardware",
                                                  "allow_fault_injection": True, "launcher_pid": os.getpid()}))
    r = subprocess.run([str(MAGREHAB), "inject", "spasm", "--force", "20", "--endpoints",
                        str(run / "endpoints.json")], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "only on the simulated platform" in r.stderr


def test_bad_flags_are_one_line_and_exit_2() -> None:
    for args in (["inject", "spasm"], ["inject", "kill"], ["session", "pause", "--bogus"],
                 ["inject", "block-laser", "--for", "-1"]):
        r = subprocess.run([str(MAGREHAB), *args], capture_output=True, text=True, timeout=30)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)
