"""A whole simulated session as the operator runs it: ``magrehab session start --sim`` in a subprocess, watched
from a test-side bus node that joins through the endpoints file the launcher announces on its first line.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import threading
import time
import uuid
from pathlib import Path

import pytest
from magrehab.contracts.bus import BusConfig, Node
from magrehab.contracts.keys import SessionKeys
from magrehab.contracts.messages import Estimate, Sample
from magrehab.contracts.session_credentials import join_auth
from magrehab.drivers.protocol import FLAG_MOTOR_ENABLED

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"
SESSION_S = 30.0
WALL_BUDGET_S = 75.0
EXPECTED_NODES = {"sim", "driver", "estimator", "scheduler", "supervisor", "cli"}
MIN_COVERAGE = 0.999
LAST_SAMPLES = 20
STILL_SPAN_M = 1e-4  # the last samples' x1 within 0.1 mm: the motor is not moving


def _lines(stream, into: list[str]) -> None:
    for line in stream:
        into.append(line.rstrip("\n"))


def test_simulated_session_runs_and_stops_the_motor(tmp_path: Path, deployment: tuple[str, tuple[str, ...]]
                                                   ) -> None:
    """Both deployments: the observer, the recording and the launcher see the same session."""
    session = f"test-{uuid.uuid4().hex[:8]}"
    proc = subprocess.Popen(
        [str(MAGREHAB), "session", "start", "--sim", *deployment[1], "--duration", f"{SESSION_S:g}", "--no-status",
         "--session", session, "--run-dir", str(tmp_path / "run"), "--viewer", "none",
         "--record", str(tmp_path / "session.rrd")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stdout.readline()
        assert " endpoints " in first, first
        info = json.loads(Path(first.split(" endpoints ", 1)[1].strip()).read_text())
        assert info["session"] == session
        out: list[str] = [first]
        err: list[str] = []
        readers = [threading.Thread(target=_lines, args=(proc.stdout, out), daemon=True),
                   threading.Thread(target=_lines, args=(proc.stderr, err), daemon=True)]
        for t in readers:
            t.start()

        keys = SessionKeys(session)
        observer = Node(BusConfig.joiner(tuple(info["endpoints"].values()),
                                         auth=join_auth(tmp_path / "run", keys)), keys, "observer")
        seen_alive: set[str] = set()
        samples: list[Sample] = []
        estimate_seqs: set[int] = set()
        with observer:
            observer.watch_liveliness(lambda n, alive: seen_alive.add(n) if alive else None)
            observer.subscribe(keys.sample, Sample, samples.append)
            observer.subscribe(keys.estimate, Estimate, lambda e: estimate_seqs.add(e.seq))
            deadline = time.monotonic() + WALL_BUDGET_S
            while proc.poll() is None and time.monotonic() < deadline:
                observer.poll(0.05)
            observer.poll(0.2)
        assert proc.poll() is not None, "the session did not end on --duration"
        for t in readers:
            t.join(timeout=2)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()

    assert proc.returncode == 0, "\n".join(out[-5:] + err)
    assert seen_alive >= EXPECTED_NODES, seen_alive
    # Every sample the driver published got its estimate (the estimator starts before and stops after it).
    seqs = [s.seq for s in samples]
    assert len(seqs) > 0.9 * SESSION_S * 200
    covered = sum(1 for q in seqs if q in estimate_seqs)
    coverage = covered / len(seqs)
    print(f"samples {len(seqs)}, estimates {len(estimate_seqs)}, coverage {coverage:.5f}")
    assert coverage >= MIN_COVERAGE
    # The motor was stopped before the nodes went: the last samples show it disabled and the magnet still.
    last = samples[-LAST_SAMPLES:]
    assert all(not s.flags & FLAG_MOTOR_ENABLED for s in last)
    x1 = [s.x1_m for s in last]
    assert max(x1) - min(x1) <= STILL_SPAN_M
    assert any("motor stopped" in line for line in out), out[-5:]
    # The scheduler is up before the driver: the recorded set-points start at the first recorded sample, and
    # every sample until the scheduler is stopped (first, at the end) has its own.
    from magrehab.viz.recordings import read_recording

    rec = read_recording(tmp_path / "session.rrd")
    sample_seqs = [int(q) for q in rec.samples["seq"]]
    setpoint_seqs = {int(m["seq"]) for m in rec.messages("setpoint")}
    assert sample_seqs and min(setpoint_seqs) == sample_seqs[0], (sample_seqs[:3], sorted(setpoint_seqs)[:3])
    without = sorted(q for q in sample_seqs if q <= max(setpoint_seqs) and q not in setpoint_seqs)
    assert not without, without[:10]
    # ... and its plan begins at the supervisor's start, not before: idle set-points (velocity 0) until then.
    start_us = next(ev["device_time_us"] for ev in rec.events
                    if ev["source"] == "supervisor" and ev["data"].get("trigger") == "start")
    setpoints = rec.messages("setpoint")
    first_planned = next(sp for sp in setpoints if sp["phase"] != "idle")
    assert first_planned["device_time_us"] > start_us, (first_planned, start_us)
    assert all(sp["velocity_mps"] == 0.0 for sp in setpoints if sp["device_time_us"] <= start_us)


def _start(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(MAGREHAB), "session", "start", *args], capture_output=True, text=True, timeout=30)


def test_bad_flag_is_one_line_and_exit_2() -> None:
    r = _start("--sim", "--no-such-flag")
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "--no-such-flag" in r.stderr


def test_bad_protocol_file_is_one_line_and_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[[step]]\nkind = "move"\nto_m = 5.0\nspeed_rpm = 15\n')
    r = _start("--sim", "--protocol", str(bad), "--run-dir", str(tmp_path / "run"))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "step[0].to_m" in lines[0], r.stderr
    assert not (tmp_path / "run").exists()  # nothing was started


def test_sim_and_port_together_is_refused(tmp_path: Path) -> None:
    r = _start("--sim", "--port", "/dev/null", "--run-dir", str(tmp_path / "run"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_a_scenario_shorter_than_the_session_ends_it_normally(tmp_path: Path) -> None:
    """Without ``--duration`` the simulator stops at its scenario's ``duration_s``: that ends the session (exit 0),
    not a failure. With ``--duration`` the operator's seconds win: the simulated participant stays on past the
    scenario's own end (a 30 s mismatch scenario can be a 2-minute calibration session)."""
    scenario = tmp_path / "short.toml"
    scenario.write_text((ROOT / "scenarios" / "nominal.toml").read_text().replace(
        'name = "nominal"', 'name = "short"\nduration_s = 8.0', 1))
    common = ["session", "start", "--sim", "--scenario", str(scenario), "--no-status", "--viewer", "none"]
    r = subprocess.run([str(MAGREHAB), *common, "--run-dir", str(tmp_path / "run"),
                        "--record", str(tmp_path / "s.rrd")], capture_output=True, text=True, timeout=90)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "ended: the scenario ended (magrehab-sim: stopped at device time 8.000 s" in r.stdout, r.stdout[-2000:]
    assert "died unexpectedly" not in r.stdout + r.stderr
    r = subprocess.run([str(MAGREHAB), *common, "--duration", "14", "--run-dir", str(tmp_path / "run2"),
                        "--record", str(tmp_path / "s2.rrd")], capture_output=True, text=True, timeout=90)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "ended: --duration 14 s reached" in r.stdout, r.stdout[-2000:]


