"""The driver's pure core: conversions, sequence gaps, command validation, staleness and liveliness stops."""

from __future__ import annotations

import math

import pytest
from magrehab.contracts import messages as bus
from magrehab.contracts.config import load_platform
from magrehab.contracts.units import encoder_x1_m, laser_x2_m
from magrehab.drivers import protocol as proto
from magrehab.drivers.driver_core import (
    U32_MODULO,
    DriverCore,
    DriverLimits,
    ReconnectBackoff,
    SeqTracker,
    sample_to_bus,
    seq_gap,
)

PARAMS = load_platform()
LO_M, HI_M = PARAMS.rail.soft_limits_m
VMAX = PARAMS.limits.max_speed_mps


def counts_at(x1_m: float) -> int:
    return math.floor(x1_m / PARAMS.encoder_m_per_count)


def dev_sample(seq: int, t_us: int, x1_m: float = 0.35, flags: int = proto.FLAG_SIMULATED) -> proto.Sample:
    return proto.Sample(t_us, seq, counts_at(x1_m), 385, proto.LASER_VALID, 7, 0, 1.5, flags, 0)


def cmd(seq: int, v: float, enable: bool = True) -> bus.Command:
    return bus.Command(seq=seq, source_seq=0, device_time_us=0, velocity_mps=v, enable=enable)


def ready_core(x1_m: float = 0.35) -> DriverCore:
    """Connected, supervisor alive, one sample seen at ``x1_m``."""
    core = DriverCore(PARAMS, "test")
    core.on_connected()
    core.on_supervisor_liveliness(True, 0.0)
    core.feed(proto.encode(dev_sample(0, 1000, x1_m)), 0, 0.0)
    return core


# ---- conversions -------------------------------------------------------------------------------------

def test_sample_conversion_units() -> None:
    s = proto.Sample(1234567, 42, -1200, 385, proto.LASER_VALID, 7, 0b00100, 1.5, 17, 41)
    b = sample_to_bus(PARAMS, s, host_rx_ns=99)
    assert (b.seq, b.device_time_us, b.host_rx_ns, b.encoder_counts) == (42, 1234567, 99, -1200)
    assert b.x1_m == encoder_x1_m(PARAMS, -1200)
    assert b.laser_range_m == 0.385 and b.laser_valid and b.laser_status == 0
    assert (b.laser_seq, b.interrupters, b.motor_force_n, b.flags, b.command_seq) == (7, 4, 1.5, 17, 41)


def test_laser_range_recovers_exact_mm_for_bit_exact_x2() -> None:
    for mm in range(65536):
        b = sample_to_bus(PARAMS, proto.Sample(0, 0, 0, mm, 0, 0, 0, 0.0, 0, 0), 0)
        assert round(b.laser_range_m * 1000) == mm
    assert laser_x2_m(PARAMS, round(0.385 * 1000)) == laser_x2_m(PARAMS, 385)


def test_invalid_and_masked_laser() -> None:
    s = proto.Sample(0, 0, 0, 8190, proto.LASER_PHASE_FAIL, 0, 0, 0.0, 0, 0)
    assert not sample_to_bus(PARAMS, s, 0).laser_valid
    good = proto.Sample(0, 0, 0, 385, proto.LASER_VALID, 0, 0, 0.0, 0, 0)
    masked = sample_to_bus(PARAMS, good, 0, laser_masked=True)
    assert not masked.laser_valid and masked.laser_status == proto.LASER_SIGNAL_FAIL


