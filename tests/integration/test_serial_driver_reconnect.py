"""The driver's reconnect path on a pty the test owns (its own module: the 1 kHz rig of test_serial_driver.py
must not run beside it)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest
from magrehab.contracts.bus import free_tcp_ports
from magrehab.contracts.keys import SessionKeys
from magrehab.drivers import protocol as proto
from test_serial_driver import (  # the shared rig helpers, not its tests
    START_TIMEOUT_S,
    FakeDevice,
    Probe,
    point,
    sample,
    start_driver,
    stop_process,
    wait_for,
)

pytestmark = pytest.mark.integration


def test_unplug_replug_reconnects_with_backoff_and_stops_on_sigterm(tmp_path: Path) -> None:
    session = f"drvpty{os.getpid()}"
    keys = SessionKeys(session)
    ports = dict(zip(("driver", "probe"), free_tcp_ports(2), strict=True))
    link = tmp_path / "ttyMAGREHAB"
    dev = FakeDevice()
    point(link, dev.path)
    driver = start_driver(session, str(link), ports)
    probe = Probe(ports, keys)
    try:
        # The port is open once STOP heartbeats arrive (no supervisor: the driver holds the motor stopped).
        stops = wait_for(lambda: [m for m in dev.received() if isinstance(m, proto.Command)], START_TIMEOUT_S,
                         "STOP heartbeats")
        assert all(not c.enable and c.velocity_mps == 0.0 for c in stops)
        wait_for(lambda: probe.status, 3, "probe joined")
        seq = 0
        for _ in range(20):
            dev.send(sample(seq))
            seq += 1
        wait_for(lambda: len(probe.samples) >= 20, 5, "samples from the fake device")
        ev0 = len(probe.events)
        dev.unplug()
        assert wait_for(lambda: probe.event("link_fault", ev0), 3, "link_fault").level == "error"
        time.sleep(0.5)  # a few failed reopen attempts (the symlink points at a vanished pty)
        dev = FakeDevice()
        point(link, dev.path)
        restored = wait_for(lambda: probe.event("link_restored", ev0), 5, "link_restored")
        assert restored.data["attempts"] >= 2
        n0 = len(probe.samples)
        for _ in range(20):
            dev.send(sample(seq))
            seq += 1
        wait_for(lambda: len(probe.samples) >= n0 + 20, 5, "samples after the reconnect")
        assert [s.seq for s in probe.samples[n0:n0 + 20]] == list(range(seq - 20, seq))
        wait_for(lambda: [m for m in dev.received() if isinstance(m, proto.Command)], 2, "STOP after reconnect")
        st = wait_for(lambda: [s for s in probe.status if s.connected and s.frames >= 40], 3, "status")[-1]
        assert st.seq_gaps == 0
    finally:
        code = stop_process(driver)
        probe.close()
    assert code == 0
    last = [m for m in dev.received() if isinstance(m, proto.Command)]
    assert last and not last[-1].enable and last[-1].velocity_mps == 0.0  # STOP before closing
    dev.unplug()
    assert "Traceback" not in driver.stderr.read()