def test_a_node_that_never_joins_the_bus_is_started_again(tmp_path: Path, deployment: tuple[str, tuple[str, ...]]
                                                         ) -> None:
    """A node hung before it joined (Zenoh's start-up deadlock; here: SIGSTOPped the moment it is launched)
    is killed after ``JOIN_RESTART_S`` and started again: the session comes up and ends normally."""
    from magrehab.app.session import JOIN_RESTART_S

    run = tmp_path / "run"
    hung = "control" if deployment[0] == "composed" else "driver"
    proc = subprocess.Popen([str(MAGREHAB), "session", "start", "--sim", *deployment[1], "--duration", "3",
                             "--no-status",
                             "--run-dir", str(run), "--viewer", "none", "--record", str(tmp_path / "s.rrd")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        pids = run / "pids.json"
        deadline = time.monotonic() + 60
        stopped = None
        while stopped is None and time.monotonic() < deadline and proc.poll() is None:
            with contextlib.suppress(OSError, ValueError):  # not written yet, or being replaced
                stopped = json.loads(pids.read_text()).get(hung)
            if stopped is None:
                time.sleep(0.005)
        assert stopped is not None, f"the {hung} was never launched"
        os.kill(stopped, signal.SIGSTOP)  # before its imports are done: it never reaches the bus
        out, err = proc.communicate(timeout=JOIN_RESTART_S + 90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out[-2000:] + err[-2000:]
    assert f"warning: node {hung} had not joined the bus {JOIN_RESTART_S:g} s after its start" in out, out
    assert "all nodes up" in out and "died unexpectedly" not in out + err, out
    assert json.loads(pids.read_text())[hung] != stopped
    assert not Path(f"/proc/{stopped}").exists(), f"the hung {hung} is still running"  # killed and reaped


@pytest.mark.parametrize("how", ["stdout closed", "SIGHUP"])
def test_losing_the_operator_console_ends_the_session_cleanly(tmp_path: Path, how: str) -> None:
    """The launcher's reader going away (a closed pipe) or its terminal hanging up (SIGHUP: a dropped SSH
    session) ends the session as Ctrl-C does: motor stopped, every node stopped, the recording closed. Before,
    the first left a Zenoh panic and the second the default SIGHUP death, each with six nodes running on."""
    from magrehab.viz.recordings import has_footer

    run, rec = tmp_path / "run", tmp_path / "s.rrd"
    # The status lines (stdout is a pipe: one a second) say when the supervisor runs the protocol: a session
    # ended before that exits 1 ("the protocol never ran"), which is not what this test is about.
    proc = subprocess.Popen([str(MAGREHAB), "session", "start", "--sim", "--duration", "60",
                             "--run-dir", str(run), "--viewer", "none", "--record", str(rec)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pids: dict[str, int] = {}
    try:
        deadline = time.monotonic() + 60
        while "all nodes up" not in (line := proc.stdout.readline()):
            assert line and time.monotonic() < deadline, "the session never came up"
        pids = json.loads((run / "pids.json").read_text())
        while "supervisor running" not in (line := proc.stdout.readline()):
            assert line and time.monotonic() < deadline, "the supervisor never ran the protocol"
        if how == "SIGHUP":
            proc.send_signal(signal.SIGHUP)
            out = proc.stdout.read()
        else:
            proc.stdout.close()
            out = ""
        proc.wait(timeout=45)
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        left = [n for n, p in pids.items() if Path(f"/proc/{p}").exists()]
        for n in left:
            os.kill(pids[n], signal.SIGKILL)
    assert proc.returncode == 0, err[-2000:]
    assert not left, f"nodes left running: {left}"
    assert "Traceback" not in err and "panicked" not in err, err[-2000:]
    if how == "SIGHUP":
        assert "ended: the operator's terminal hung up (SIGHUP)" in out and "motor stopped" in out, out[-1500:]
    else:
        assert "warning: the launcher's output went away (stdout closed): stopping the session" in err, err
    assert has_footer(rec)  # closed and finalized, as after any normal end


def test_a_missing_port_is_one_line_and_exit_2_before_anything_starts(tmp_path: Path) -> None:
    r = _start("--port", "/dev/nonexistent-magrehab", "--run-dir", str(tmp_path / "run"))
    assert r.returncode == 2, r.stdout + r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "no such device" in r.stderr, r.stderr
    assert "all nodes up" not in r.stdout and not (tmp_path / "run").exists()


@pytest.mark.parametrize(("flags", "says"), [
    (("--sim", "--loop-nice", "25"), "--loop-nice: expected a nice value -20..19, got 25"),
    (("--sim", "--isolate", "--loop-nice", "5"), "--loop-nice: only for the composed control loop"),
])
def test_a_bad_loop_nice_is_one_line_and_exit_2(tmp_path: Path, flags: tuple[str, ...], says: str) -> None:
    r = _start(*flags, "--run-dir", str(tmp_path / "run"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and says in r.stderr, r.stderr
    assert not (tmp_path / "run").exists()


def test_status_of_a_session_that_is_not_running_says_so_and_exits_1(tmp_path: Path) -> None:
    run = tmp_path / "old"
    run.mkdir()
    (run / "endpoints.json").write_text(json.dumps({"session": "old", "endpoints": {"cli": "tcp/127.0.0.1:9"}}))
    dead = subprocess.Popen(["true"])
    dead.wait()
    (run / "session.json").write_text(json.dumps({"session": "old", "mode": "sim", "launcher_pid": dead.pid}))
    r = subprocess.run([str(MAGREHAB), "session", "status", "--endpoints", str(run / "endpoints.json")],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "session old is not running" in r.stderr, r.stderr
