"""Trajectory scheduler core: protocol → velocity set-points, driven by device time (no I/O, no clock).

Each move is a bounded-acceleration plan (scheduler/motion_profile.py). The set-point is the plan's
velocity plus a small proportional pull toward the plan's position, so a plant that lags or slips
cannot drift away from the protocol; plans chain from planned (not measured) targets for the same
reason. The result is bounded twice: never faster than the step's speed (nor ``limits.max_speed_mps``)
and never changing faster than ``limits.max_accel_mps2`` between consecutive set-points. The node
calls ``step`` once per sample; commands (pause, resume, replan_from, stop) take effect from the last
sample's device time, so the same inputs always give the same set-points.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from magrehab.contracts.config import PlatformParams
from magrehab.scheduler.motion_profile import MotionPlan, plan_move, plan_stop, planning_accel_mps2
from magrehab.scheduler.protocol_file import DwellStep, MoveStep, TrajectoryProtocol

POSITION_GAIN_PER_S = 2.0
"""Proportional gain of the pull toward the planned position, (m/s) per m = 1/s. A 0.5 s time
constant: slow next to the drive's velocity loop and the 10–20 Hz coupling mode (never excites them),
fast next to a stroke (8–14 s), so drift is gone well within one stroke."""

CORRECTION_SPEED_FRACTION = 0.25
"""Largest correction as a share of the plan's speed (1): the pull can trim the profile, never
replace it, and a stalled plant (motor held by the supervisor) cannot wind it up."""

SETTLE_TOLERANCE_M = 0.5e-3
"""A move is finished when the bottom magnet is this close to its target (m): half the 1 mm accuracy
expected at each target, well above the encoder's ~37 µm resolution."""

SETTLE_TIMEOUT_S = 5.0 / POSITION_GAIN_PER_S
"""Longest wait for settling after a move's plan ends (s): five time constants of the correction;
past it the run goes on and the next move's correction removes what is left."""

IDLE, MOVE, DWELL, PAUSED, DONE = "idle", "move", "dwell", "paused", "done"
"""Phases reported in ``SetpointOut.phase`` (the ``Setpoint`` message's ``phase``)."""

_RUNNING, _PAUSED, _STOPPING, _DONE, _IDLE = range(5)


class SetpointOut(NamedTuple):
    """One set-point. ``step_index`` and ``repetition`` count from 0; ``planned_m`` is the plan's position.

    ``done`` is true once the protocol is over (finished or stopped) *and* the set-point is at rest.
    """

    velocity_mps: float
    target_m: float
    step_index: int
    repetition: int
    phase: str
    done: bool
    planned_m: float


