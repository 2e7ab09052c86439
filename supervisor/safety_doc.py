"""docs/safety.md, generated from the code (``magrehab docs safety > docs/safety.md``), so it cannot drift."""

from __future__ import annotations

import dataclasses

from magrehab.supervisor.arbiter import ArbiterTuning
from magrehab.supervisor.recovery import RecoveryTuning
from magrehab.supervisor.safety_states import mermaid_diagram, transition_table_markdown
from magrehab.supervisor.supervisor_core import SupervisorTuning
from magrehab.supervisor.watchdog import WatchdogTuning

_INTRO = """\
# Safety: states, detachment watchdog, recovery, arbitration

*Generated from `supervisor/` by `magrehab docs safety > docs/safety.md`; do not edit by hand
(`tests/unit/test_safety_states.py` checks it is current).*

Each layer stops the motor on its own: the **firmware** at an end stop and without COMMANDs for 250 ms (both
latched until RESET, docs/protocol.md §7); the **driver** on an invalid command, without valid commands for
100 ms or without the supervisor's token (docs/architecture.md); the **supervisor**, here, on detachment and
on any silent node or input. Every fault ends the same way: motor stopped, an event with its reason, the
recording intact.

An operator reset that clears a device latch (`device_end_stop`, `device_timeout_stop`) also makes the driver
send RESET; samples already on their way still carry the flag, so for 300 ms of device time
(`DEVICE_RESET_GRACE_US`), ended by the first sample without it, the flag is not a new fault.

## States

| state | motor | meaning |
|---|---|---|
| `idle` | stopped | waiting for fresh inputs |
| `running` | scheduler's set-point | following the protocol |
| `warning` | set-point × {warning_factor} | coupling force near its peak (pre-alarm) |
| `paused` | ramps to zero | operator pause; the plan is kept |
| `recovering` | P-controller | detachment confirmed: bring the bottom magnet under the top one |
| `fault` | stopped | latched; `reset` once every cause has cleared |
| `estop` | stopped | operator emergency stop; `reset` leads to `paused` |
| `done` | stopped | the protocol finished |

"Stopped" is zero velocity with the motor disabled.

Every transition is published as an event with its reason; a trigger the table does not list for the
current state is refused and counted.

## Faults

A fault latches under a key (`SupervisorState.faults`) until its cause has cleared and an operator resets:
`estimates_stale` (none for 150 ms of awake time), `setpoints_stale` (while running), `node_<name>` (an
expected node's token gone), `link` (the driver lost the port), `device_end_stop`, `device_timeout_stop`
(the firmware's latches), `estimator_health` (an estimate not finite, or σ of the offset above the critical
offset), `top_unknown` (laser blind, the force at {blind:.0%} of the limit while moving), `recovery` (it
failed), `supervisor_restarted` (a new supervisor never resumes a plan by itself), `samples_stale`,
`loop_deadline` (composed: no sample for 150 ms; the loop's watchdog fired).

## Transitions

"""

_WATCHDOG = """
## Detachment watchdog

The estimated offset alone cannot show a detachment: at the force peak the slope is zero, so a force below
the peak fits two offsets and the sensorless filter stays on the attached branch (DESIGN.md §6). The
watchdog watches the **coupling force seen through the bottom magnet** (motor force − m1·a1 − b1·v1,
published by the estimator as `coupling_force_n`) and the laser, with evidence that does not need the real
coupling's peak known (docs/detection.md: the table, derivations and figures):

- armed when the force reaches {arm_fraction:.0%} of the model's peak force Fp (13.78 N with the shipped
  parameters);
- pre-alarm at {prealarm_fraction:.0%} of the peak limit (Fp; the adapted peak or {parted:.2f}× a confirmed
  parting's crest when lower, never higher) (→ `warning`: the motor slows), cleared below
  {prealarm_clear_fraction:.0%} once disarmed;
- confirmed when, armed, the force **collapses** by {collapse_drop:.0%} from its maximum within
  {collapse_window_ms:.0f} ms (steepest {steepest_window_ms:.0f} ms fall ≥ {steepest_min_rate_per_s:.0f}× it per s),
  or falls below {gone_fraction:.0%} of it within {gone_window_ms:.0f} ms (the bottom magnet moving alone), or the
  laser has failed (readings rejected for ≥ 0.15 s) within {laser_after_armed_ms:.0f} ms of being armed, the force
  down to {gone_fraction:.0%} of its recent maximum;
- or when, with a healthy laser, the sensor-based offset passes {laser_offset_factor:.1f} × the critical
  offset and the force no longer holds (disarmed, or down {collapse_drop:.0%} from its crest);
- or, armed and the force down {run_force_drop:.0%} from its crest, when the last {run_readings} laser
  innovations lie on the parting's side, {run_sum_sigma:.0f} σ together.

Detection runs in every state (`idle`, `paused`, `done`, `fault`, `estop`): a detachment there is reported
as an event; where the state allows it the supervisor goes to `recovering`, and a latched state remembers
it, so the `reset` (or `resume`) that follows goes through recovery, never straight to motion.

A force that stays above the pre-alarm without collapsing is a patient resisting the motion: the warning
stays on, the motor slowed. Figures: `magrehab evaluate` of `scenarios/nominal-48` (false alarms),
`scenarios/spasms` and `scenarios/mismatch` (latency).

## Recovery (P-controller)

1. `locate`: motor held at zero for at least {min_locate_s:.2f} s and until the laser is healthy and the
   sensor-based σ(x2) ≤ {max_position_sigma_mm:.1f} mm; not within {locate_timeout_s:.1f} s → `fault`:
   without the laser there is no recovery to a guess.
2. `approach`: v = {kp_per_s:.1f} /s × (x2 − x1), at most {max_speed_mps:.3f} m/s (and the arbiter's clamps).
   Losing the laser for more than {lost_grace_s:.2f} s → `fault`.
3. `hold`: re-attached when |offset| < {band_fraction:.0%} of the critical offset and the force is below
   the pre-alarm for {hold_s:.1f} s → the scheduler re-plans from the magnets' position → `running`.
Not re-attached within {timeout_s:.1f} s → `fault`.

## Command arbitration

The supervisor is the only publisher of motor commands, one per estimate, which are also the driver's
heartbeat: the set-point when `running`, × {warning_factor} in `warning`, the recovery controller's in
`recovering`, a ramp to zero when `paused`, zero with the motor disabled otherwise. Every command is clamped
to `limits.max_speed_mps`, to `limits.max_accel_mps2` per device-time step, and to the travel soft limits
(braking distance respected). Without estimates it latches a fault and sends zero commands at 50 Hz.
"""


def render() -> str:
    w, r, a = WatchdogTuning(), RecoveryTuning(), ArbiterTuning()
    e = w.evidence
    values = {**dataclasses.asdict(e), **dataclasses.asdict(r),
              "collapse_window_ms": e.collapse_window_s * 1000,
              "steepest_window_ms": e.steepest_window_s * 1000, "gone_window_ms": e.gone_window_s * 1000,
              "laser_after_armed_ms": e.laser_after_armed_s * 1000,
              "max_position_sigma_mm": r.max_position_sigma_m * 1000,
              "warning_factor": a.warning_speed_factor, "blind": SupervisorTuning().blind_force_fraction,
              "parted": 1.0 + e.parted_margin}
    return (_INTRO.format(**values) + transition_table_markdown() + "\n```mermaid\n" + mermaid_diagram() + "```\n"
            + _WATCHDOG.format(**values))
