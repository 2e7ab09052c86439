"""The driver node's decisions around DriverCore, without a port or a bus: link outages, notices, rejection
pacing, injections, the supervisor's token, and the port/publish adapters' own rules."""

from __future__ import annotations

import threading

import pytest
from magrehab.contracts import messages as bus
from magrehab.contracts.awake_clock import Clocks
from magrehab.contracts.config import load_platform
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.publish_queue import PublishQueue
from magrehab.drivers import protocol as proto
from magrehab.drivers.driver_core import DriverCore
from magrehab.drivers.driver_duties import DriverDuties
from magrehab.drivers.driver_notices import RejectPacer
from magrehab.drivers.link_watch import LinkWatch
from magrehab.drivers.serial_link import PortLink, serve_port

PARAMS = load_platform()


def at(s: float, wall_ns: int = 0) -> Clocks:
    return Clocks(host_s=s, wall_ns=wall_ns)


def dev_sample(seq: int, x1_counts: int = 9545, flags: int = proto.FLAG_SIMULATED) -> bytes:
    return proto.encode(proto.Sample(seq * 1000, seq, x1_counts, 385, proto.LASER_VALID, 7, 0, 1.5, flags, 0))


def cmd(seq: int, v: float, source_seq: int = 0) -> bus.Command:
    return bus.Command(seq=seq, source_seq=source_seq, device_time_us=0, velocity_mps=v, enable=True)


def live(supervisor: str = "supervisor", allow_inject: bool = False, flags: int = proto.FLAG_SIMULATED
         ) -> DriverDuties:
    """Port open, supervisor alive, one sample seen."""
    d = DriverDuties(DriverCore(PARAMS, "loop://"), supervisor, allow_inject)
    d.opened(at(0.0))
    d.liveliness(supervisor, True, at(0.0))
    d.received(dev_sample(0, flags=flags), at(0.0, wall_ns=1_000))
    return d


# ---- the link ------------------------------------------------------------------------------------------

def test_an_outage_is_one_fault_then_attempts_then_restored_with_its_length() -> None:
    w = LinkWatch("loop://")
    assert w.opened(0.0).kind == "link_open"
    wait, fault = w.lost(1.0, "port loop:// lost: gone")
    assert (wait, fault.kind, fault.level, fault.text) == (0.05, "link_fault", "error", "port loop:// lost: gone")
    waits = []
    for t in (1.05, 1.15, 1.35):
        wait, fault = w.open_failed(t, "cannot open")
        assert fault is None  # the outage was said once
        waits.append(wait)
    assert waits == [0.1, 0.2, 0.4]
    back = w.opened(2.0)
    assert (back.kind, back.data) == ("link_restored", {"outage_s": 1.0, "attempts": 3})
    assert w.lost(3.0, "again")[0] == 0.05  # the backoff starts over


def test_a_first_open_that_fails_is_a_fault_and_the_core_disconnected() -> None:
    d = DriverDuties(DriverCore(PARAMS, "/dev/none"), "supervisor")
    duty = d.link_failed("cannot open /dev/none: no such file", False, at(0.0))
    assert [n.kind for n in duty.notices] == ["link_fault"] and duty.log == "cannot open /dev/none: no such file"
    assert duty.status is not None and not duty.status.connected and duty.wait_s == 0.05
    again = d.link_failed("cannot open /dev/none: no such file", False, at(0.05))
    assert again.notices == [] and again.status is None and again.log is None and again.wait_s == 0.1
    assert d.opened(at(0.5)).notices[0].data == {"outage_s": 0.5, "attempts": 2}


def test_a_lost_port_stops_forwarding_and_reports_disconnected() -> None:
    d = live()
    assert d.command(cmd(1, 0.05), at(0.01)).frames
    duty = d.link_failed("port loop:// lost: x", True, at(0.02))
    assert duty.status is not None and not duty.status.connected and d.core.state == "stopped"
    unsent = d.command(cmd(2, 0.05), at(0.03))
    assert unsent.frames == [] and unsent.then is None and unsent.notices == []  # nothing to write to, not a fault
    assert d.pacer.pending == 0


# ---- commands -------------------------------------------------------------------------------------------

