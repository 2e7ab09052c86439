"""``magrehab report`` on the committed sample: evaluate-style keys, sane figures, plots, bad input exit 2."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
from magrehab.app.report import repetitions_from_targets, report, reversals
from magrehab.viz.recordings import read_recording

ROOT = Path(__file__).resolve().parents[2]
MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"
SAMPLE = ROOT / "recordings" / "sample-spasm-laser.rrd"
EVALUATE_KEYS = {"name", "path", "protocol", "duration_s", "samples", "sample_period_s", "coupled_fraction",
                 "rmse_m", "rmse_coupled_m", "mode_switches", "max_switch_jump_sigma", "laser_resets",
                 "detachments", "false_detachments", "false_detections_s", "faults", "transitions",
                 "end_stop_hits", "final_state"}
"""The per-scenario keys of ``magrehab evaluate --json`` (app/evaluation.py run_scenario)."""


@pytest.fixture(scope="module")
def figures() -> dict:
    return report(read_recording(SAMPLE))


def test_evaluate_keys_and_table_shape(figures) -> None:
    assert set(figures) >= EVALUATE_KEYS
    for table in ("rmse_m", "rmse_coupled_m"):
        assert set(figures[table]) == {"sensor", "sensorless", "fused", "follow_baseline"}
        assert set(figures[table]["follow_baseline"]) == {"x2"}
    assert set(figures["detachments"][0]) == {"true_s", "detected_s", "reattached_s", "laser_blocked", "fault_s",
                                              "depth_mm"}


def test_figures_are_sane(figures) -> None:
    c = figures["rmse_coupled_m"]
    assert c["sensor"]["x2"] < c["follow_baseline"]["x2"] / 2  # beats "x2 = x1" while coupled
    assert c["sensor"]["x1"] < 1e-4  # encoder-limited
    (d,) = figures["detachments"]
    assert 0 <= d["detected_s"] - d["true_s"] < 0.1  # detection latency
    assert 0 < d["reattached_s"] - d["detected_s"] < 3.0  # recovery time
    assert d["depth_mm"] > 5.0  # the sample's spasm parts the magnets: no graze
    assert figures["false_detachments"] == 0 and figures["faults"] == [] and figures["end_stop_hits"] == 0
    (w,) = figures["laser_blocked_windows"]
    assert w["sensorless_fraction"] > 0.9  # the laser-blocked window ran on the sensorless filter
    assert 15 < figures["duration_s"] < 40 and figures["participant"] == "SAMPLE"
    assert figures["distance_travelled_m"] > 0 and figures["repetitions"] >= 1
    assert [a["action"] for a in figures["operator_actions"]] == ["stop"]
    assert figures["link"]["crc_errors"] == 0


def test_repetitions_and_reversals() -> None:
    assert repetitions_from_targets([0.4, 0.4, 0.3, 0.3, 0.4, 0.3]) == 2
    import numpy as np

    x = np.concatenate([np.linspace(0.3, 0.4, 50), np.linspace(0.4, 0.3, 50), np.linspace(0.3, 0.4, 50)])
    assert reversals(x) == 2


@pytest.mark.integration
def test_cli_json_and_plots(tmp_path: Path) -> None:
    r = subprocess.run([str(MAGREHAB), "report", str(SAMPLE), "--json", "--plots", str(tmp_path / "plots")],
                       capture_output=True, text=True, timeout=120, check=False,
                       env=dict(os.environ, MPLCONFIGDIR=str(tmp_path / "mpl")))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) >= EVALUATE_KEYS
    names = sorted(Path(p).name for p in out["plots"])
    assert names == ["detachment_1.png", "positions.png", "rmse_over_time.png"]
    for p in out["plots"]:
        data = Path(p).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


@pytest.mark.integration
def test_bad_input_is_one_line_and_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(os.urandom(2000))
    truncated = tmp_path / "cut.rrd"
    truncated.write_bytes(SAMPLE.read_bytes()[:100])
    for f in (tmp_path / "missing.rrd", bad, truncated):
        r = subprocess.run([str(MAGREHAB), "report", str(f), "--json"], capture_output=True, text=True,
                           timeout=60, check=False)
        assert r.returncode == 2, (f, r.stdout, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr


@pytest.mark.integration
def test_a_file_missing_its_last_bytes_is_reported_with_a_warning_naming_recover(tmp_path: Path) -> None:
    cut = tmp_path / "cut7.rrd"
    cut.write_bytes(SAMPLE.read_bytes()[:-7])
    r = subprocess.run([str(MAGREHAB), "report", str(cut), "--json"], capture_output=True, text=True, timeout=120,
                       check=False)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["finished"] is False
    warning = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warning) == 1 and f"magrehab recover {cut}" in warning[0], r.stderr
    whole = subprocess.run([str(MAGREHAB), "report", str(SAMPLE), "--json"], capture_output=True, text=True,
                           timeout=120, check=False)
    assert whole.returncode == 0 and "warning" not in whole.stderr, whole.stderr