def test_events_and_hello_become_device_events() -> None:
    core = DriverCore(PARAMS, "test")
    data = b"".join(proto.encode(m) for m in (
        proto.Hello(5, 1, 0, 1, 0, 1000, 250, PARAMS.encoder.counts_per_rev),
        proto.Event(10, proto.EVENT_END_STOP_HIT, 4, 777),
        proto.Event(11, proto.EVENT_TIMEOUT_STOP, 251, 3),
        proto.Event(12, proto.EVENT_RESET_DONE, 9, 0),
        proto.Event(13, proto.EVENT_COMMAND_REJECTED, proto.REJECT_STOP_LATCHED, 8),
        proto.Event(14, 99, 0, 0)))
    out, writes = core.feed(data, 0, 0.0)
    assert [e.kind for e in out] == ["hello", "end_stop_hit", "timeout_stop", "reset_done", "command_rejected"]
    assert out[0].values["sample_rate_hz"] == 1000 and out[1].values == {"interrupter": 4, "encoder_counts": 777}
    assert out[4].values["reason"] == proto.REJECT_STOP_LATCHED and core.unknown_events == 1
    assert not writes and not core.counts_mismatch


def test_hello_with_other_counts_per_rev_is_flagged() -> None:
    core = DriverCore(PARAMS, "test")
    core.feed(proto.encode(proto.Hello(5, 1, 0, 1, 0, 1000, 250, 1234)), 0, 0.0)
    assert core.counts_mismatch


# ---- sequence and rate -------------------------------------------------------------------------------

def test_seq_gap_wraps() -> None:
    assert seq_gap(5, 6) == 0
    assert seq_gap(5, 9) == 3
    assert seq_gap(U32_MODULO - 1, 0) == 0
    assert seq_gap(U32_MODULO - 2, 1) == 2


def test_tracker_counts_gaps_across_the_wrap_and_restarts() -> None:
    t = SeqTracker()
    for i, seq in enumerate([U32_MODULO - 3, U32_MODULO - 2, U32_MODULO - 1, 0, 1, 4, 5]):
        t.observe(seq, i * 1000)
    assert (t.gaps, t.gap_events, t.restarts) == (2, 1, 0)
    t.observe(0, 10_000)  # device rebooted: not 4 billion lost samples
    t.observe(1, 11_000)
    assert (t.gaps, t.restarts) == (2, 1)


def test_rate_from_device_time() -> None:
    t = SeqTracker()
    for i in range(1001):
        t.observe(i, 5_000_000 + i * 1000)  # 1 kHz device clock, whatever the host's timing
    assert t.take_rate_hz() == pytest.approx(1000.0)
    for i in range(1001, 1201):
        t.observe(i, 6_000_000 + (i - 1000) * 5000)  # device switched to 200 Hz
    assert t.take_rate_hz() == pytest.approx(200.0)
    assert t.take_rate_hz() == 0.0


def test_seq_gap_through_feed_and_reconnect_forgets_baseline() -> None:
    core = DriverCore(PARAMS, "test")
    core.on_connected()
    core.feed(b"".join(proto.encode(dev_sample(s, s * 1000)) for s in (0, 1, 2, 5)), 0, 0.0)
    assert core.link_status().seq_gaps == 2
    core.on_disconnected()
    core.on_connected()
    core.feed(proto.encode(dev_sample(100, 100_000)), 0, 0.0)
    st = core.link_status()
    assert st.seq_gaps == 2 and st.frames == 5 and st.connected


# ---- validation ----------------------------------------------------------------------------------------

def test_valid_command_forwarded() -> None:
    core = ready_core()
    v = core.on_command(cmd(1, 0.03), 0.0)
    assert v.accepted and v.frame.velocity_mps == pytest.approx(0.03) and v.frame.enable
    assert core.state == "active"


@pytest.mark.parametrize(("velocity", "reason"), [
    (math.nan, "velocity_not_finite"), (math.inf, "velocity_not_finite"), (-math.inf, "velocity_not_finite"),
    (VMAX * 1.01, "over_speed"), (-VMAX * 2, "over_speed")])
def test_bad_velocity_rejected_with_a_stop(velocity: float, reason: str) -> None:
    core = ready_core()
    core.on_command(cmd(1, 0.02), 0.0)
    v = core.on_command(cmd(2, velocity), 0.01)
    assert v.reason == reason and v.frame.velocity_mps == 0.0 and not v.frame.enable
    assert core.commands_rejected == 1 and core.state == "stopped"


