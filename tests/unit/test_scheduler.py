"""The trajectory scheduler core, closed around a first-order velocity plant in device time."""

from __future__ import annotations

import itertools
import random
from collections.abc import Callable
from pathlib import Path

import pytest
from magrehab.scheduler.protocol_file import DwellStep, MoveStep, TrajectoryProtocol, load_protocol
from magrehab.scheduler.trajectory import SetpointOut, TrajectoryScheduler

PROTOCOLS = Path(__file__).resolve().parents[2] / "protocols"
PLANT_TAU_S = 0.02  # velocity lag of the drive's loop, seen from the set-point
TARGET_TOLERANCE_M = 1e-3
TINY = 1e-12


def _protocol(params, repeat: int = 2) -> TrajectoryProtocol:
    """Two speeds, a short (triangular) move, back-to-back moves and dwells."""
    return TrajectoryProtocol(
        name="test", repeat=repeat, start_m=0.20,
        steps=(MoveStep(0.35, params.rpm_to_mps(25)), DwellStep(0.5), MoveStep(0.352, params.rpm_to_mps(15)),
               MoveStep(0.20, params.rpm_to_mps(15)), DwellStep(0.3)),
        path="<test>",
    )


class Run:
    """Closes the loop: v_plant follows gain * set-point with a first-order lag; x integrates v_plant."""

    def __init__(self, sched: TrajectoryScheduler, x0_m: float, rate_hz: float = 500.0, gain: float = 1.0,
                 jitter: float = 0.0, seed: int = 1) -> None:
        self.sched, self.x_m, self.v_mps = sched, x0_m, 0.0
        self.dt_s, self.gain, self.jitter = 1.0 / rate_hz, gain, jitter
        self.rng = random.Random(seed)
        self.t_s = 0.0
        self.log: list[tuple[float, float, SetpointOut]] = []

    def run(self, until_s: float = 1e4, hook: Callable[[Run, SetpointOut], None] | None = None) -> Run:
        while self.t_s < until_s:
            out = self.sched.step(self.t_s, self.x_m)
            self.log.append((self.t_s, self.x_m, out))
            if hook is not None:
                hook(self, out)
            if out.done:
                break
            dt = self.dt_s * (1.0 + self.jitter * (2.0 * self.rng.random() - 1.0))
            self.v_mps += (self.gain * out.velocity_mps - self.v_mps) * dt / PLANT_TAU_S
            self.x_m += self.v_mps * dt
            self.t_s += dt
        return self

    def move_ends(self) -> list[tuple[int, int, float, float]]:
        """(repetition, step, target, x) where each move step hands over to the next step or ends."""
        ends = []
        for (_, _, prev), (_, x, cur) in itertools.pairwise(self.log):
            if prev.phase == "move" and ((cur.step_index, cur.repetition) != (prev.step_index, prev.repetition)
                                         or cur.phase == "done"):
                ends.append((prev.repetition, prev.step_index, prev.target_m, x))
        return ends


def _accels(log) -> list[float]:
    return [abs(b.velocity_mps - a.velocity_mps) / (tb - ta)
            for (ta, _, a), (tb, _, b) in itertools.pairwise(log) if tb > ta]


# A plant slower than the set-point cannot catch up while cruising (the set-point never exceeds the step's
# speed), so a slow plant ends a stroke behind and the move settles on the target before handing over.
@pytest.mark.parametrize("gain", [1.0, 0.95, 1.1])
@pytest.mark.parametrize("rate_hz", [200.0, 1000.0])
def test_reaches_every_target_within_a_millimetre(params, rate_hz, gain):
    proto = _protocol(params)
    run = Run(TrajectoryScheduler(proto, params), proto.start_m, rate_hz, gain=gain).run()
    ends = run.move_ends()
    moves = [(i, s) for i, s in enumerate(proto.steps) if isinstance(s, MoveStep)]
    assert [(r, i) for r, i, _, _ in ends] == [(r, i) for r in range(proto.repeat) for i, _ in moves]
    for _, i, target, x in ends:
        assert target == proto.steps[i].to_m
        assert abs(x - target) <= TARGET_TOLERANCE_M, (i, x, target)
    assert run.log[-1][2].done
    assert abs(run.x_m - proto.steps[-2].to_m) <= TARGET_TOLERANCE_M


@pytest.mark.parametrize("jitter", [0.0, 0.3])
def test_acceleration_and_speed_stay_bounded(params, jitter):
    proto = _protocol(params)
    run = Run(TrajectoryScheduler(proto, params), proto.start_m, 500.0, gain=0.9, jitter=jitter).run()
    assert max(_accels(run.log)) <= params.limits.max_accel_mps2 + TINY
    for _, _, out in run.log:
        assert abs(out.velocity_mps) <= params.limits.max_speed_mps
        if out.phase == "move":
            assert abs(out.velocity_mps) <= proto.steps[out.step_index].speed_mps + TINY


