"""Replay: the schedule (pure) and, integration-marked, determinism of ``magrehab replay`` on real processes.

Determinism (docs/replay.md): the same recording replayed twice gives bit-identical estimates and the same
supervisor decisions; a replay's estimates are bit-identical to the live session's; the new file verifies.
"""

from __future__ import annotations

import math
import os
import subprocess
import time
from pathlib import Path

import pytest
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.messages import Control, Event, Sample, Setpoint
from magrehab.viz.raw_messages import message_from_row, without_log_columns
from magrehab.viz.recordings import read_recording, verify
from magrehab.viz.replay import build_schedule, due_s, shifted
from magrehab.viz.replay_diff import decision_differences, decisions, estimate_differences
from magrehab.viz.replay_flow import parse_speed
from support.session_harness import SLOW_STROKES, LiveSession

ROOT = Path(__file__).resolve().parents[2]
MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"
SAMPLE = ROOT / "recordings" / "sample-spasm-laser.rrd"


@pytest.fixture(scope="module")
def sample_rec():
    return read_recording(SAMPLE)


def _env(tmp: Path) -> dict[str, str]:
    env = dict(os.environ, HOME=str(tmp / "home"))
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    return env


def _replay(src: Path, out: Path, tmp: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(MAGREHAB), "replay", str(src), "--speed", "max", "--record", str(out),
                           "--no-progress", "--run-dir", str(tmp / f"run-{out.stem}"), *extra],
                          capture_output=True, text=True, env=_env(tmp), timeout=120, check=False)


# -- the schedule (pure) -------------------------------------------------------------------------------------
def test_setpoint_goes_just_before_the_sample_of_its_seq(sample_rec) -> None:
    sc = build_schedule(sample_rec)
    items = sc.items
    setpoints = [i for i, it in enumerate(items) if it.topic == "setpoint"]
    assert setpoints
    for i in setpoints:
        nxt = next(it for it in items[i + 1:] if it.topic == "sample")
        assert nxt.message.seq == items[i].message.seq
    samples = [it.message.seq for it in items if it.topic == "sample"]
    assert samples == sorted(samples) and len(samples) == sc.samples == len(sample_rec.samples["seq"])


def test_outputs_and_housekeeping_are_not_republished_operator_controls_are_barriers(sample_rec) -> None:
    items = build_schedule(sample_rec).items
    events = [it.message for it in items if it.topic == "events"]
    assert all(isinstance(e, Event) and e.source not in ("estimator", "supervisor", "viz") for e in events)
    assert not any(e.kind == "node_status" for e in events)
    controls = [it for it in items if it.topic == "control"]
    assert all(isinstance(c.message, Control) and c.message.origin == "operator" and c.barrier for c in controls)
    assert {it.topic for it in items} <= {"sample", "setpoint", "truth", "events", "control", "device_event",
                                          "link_status", "inject"}


def test_from_to_window_and_pacing(sample_rec) -> None:
    sc = build_schedule(sample_rec, 5.0, 10.0)
    assert sc.span_s == pytest.approx(5.0, abs=0.006)
    assert due_s(sc.first_time_us + 2_000_000, sc.first_time_us, 4.0) == pytest.approx(0.5)
    assert due_s(sc.last_time_us, sc.first_time_us, math.inf) == 0.0
    with pytest.raises(ValueError, match="no samples"):
        build_schedule(sample_rec, 1000.0, 1001.0)


def test_loop_pass_continues_seq_and_device_time(sample_rec) -> None:
    sc = build_schedule(sample_rec, 0.0, 1.0)
    first = next(it for it in sc.items if it.topic == "sample")
    later = shifted(first, sc.seq_period, sc.time_period_us)
    assert later.message.seq == sc.last_seq + 1
    assert later.message.device_time_us > sc.last_time_us


def test_raw_rows_become_the_messages_again(sample_rec) -> None:
    rows = sample_rec.messages("sample")
    assert message_from_row(Sample, without_log_columns(rows[10])) == sample_rec.sample_messages()[10]
    sp = message_from_row(Setpoint, without_log_columns(sample_rec.messages("setpoint")[0]))
    assert isinstance(sp, Setpoint)


def test_speed_flag() -> None:
    assert parse_speed("max") == math.inf and parse_speed("2.5") == 2.5
    for bad in ("0", "-1", "fast", "nan"):
        with pytest.raises(UserInputError):
            parse_speed(bad)


