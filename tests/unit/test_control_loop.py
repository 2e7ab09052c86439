"""The control process's pieces without a bus or a port: the publisher queue, the loop watchdog and the fault it
latches, the launcher's end verdict. (The loop over a real port and bus runs in the integration tests:
tests/integration/test_session.py and others.)"""

from __future__ import annotations

import math
import os
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
from magrehab.app.session import SessionLauncher, SessionOptions
from magrehab.contracts import messages as bus
from magrehab.contracts.keys import SessionKeys
from magrehab.contracts.messages import SupervisorState
from magrehab.contracts.paths import DEFAULT_PROTOCOL
from magrehab.drivers import protocol as proto
from magrehab.drivers.driver_core import DriverCore, DriverLimits
from magrehab.estimation.estimator import DualEstimator
from magrehab.nodes.control_loop import ControlLoop
from magrehab.nodes.loop_outbox import Outbox
from magrehab.nodes.loop_watchdog import (
    CLOCK_TICKS_PER_S,
    LoopWatchdog,
    ThreadSched,
    cpu_steal_ticks,
    process_thread_ids,
    stall_threads,
    stolen_from,
    waiting_for_a_cpu,
)
from magrehab.scheduler.protocol_file import load_protocol
from magrehab.scheduler.trajectory import TrajectoryScheduler
from magrehab.supervisor.supervisor_core import LOOP_DEADLINE, SupervisorCore
from magrehab.supervisor.watchdog import SafetyLimits


class _Publisher:
    """Stands in for the bus Node: records what the side thread publishes; can be held up."""

    def __init__(self) -> None:
        self.published: list[tuple[str, object]] = []
        self.gate = threading.Event()
        self.gate.set()

    def publish(self, key: str, msg: object) -> None:
        self.gate.wait()
        self.published.append((key, msg))


def _wait(cond, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline
        time.sleep(0.005)


def test_outbox_publishes_in_order_from_its_own_thread() -> None:
    pub = _Publisher()
    box = Outbox(pub, maxlen=8)  # type: ignore[arg-type]
    box.start()
    for i in range(5):
        box.put("k", i)
    box.wake()
    _wait(lambda: len(pub.published) == 5)
    box.close()
    assert [m for _, m in pub.published] == [0, 1, 2, 3, 4]
    assert box.dropped == 0


def _blocked_reading(box: Outbox) -> bool:
    """The publisher thread is asleep in its pipe's read (Linux: the read system call, number 0 on x86-64 and
    63 on arm64)."""
    try:
        return Path(f"/proc/self/task/{box.native_id}/syscall").read_text().split()[0] in ("0", "63")
    except (OSError, IndexError):
        return False


def test_the_loop_wakes_the_publisher_at_most_once_a_period_and_it_then_puts_every_message_queued() -> None:
    """Cycles that end within ``period_s`` of the publisher's last wake-up make no system call: their messages go
    out, each on its own, at the first cycle end after the period (a fake clock: no timing here)."""
    pub = _Publisher()
    now = [100.0]
    box = Outbox(pub, maxlen=64, period_s=0.02, clock=lambda: now[0])  # type: ignore[arg-type]
    box.start()
    _wait(lambda: _blocked_reading(box))
    box.put("k", 0)
    box.wake()  # the first: at once
    _wait(lambda: len(pub.published) == 1 and _blocked_reading(box))  # asleep on its pipe: only a wake-up wakes it
    for i in range(1, 4):  # three more cycles within the period
        box.put("k", i)
        now[0] += 0.005
        box.wake()
    assert box.wakeups == 1 and len(pub.published) == 1 and len(box.items) == 3
    now[0] += 0.006  # the period has passed since the first wake-up
    box.wake()
    _wait(lambda: len(pub.published) == 4)
    assert box.wakeups == 2
    box.close()
    assert [m for _, m in pub.published] == [0, 1, 2, 3] and box.dropped == 0


def test_a_full_outbox_drops_the_oldest_and_counts_them_without_blocking_the_producer() -> None:
    pub = _Publisher()
    pub.gate.clear()  # the bus is stuck: nothing leaves
    box = Outbox(pub, maxlen=4)  # type: ignore[arg-type]
    box.start()
    box.put("k", -1)
    box.wake()
    _wait(lambda: not box.items)  # the thread took it and is now stuck publishing it
    t0 = time.monotonic()
    for i in range(10):
        box.put("k", i)
    box.wake()
    assert time.monotonic() - t0 < 5.0  # generous: the point is that put() returned at all
    assert box.dropped == 6 and box.high_water == 4
    pub.gate.set()
    box.close()
    assert [m for _, m in pub.published] == [-1, 6, 7, 8, 9]


def test_the_outbox_publishes_nothing_while_the_loop_works_a_cycle_and_the_rest_after_it() -> None:
    """The publisher yields the GIL to the loop: a cycle that begins (``busy``) while it drains stops it after the
    message in hand; the end of the cycle (``wake``) lets it go on, in order."""
    seen_busy: list[bool] = []

    class _Starts(_Publisher):
        def publish(self, key: str, msg: object) -> None:
            seen_busy.append(box.busy)
            if msg == 0:
                box.busy = True  # the loop read a sample meanwhile
            super().publish(key, msg)

    pub = _Starts()
    box = Outbox(pub, maxlen=8)  # type: ignore[arg-type]
    for i in range(4):
        box.put("k", i)
    box.start()
    _wait(lambda: box._sleeping and len(pub.published) == 1)  # stopped after the message in hand
    assert len(box.items) == 3
    box.wake()
    _wait(lambda: len(pub.published) == 4)
    box.close()
    assert [m for _, m in pub.published] == [0, 1, 2, 3] and not any(seen_busy)


def test_a_loop_that_stays_busy_does_not_starve_the_bus_past_the_yield_threshold() -> None:
    pub = _Publisher()
    box = Outbox(pub, maxlen=16, yield_below=3)  # type: ignore[arg-type]
    box.busy = True  # a loop working off a backlog, never between cycles
    for i in range(5):
        box.put("k", i)
    box.start()
    _wait(lambda: box._sleeping and len(pub.published) == 3)  # down to the threshold, then it yields again
    assert len(box.items) == 2
    box.close()
    assert [m for _, m in pub.published] == [0, 1, 2, 3, 4]


class _Port:
    is_open = True

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, frame: bytes) -> bool:
        self.frames.append(frame)
        return True