def test_an_accepted_written_command_starts_the_loop_latency_clock() -> None:
    d = live()
    duty = d.command(cmd(1, 0.05, source_seq=0), at(0.01))
    assert [f.velocity_mps for f in duty.frames] == [0.05] and duty.then is not None
    duty.then(True, at(0.01, wall_ns=251_000))
    assert d.core.link_status().loop_latency_us == [250]  # received at 1 µs, written at 251 µs


def test_a_failed_write_records_no_latency() -> None:
    d = live()
    duty = d.command(cmd(1, 0.05), at(0.01))
    assert duty.then is not None
    duty.then(False, at(0.01, wall_ns=251_000))
    assert d.core.link_status().loop_latency_us == []


def test_rejections_are_paced_to_one_notice_a_second_with_the_count() -> None:
    d = live()
    first = d.command(cmd(1, 99.0), at(0.0))
    assert first.then is None and [f.enable for f in first.frames] == [False]  # a STOP instead
    said = [(n.kind, n.data["count"], n.data["reason"]) for n in first.notices]
    assert said == [("command_rejected", 1, "over_speed")]
    assert all(not d.command(cmd(s, 99.0), at(0.1 * s)).notices for s in range(2, 10))
    late = d.command(cmd(10, 99.0), at(1.0))
    assert late.notices[0].data["count"] == 9


def test_reject_pacer_alone() -> None:
    p = RejectPacer(period_s=0.5)
    assert p.rejected(cmd(1, 9.0), "over_speed", 10.0) is not None
    assert p.rejected(cmd(2, 9.0), "over_speed", 10.4) is None
    n = p.rejected(cmd(3, 9.0), "over_speed", 10.5)
    assert n is not None and n.data["count"] == 2 and n.data["seq"] == 3


def test_reset_is_said_after_the_write_whatever_its_outcome() -> None:
    d = live()
    assert d.control(bus.Control(action="pause", wall_ns=0), at(0.0)).frames == []
    duty = d.control(bus.Control(action="reset", wall_ns=0), at(0.0))
    assert isinstance(duty.frames[0], proto.Reset) and duty.then is not None
    assert [n.kind for n in duty.then(True, at(0.0)).notices] == ["reset_sent"]
    assert [(n.kind, n.level) for n in duty.then(False, at(0.0)).notices] == [("reset_not_sent", "warning")]


# ---- faults, tokens, ticks -----------------------------------------------------------------------------

def inject(kind: str, target: str = "driver") -> bus.Inject:
    return bus.Inject(target=target, kind=kind, wall_ns=0)


def test_real_hardware_refuses_injections_unless_allowed() -> None:
    real = live(flags=0)
    assert [n.kind for n in real.inject(inject("block_laser"), at(0.0)).notices] == ["inject_refused"]
    assert not real.core.laser_masked
    allowed = live(flags=0, allow_inject=True)
    assert [n.kind for n in allowed.inject(inject("block_laser"), at(0.0)).notices] == ["inject_applied"]
    assert allowed.core.laser_masked


def test_injections_on_the_simulator() -> None:
    d = live()
    assert d.inject(inject("block_laser", target="sim"), at(0.0)).notices == []  # not ours
    unplug = d.inject(inject("unplug_serial"), at(0.0))
    assert unplug.unplug == "injected unplug" and unplug.notices[0].kind == "inject_applied"
    assert [n.kind for n in d.inject(inject("spasm"), at(0.0)).notices] == ["inject_ignored"]


def test_only_the_supervisors_token_matters_and_its_loss_stops_the_motor() -> None:
    d = live(supervisor="boss")
    d.command(cmd(1, 0.05), at(0.0))
    assert d.liveliness("estimator", False, at(0.01)).notices == []
    gone = d.liveliness("boss", False, at(0.02))
    assert [f.enable for f in gone.frames] == [False]
    assert (gone.notices[0].kind, gone.notices[0].text) == ("supervisor_lost", "supervisor token gone: motor stopped")
    back = d.liveliness("boss", True, at(0.03))
    assert back.frames == [] and back.notices[0].kind == "supervisor_alive"


