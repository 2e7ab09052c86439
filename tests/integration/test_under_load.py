"""A 200 Hz session under ordinary load: ``session status`` every few seconds (as an operator would, not niced)
and one busy-loop process at default priority beside it. Nothing may latch a fault and no sample may be lost.

The short version of the 10-minute run in docs/control-loop.md (``MAGREHAB_UNDER_LOAD_S=600`` runs that one);
it runs against the default (composed) deployment, which is what ``session start`` and ``make run`` give a new user.
"""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from support.session_harness import MAGREHAB, LiveSession, slow_strokes

pytestmark = pytest.mark.integration

SESSION_S = float(os.environ.get("MAGREHAB_UNDER_LOAD_S", "24"))
STATUS_EVERY_S = 4.0 if SESSION_S < 60 else 5.0
STATUS_TIMEOUT_S = 30.0
BUSY = "while True:\n    pass\n"
STROKES = slow_strokes(max(20, int(SESSION_S / 16) + 4))  # one stroke out and back is ~17 s: moving throughout


@pytest.mark.timeout(max(600, int(3 * SESSION_S) + 120))
def test_a_200hz_session_with_status_queries_and_a_busy_process_latches_nothing(tmp_path: Path) -> None:
    busy = subprocess.Popen([sys.executable, "-c", BUSY])
    try:  # the busy process goes however the session fails, even before it is up
        live = LiveSession(tmp_path, "load", STROKES, rate_hz=200,
                           duration_s=max(600.0, 2 * SESSION_S), keep_samples=False)
        statuses: list[int] = []
        try:
            end = time.monotonic() + SESSION_S
            while time.monotonic() < end:
                r = subprocess.run([str(MAGREHAB), "session", "status", "--endpoints", str(live.endpoints)],
                                   capture_output=True, text=True, timeout=STATUS_TIMEOUT_S)
                statuses.append(r.returncode)
                assert r.returncode == 0, r.stdout + r.stderr
                assert r.stdout.startswith(f"session     {live.name}") and "no SupervisorState heard" not in \
                    r.stdout, r.stdout
                time.sleep(STATUS_EVERY_S)
            states = [st for _, st in live.states]
            seqs = list(live.sample_seqs)
            link = live.link[-1][1] if live.link else None
            code = live.stop()
        finally:
            live.close()
    finally:
        busy.kill()
        busy.wait()
    faults = [(st.state, st.reason) for st in states if st.state == "fault" or st.faults]
    print(f"under load: {len(statuses)} status queries, {len(seqs)} samples seen, states "
          f"{sorted({st.state for st in states})}, link gaps {link.seq_gaps if link else '-'}")
    assert code == 0, live.out[-5:] + live.err
    assert any(st.state == "running" for st in states)
    assert not faults, faults[:5]
    assert link is not None and link.seq_gaps == 0, link
    gaps = [(a, b) for a, b in itertools.pairwise(seqs) if b != a + 1]
    assert not gaps, gaps[:10]