def test_the_watchdog_stops_the_motor_once_when_the_loop_stops_beating_and_rearms_when_it_beats() -> None:
    loop = SimpleNamespace(beat=0, watchdog_stops=0, port=_Port(), stop_requested=False)
    dog = LoopWatchdog(loop, deadline_s=0.03)  # type: ignore[arg-type]
    dog.start()
    try:
        for _ in range(20):  # a live loop: no stop
            loop.beat += 1
            time.sleep(0.005)
        assert loop.port.frames == []
        _wait(lambda: loop.watchdog_stops == 1)  # the loop is stuck
        time.sleep(0.1)
        assert loop.watchdog_stops == 1  # once per missed deadline, not a stream
        stop = proto.decode_packet(proto.cobs.decode(loop.port.frames[0][:-1]))
        assert isinstance(stop, proto.Command) and not stop.enable and stop.velocity_mps == 0.0
        loop.beat += 1  # it runs again ...
        time.sleep(0.02)
        _wait(lambda: loop.watchdog_stops == 2)  # ... and is stuck again
    finally:
        dog.stop()


def test_a_stall_report_names_the_threads_that_ran_in_it_with_a_python_thread_s_frame() -> None:
    """The one that ran 40 ms (this thread) is named with its CPU time and frame; one that did not run is left out."""
    me = threading.get_native_id()
    first = {"loop": 5_000_000, me: 1_000_000}
    last = {"loop": 5_000_000, me: 41_000_000}
    out = stall_threads(first, last, {"loop": ("S", 5_000_000), me: ("R", 41_000_000)}, {"loop": lambda: 1})
    ((name, text),) = out.items()
    assert name.endswith(f"/{me}")
    assert text.startswith("R ran 40.0 ms at ") and "test_a_stall_report" in text


def test_steal_is_read_per_cpu_and_only_the_loop_cpu_s_counts() -> None:
    """A stolen virtual CPU stalls a thread asleep on it (its timer cannot fire): the watchdog leaves that out."""
    steal = cpu_steal_ticks()
    assert len(steal) == os.cpu_count() and all(t >= 0 for t in steal)
    tick = 1 / CLOCK_TICKS_PER_S
    assert stolen_from(1, [5, 7], [5, 12]) == pytest.approx(5 * tick)
    assert stolen_from(0, [5, 7], [5, 12]) == 0.0  # another CPU's steal says nothing of the loop's
    assert stolen_from(None, [5, 7], [5, 12]) == stolen_from(3, [5, 7], [5, 12]) == stolen_from(0, [], [1]) == 0.0


def test_thread_sched_reads_the_state_and_run_time_of_a_thread() -> None:
    """This thread: running (R) and its run time advancing; nothing for no thread or one that is gone."""
    sched = ThreadSched()
    tid = threading.get_native_id()
    state, ran = sched.read(tid)
    sum(range(2_000_000))
    state2, ran2 = sched.read(tid)
    assert state == state2 == "R" and 0 < ran <= ran2
    assert sched.cpu is not None and 0 <= sched.cpu < (os.cpu_count() or 1)
    assert sched.read(None) == ("?", 0) and sched.read(2**22 + 12345) == ("?", 0)
    sched.close()


