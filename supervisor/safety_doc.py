"""docs/safety.md, generated from the code (``magrehab docs safety > docs/safety.md``), so it cannot drift."""

from __future__ import annotations

import dataclasses

from magrehab.supervisor.arbiter import ArbiterTuning
from magrehab.supervisor.recovery import RecoveryTuning
from magrehab.supervisor.safety_states import mermaid_diagram, transition_table_markdown
from magrehab.supervisor.watchdog import WatchdogTuning

_INTRO = """\
# Safety: states, detachment watchdog, recovery, arbitration

*Generated from `supervisor/safety_states.py`, `watchdog.py`, `recovery.py`, `arbiter.py` by
`magrehab docs safety` — do not edit by hand; `tests/unit/test_safety_states.py` checks it is current.*

Safety is layered (DESIGN.md §3): the **firmware** stops the motor at an end stop and when COMMANDs stop
for 250 ms (both latched until RESET, docs/protocol.md §7); the **driver** validates every command (speed,
travel, sequence, sender's liveliness) and stops the motor when the supervisor's commands are stale for 100 ms
or its liveliness token vanishes; the **supervisor** (this document) handles detachment, recovery, the
liveness and freshness of every node and input, and latches faults until an operator resets. Any fault ends in
the same safe state: motor stopped, fault recorded (an event with its reason), recording intact.

A device latch (`device_end_stop`, `device_timeout_stop`) is one of the causes an operator reset clears: the
same reset makes the driver send RESET to the firmware. SAMPLEs already on their way still carry the latch
flag, so for 300 ms of device time after such a reset (`DEVICE_RESET_GRACE_US`) the flag is not a new fault,
until the first SAMPLE without it; a device that never takes the RESET faults again after that.

## States

| state | motor | meaning |
|---|---|---|
| `idle` | stopped, disabled | session open, waiting for fresh inputs |
| `running` | scheduler's set-point | following the protocol |
| `warning` | set-point × {warning_factor} | coupling force near its peak (pre-alarm) |
| `paused` | ramps to zero | operator pause; the plan is kept |
| `recovering` | P-controller | detachment confirmed: bring the bottom magnet under the top one |
| `fault` | stopped, disabled | latched; `reset` only once every cause has cleared |
| `estop` | stopped, disabled | operator emergency stop; `reset` leads to `paused` |
| `done` | stopped, disabled | the protocol finished |

Every transition is published as an event with its reason. A trigger that the table below does not list
for the current state is refused (counted; the state does not change).

## Transitions

"""

_WATCHDOG = """
## Detachment watchdog

The estimated offset alone cannot show a detachment: at the force peak the slope is zero, so a force below
the peak fits two offsets and the sensorless filter stays on the attached branch (DESIGN.md §6). The
watchdog watches the **coupling force seen through the bottom magnet** (motor force − m1·a1 − b1·v1,
published by the estimator as `coupling_force_n`), with thresholds that are fractions of the model's
**peak force Fp** (13.78 N with the shipped parameters), derived at start-up from the platform file:

- pre-alarm at {prealarm_fraction:.0%} of Fp (→ `warning`: the motor slows), cleared below
  {prealarm_clear_fraction:.0%} of Fp once the force has fallen slowly;
- confirmed detachment when the force collapses to {collapse_fraction:.0%} of the peak it reached within
  {collapse_window_ms:.0f} ms of that peak (a parting collapses at 100–450 N/s, a voluntary push loses
  < 16 % in that time),
  the peak having reached at least {confirm_min_peak_fraction:.0%} of Fp (a real parting passes the
  coupling's peak; an arm resisting the motion near the pre-alarm level does not);
- or when, with a healthy laser, the sensor-based offset passes {laser_offset_factor:.1f} × the critical
  offset (the force is flat at its peak and cannot see an offset that passes it and comes back).

A force that stays above the pre-alarm without collapsing is a patient resisting the motion (spasticity),
not a parting: the warning stays on and the motor stays slowed. A strong spasm that the coupling only just
holds can fade as fast as a slow parting; we accept that rare false alarm (a recovery that finds the
magnets together within a second) rather than confirm a real parting late. In nominal use (no spasm) the
shipped 48 four-minute scenarios give no false alarm.

On the shipped spasm scenarios the confirmation comes 20–35 ms after the true crossing of the critical
offset (`magrehab evaluate scenarios/spasms`).

## Recovery (P-controller)

1. `locate`: motor held at zero for at least {min_locate_s:.2f} s and until the laser is healthy and the
   sensor-based σ(x2) ≤ {max_position_sigma_mm:.1f} mm; not within {locate_timeout_s:.1f} s → `fault`
   ("top magnet position not known well enough"). Without the laser we never recover to a guess.
2. `approach`: v = {kp_per_s:.1f} /s × (x2 − x1), at most {max_speed_mps:.3f} m/s (and the arbiter's clamps).
   Losing the laser for more than {lost_grace_s:.2f} s → `fault`.
3. `hold`: re-attached when |offset| < {band_fraction:.0%} of the critical offset and the force is below
   the pre-alarm for {hold_s:.1f} s → the scheduler re-plans from the magnets' position → `running`.
Not re-attached within {timeout_s:.1f} s → `fault`.

## Command arbitration

The supervisor is the only publisher of motor commands, one per estimate (the sample rate), which are also
the driver's heartbeat: the set-point when `running`, × {warning_factor} in `warning`, the recovery
controller's in `recovering`, a ramp to zero when `paused`, zero with the motor disabled otherwise. Every
command is clamped to `limits.max_speed_mps`, to `limits.max_accel_mps2` per device-time step, and to the
travel soft limits (no velocity further out past a soft limit; braking distance respected before it).
When estimates stop arriving the supervisor latches a fault and keeps sending zero commands.
"""


def render() -> str:
    w, r, a = WatchdogTuning(), RecoveryTuning(), ArbiterTuning()
    values = {**dataclasses.asdict(w), **dataclasses.asdict(r),
              "collapse_window_ms": w.collapse_window_s * 1000, "max_position_sigma_mm": r.max_position_sigma_m * 1000,
              "warning_factor": a.warning_speed_factor}
    return (_INTRO.format(**values) + transition_table_markdown() + "\n```mermaid\n" + mermaid_diagram() + "```\n"
            + _WATCHDOG.format(**values))
