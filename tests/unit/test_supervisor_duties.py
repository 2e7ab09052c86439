"""The supervisor node's work between the bus and its core, without Zenoh: pairing by seq, one command per
estimate, operator Controls, the watch, the restart check and what goes out in which order."""

from __future__ import annotations

from typing import Any

from magrehab.contracts.awake_clock import Clocks
from magrehab.contracts.messages import (
    Command,
    Control,
    Estimate,
    Event,
    FilterState,
    LinkStatus,
    Sample,
    Setpoint,
    SupervisorState,
)
from magrehab.supervisor.supervisor_core import SupervisorCore
from magrehab.supervisor.supervisor_duties import INPUTS_THROUGH_KIND, SupervisorDuties
from magrehab.supervisor.supervisor_messages import supervisor_input
from magrehab.supervisor.watchdog import SafetyLimits

LIMITS = SafetyLimits(13.8, 0.0035)


def at(s: float) -> Clocks:
    return Clocks(host_s=s, wall_ns=int(s * 1e9))


def duties(params, **kw: Any) -> SupervisorDuties:
    kw.setdefault("restart_check", False)
    return SupervisorDuties(SupervisorCore(params, LIMITS), **kw)


def filt(x1_m: float = 0.35, x2_m: float = 0.35) -> FilterState:
    return FilterState(x1_m=x1_m, v1_mps=0.0, x2_m=x2_m, v2_mps=0.0, disturbance_n=0.0,
                       sigma=[1e-5, 1e-4, 1e-5, 1e-4], innovation=[], test_ratio=[])


def estimate(seq: int) -> Estimate:
    f = filt()
    return Estimate(seq=seq, device_time_us=seq * 5000, mode="sensor", sensor=f, sensorless=f, fused=f,
                    laser_health="ok", offset_m=0.0, offset_sigma_m=1e-5, coupling_force_n=0.5)


def sample(seq: int, flags: int = 0) -> Sample:
    return Sample(seq=seq, device_time_us=seq * 5000, host_rx_ns=0, x1_m=0.35, encoder_counts=0, laser_range_m=0.385,
                  laser_status=0, laser_valid=True, laser_seq=seq, interrupters=0, motor_force_n=0.0, flags=flags,
                  command_seq=0)


def setpoint(seq: int, v: float = 0.02) -> Setpoint:
    return Setpoint(seq=seq, device_time_us=seq * 5000, velocity_mps=v, target_m=0.4, step_index=0, phase="move",
                    done=False)


def topics(out: list[tuple[str, Any]]) -> list[str]:
    return [t for t, _ in out]


def feed(d: SupervisorDuties, seq: int, t: float) -> list[tuple[str, Any]]:
    """Sample, estimate and set-point ``seq`` at ``t``: what the last of them let out."""
    d.sample(sample(seq), at(t))
    d.estimate(estimate(seq), at(t))
    return d.setpoint(setpoint(seq), at(t))


def test_the_first_state_goes_out_before_any_estimate(params) -> None:
    (topic, st), = duties(params).state(at(0.0))
    assert topic == "supervisor_state" and isinstance(st, SupervisorState) and st.seq == -1 and st.state == "idle"


def test_an_estimate_is_decided_with_its_own_setpoint_whatever_arrives_first(params) -> None:
    d = duties(params)
    assert d.estimate(estimate(1), at(0.0)) == []  # its set-point and sample are not here yet
    assert d.setpoint(setpoint(1), at(0.001)) == []
    out = d.sample(sample(1), at(0.002)) + d.watch(at(0.003))
    cmds = [m for t, m in out if t == "command"]
    assert len(cmds) == 1 and cmds[0].source_seq == 1 and cmds[0].seq == 1
    # inputs fresh: the protocol starts, and the scheduler is told so by a supervisor-origin Control
    assert [m.action for t, m in out if t == "control"] == ["start"]
    assert all(m.origin == "supervisor" for t, m in out if t == "control")
    assert [m.data["to"] for t, m in out if t == "events" and m.kind == "transition"] == ["running"]
    assert cmds[0].enable


def test_one_command_per_estimate_in_seq_order(params) -> None:
    d = duties(params)
    seqs = [m.source_seq for i in range(1, 6) for t, m in feed(d, i, 0.005 * i) if t == "command"]
    assert seqs == [1, 2, 3, 4, 5]


