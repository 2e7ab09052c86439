"""The bus messages of the safety supervisor ↔ its core: one mapping, for the isolated node and the control loop."""

from __future__ import annotations

import math

from magrehab.contracts.messages import Estimate, Event, EventLevel
from magrehab.supervisor.safety_states import State, Transition
from magrehab.supervisor.supervisor_core import SupervisorInput

SOURCE = "supervisor"
"""``Event.source`` of the supervisor's events (its node name in both deployments)."""
_LEVEL_BY_STATE: dict[State, EventLevel] = {State.FAULT: "error", State.ESTOP: "warning",
                                            State.RECOVERING: "warning", State.WARNING: "warning"}


def supervisor_input(est: Estimate, device_flags: int) -> SupervisorInput:
    """A bus ``Estimate`` as the core takes it (the same mapping ``evaluation.supervisor_input`` does)."""
    s = est.sensor
    return SupervisorInput(seq=est.seq, device_time_us=est.device_time_us, x1_m=est.fused.x1_m,
                           coupling_force_n=est.coupling_force_n, laser_health=est.laser_health,
                           sensor_x2_m=s.x2_m, sensor_x2_sigma_m=s.sigma[2] if len(s.sigma) > 2 else math.nan,
                           sensor_offset_m=s.x1_m - s.x2_m, fused_offset_sigma_m=est.offset_sigma_m,
                           device_flags=device_flags, peak_force_n=est.peak_force_n,
                           laser_innovation_m=s.innovation[1] if len(s.innovation) > 1 else 0.0)


def transition_event(tr: Transition, wall_ns: int, control_wall_ns: int | None = None) -> Event:
    """A state-machine transition for the timeline: ``Event(kind="transition")``, its level by the new state.

    ``control_wall_ns``: the operator ``Control`` this transition answers (its ``wall_ns``), so that a replay
    puts the control where the live supervisor acted on it, whatever order the recorder saw the two in."""
    data: dict[str, str | int] = {"from": str(tr.previous), "trigger": str(tr.trigger), "to": str(tr.state)}
    if control_wall_ns is not None:
        data["control_wall_ns"] = control_wall_ns
    return Event(device_time_us=tr.device_time_us, wall_ns=wall_ns, source=SOURCE, kind="transition",
                 level=_LEVEL_BY_STATE.get(tr.state, "info"), text=tr.reason, data=data)