def test_a_runnable_thread_that_got_no_cpu_is_the_hosts_stall_whichever_thread_it_is() -> None:
    """Any thread of the process may hold the GIL the loop waits for (a Zenoh callback's too): runnable with its
    run time unchanged since the last read is a wait for a CPU; running, sleeping, or read for the first time is not."""
    before = {"loop": 100, 4242: 500}
    assert waiting_for_a_cpu(before, {"loop": ("S", 100), 4242: ("R", 500)})  # a Zenoh thread, preempted
    assert not waiting_for_a_cpu(before, {"loop": ("S", 100), 4242: ("R", 900)})  # it ran: the loop's own stall
    assert not waiting_for_a_cpu(before, {"loop": ("S", 100), 4242: ("S", 500)})
    assert not waiting_for_a_cpu(before, {"loop": ("S", 100), 777: ("R", 1)})  # first read: says nothing yet
    assert waiting_for_a_cpu(before, {"loop": ("R", 100)})


def test_the_watchdog_sees_every_other_thread_of_the_process_and_forgets_gone_ones() -> None:
    started, done = threading.Event(), threading.Event()
    worker = threading.Thread(target=lambda: (started.set(), done.wait(5)))
    worker.start()
    started.wait(5)
    known = {2**22 + 12345: ThreadSched()}  # a thread that is gone
    try:
        tids = process_thread_ids(threading.get_native_id(), known)
        assert worker.native_id in tids and threading.get_native_id() not in tids
        assert known == {}
    finally:
        done.set()
        worker.join()


def _frames(port: _Port) -> list[proto.Command]:
    return [proto.decode_packet(proto.cobs.decode(f[:-1])) for f in port.frames]  # type: ignore[misc]


def test_a_missed_loop_deadline_stops_the_motor_and_latches_a_fault_until_an_operator_reset(params) -> None:
    """The real loop's cores over a stand-in port: running, the loop stalls (no cycle) past its deadline; the
    watchdog writes a STOP and publishes the miss, the loop's next command is a stop and the fault stays latched
    (later samples do not move the motor) until the operator resets."""
    port = _Port()
    port.url, port.broken = "test", None  # type: ignore[attr-defined]
    node = SimpleNamespace(keys=SessionKeys("t"), publish=lambda key, msg: None)
    driver = DriverCore(params, "test", DriverLimits.from_params(params))
    driver.on_connected()
    loop = ControlLoop(node, params, port, driver, DualEstimator(params),  # type: ignore[arg-type]
                       TrajectoryScheduler(load_protocol(DEFAULT_PROTOCOL, params), params, autostart=False),
                       SupervisorCore(params, SafetyLimits(20.0, 0.01)), "test", loop_deadline_s=0.03)
    driver.on_supervisor_liveliness(True, 0.0)
    counts = math.floor(0.35 / params.encoder_m_per_count)

    def sample(seq: int) -> None:
        loop.cycle.received(proto.encode(proto.Sample(1000 + 5000 * seq, seq, counts, 385, proto.LASER_VALID, 7, 0,
                                                 1.5, proto.FLAG_SIMULATED, 0)))

    for seq in range(60):
        sample(seq)
    assert str(loop.cycle.supervisor.state) == "running" and _frames(port)[-1].enable  # moving
    written = len(port.frames)
    dog = LoopWatchdog(loop, deadline_s=0.03)
    dog.start()
    try:
        _wait(lambda: loop.watchdog_stops == 1)  # no cycle completed: stuck
    finally:
        dog.stop()
    stop = _frames(port)[written]
    assert not stop.enable and stop.velocity_mps == 0.0
    missed = [m for _, m in loop.outbox.items if isinstance(m, bus.Event) and m.kind == "loop_deadline_missed"]
    assert len(missed) == 1 and missed[0].level == "error"
    assert isinstance(missed[0].data["threads"], str) and missed[0].data["host_steal_ms"] >= 0
    assert bus.decode(bus.encode(missed[0]), bus.Event) == missed[0]  # what viz decodes (flat data)
    sample(60)  # the loop runs again
    after = _frames(port)[written + 1:]
    assert after and all(not c.enable and c.velocity_mps == 0.0 for c in after)
    assert str(loop.cycle.supervisor.state) == "fault" and LOOP_DEADLINE in loop.cycle.supervisor.active_faults
    states = [m for _, m in loop.outbox.items if isinstance(m, bus.SupervisorState)]
    assert states[-1].state == "fault" and LOOP_DEADLINE in states[-1].faults
    assert any(isinstance(m, bus.Event) and LOOP_DEADLINE in m.text and m.source == "supervisor"
               for _, m in loop.outbox.items)  # the transition, with its reason
    for seq in range(61, 100):
        sample(seq)
    assert all(not c.enable for c in _frames(port)[written + 1:])  # latched: nothing moves by itself
    loop.cycle.handle(bus.Control(action="reset", wall_ns=0))
    assert LOOP_DEADLINE not in loop.cycle.supervisor.active_faults and str(loop.cycle.supervisor.state) != "fault"