def test_a_window_the_pairing_ring_cannot_keep_deterministic_is_refused(tmp_path: Path) -> None:
    """Beyond KEPT - EARLIER_SETPOINT_SPAN set-points ahead, the earlier-set-point search could read a slot a
    later set-point overwrote: the replay node refuses such a window before reading anything."""
    from magrehab.nodes import replay as replay_node

    missing = str(tmp_path / "missing.rrd")
    for window in (0, replay_node.WINDOW_MAX + 1, 200):
        with pytest.raises(UserInputError, match=f"--window {window}: expected 1-"):
            replay_node.main(["--session", "x", "--recording", missing, "--window", str(window)])
    with pytest.raises(UserInputError, match="recording not found"):  # the largest allowed gets past the check
        replay_node.main(["--session", "x", "--recording", missing, "--window", str(replay_node.WINDOW_MAX)])


# -- processes ---------------------------------------------------------------------------------------------
@pytest.mark.integration
def test_bad_input_is_one_line_and_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"not a recording at all")
    for args in ([str(tmp_path / "missing.rrd")], [str(bad)], [str(SAMPLE), "--speed", "0"],
                 [str(SAMPLE), "--loop", "--speed", "max"], [str(SAMPLE), "--from", "500"]):
        r = subprocess.run([str(MAGREHAB), "replay", *args, "--no-progress", "--record", str(tmp_path / "o.rrd")],
                           capture_output=True, text=True, env=_env(tmp_path), timeout=60, check=False)
        assert r.returncode == 2, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr


@pytest.mark.integration
def test_replaying_the_sample_twice_gives_identical_estimates_and_decisions(tmp_path: Path, sample_rec) -> None:
    outs = [tmp_path / "A.rrd", tmp_path / "B.rrd"]
    for out in outs:
        r = _replay(SAMPLE, out, tmp_path)
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
        assert "drained=True" in r.stdout
        ok, line = verify(out)
        assert ok, line
    a, b = (read_recording(p) for p in outs)
    assert estimate_differences(a, b) == []
    assert estimate_differences(sample_rec, a) == []  # the sample's estimates: the recorded ones, bit for bit
    assert decision_differences(a, b) == []
    d = decisions(a)
    assert [t[2] for t in d["transitions"]][:4] == ["start", "prealarm", "detached", "reattached"]
    # The sample is a live session: the replay takes the same decisions as the live supervisor did,
    # including the operator's stop that ended it (republished as a barrier after the sample the recorder
    # had seen last, which is where the live supervisor acted on it too).
    live = decisions(sample_rec)
    assert d["transitions"] == live["transitions"]
    assert d["transitions"][-1][2] == "stop"
    # Commands: the same up to that stop; after it the live supervisor also sent wall-clock-paced stop
    # heartbeats (a replay has no wall clock to pace them by).
    stop_us = live["transitions"][-1][0]
    stop_seq = next(int(q) for q, t in zip(sample_rec.samples["seq"], sample_rec.samples["device_time_us"],
                                          strict=True) if t >= stop_us)
    n = len([c for c in live["commands"] if c[0] < stop_seq])
    assert d["commands"][:n] == live["commands"][:n]
    first, last = int(a.samples["seq"][0]), int(a.samples["seq"][-1])
    assert {c[0] for c in d["commands"]} == set(range(first, last + 1))  # one command per sample, at least


@pytest.mark.integration
def test_a_file_flush_that_times_out_mid_replay_is_counted_and_the_replay_completes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], sample_rec) -> None:
    """A loaded machine: rerun's flush to the OS outlasts its timeout mid-replay (its RuntimeError); the columns
    were sent, so the replay goes on, says so in one line, and OUT is complete (no traceback, exit 0)."""
    import gc

    from magrehab.app import replay_recorder
    from magrehab.app.replay_plan import prepare_replay, run_replay
    from magrehab.viz.batching import StreamBatcher

    real = StreamBatcher.write_file
    calls = []

    def write_then_time_out(self: StreamBatcher, timeout_s: float) -> None:
        real(self, timeout_s)
        calls.append(timeout_s)
        if len(calls) == 1:
            raise RuntimeError("Flush timed out - not all log messages were sent")

    monkeypatch.setattr(StreamBatcher, "write_file", write_then_time_out)
    # A write mid-replay whatever the machine's speed: every 0.5 s, an idle one replays the 21 s sample in less
    monkeypatch.setattr(replay_recorder, "FILE_WRITE_PERIOD_S", 0.0)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    out = tmp_path / "out.rrd"
    plan = prepare_replay(SAMPLE, session="t-flush", speed=math.inf, from_s=0.0, to_s=math.inf, loop=False,
                          record=out, viewer="none", bind="127.0.0.1", run_dir=tmp_path / "run", status_panel=False,
                          recordings_dir=tmp_path)
    try:
        code = run_replay(plan)  # in this process, as the composed replay runs (the CLI's gc.disable aside)
    finally:
        gc.unfreeze()
    text = capsys.readouterr().out
    assert len(calls) >= 2 and code == 0, text[-2000:]
    assert "1 file flushes took over" in text and "drained=True" in text
    ok, line = verify(out)
    assert ok, line
    assert estimate_differences(sample_rec, read_recording(out)) == []


