"""The supervisor's orders to the trajectory scheduler, applied the same way live and in ``evaluate``.

The safety supervisor (``SupervisorStep.scheduler_actions``) emits ``(action, from_m)`` pairs: ``start``,
``pause``, ``resume``, ``stop`` and ``replan`` from the measured position ``from_m``. A replan follows a
detachment recovery or a reset after a fault: the supervisor held the motor meanwhile (its own recovery
velocity, then zero), so the plan restarts from rest at ``from_m`` — not from the scheduler's last set-point,
which the motor never followed. ``from_m`` None (no position known yet) leaves the plan as it is.
"""

from __future__ import annotations

from magrehab.scheduler.trajectory import TrajectoryScheduler

ACTIONS = ("start", "pause", "resume", "replan", "stop")


def apply_action(scheduler: TrajectoryScheduler, action: str, from_m: float | None = None) -> None:
    """Apply one supervisor order; an unknown action is ignored (the supervisor only sends ``ACTIONS``)."""
    if action == "start":
        scheduler.start()
    elif action == "pause":
        scheduler.pause()
    elif action == "resume":
        scheduler.resume()
    elif action == "replan" and from_m is not None:
        scheduler.replan_from(from_m, 0.0)
    elif action == "stop":
        scheduler.stop()