def test_operator_stop_is_a_stop_command_at_once_and_a_barrier(params) -> None:
    d = duties(params)
    feed(d, 1, 0.0)
    out = d.control(Control(action="stop", wall_ns=0), at(0.01))
    cmd = next(m for t, m in out if t == "command")
    assert isinstance(cmd, Command) and not cmd.enable and cmd.velocity_mps == 0.0 and cmd.source_seq == 1
    state = [m for t, m in out if t == "supervisor_state"][-1]
    assert state.state == "estop" and state.barriers_applied == 1


def test_own_and_scheduler_only_controls_are_ignored_and_a_refusal_is_said(params) -> None:
    d = duties(params)
    assert d.control(Control(action="pause", wall_ns=0, origin="supervisor"), at(0.0)) == []
    assert d.control(Control(action="replan", from_m=0.3, wall_ns=0), at(0.0)) == []
    out = d.control(Control(action="resume", wall_ns=0), at(0.0))  # idle: nothing to resume
    refused = [m for t, m in out if t == "events"]
    assert [(e.kind, e.source, e.data) for e in refused] == [("operator_refused", "supervisor", {"action": "resume"})]
    assert d.barriers_applied == 1


def test_silent_estimates_stop_the_motor_on_every_watch(params) -> None:
    d = duties(params)
    feed(d, 1, 0.0)
    watches = [d.watch(at(0.02 * i)) for i in range(1, 11)]  # the node's 20 ms watch: no host stall
    assert [i for i, out in enumerate(watches, 1) if "command" in topics(out)] == [8, 9, 10]  # 160 ms > 150 ms
    assert "estimates_stale" in d.core.active_faults and d.counters["host_stalls"] == 0
    assert all(not m.enable for out in watches for t, m in out if t == "command")


def test_inputs_through_ends_the_wait_for_a_setpoint_the_recording_lacks(params) -> None:
    d = duties(params, pair_wait_s=60.0)
    d.sample(sample(1), at(0.0))
    assert d.estimate(estimate(1), at(0.0)) == []
    assert d.event(Event(device_time_us=0, wall_ns=0, source="replay", kind=INPUTS_THROUGH_KIND, level="info", text="",
                         data={"seq": True}), at(0.0)) == []  # not a seq
    out = d.event(Event(device_time_us=0, wall_ns=0, source="replay", kind=INPUTS_THROUGH_KIND, level="info", text="",
                        data={"seq": 1}), at(0.0))
    assert [m.source_seq for t, m in out if t == "command"] == [1] and d.counters["unpaired_estimates"] == 1


def test_the_drivers_link_fault_stops_at_once(params) -> None:
    d = duties(params)
    feed(d, 1, 0.0)
    out = d.event(Event(device_time_us=0, wall_ns=0, source="driver", kind="link_fault", level="error",
                        text="port lost"), at(0.01))
    assert "command" in topics(out) and d.core.active_faults["link"] == "port lost" and d.barriers_applied == 1


def test_a_supervisor_restart_latches_until_reset(params) -> None:
    d = duties(params, restart_check=True)
    assert feed(d, 1, 0.0) and d.core.state == "idle"  # no autostart before the driver's link status
    link = LinkStatus(frames=0, crc_errors=0, bad_frames=0, resyncs=0, seq_gaps=0, rate_hz=0.0, port="p",
                      connected=True, commands_sent=0, commands_rejected=0, stale_stops=0, supervisor_losses=1)
    out = d.link_status(link, at(0.01))
    assert "supervisor_restarted" in d.core.active_faults and "command" in topics(out)


def test_an_expected_nodes_token_gone_is_a_fault(params) -> None:
    d = duties(params)
    assert d.liveliness("estimator", True, at(0.0)) == []
    out = d.liveliness("estimator", False, at(0.01))
    assert "node_estimator" in d.core.active_faults and topics(out)[0] == "command"


def test_leaving_says_stop(params) -> None:
    (topic, cmd), = duties(params).stop(at(0.0))
    assert topic == "command" and not cmd.enable and cmd.source_seq == -1


def test_the_bus_estimate_as_the_core_takes_it() -> None:
    e = estimate(3)
    inp = supervisor_input(e, 0b10)
    assert (inp.seq, inp.device_flags, inp.sensor_x2_sigma_m, inp.sensor_offset_m) == (3, 0b10, 1e-5, 0.0)