@pytest.mark.integration
def test_the_isolated_replay_decides_as_the_composed_one(tmp_path: Path, sample_rec) -> None:
    """``--isolate`` (a replay node, the estimator and supervisor nodes over the bus) and the composed default (one
    process, no bus): the same estimates, commands and transitions, and reports that agree."""
    outs = {"composed": tmp_path / "C.rrd", "isolated": tmp_path / "I.rrd"}
    for how, out in outs.items():
        r = _replay(SAMPLE, out, tmp_path, *(["--isolate"] if how == "isolated" else []))
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
        assert "drained=True" in r.stdout and ("composed: one loop" in r.stdout) == (how == "composed")
        assert verify(out)[0]
    c, i = (read_recording(p) for p in outs.values())
    assert estimate_differences(c, i) == []
    assert estimate_differences(sample_rec, c) == []
    dc, di = decisions(c), decisions(i)
    assert dc["transitions"] == di["transitions"]
    # the isolated supervisor's watch also sends stop heartbeats before the first estimate (wall-clock paced)
    assert [x for x in dc["commands"] if x[0] >= 0] == [x for x in di["commands"] if x[0] >= 0]
    reports = [subprocess.run([str(MAGREHAB), "report", str(p), "--json"], capture_output=True, text=True,
                              env=_env(tmp_path), timeout=120, check=True).stdout for p in outs.values()]
    import json

    a, b = (json.loads(t) for t in reports)
    for key in ("rmse_m", "detachments", "false_detachments", "transitions", "final_state", "faults",
                "mode_switches"):
        assert a[key] == b[key], key


@pytest.mark.integration
def test_replay_of_a_fresh_live_session_reproduces_its_live_estimates(tmp_path: Path,
                                                                     deployment: tuple[str, tuple[str, ...]]) -> None:
    """Deterministic whichever deployment recorded it: the replay's estimates are the live ones."""
    live = tmp_path / "R.rrd"
    r = subprocess.run([str(MAGREHAB), "session", "start", "--sim", *deployment[1], "--duration", "5", "--viewer",
                        "none", "--no-status", "--record", str(live), "--run-dir", str(tmp_path / "run-live"),
                        "--scenario", str(ROOT / "scenarios" / "spasm.toml"), "--protocol",
                        str(ROOT / "protocols" / "short-demo.toml")],
                       capture_output=True, text=True, env=_env(tmp_path), timeout=120, check=False)
    assert live.exists(), r.stdout[-2000:] + r.stderr[-2000:]
    r2 = _replay(live, tmp_path / "R2.rrd", tmp_path)
    assert r2.returncode == 0, r2.stdout[-2000:] + r2.stderr[-2000:]
    rec, rec2 = read_recording(live), read_recording(tmp_path / "R2.rrd")
    assert len(rec.estimates["seq"]) > 500
    assert estimate_differences(rec, rec2) == []
    assert verify(tmp_path / "R2.rrd")[0]




@pytest.mark.integration
def test_operator_controls_of_a_live_session_land_where_the_live_supervisor_acted(
        tmp_path: Path, deployment: tuple[str, tuple[str, ...]]) -> None:
    """Pause, resume and stop during a live session, in either deployment: the replay takes the same transitions
    at the same device times. (The composed loop runs ahead of the recorder: placed where the recorder saw it,
    a control landed a sample or more before the live supervisor had acted on it.)"""
    for attempt in range(2):
        # A session a loaded host starves into a staleness fault (the isolated scheduler's set-points 150 ms
        # late) refuses the controls, rightly: that is not what this checks, so it runs once more.
        live = LiveSession(tmp_path, "ctl", SLOW_STROKES, extra_args=deployment[1],
                           keep_samples=False)
        try:
            live.wait_for(lambda s=live: s.state() is not None and s.state().state == "running", 30, "running")
            for action in ("pause", "resume", "stop"):
                time.sleep(1.0)
                out = live.cli("session", action, expect=None)
                stale = any(st.state == "fault" and "stale" in st.reason for _, st in live.states)
                if "refused" in out and attempt == 0 and stale:
                    break
                assert "refused" not in out, out
            else:
                time.sleep(0.5)
                live.stop()
                break
        finally:
            live.close()
    r = _replay(live.record, tmp_path / "R2.rrd", tmp_path)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    def operator_transitions(path: Path) -> list[tuple]:
        return [t for t in decisions(read_recording(path))["transitions"] if t[2] in ("pause", "resume", "stop")]

    recorded, replayed = operator_transitions(live.record), operator_transitions(tmp_path / "R2.rrd")
    assert [t[2] for t in recorded] == ["pause", "resume", "stop"]
    assert replayed == recorded  # same device time, same states (the isolated autostart's time may differ)