def test_speed_exactly_at_limit_accepted() -> None:
    assert ready_core().on_command(cmd(1, -VMAX), 0.0).accepted


@pytest.mark.parametrize(("x1", "velocity", "accepted"), [
    (HI_M + 0.001, 0.02, False), (HI_M + 0.001, -0.02, True),  # beyond high: only away from it
    (LO_M - 0.001, -0.02, False), (LO_M - 0.001, 0.02, True),
    (HI_M - 0.01, 0.02, True), (HI_M + 0.001, 0.0, True)])
def test_travel_limits(x1: float, velocity: float, accepted: bool) -> None:
    v = ready_core(x1).on_command(cmd(1, velocity), 0.0)
    assert v.accepted is accepted
    if not accepted:
        assert v.reason == "beyond_travel" and v.frame.velocity_mps == 0.0


def test_crossing_a_soft_limit_stops_on_the_sample() -> None:
    core = ready_core(HI_M - 0.002)
    assert core.on_command(cmd(1, 0.02), 0.0).accepted
    _, writes = core.feed(proto.encode(dev_sample(1, 2000, HI_M - 0.001)), 0, 0.001)
    assert writes == []
    _, writes = core.feed(proto.encode(dev_sample(2, 3000, HI_M + 0.0005)), 0, 0.002)
    assert len(writes) == 1 and writes[0].velocity_mps == 0.0 and not writes[0].enable
    assert core.travel_stops == 1 and core.state == "stopped"


def test_disable_command_accepted_anywhere_and_sent_as_zero() -> None:
    v = ready_core(HI_M + 0.01).on_command(cmd(1, 0.04, enable=False), 0.0)
    assert v.accepted and v.frame.velocity_mps == 0.0 and not v.frame.enable


def test_seq_must_increase_until_the_supervisor_restarts() -> None:
    core = ready_core()
    assert core.on_command(cmd(5, 0.01), 0.0).accepted
    assert core.on_command(cmd(5, 0.01), 0.01).reason == "seq_not_increasing"
    assert core.on_command(cmd(3, 0.01), 0.02).reason == "seq_not_increasing"
    core.on_supervisor_liveliness(False, 0.03)
    core.on_supervisor_liveliness(True, 0.04)
    assert core.on_command(cmd(1, 0.01), 0.05).accepted


def test_no_command_authority_without_the_supervisor_token() -> None:
    core = DriverCore(PARAMS, "test")
    core.on_connected()
    core.feed(proto.encode(dev_sample(0, 0)), 0, 0.0)
    assert core.on_command(cmd(1, 0.01), 0.0).reason == "supervisor_absent"


def test_no_position_yet_rejects_motion_but_not_a_stop() -> None:
    core = DriverCore(PARAMS, "test")
    core.on_connected()
    core.on_supervisor_liveliness(True, 0.0)
    assert core.on_command(cmd(1, 0.01), 0.0).reason == "no_position"
    assert core.on_command(cmd(2, 0.0, enable=False), 0.0).accepted


# ---- staleness and liveliness ------------------------------------------------------------------------

def test_stale_commands_stop_after_100_ms_then_heartbeat() -> None:
    core = ready_core()
    core.on_command(cmd(1, 0.03), 10.0)
    assert core.tick(10.05) is None
    assert core.tick(10.100) is None  # exactly at the limit: still fresh
    stop = core.tick(10.1001)
    assert stop is not None and stop.velocity_mps == 0.0 and not stop.enable
    assert core.stale_stops == 1 and core.state == "stopped"
    assert core.tick(10.12) is None  # heartbeats every stop_heartbeat_s while stale
    assert core.tick(10.1001 + core.limits.stop_heartbeat_s) is not None
    assert core.stale_stops == 1  # one episode, however many heartbeats
    assert core.on_command(cmd(2, 0.03), 10.2).accepted and core.state == "active"