def _launcher(tmp_path: Path) -> SessionLauncher:
    launcher = SessionLauncher(SessionOptions(session="t", protocol=Path("p.toml"), sim=True, run_dir=tmp_path),
                               out=open("/dev/null", "w"))  # noqa: SIM115
    launcher._protocol_started_s = 0.0
    return launcher


def _state(name: str, reason: str = "") -> SupervisorState:
    return SupervisorState(seq=1, device_time_us=0, state=name, reason=reason)


def test_a_session_whose_supervisor_never_ran_fails(tmp_path: Path) -> None:
    launcher = _launcher(tmp_path)
    launcher.status.supervisor = _state("idle", "waiting")
    launcher._account(30.0)
    assert "the protocol never ran" in (launcher._verdict() or "")


def test_a_session_latched_in_a_fault_most_of_its_time_fails_and_one_that_ran_passes(tmp_path: Path) -> None:
    launcher = _launcher(tmp_path)
    launcher.status.supervisor = _state("running")
    launcher._account(2.0)
    launcher.status.supervisor = _state("fault", "estimates_stale: no estimate for 150 ms")
    launcher._account(28.0)
    verdict = launcher._verdict() or ""
    assert "latched in a fault for 28.0 of 30.0 s" in verdict and "estimates_stale" in verdict
    ok = _launcher(tmp_path)
    ok.status.supervisor = _state("running")
    ok._account(25.0)
    ok.status.supervisor = _state("fault", "spasm")
    ok._account(5.0)
    assert ok._verdict() is None


def test_a_node_shape_runs_without_a_bus(params) -> None:
    """The scheduler node as a NodeShape: its handlers are plain methods, its outputs go to ``emit``."""
    from magrehab.contracts.messages import Control, Sample
    from magrehab.contracts.paths import DEFAULT_PROTOCOL
    from magrehab.nodes.scheduler import SchedulerNode
    from magrehab.scheduler.protocol_file import load_protocol

    node = SchedulerNode(load_protocol(DEFAULT_PROTOCOL, params), params)
    out: list[tuple[str, object]] = []
    node.emit = lambda topic, msg: out.append((topic, msg))
    assert set(node.inputs) == {"sample", "control"} and set(node.outputs) == {"setpoint", "events"}

    def sample(seq: int) -> Sample:
        return Sample(seq=seq, device_time_us=seq * 5000, host_rx_ns=0, x1_m=0.37, encoder_counts=0,
                      laser_range_m=0.1, laser_status=0, laser_valid=True, laser_seq=seq, interrupters=0,
                      motor_force_n=0.0, flags=0, command_seq=0)

    node.inputs["sample"].handler(sample(1))
    node.inputs["control"].handler(Control(action="start", wall_ns=0))  # an operator's: ignored
    node.inputs["sample"].handler(sample(2))
    node.inputs["control"].handler(Control(action="start", wall_ns=0, origin="supervisor"))
    for q in range(3, 200):
        node.inputs["sample"].handler(sample(q))
    setpoints = [m for t, m in out if t == "setpoint"]
    assert len(setpoints) == 199 and setpoints[0].phase == "idle" and setpoints[1].phase == "idle"
    assert any(sp.velocity_mps != 0.0 for sp in setpoints[2:])


def test_a_restarted_viz_s_unjoined_recording_is_set_aside_never_overwritten(tmp_path: Path) -> None:
    """Its restart may record again under the same name; what the killed one wrote stays next to it."""
    from magrehab.app.session import set_aside

    rec = tmp_path / "s.rrd"
    assert set_aside(rec) is None and set_aside(None) is None  # it never opened one
    rec.write_bytes(b"first")
    assert set_aside(rec) == tmp_path / "s.rrd.unjoined" and not rec.exists()
    rec.write_bytes(b"second")
    assert set_aside(rec) == tmp_path / "s.rrd.unjoined-2"
    assert (tmp_path / "s.rrd.unjoined").read_bytes() == b"first"
    assert (tmp_path / "s.rrd.unjoined-2").read_bytes() == b"second"
