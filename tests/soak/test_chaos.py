"""Chaos: ONE simulated session (200 Hz) through a seeded random schedule of ≥ 20 faults of mixed kinds, each
injected through the operator CLI (``magrehab inject ...``) and each answered as docs/safety.md says.

``MAGREHAB_CHAOS_SEED`` (default 20261212) fixes the schedule (printed first: a failure replays with the same
seed); ``MAGREHAB_CHAOS_FAULTS`` (default 20) its length. Kinds and what is asserted after each:

* ``kill estimator`` / ``kill scheduler`` (SIGKILL, ``magrehab inject kill``): motor disabled ≤ 200 ms after the
  kill (device time, from the samples, and wall time), ``node_<name>`` latched in ``SupervisorState.faults``;
  the node is restarted (below), its token clears the cause, ``magrehab session reset`` → running, motor moves.
* ``kill supervisor``: the driver stops the motor ≤ 150 ms (its liveliness layer) and says ``supervisor_lost``;
  restarted, the new supervisor latches ``supervisor_restarted`` (the driver's ``LinkStatus.supervisor_losses``:
  it never autostarts mid-plan, DESIGN §3), ``magrehab session reset`` → running, motor moves.
* ``unplug-serial --for S``: nothing reaches the device, so the firmware's 250 ms command timeout is the only
  stop: braking starts ≤ 300 ms (device time, sim ``Truth``); ``link`` latched; after ``link_restored`` and
  fresh estimates, reset → running, motor moves.
* ``block-laser --for S``: the estimator goes ``sensorless`` and nothing else happens (no transition: no false
  detachment, no fault), the motor keeps moving.
* ``spasm --force N`` (|N| 20–30 N, 0.4 s: past the coupling's 13.8 N peak): detachment confirmed (→
  ``recovering``) ≤ 200 ms after the true offset passed the critical offset (``Truth``); then either
  re-attached (→ running) or ``recovery_failed`` (→ fault, reset → running); the motor moves again.

Between faults: the recording file has grown; at the end (clean stop, footer) ``read_recording`` holds every
sample seq the observer saw before the last fault (and it is asserted for all of them).

Restarting a killed node: the launcher does not restart nodes; the test reads the node's command line,
environment and working directory from ``/proc/<pid>`` before the kill and starts the same command again (same
``--listen`` port: its peers redial it every 100 ms), logging to ``<run dir>/<node>.log`` like the launcher, and
re-points ``pids.json`` at it so the next ``magrehab inject kill`` finds it. The test stops the restarted nodes
after the launcher has ended the session. No product code changes for this.

A fault latched by a stall of this shared 2-core machine before an injection (``estimates_stale`` /
``setpoints_stale``, not caused by the test) is reset and counted; one during a ``block-laser`` window is
accepted only if it is such a stall fault (printed), never a detachment.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import re
import time
from pathlib import Path

import pytest
from magrehab.drivers.protocol import FLAG_MOTOR_ENABLED
from support.session_harness import STALL_FAULTS, LaunchLine, LiveSession, slow_strokes

# `make soak`, not `make test`: on this VM it passed 3 of 7 runs today (docs/performance.md, "Chaos"); a CI gate
# that fails on the host's timing would keep everything else from landing.
pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.soak]

SEED = int(os.environ.get("MAGREHAB_CHAOS_SEED", "20261212"))
N_FAULTS = int(os.environ.get("MAGREHAB_CHAOS_FAULTS", "20"))
SUPERVISOR_DEADLINE_S = 0.200
DRIVER_DEADLINE_S = 0.150
FIRMWARE_DEADLINE_S = 0.250 + 0.050
DETECTION_DEADLINE_S = 0.200
CRITICAL_OFFSET_M = 0.0035190667935363004  # magrehab.estimation.model of the shipped platform (checked below)
MOVING_MPS = 0.010
BRAKING_FRACTION = 0.8
VOID_ATTEMPTS = 3
"""A fault whose injection met a session already stopped by a machine stall is void and injected again."""
PROTOCOL = slow_strokes(200)
KINDS = ("kill estimator", "kill scheduler", "kill supervisor", "unplug", "block-laser", "spasm")
COMPOSED_KINDS = ("unplug", "block-laser", "spasm")
"""The composed deployment has no estimator, scheduler or supervisor process to kill (one control loop: killing
it ends the session, tests/integration/test_fault_injection.py)."""


def schedule(seed: int, n: int, kinds_of: tuple[str, ...] = KINDS) -> list[tuple[str, float]]:
    """(kind, parameter) × n: every kind at least twice, the rest drawn at random, in random order."""
    rng = random.Random(seed)
    kinds = [*kinds_of, *kinds_of]
    kinds += [rng.choice(kinds_of) for _ in range(max(0, n - len(kinds)))]
    rng.shuffle(kinds)
    out = []
    for k in kinds:
        if k == "unplug":
            p = round(rng.uniform(0.5, 1.5), 2)
        elif k == "block-laser":
            p = round(rng.uniform(1.0, 3.0), 2)
        elif k == "spasm":
            p = round(rng.choice((-1, 1)) * rng.uniform(20.0, 30.0), 1)
        else:
            p = 0.0
        out.append((k, p))
    return out


def last_before_gap(samples: list, t_ns: int, gap_us: int = 100_000) -> object:
    """The last sample before the first gap in device time after wall ``t_ns`` (a cut cable), or the last."""
    i = next(i for i in range(len(samples) - 1, -1, -1) if samples[i].host_rx_ns <= t_ns)
    for a, b in zip(samples[i:], samples[i + 1:], strict=False):
        if b.device_time_us - a.device_time_us > gap_us:
            return a
    return samples[-1]


class Retry(Exception):
    """A void measurement (control flow, not an error)."""


class Chaos:
    def __init__(self, live: LiveSession) -> None:
        self.live = live
        self.stall_resets = 0
        self.join_restarts = 0
        self.voids: list[str] = []
        self.restarts: dict[str, int] = {}

    # -- session helpers -------------------------------------------------------------------------------
    def speed_mps(self, window: int = 10) -> float:
        s = self.live.samples[-window:]
        if len(s) < window:
            return 0.0
        return (s[-1].x1_m - s[0].x1_m) / ((s[-1].device_time_us - s[0].device_time_us) * 1e-6)

    def moving(self) -> bool:
        st = self.live.state()
        return abs(self.speed_mps()) > MOVING_MPS and bool(self.live.samples[-1].flags & FLAG_MOTOR_ENABLED) \
            and st is not None and st.state == "running"

    def moved_recently(self, window_s: float = 1.0, min_m: float = 0.002) -> bool:
        """The motor enabled and x1 moved ≥ 2 mm over the last second (a stroke's turnaround included)."""
        s = self.live.samples
        recent = [x for x in s[-int(400 * window_s):] if s[-1].device_time_us - x.device_time_us <= window_s * 1e6]
        return bool(recent) and bool(s[-1].flags & FLAG_MOTOR_ENABLED) and \
            max(x.x1_m for x in recent) - min(x.x1_m for x in recent) >= min_m

    def wait_moving(self, timeout_s: float = 10.0, stall_resets: int = 3) -> float:
        """Seconds until the motor moves in ``running``; a stall fault of the machine is reset (counted)."""
        t0 = time.monotonic()
        for _ in range(stall_resets + 1):
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline and not self.moving():
                assert self.live.proc.poll() is None, f"session ended: {self.live.out[-3:]} {self.live.err[-3:]}"
                time.sleep(0.01)
            if self.moving():
                return time.monotonic() - t0
            st = self.live.state()
            if st is not None and st.state == "fault" and set(st.faults) <= set(STALL_FAULTS):
                print(f"  (stall fault before injection: {st.reason}; reset)")
                self.stall_resets += 1
                self.live.cli("session", "reset", expect=None)
                continue
            break
        raise AssertionError(f"the motor never moved; state {self.live.state()}; events {self.live.log()}")

    def motor_off_after(self, t_ns: int, timeout_s: float = 2.0) -> tuple[float, float]:
        live = self.live
        live.wait_for(lambda: any(s.host_rx_ns > t_ns and not s.flags & FLAG_MOTOR_ENABLED
                                  for s in live.samples[-2000:]), timeout_s, "the motor disabled")
        before = [s for s in live.samples if s.host_rx_ns <= t_ns]
        off = next(s for s in live.samples if s.host_rx_ns > t_ns and not s.flags & FLAG_MOTOR_ENABLED)
        assert before and before[-1].flags & FLAG_MOTOR_ENABLED, "the motor was not enabled at the fault"
        return (off.device_time_us - before[-1].device_time_us) * 1e-6, (off.host_rx_ns - t_ns) * 1e-9

    def faults_after(self, t_ns: int, key: str, timeout_s: float = 3.0) -> str:
        """Wait until ``key`` is among the active faults of a SupervisorState after ``t_ns``; its reason."""
        live = self.live
        live.wait_for(lambda: any(t > t_ns and key in st.faults for t, st in live.states), timeout_s, f"{key}")
        return next(st.faults[key] for t, st in live.states if t > t_ns and key in st.faults)

    def check_running_at(self, t_ns: int) -> None:
        """The fault met a running session with the motor enabled; else (a machine stall latched a fault just
        before the injection, e.g. while the CLI started) the measurement is void: Retry."""
        live = self.live
        st = [s for t, s in live.states if t <= t_ns]
        before = self.samples_until(t_ns)
        if not (st and st[-1].state in ("running", "warning") and before and before[-1].flags & FLAG_MOTOR_ENABLED):
            self.stall_resets += 1
            faults = [e for e in live.events if e.kind == "transition" and e.data.get("to") == "fault"
                      and e.wall_ns <= t_ns]
            when = f", latched {(faults[-1].wall_ns - live.cli_started_ns) / 1e6:.0f} ms after the CLI started " \
                   f"({(t_ns - live.cli_started_ns) / 1e6:.0f} ms: injection)" if faults else ""
            self.voids.append(when)
            raise Retry(f"not running at the injection: {st[-1].reason if st else '-'}{when}")

    def samples_until(self, t_ns: int, n: int = 20) -> list:
        """The last ``n`` samples received at or before wall ``t_ns``."""
        samples = self.live.samples
        i = len(samples)
        while i > 0 and samples[i - 1].host_rx_ns > t_ns:
            i -= 1
        return samples[max(0, i - n):i]

    def transitions_after(self, t_ns: int) -> list:
        return [e for e in self.live.events if e.kind == "transition" and e.wall_ns > t_ns]

    def causes_cleared(self, timeout_s: float) -> None:
        live = self.live
        live.wait_for(lambda: live.state() is not None and live.state().state == "fault"
                      and not (set(live.state().faults) - {"device_timeout_stop", "device_end_stop"}),
                      timeout_s, "every fault cause cleared")

    def reset(self) -> None:
        out = self.live.cli("session", "reset", expect=None)
        if "→ running" not in out:  # a stall between the clearing and the reset may have latched again
            time.sleep(0.3)
            out = self.live.cli("session", "reset")
        assert "→ running" in out, out

    # -- restarting a node with its own command line -------------------------------------------------------
    def restart(self, name: str, launch: LaunchLine) -> None:
        """Start the killed node again, as a process manager would, and wait for its token
        (``LaunchLine.start_until_joined``: a start that hangs joining the bus is started once more, counted)."""
        live = self.live
        with contextlib.suppress(AssertionError):  # the observer may already have seen the old token go
            live.wait_for(lambda: not live.alive.get(name, False), 2.0, f"{name}'s old token gone")
        p, hung = launch.start_until_joined(live.run_dir / f"{name}.log", lambda: live.alive.get(name, False),
                                            live.extra_procs.append)
        self.join_restarts += hung
        self.live.pids[name] = p.pid
        pids_file = self.live.run_dir / "pids.json"
        tmp = pids_file.with_name(".pids.json.chaos")
        tmp.write_text(json.dumps(self.live.pids, indent=2) + "\n")
        tmp.replace(pids_file)
        self.restarts[name] = self.restarts.get(name, 0) + 1

    # -- the faults ----------------------------------------------------------------------------------------
    def kill(self, name: str) -> dict:
        live = self.live
        launch = LaunchLine.of(live.pids[name])
        n_ev = len(live.events)
        out = live.cli("inject", "kill", name)
        t_ns = int(re.search(r"wall_ns=(\d+)", out).group(1))
        res: dict = {}
        try:
            self.check_running_at(t_ns)
        except Retry:
            self.restart(name, launch)
            self.recover_after_void(name)
            raise
        if name == "supervisor":
            device_s, wall_s = self.motor_off_after(t_ns)
            live.wait_for(lambda: any(e.kind == "supervisor_lost" for e in live.events[n_ev:]), 2.0,
                          "supervisor_lost")
            res["response"] = "driver: supervisor_lost"
            deadline = DRIVER_DEADLINE_S
        else:
            device_s, wall_s = self.motor_off_after(t_ns)
            res["response"] = self.faults_after(t_ns, f"node_{name}")
            deadline = SUPERVISOR_DEADLINE_S
        res.update(stop_ms_device=round(device_s * 1000, 1), stop_ms_wall=round(wall_s * 1000, 1))
        assert device_s <= deadline and wall_s <= deadline, res
        t_restart_ns = time.time_ns()  # the old supervisor's last states are in by now (it died ≥ 150 ms ago)
        self.restart(name, launch)
        t_restart = time.monotonic()
        if name == "supervisor":
            live.wait_for(lambda: any(e.kind == "supervisor_alive" for e in live.events[n_ev:]), 30.0,
                          "the restarted supervisor's token")
            res["after_restart"] = settled = self.state_when_settled(t_restart_ns)
            assert settled.startswith("fault") and "supervisor_restarted" in settled, res  # never autostarts
            self.reset()
        else:
            self.causes_cleared(30.0)
            self.reset()
        res["restart_s"] = round(time.monotonic() - t_restart, 2)
        return res

    def recover_after_void(self, name: str | None = None) -> None:
        """Bring the session back after a void measurement (node restarted by the caller)."""
        live = self.live
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            st = live.state()
            if st is not None and st.state == "running" and (name is None or f"node_{name}" not in st.faults):
                return
            if st is not None and st.state == "fault" and not (set(st.faults) - {
                    "device_timeout_stop", "device_end_stop", "supervisor_restarted"}):
                live.cli("session", "reset", expect=None)
            time.sleep(0.2)
        raise AssertionError(f"no recovery after a void measurement: {live.state()}")

    def state_when_settled(self, after_ns: int) -> str:
        """The restarted supervisor's first decisive state after ``after_ns`` (its start): ``running`` would be an
        autostart, a fault with ``supervisor_restarted`` in its causes is the latch that waits for a reset."""
        live = self.live
        live.wait_for(lambda: any(t > after_ns and st.state in ("running", "fault") for t, st in live.states),
                      30.0, "the new supervisor's state")
        st = next(st for t, st in live.states if t > after_ns and st.state in ("running", "fault"))
        return f"{st.state} ({st.reason})"

    def unplug(self, for_s: float) -> dict:
        live = self.live
        n_ev = len(live.events)
        # Braking can only be seen from a speed: not in a dwell or at a stroke's end (seen: 4.7 mm/s at the cut).
        live.wait_for(lambda: bool(live.truth) and abs(live.truth[-1].v1_mps) > 2 * MOVING_MPS, 15.0,
                      "the motor moving fast enough to see it brake")
        out = live.cli("inject", "unplug-serial", "--for", f"{for_s:g}")
        t_ns = int(re.search(r"wall_ns=(\d+)", out).group(1))
        try:
            self.check_running_at(t_ns)
        except Retry:
            time.sleep(for_s + 1.0)
            self.recover_after_void()
            raise
        sent_us = [s for s in live.samples if s.host_rx_ns <= t_ns][-1].device_time_us
        live.wait_for(lambda: bool(live.truth) and live.truth[-1].device_time_us > sent_us + 600_000, 5.0,
                      "truth after the unplug")
        # The cut itself, in device time (the simulator's ``injection_applied``): the firmware's timeout runs
        # from the last command it got, which may be up to then. The host's last sample is no reference: the
        # frames still in the pty when the cable goes are lost, and the driver may be reading 50-70 ms behind.
        live.wait_for(lambda: any(e.kind == "injection_applied" and e.data.get("kind") == "unplug_serial"
                                  for e in live.events[n_ev:]), 3.0, "the simulator's unplug applied")
        ref_us = next(e for e in live.events[n_ev:] if e.kind == "injection_applied"
                      and e.data.get("kind") == "unplug_serial").device_time_us
        at = [t for t in live.truth if t.device_time_us <= ref_us][-1]
        after = [t for t in live.truth if t.device_time_us > ref_us]
        if abs(at.v1_mps) <= MOVING_MPS:
            # The CLI's ~1 s start-up ended at a stroke's end (seen: 3.8 mm/s at the cut): a stop cannot be told
            # from the profile's own braking there. Void: let the link come back, reset, cut again.
            live.wait_for(lambda: any(e.kind == "link_restored" for e in live.events[n_ev:]), for_s + 10.0,
                          "link_restored")
            self.causes_cleared(10.0)
            self.recover_after_void()
            raise Retry(f"the motor at {abs(at.v1_mps) * 1000:.1f} mm/s when the cable was pulled")
        braking = next((t for t in after if abs(t.v1_mps) < BRAKING_FRACTION * abs(at.v1_mps)), None)
        assert braking is not None, (at, after[-1])
        stop_s = (braking.device_time_us - ref_us) * 1e-6
        res = {"stop_ms_device": round(stop_s * 1000, 1), "host_behind_ms": round(
            (ref_us - last_before_gap(live.samples, t_ns).device_time_us) / 1000, 1),
               "response": self.faults_after(t_ns, "link", 5.0)}
        assert stop_s <= FIRMWARE_DEADLINE_S, res
        live.wait_for(lambda: any(e.kind == "link_restored" for e in live.events[n_ev:]), for_s + 10.0,
                      "link_restored")
        self.causes_cleared(10.0)
        self.reset()
        return res

    def block_laser(self, for_s: float) -> dict:
        live = self.live
        n_est = len(live.estimates)
        out = live.cli("inject", "block-laser", "--for", f"{for_s:g}")
        t_ns = int(re.search(r"wall_ns=(\d+)", out).group(1))
        time.sleep(for_s + 0.5)
        try:
            self.check_running_at(t_ns)
        except Retry:
            self.recover_after_void()
            raise
        modes = {e.mode for e in live.estimates[n_est:]}
        trs = self.transitions_after(t_ns)
        stalls = [e.text for e in trs if e.text.startswith(STALL_FAULTS) or e.data.get("trigger") == "reset"]
        others = [e.text for e in trs if e.text not in stalls]
        assert "sensorless" in modes, modes
        assert not others, others  # no detachment (false or otherwise), no fault of its own
        res = {"response": f"modes {sorted(modes)}, no transition", "moving_mm_s": round(self.speed_mps() * 1000, 1)}
        if stalls:
            res["stall"] = stalls
            self.stall_resets += 1
            if live.state().state == "fault":
                self.reset()
        else:
            assert live.state().state == "running" and self.moved_recently(), live.state()
        return res

    def spasm(self, force_n: float) -> dict:
        live = self.live
        out = live.cli("inject", "spasm", "--force", f"{force_n:g}", "--for", "0.4")
        t_ns = int(re.search(r"wall_ns=(\d+)", out).group(1))
        try:
            self.check_running_at(t_ns)
        except Retry:
            time.sleep(3.0)  # the spasm still acts on a stopped motor: let it and any recovery play out
            self.recover_after_void()
            raise
        ref_us = [s for s in live.samples if s.host_rx_ns <= t_ns][-1].device_time_us
        live.wait_for(lambda: any(e.data.get("trigger") == "detached" for e in self.transitions_after(t_ns)), 3.0,
                      "the detachment confirmed")
        det = next(e for e in self.transitions_after(t_ns) if e.data.get("trigger") == "detached")
        crossing = next((t for t in live.truth if t.device_time_us > ref_us and abs(t.x1_m - t.x2_m) >
                         CRITICAL_OFFSET_M), None)
        assert crossing is not None, "the offset never passed the critical offset (truth)"
        delay_s = (det.device_time_us - crossing.device_time_us) * 1e-6
        res = {"response": det.text, "detect_ms_after_true_crossing": round(delay_s * 1000, 1)}
        assert delay_s <= DETECTION_DEADLINE_S, res
        live.wait_for(lambda: any(e.data.get("trigger") in ("reattached", "recovery_failed", "fault")
                                  for e in self.transitions_after(t_ns)), 10.0, "the recovery's outcome")
        end = next(e for e in self.transitions_after(t_ns) if e.data.get("trigger") in
                   ("reattached", "recovery_failed", "fault"))
        res["outcome"] = f"{end.data.get('trigger')}: {end.text}"
        if end.data.get("trigger") != "reattached":
            assert end.data.get("trigger") == "recovery_failed" or end.text.startswith(STALL_FAULTS), res
            time.sleep(0.5)  # the magnets re-seated by the patient's arm: the operator's reset
            self.reset()
        return res


def inject(chaos: Chaos, kind: str, p: float) -> dict:
    if kind.startswith("kill "):
        return chaos.kill(kind.split()[1])
    if kind == "unplug":
        return chaos.unplug(p)
    if kind == "block-laser":
        return chaos.block_laser(p)
    return chaos.spasm(p)


@pytest.mark.timeout(420)
def test_chaos(tmp_path: Path, deployment: tuple[str, tuple[str, ...]]) -> None:
    from magrehab.contracts.config import load_platform
    from magrehab.estimation.model import PlatformModel

    assert abs(PlatformModel.from_params(load_platform(None)).critical_offset_m - CRITICAL_OFFSET_M) < 1e-9
    plan = schedule(SEED, N_FAULTS, COMPOSED_KINDS if deployment[0] == "composed" else KINDS)
    print(f"\nchaos ({deployment[0]}): MAGREHAB_CHAOS_SEED={SEED} MAGREHAB_CHAOS_FAULTS={N_FAULTS}: {plan}")
    t_start = time.monotonic()
    live = LiveSession(tmp_path, "chaos", PROTOCOL, duration_s=900, keep_truth=True, extra_args=deployment[1])
    chaos = Chaos(live)
    results = []
    last_fault_seen: list[int] = []
    try:
        for i, (kind, p) in enumerate(plan):
            chaos.wait_moving()
            size = live.record.stat().st_size
            last_fault_seen = list(live.sample_seqs)
            t0 = time.monotonic()
            attempts = 0
            while attempts < VOID_ATTEMPTS:
                attempts += 1
                try:
                    res = inject(chaos, kind, p)
                    break
                except Retry as e:
                    print(f"  (fault {i} {kind}: measurement void, {e}; again)")
                    chaos.wait_moving()
                    size, last_fault_seen = live.record.stat().st_size, list(live.sample_seqs)
            else:
                raise AssertionError(f"fault {i} {kind}: void on {VOID_ATTEMPTS} attempts (machine stalls)")
            res["attempts"] = attempts
            res["moving_again_s"] = round(chaos.wait_moving(), 2)
            grown = live.record.stat().st_size
            assert grown > size, f"the recording did not grow during fault {i} ({kind})"
            res.update(i=i, kind=kind, param=p, cycle_s=round(time.monotonic() - t0, 1))
            results.append(res)
            print(f"chaos[{i}] {kind} {p:g}: {json.dumps(res)}")
        seen = list(live.sample_seqs)
        code = live.stop()
        assert code is not None
    finally:
        live.close()
    from magrehab.viz.recordings import read_recording

    rec = read_recording(live.record)
    recorded = {int(s) for s in rec.samples["seq"]}
    lost_before_last = sorted(set(last_fault_seen) - recorded)
    lost_all = sorted(set(seen) - recorded)
    summary = {"seed": SEED, "faults": len(results), "wall_s": round(time.monotonic() - t_start, 1),
               "stall_resets": chaos.stall_resets, "join_restarts": chaos.join_restarts, "voids": chaos.voids,
               "restarts": chaos.restarts,
               "launcher_exit": code,
               "samples_seen": len(seen), "recorded": len(recorded), "seen_not_recorded_before_last_fault":
               len(lost_before_last), "seen_not_recorded": len(lost_all), "recording_finished": rec.finished}
    print("chaos: " + json.dumps(summary))
    assert len(results) >= 20 or N_FAULTS < 20
    assert not lost_before_last, lost_before_last[:20]
    assert not lost_all, lost_all[:20]