def test_custom_stale_threshold() -> None:
    core = DriverCore(PARAMS, "t", DriverLimits.from_params(PARAMS, command_stale_s=0.02))
    core.on_connected()
    core.on_supervisor_liveliness(True, 0.0)
    core.feed(proto.encode(dev_sample(0, 0)), 0, 0.0)
    core.on_command(cmd(1, 0.01), 0.0)
    assert core.tick(0.021) is not None and core.stale_stops == 1


def test_idle_driver_sends_stop_heartbeats_without_counting() -> None:
    core = DriverCore(PARAMS, "t")
    assert core.tick(0.0) is None  # not connected: nothing to write to
    core.on_connected()
    first = core.tick(0.0)
    assert first is not None and not first.enable and core.tick(0.01) is None
    assert core.stale_stops == 0 and core.commands_sent == 1


def test_supervisor_token_lost_stops_at_once() -> None:
    core = ready_core()
    core.on_command(cmd(1, 0.03), 0.0)
    stop = core.on_supervisor_liveliness(False, 0.01)
    assert stop is not None and stop.velocity_mps == 0.0 and core.stale_stops == 1
    assert core.on_command(cmd(2, 0.03), 0.02).reason == "supervisor_absent"


def test_supervisor_losses_are_counted_for_the_next_supervisor() -> None:
    core = ready_core()
    assert core.link_status().supervisor_losses == 0
    core.on_supervisor_liveliness(True, 0.0)  # the same token again: no loss
    core.on_supervisor_liveliness(False, 0.1)
    core.on_supervisor_liveliness(False, 0.2)  # already gone: counted once
    assert core.link_status().supervisor_losses == 1
    core.on_supervisor_liveliness(True, 0.3)
    core.on_supervisor_liveliness(False, 0.4)
    assert core.link_status().supervisor_losses == 2


def test_shutdown_and_reset_frames_use_the_driver_counter() -> None:
    core = ready_core()
    a = core.on_command(cmd(100, 0.01), 0.0).frame
    r = core.reset_frame()
    s = core.shutdown_stop(0.1)
    assert (a.seq, r.seq, s.seq) == (1, 2, 3) and not s.enable and isinstance(r, proto.Reset)


# ---- faults ----------------------------------------------------------------------------------------------

def test_laser_mask_for_a_device_time_duration() -> None:
    core = ready_core()
    assert core.on_inject(bus.Inject(kind="block_laser", duration_s=0.01, target="driver", wall_ns=0))
    out, _ = core.feed(proto.encode(dev_sample(1, 5000)), 0, 0.0)
    assert not out[0].laser_valid
    out, _ = core.feed(proto.encode(dev_sample(2, 11_000)), 0, 0.0)
    assert out[0].laser_valid
    assert not core.on_inject(bus.Inject(kind="block_laser", target="sim", wall_ns=0))
    assert core.on_inject(bus.Inject(kind="block_laser", target="driver", wall_ns=0))
    assert core.on_inject(bus.Inject(kind="unblock_laser", target="driver", wall_ns=0))
    assert not core.laser_masked


def test_disconnect_drops_the_active_command() -> None:
    core = ready_core()
    core.on_command(cmd(1, 0.03), 0.0)
    core.on_disconnected()
    assert core.state == "stopped" and core.tick(1.0) is None
    core.on_connected()
    assert core.tick(1.0) is not None  # first thing after a reconnect: a STOP


def test_backoff_doubles_to_a_cap_and_resets() -> None:
    b = ReconnectBackoff()
    assert [b.next_delay_s() for _ in range(7)] == [0.05, 0.1, 0.2, 0.4, 0.8, 1.0, 1.0]
    b.reset()
    assert b.next_delay_s() == 0.05


def test_garbage_bytes_never_raise_and_are_counted() -> None:
    core = DriverCore(PARAMS, "t")
    out, _ = core.feed(bytes(range(256)) * 4 + b"\x00\x05\x01\x02\x00", 0, 0.0)
    st = core.link_status(extra_rejected=3)
    assert out == [] and st.crc_errors + st.bad_frames >= 1 and st.commands_rejected == 3