def test_cruise_reaches_the_step_speed(params):
    proto = _protocol(params, repeat=1)
    run = Run(TrajectoryScheduler(proto, params), proto.start_m).run()
    fast = max(abs(o.velocity_mps) for _, _, o in run.log if o.step_index == 0)
    assert fast == pytest.approx(params.rpm_to_mps(25), rel=1e-9)


def test_dwell_holds_zero(params):
    proto = _protocol(params)
    run = Run(TrajectoryScheduler(proto, params), proto.start_m, gain=0.9).run()
    a_max = params.limits.max_accel_mps2
    dwell_start = None
    for t, _, out in run.log:
        if out.phase != "dwell":
            dwell_start = None
            continue
        if dwell_start is None:
            dwell_start, v_entry = t, abs(out.velocity_mps)
        # only the hand-over from the move may leave a residual, ramped down at the acceleration limit
        if t - dwell_start > v_entry / a_max + 2 * run.dt_s:
            assert out.velocity_mps == 0.0
        assert out.target_m == proto.steps[out.step_index - 1].to_m


def test_duration_matches_the_protocols_nominal_duration(params):
    proto = load_protocol(PROTOCOLS / "short-demo.toml", params)
    run = Run(TrajectoryScheduler(proto, params), proto.start_m, 1000.0).run()
    assert run.log[-1][0] == pytest.approx(proto.nominal_duration_s(params), abs=0.01)
    travelled = sum(abs(b[1] - a[1]) for a, b in itertools.pairwise(run.log))
    assert travelled == pytest.approx(proto.total_distance_m, abs=2e-3)


def test_repeat_count_and_order(params):
    proto = _protocol(params, repeat=3)
    run = Run(TrajectoryScheduler(proto, params), proto.start_m).run()
    seen: list[tuple[int, int]] = []
    for _, _, out in run.log:
        if out.phase in ("move", "dwell") and (not seen or seen[-1] != (out.repetition, out.step_index)):
            seen.append((out.repetition, out.step_index))
    assert seen == [(r, i) for r in range(3) for i in range(len(proto.steps))]


def test_done_at_the_end_and_stays_done(params):
    proto = _protocol(params, repeat=1)
    sched = TrajectoryScheduler(proto, params)
    run = Run(sched, proto.start_m).run()
    last = run.log[-1][2]
    assert last.done and last.phase == "done" and last.velocity_mps == 0.0
    assert (last.repetition, last.step_index) == (0, len(proto.steps) - 1)
    for k in range(5):
        out = sched.step(run.t_s + k, run.x_m)
        assert out.done and out.velocity_mps == 0.0 and out.target_m == 0.20
    assert not any(o.done for _, _, o in run.log[:-1])


def test_pause_decelerates_smoothly_and_resume_reaches_the_same_targets(params):
    proto = _protocol(params)
    pause_at_s, resume_at_s = 3.0, 6.0
    state: dict[str, float] = {}

    def hook(run: Run, out: SetpointOut) -> None:
        if "paused" not in state and run.t_s >= pause_at_s:
            state["paused"] = run.t_s
            state["index"], state["target"] = out.step_index, out.target_m
            run.sched.pause()
        elif "resumed" not in state and run.t_s >= resume_at_s:
            state["resumed"] = run.t_s
            run.sched.resume()

    run = Run(TrajectoryScheduler(proto, params), proto.start_m, gain=0.95).run(hook=hook)
    paused = [(t, o) for t, _, o in run.log if state["paused"] < t < state["resumed"]]
    assert all(o.phase == "paused" for _, o in paused)
    assert all(o.step_index == state["index"] and o.target_m == state["target"] for _, o in paused)
    speeds = [abs(o.velocity_mps) for _, o in paused]
    assert all(b <= a + TINY for a, b in itertools.pairwise(speeds)), "monotone deceleration"
    stop_time_s = params.rpm_to_mps(25) / (0.9 * params.limits.max_accel_mps2)
    assert all(o.velocity_mps == 0.0 for t, o in paused if t > state["paused"] + stop_time_s + 0.1)
    assert max(_accels(run.log)) <= params.limits.max_accel_mps2 + TINY
    reference = Run(TrajectoryScheduler(proto, params), proto.start_m, gain=0.95).run()
    assert [e[:3] for e in run.move_ends()] == [e[:3] for e in reference.move_ends()]
    for _, _, target, x in run.move_ends():
        assert abs(x - target) <= TARGET_TOLERANCE_M
    assert run.log[-1][0] == pytest.approx(reference.log[-1][0] + resume_at_s - pause_at_s, abs=0.5)