class TrajectoryScheduler:
    """Turns a protocol into velocity set-points, one ``step(device_time_s, x1_m)`` per sample.

    The run starts at the first ``step`` (or at ``start()`` when built with ``autostart=False``), from the
    measured position: the session has put the magnet at ``protocol.start_m``, and a small difference is
    absorbed into the first move instead of a jump of the correction.
    """

    def __init__(self, protocol: TrajectoryProtocol, params: PlatformParams, *, autostart: bool = True) -> None:
        self.protocol = protocol
        self._steps = protocol.steps
        self._accel_limit_mps2 = params.limits.max_accel_mps2
        self._plan_accel_mps2 = planning_accel_mps2(params.limits.max_accel_mps2)
        self._speed_limit_mps = params.limits.max_speed_mps
        self._state = _IDLE
        self._start_requested = autostart
        self._index = 0
        self._repetition = 0
        self._target_m = protocol.start_m
        self._plan = MotionPlan((), protocol.start_m, protocol.start_m, -math.inf, 0.0)
        self._dwell_end_s = 0.0
        self._dwell_left_s = 0.0
        self._t_s = -math.inf
        self._v_mps = 0.0

    # --- commands (take effect from the last sample's device time) ---------------------------------

    def start(self) -> None:
        """Begin the run at the next ``step`` (only needed with ``autostart=False``)."""
        self._start_requested = True

    def pause(self) -> None:
        """Decelerate to rest with bounded acceleration and hold; the current step and target are kept."""
        if self._state != _RUNNING:
            return
        if isinstance(self._steps[self._index], DwellStep):
            self._dwell_left_s = max(self._dwell_end_s - self._t_s, 0.0)
        self._brake_from(self._plan.at(self._t_s)[0], self._v_mps)
        self._state = _PAUSED

    def resume(self) -> None:
        """Continue after ``pause``: re-plan the current move (or the rest of the dwell) from where we are."""
        if self._state != _PAUSED:
            return
        self._state = _RUNNING
        x_m = self._plan.at(self._t_s)[0]
        step = self._steps[self._index]
        if isinstance(step, DwellStep):
            self._dwell_end_s = self._t_s + self._dwell_left_s
        self._replan(x_m, self._v_mps)

    def replan_from(self, x1_m: float, v1_mps: float | None = None) -> None:
        """Continue the current step from the measured position (after a detachment recovery).

        The current move is re-planned from ``x1_m`` and the current velocity — ``v1_mps`` if the caller
        knows it (e.g. 0 when the supervisor held the motor), else the last set-point — with bounded
        acceleration. In a dwell or a pause the hold position becomes ``x1_m``.
        """
        if self._state in (_IDLE, _DONE) or not math.isfinite(x1_m):
            return
        if v1_mps is not None and math.isfinite(v1_mps):
            self._v_mps = v1_mps
        if self._state == _RUNNING:
            self._replan(x1_m, self._v_mps)
        else:
            self._brake_from(x1_m, self._v_mps)
            if self._state == _STOPPING:
                self._target_m = self._plan.end_m

    def stop(self) -> None:
        """End the run: decelerate to rest with bounded acceleration; ``done`` once at rest."""
        if self._state == _IDLE:
            self._state = _DONE
        elif self._state in (_RUNNING, _PAUSED):
            self._brake_from(self._plan.at(self._t_s)[0], self._v_mps)
            self._target_m = self._plan.end_m
            self._state = _STOPPING

    # --- the per-sample core ------------------------------------------------------------------------

    def step(self, device_time_s: float, x1_m: float) -> SetpointOut:
        """The set-point for the sample at ``device_time_s`` with the bottom magnet at ``x1_m``.

        Device time is taken as non-decreasing (an earlier stamp counts as a repeat of the last one); a
        non-finite ``x1_m`` disables the position correction for that sample.
        """
        t = device_time_s if device_time_s > self._t_s else self._t_s
        state = self._state
        if state == _IDLE:
            if not self._start_requested:
                self._t_s = t
                return SetpointOut(0.0, self._target_m, 0, 0, IDLE, False, self._target_m)
            self._begin(t, x1_m)
            state = _RUNNING
        x_ok = math.isfinite(x1_m)
        if state == _RUNNING:
            self._advance(t, x1_m if x_ok else math.nan)
            state = self._state
        plan = self._plan
        x_plan, v_plan = plan.at(t)
        if t < plan.end_s or (state == _RUNNING and isinstance(self._steps[self._index], MoveStep)):
            v_des = v_plan
            if x_ok:
                cap = plan.cap_mps
                limit = CORRECTION_SPEED_FRACTION * cap
                corr = POSITION_GAIN_PER_S * (x_plan - x1_m)
                v_des += limit if corr > limit else -limit if corr < -limit else corr
                v_des = cap if v_des > cap else -cap if v_des < -cap else v_des
        else:
            v_des = 0.0
        t_prev = self._t_s
        v_prev = self._v_mps
        dv = self._accel_limit_mps2 * (t - t_prev) if t_prev > -math.inf else 0.0
        v = v_prev + dv if v_des > v_prev + dv else v_prev - dv if v_des < v_prev - dv else v_des
        s_max = self._speed_limit_mps
        v = s_max if v > s_max else -s_max if v < -s_max else v
        self._t_s = t
        self._v_mps = v
        if state == _STOPPING and t >= plan.end_s:
            self._state = state = _DONE
        if state == _RUNNING:
            phase = MOVE if isinstance(self._steps[self._index], MoveStep) else DWELL
        else:
            phase = PAUSED if state == _PAUSED else DONE
        done = state == _DONE and v == 0.0
        return SetpointOut(v, self._target_m, self._index, self._repetition, phase, done, x_plan)

    # --- internals ----------------------------------------------------------------------------------

    def _begin(self, t_s: float, x1_m: float) -> None:
        self._state = _RUNNING
        self._t_s = t_s
        self._v_mps = 0.0
        x0_m = x1_m if math.isfinite(x1_m) else self.protocol.start_m
        self._enter(t_s, x0_m)

    def _enter(self, t_s: float, x0_m: float) -> None:
        """Start the current step at ``t_s`` from rest at ``x0_m``."""
        step = self._steps[self._index]
        if isinstance(step, MoveStep):
            self._target_m = step.to_m
            self._plan = plan_move(t_s, x0_m, 0.0, step.to_m, step.speed_mps, self._plan_accel_mps2)
        else:
            self._target_m = x0_m
            self._plan = MotionPlan((), x0_m, x0_m, t_s, 0.0)
            self._dwell_end_s = t_s + step.duration_s

    def _advance(self, t_s: float, x1_m: float) -> None:
        """Move on past every step that has finished by ``t_s``.

        A step that finishes on time ends exactly at its planned time (so the run keeps its nominal
        duration whatever the sample rate); a move that needed settling ends when it settled.
        """
        while self._state == _RUNNING:
            step = self._steps[self._index]
            plan = self._plan
            if isinstance(step, MoveStep):
                if t_s < plan.end_s:
                    return
                if not abs(x1_m - step.to_m) > SETTLE_TOLERANCE_M:  # NaN (no measurement) counts as settled
                    end_s = plan.end_s if self._t_s < plan.end_s else t_s
                elif t_s >= plan.end_s + SETTLE_TIMEOUT_S:
                    end_s = plan.end_s + SETTLE_TIMEOUT_S
                else:
                    return
            else:
                end_s = max(self._dwell_end_s, plan.end_s)
                if t_s < end_s:
                    return
            self._next(end_s, plan.end_m)

    def _next(self, t_s: float, x_m: float) -> None:
        self._index += 1
        if self._index == len(self._steps):
            if self._repetition + 1 == self.protocol.repeat:
                self._index -= 1
                self._state = _DONE
                self._plan = MotionPlan((), x_m, x_m, t_s, 0.0)
                return
            self._repetition += 1
            self._index = 0
        self._enter(t_s, x_m)

    def _replan(self, x_m: float, v_mps: float) -> None:
        """Re-plan the current (running) step from ``(x_m, v_mps)`` at the last sample's time."""
        step = self._steps[self._index]
        if isinstance(step, MoveStep):
            self._plan = plan_move(self._t_s, x_m, v_mps, step.to_m, step.speed_mps, self._plan_accel_mps2)
        else:
            self._brake_from(x_m, v_mps)

    def _brake_from(self, x_m: float, v_mps: float) -> None:
        """Come to rest from ``(x_m, v_mps)``; a dwell's hold position becomes where it stops."""
        self._plan = plan_stop(self._t_s, x_m, v_mps, self._plan_accel_mps2)
        if isinstance(self._steps[self._index], DwellStep):
            self._target_m = self._plan.end_m
