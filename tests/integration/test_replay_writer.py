"""A composed replay's file writer in a process of its own (app/replay_recorder.py ``FileWriter``): OUT holds what
the inline recorder writes (every entity, every row, ``/meta/closed``), and a writer that dies is one line and
exit 1, never a traceback or a hang."""

from __future__ import annotations

import gc
import math
from collections import Counter
from pathlib import Path

import pytest
import rerun as rr
from magrehab.viz.recordings import CLOSED_ENTITY, read_recording, verify
from magrehab.viz.replay_diff import decision_differences, estimate_differences

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "recordings" / "sample-spasm-laser.rrd"


def _replay(tmp: Path, name: str, writer: object) -> tuple[int, Path]:
    from magrehab.app.replay_plan import prepare_replay, run_replay

    out = tmp / f"{name}.rrd"
    plan = prepare_replay(SAMPLE, session=f"t-{name}", speed=math.inf, from_s=0.0, to_s=math.inf, loop=False,
                          record=out, viewer="none", bind="127.0.0.1", run_dir=tmp / f"run-{name}",
                          status_panel=False, recordings_dir=tmp)
    try:
        return run_replay(plan, writer), out
    finally:
        gc.unfreeze()


def _rows(path: Path) -> Counter[tuple[str, str]]:
    """(entity, column) → rows over the file's chunks (timelines and components alike)."""
    rows: Counter[tuple[str, str]] = Counter()
    for c in rr.chunk.RrdReader(str(path)).stream().to_chunks():
        b = c.to_record_batch()
        for name in b.schema.names:
            rows[(c.entity_path, name)] += b.num_rows
    return rows


@pytest.mark.integration
def test_the_writer_process_writes_what_the_inline_recorder_writes(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    from magrehab.app.replay_recorder import FileWriter

    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    code_inline, inline = _replay(tmp_path, "inline", None)
    code_process, process = _replay(tmp_path, "process", FileWriter())
    assert code_inline == 0 and code_process == 0
    for out in (inline, process):
        ok, line = verify(out)
        assert ok, line
    a, b = _rows(inline), _rows(process)
    assert any(entity == CLOSED_ENTITY for entity, _c in b)  # a clean end
    assert len(a) > 50 and a == b  # the same entities, columns and rows (static ones included)
    ra, rb = read_recording(inline), read_recording(process)
    assert estimate_differences(ra, rb) == [] and decision_differences(ra, rb) == []
    assert len(rb.estimates["seq"]) == len(rb.samples["seq"]) > 1000


@pytest.mark.integration
def test_a_writer_that_died_is_one_line_and_exit_1(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from magrehab.app.replay_recorder import FileWriter

    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    writer = FileWriter()
    writer.proc.kill()
    writer.proc.wait()
    code, _out = _replay(tmp_path, "dead", writer)
    err = capsys.readouterr().err
    assert code == 1
    assert "the replay's file writer failed" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.integration
def test_a_replay_killed_mid_way_leaves_a_readable_file_of_what_it_had_replayed(tmp_path: Path) -> None:
    """SIGKILL to a paced composed replay: its writer process sees the pipe close, writes every message it had
    been sent and ends the file (footer, no ``/meta/closed``): ``rerun rrd verify`` accepts it, and it holds the
    estimates of a first part of the recording (a killed viz node's file, docs/recordings.md)."""
    import os
    import signal
    import subprocess
    import time

    from magrehab.viz.recordings import closed_cleanly

    out = tmp_path / "killed.rrd"
    env = dict(os.environ, HOME=str(tmp_path / "home"))
    env.pop("DISPLAY", None)
    proc = subprocess.Popen([str(ROOT / ".venv" / "bin" / "magrehab"), "replay", str(SAMPLE), "--speed", "2",
                             "--record", str(out), "--no-progress", "--run-dir", str(tmp_path / "run")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout is not None
        for line in proc.stdout:  # the loop has started
            if "replaying" in line:
                break
        sizes = [out.stat().st_size if out.exists() else 0]
        deadline = time.monotonic() + 60  # the 21 s sample at 2×: a file write every 0.5 s for ~10 s
        while len(set(sizes)) < 4 and time.monotonic() < deadline:  # three writes after the first bytes
            time.sleep(0.05)
            sizes.append(out.stat().st_size if out.exists() else 0)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    deadline = time.monotonic() + 60  # the writer process finishes the file after the replay died
    while not verify(out)[0] and time.monotonic() < deadline:
        time.sleep(0.2)
    ok, line = verify(out)
    assert ok, line
    assert not closed_cleanly(out)
    rec, whole = read_recording(out), read_recording(SAMPLE)
    samples = [int(q) for q in rec.samples["seq"]]
    estimated = {int(q) for q in rec.estimates["seq"]}
    assert 0 < len(samples) < len(whole.samples["seq"])
    assert samples == [int(q) for q in whole.samples["seq"][:len(samples)]]  # a first part, in order
    assert estimated == {q for q in samples if q <= max(estimated)}  # each estimated, up to the last sent