def test_pause_during_a_dwell_keeps_the_rest_of_the_dwell(params):
    proto = TrajectoryProtocol("d", 1, 0.3, (DwellStep(2.0), MoveStep(0.31, 0.02)), "<test>")
    sched = TrajectoryScheduler(proto, params)
    assert sched.step(0.0, 0.3).phase == "dwell"
    assert sched.step(1.0, 0.3).phase == "dwell"
    sched.pause()
    assert sched.step(50.0, 0.3).phase == "paused"
    sched.resume()
    assert sched.step(50.9, 0.3).phase == "dwell"
    assert sched.step(51.0, 0.3).phase == "move"


@pytest.mark.parametrize("offset_m", [0.005, -0.008])
def test_replan_from_an_offset_position_mid_move_still_reaches_the_target(params, offset_m):
    proto = _protocol(params)
    done: dict[str, bool] = {}

    def hook(run: Run, out: SetpointOut) -> None:
        if not done and run.t_s >= 4.0 and out.phase == "move":
            # the supervisor held the motor during a detachment recovery, which left it elsewhere, at rest
            done["replanned"] = True
            run.x_m += offset_m
            run.v_mps = 0.0
            run.sched.replan_from(run.x_m, 0.0)

    run = Run(TrajectoryScheduler(proto, params), proto.start_m).run(hook=hook)
    assert done
    ends = run.move_ends()
    assert len(ends) == 3 * proto.repeat
    for _, _, target, x in ends:
        assert abs(x - target) <= TARGET_TOLERANCE_M
    after = [(t, x, o) for t, x, o in run.log if t >= 4.0]
    assert after[1][2].velocity_mps == pytest.approx(0.0, abs=params.limits.max_accel_mps2 * run.dt_s + TINY)
    assert max(_accels(after[1:])) <= params.limits.max_accel_mps2 + TINY


def test_replan_from_a_moving_start_past_the_target_comes_back(params):
    proto = TrajectoryProtocol("r", 1, 0.30, (MoveStep(0.32, 0.02),), "<test>")
    sched = TrajectoryScheduler(proto, params)

    def hook(run: Run, out: SetpointOut) -> None:
        if abs(run.t_s - 0.5) < run.dt_s / 2:
            run.x_m = 0.325  # beyond the target while moving toward it: brake, then come back
            run.sched.replan_from(run.x_m)

    run = Run(sched, proto.start_m).run(hook=hook)
    assert abs(run.x_m - 0.32) <= TARGET_TOLERANCE_M
    assert max(_accels(run.log)) <= params.limits.max_accel_mps2 + TINY


def test_stop_decelerates_then_done(params):
    proto = _protocol(params)

    def hook(run: Run, out: SetpointOut) -> None:
        if abs(run.t_s - 3.0) < run.dt_s / 2:
            run.sched.stop()

    run = Run(TrajectoryScheduler(proto, params), proto.start_m).run(hook=hook)
    t_end = run.log[-1][0]
    assert run.log[-1][2].done
    assert 3.0 < t_end < 3.0 + params.rpm_to_mps(25) / (0.9 * params.limits.max_accel_mps2) + 0.1
    assert max(_accels(run.log)) <= params.limits.max_accel_mps2 + TINY
    assert all(o.phase == "done" for t, _, o in run.log if t > 3.0)


def test_idle_until_started(params):
    proto = _protocol(params)
    sched = TrajectoryScheduler(proto, params, autostart=False)
    out = sched.step(0.0, 0.2)
    assert (out.phase, out.velocity_mps, out.done) == ("idle", 0.0, False)
    sched.start()
    assert sched.step(0.01, 0.2).phase == "move"


def test_starts_from_the_measured_position(params):
    proto = _protocol(params, repeat=1)
    run = Run(TrajectoryScheduler(proto, params), proto.start_m + 0.003).run()
    assert run.log[0][2].planned_m == proto.start_m + 0.003
    assert abs(run.move_ends()[0][3] - 0.35) <= TARGET_TOLERANCE_M


def test_same_inputs_give_identical_outputs(params):
    proto = load_protocol(PROTOCOLS / "short-demo.toml", params)

    def once() -> list[tuple[float, float, SetpointOut]]:
        def hook(run: Run, out: SetpointOut) -> None:
            if abs(run.t_s - 5.0) < run.dt_s / 2:
                run.sched.pause()
            if abs(run.t_s - 7.0) < run.dt_s / 2:
                run.sched.resume()
        return Run(TrajectoryScheduler(proto, params), proto.start_m, gain=0.93, jitter=0.2).run(hook=hook).log

    assert once() == once()


def test_bad_inputs_do_not_break_the_core(params):
    proto = _protocol(params, repeat=1)
    sched = TrajectoryScheduler(proto, params)
    sched.step(1.0, 0.2)
    a = sched.step(1.1, float("nan"))
    b = sched.step(1.05, 0.2)  # device time going backwards counts as a repeat of the last sample
    assert a.velocity_mps == b.velocity_mps
    assert abs(a.velocity_mps) <= params.limits.max_accel_mps2 * 0.1 + TINY