def test_a_stale_command_is_one_stale_stop_notice() -> None:
    d = live()
    d.command(cmd(1, 0.05), at(0.0))
    ticks = [d.tick(at(0.01 * i)) for i in range(1, 21)]  # the node's 100 Hz tick
    said = [(i, n.kind) for i, duty in enumerate(ticks, 1) for n in duty.notices]
    assert said == [(11, "stale_stop")]  # 110 ms > 100 ms, once: the STOP heartbeats after it are not news
    assert [f.enable for f in ticks[10].frames] == [False] and not any(t.frames for t in ticks[:10])


def test_a_host_stall_does_not_make_the_command_stale() -> None:
    d = live()
    d.command(cmd(1, 0.05), at(0.0))
    assert d.tick(at(0.5)).notices == []  # the whole host froze: 40 ms of it count (contracts/awake_clock.py)
    assert d.counters["host_stalls"] == 1


def test_received_bytes_become_messages_and_a_travel_stop_is_said() -> None:
    d = live()
    hi_m = PARAMS.rail.soft_limits_m[1]
    d.command(cmd(1, 0.05), at(0.0))
    beyond = int(hi_m / PARAMS.encoder_m_per_count) + 10
    duty = d.received(dev_sample(1) + dev_sample(2, x1_counts=beyond), at(0.01))
    assert [type(m) for m in duty.messages] == [bus.Sample, bus.Sample]
    assert [f.enable for f in duty.frames] == [False] and [n.kind for n in duty.notices] == ["travel_stop"]


def test_a_firmware_counts_per_rev_mismatch_is_said_once() -> None:
    d = live()
    hello = proto.encode(proto.Hello(5, 1, 0, 1, 0, 1000, 250, PARAMS.encoder.counts_per_rev + 1))
    assert [n.kind for n in d.received(hello, at(0.0)).notices] == ["config_mismatch"]
    assert d.received(hello, at(0.0)).notices == []


def test_shutdown_ends_with_a_stop_and_a_disconnected_status() -> None:
    d = live()
    d.command(cmd(1, 0.05), at(0.0))
    assert [f.enable for f in d.shutdown(at(0.01)).frames] == [False]
    status = d.closed(at(0.02)).status
    assert status is not None and not status.connected
    assert d.summary().startswith("magrehab-driver: stopped: 1 frames, 0 samples lost, 2 commands sent")


def test_undecodable_commands_count_as_rejected() -> None:
    d = live()
    d.rejected_on_bus = lambda: 4
    assert d.report(at(0.0)).status.commands_rejected == 4  # type: ignore[union-attr]


# ---- the adapters ---------------------------------------------------------------------------------------

@pytest.mark.parametrize(("port", "baud", "match"), [("nope://x", None, "--port 'nope://x'"),
                                                     ("loop://", 0, "--baud: expected a positive integer")])
def test_bad_port_flags_are_user_errors(port: str, baud: int | None, match: str) -> None:
    with pytest.raises(UserInputError, match=match):
        PortLink.from_flags(port, baud, 115200)
    assert PortLink.from_flags("/dev/ttyX", None, 115200).baud == 115200  # a path is only tried when opened


def test_serve_port_reads_reports_a_broken_port_and_stops() -> None:
    link, stop = PortLink.from_flags("loop://", None, 115200), threading.Event()
    seen: list[object] = []

    def failed(text: str, was_open: bool) -> float:
        seen.append((text, was_open))
        stop.set()
        return 0.0

    def received(data: bytes) -> None:
        seen.append(data)
        if len(b"".join(s for s in seen if isinstance(s, bytes))) >= 3:
            link.broken = "injected unplug"

    reader = threading.Thread(target=serve_port, args=(link, stop, lambda: seen.append("open"), failed, received))
    reader.start()
    for _ in range(200):
        if "open" in seen:
            break
        stop.wait(0.01)
    assert link.write(b"xyz")
    reader.join(5.0)
    assert not reader.is_alive()
    assert seen[0] == "open" and b"".join(s for s in seen if isinstance(s, bytes)) == b"xyz"
    assert seen[-1] == ("port loop:// lost: injected unplug", True)


def test_publish_queue_keeps_order_and_flushes_on_close() -> None:
    out: list[tuple[str, object]] = []
    q = PublishQueue(lambda topic, msg: out.append((topic, msg)))
    q.start()
    for i in range(100):
        q.put("sample", i)
    q.close(5.0)
    assert out == [("sample", i) for i in range(100)]
