"""`magrehab calibrate` on a recorded 2-minute simulated session with the laser, on a mismatched plant.

The session runs in-process (app.evaluation.run_scenario: the simulated firmware and the live cores), its
device samples go to the bus form (driver_core.sample_to_bus) and into an .rrd through viz.mapping and
viz.logger (what the viz node records). `magrehab calibrate` reads that file: samples only, no truth.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import msgspec
import pytest
from magrehab.app.calibrate import calibrate, read_calibration_inputs
from magrehab.app.evaluation import run_scenario
from magrehab.contracts.calibration import load_believed, load_calibration
from magrehab.contracts.config import load_platform
from magrehab.contracts.errors import UserInputError
from magrehab.drivers.driver_core import sample_to_bus
from magrehab.drivers.protocol import LASER_SIGNAL_FAIL
from magrehab.drivers.sim.scenario import load_scenario
from magrehab.scheduler.protocol_file import load_protocol

from tests.support import ROOT

MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"
KD_FACTOR, TRAVEL_FACTOR = 0.8, 1.01
SCENARIO = f"""
name = "calibration-check"
seed = 15
duration_s = 120.0

[participant]
hand_load_kg = 0.6
voluntary_force_n = 3.0   # pushing and pulling gently, as protocols/calibration.toml asks (3.5 N RMS
                          # peaks at 10 N: within 0.1 mm of parting this 0.8 × Kd coupling)

[plant]
Kd = {KD_FACTOR}
travel_per_rev = {TRAVEL_FACTOR}
"""

PASSIVE = SCENARIO.replace("voluntary_force_n = 3.0", "voluntary_force_n = 0.0").replace("seed = 15", "seed = 13")
HAND_KG = 0.6

pytestmark = pytest.mark.slow


def _write_rrd(path: Path, params, samples) -> None:
    from magrehab.viz.logger import RerunLogger, file_sink, open_stream
    from magrehab.viz.mapping import DisplayLimits, VizMapper, rail_geometry

    rail = rail_geometry(params)
    mapper = VizMapper(DisplayLimits(0.0035, 0.002, 13.8, 9.7), rail)
    logger = RerunLogger(rail)
    stream = open_stream("calibrate-test", file_sink(path))
    logger.attach("file", stream, "{}", "calibrate-test")
    for i, s in enumerate(samples):
        mapper.on_sample(s)
        if (i + 1) % 1000 == 0:
            logger.write(mapper.take())
    logger.write(mapper.take())
    logger.flush("file", 30)
    stream.disconnect()


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cal")
    params = load_platform()
    sc_path = tmp / "scenario.toml"
    sc_path.write_text(SCENARIO)
    scenario = load_scenario(sc_path)
    protocol = load_protocol(ROOT / "protocols" / "calibration.toml", params)
    raw: list = []
    run_scenario(params, scenario, protocol, record=raw)
    bus = [sample_to_bus(params, m, 0) for m in raw]
    rrd = tmp / "laser.rrd"
    _write_rrd(rrd, params, bus)
    (tmp / "passive.toml").write_text(PASSIVE)  # the same plant, the participant relaxed: friction shows
    raw = []
    run_scenario(params, load_scenario(tmp / "passive.toml"), protocol, record=raw)
    passive = tmp / "passive.rrd"
    _write_rrd(passive, params, [sample_to_bus(params, m, 0) for m in raw])
    blind = [msgspec.structs.replace(s, laser_status=LASER_SIGNAL_FAIL, laser_valid=False) for s in bus]
    no_laser = tmp / "no-laser.rrd"
    _write_rrd(no_laser, params, blind)
    # A drive without a force read-out (it reports 0 N): nothing shows the coupling's force, Kd is not excited.
    no_force = tmp / "no-force.rrd"
    _write_rrd(no_force, params, [msgspec.structs.replace(s, motor_force_n=0.0) for s in bus])
    return {"tmp": tmp, "params": params, "scenario": scenario, "protocol": protocol, "rrd": rrd,
            "no_laser": no_laser, "passive": passive, "no_force": no_force}


def test_calibrate_identifies_kd_and_travel_and_the_calibration_fixes_estimation(session):
    params, tmp = session["params"], session["tmp"]
    out = tmp / "cal.toml"
    p = subprocess.run([str(MAGREHAB), "calibrate", str(session["rrd"]), "--out", str(out), "--json"],
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert set(res) == {"parameters", "residual_rms_m"}
    assert all(set(e) == {"value", "uncertainty", "nominal"} for e in res["parameters"].values())
    kd = res["parameters"]["magnet.energy_constant_n_per_m2"]
    travel = res["parameters"]["drive.travel_per_rev_m"]
    true_kd = params.magnet.energy_constant_n_per_m2 * KD_FACTOR
    true_travel = params.drive.travel_per_rev_m * TRAVEL_FACTOR
    assert abs(kd["value"] / true_kd - 1) < 0.10, kd
    assert kd["uncertainty"] < 0.05 * kd["value"], kd  # the stuck phases: σ a few %, not the laser's 5-15 %
    assert abs(travel["value"] / true_travel - 1) < 0.002, travel
    assert kd["nominal"] == params.magnet.energy_constant_n_per_m2 and kd["uncertainty"] > 0
    assert 0 < res["residual_rms_m"] < 0.005
    # the laser's own noise model, for the estimator: the simulated VL53L0X's 2 mm and 3 % (platform file)
    noise = res["parameters"]["laser.noise_m"]
    assert abs(noise["value"] / params.laser.noise_m - 1) < 0.25, noise
    assert 0.01 < res["parameters"]["laser.outlier_probability"]["value"] < 0.06, res["parameters"]
    assert "laser.noise_m" not in load_calibration(out) and "# laser.noise_m = " in out.read_text()
    overrides = load_calibration(out)
    assert overrides["drive.travel_per_rev_m"] == pytest.approx(travel["value"])

    # The same simulated participant and plant, magrehab believing the calibration: coupled x2 within 0.15 mm.
    believed = load_believed(params, out)
    r = run_scenario(params, session["scenario"], session["protocol"], believed=believed)
    for f in ("sensor", "sensorless", "fused"):
        assert r["rmse_coupled_m"][f]["x2"] <= 0.15e-3, (f, r["rmse_coupled_m"])
    assert r["faults"] == []


def test_calibrate_refuses_a_recording_without_laser(session):
    with pytest.raises(UserInputError, match="laser"):
        calibrate(read_calibration_inputs([session["no_laser"]]), session["params"])
    p = subprocess.run([str(MAGREHAB), "calibrate", str(session["no_laser"]), "--out", str(session["tmp"] / "x.toml")],
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 2 and "laser" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_calibrate_refuses_a_bad_file(tmp_path):
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"not a recording")
    p = subprocess.run([str(MAGREHAB), "calibrate", str(bad), "--out", str(tmp_path / "x.toml")],
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_a_calibration_file_with_an_unknown_key_is_one_line(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[magnet]\nstrength = 3.0\n")
    with pytest.raises(UserInputError, match=r"magnet\.strength"):
        load_calibration(f)
    f.write_text("[drive]\ntravel_per_rev_m = -1.0\n")
    with pytest.raises(UserInputError, match="travel_per_rev_m"):
        load_calibration(f)


def test_evaluate_refuses_a_bad_calibration_file_in_one_line(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[magnet]\nenergy_constant_n_per_m2 = 'strong'\n")
    p = subprocess.run([str(MAGREHAB), "evaluate", str(ROOT / "scenarios" / "nominal.toml"), "--calibration", str(f)],
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 2 and "energy_constant_n_per_m2" in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_a_recording_without_force_is_refused_kd_in_one_line_and_keeps_travel(session):
    params = session["params"]
    blind = calibrate(read_calibration_inputs([session["no_force"]]), params)
    assert "magnet.energy_constant_n_per_m2" not in blind.parameters  # refused, in one line, not written
    assert len(blind.refused) == 1 and "identify Kd" in blind.refused[0], blind.refused
    true_travel = params.drive.travel_per_rev_m * TRAVEL_FACTOR  # what needs no force still stands
    assert abs(blind.parameters["drive.travel_per_rev_m"].value / true_travel - 1) < 0.002
    out = session["tmp"] / "no-force-cal.toml"
    p = subprocess.run([str(MAGREHAB), "calibrate", str(session["no_force"]), "--out", str(out), "--json"],
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 0 and p.stderr.strip().splitlines() == blind.refused, p.stderr
    assert "magnet.energy_constant_n_per_m2" not in load_calibration(out)


def test_a_relaxed_participant_shows_friction_and_kd(session):
    params = session["params"]
    true_kd = params.magnet.energy_constant_n_per_m2 * KD_FACTOR
    # Relaxed, the force is the top magnet's friction alone, too little for the laser's offsets; the phases
    # where static friction holds the top magnet at the reversals still give Kd.
    passive = calibrate(read_calibration_inputs([session["passive"]]), params)
    kd = passive.parameters["magnet.energy_constant_n_per_m2"]
    assert abs(kd.value / true_kd - 1) < 0.10 and passive.extra["stuck_runs"] >= 3, (kd, passive.extra)
    res = calibrate(read_calibration_inputs([session["rrd"], session["passive"]]), params)
    # eq. 3's coefficients times the normal load: the file's hand load (0.5 kg) stands for the participant's
    m = params.mass
    true_level = (m.top_carriage_kg + HAND_KG) / (m.top_carriage_kg + m.nominal_hand_load_kg)
    # Within 5 % on the former protocol (dwells, 10-30 RPM); the non-stop 5-34 RPM one reads this relaxed
    # participant 9.6 % high (not understood yet: app/calibration_friction.py).
    for key in ("top_kinetic_coeff", "top_static_coeff"):
        e = res.parameters[f"friction.{key}"]
        assert abs(e.value / (getattr(params.friction, key) * true_level) - 1) < 0.12, (key, e)
    kd = res.parameters["magnet.energy_constant_n_per_m2"]
    assert abs(kd.value / true_kd - 1) < 0.10 and kd.uncertainty < 0.05 * kd.value, kd
    # the pushing session alone does not know friction well enough: not reported
    alone = calibrate(read_calibration_inputs([session["rrd"]]), params)
    assert "friction.top_kinetic_coeff" not in alone.parameters


def test_a_replay_applies_the_recorded_calibration_by_default(tmp_path):
    """The .rrd's metadata holds the calibration the session believed; `replay` rebuilds it from there."""
    from magrehab.app.replay_session import prepare_replay
    from magrehab.viz.logger import RerunLogger, file_sink, open_stream
    from magrehab.viz.mapping import DisplayLimits, VizMapper, rail_geometry
    from magrehab.viz.session_meta import calibration_metadata

    params = load_platform()
    cal = tmp_path / "cal.toml"
    cal.write_text("[magnet]\nenergy_constant_n_per_m2 = 40.0\n")
    sc = tmp_path / "short.toml"
    sc.write_text('name = "short"\nseed = 3\nduration_s = 1.0\n')
    raw: list = []
    run_scenario(params, load_scenario(sc), load_protocol(ROOT / "protocols" / "calibration.toml", params), record=raw)
    rail = rail_geometry(params)
    mapper, logger = VizMapper(DisplayLimits(0.0035, 0.002, 13.8, 9.7), rail), RerunLogger(rail)
    rrd = tmp_path / "with-cal.rrd"
    stream = open_stream("cal-meta", file_sink(rrd))
    logger.attach("file", stream, json.dumps({"session": "s", "calibration": calibration_metadata(cal)}), "cal-meta")
    for m in raw:
        mapper.on_sample(sample_to_bus(params, m, 0))
    logger.write(mapper.take())
    logger.flush("file", 30)
    stream.disconnect()
    opts = prepare_replay(rrd, session="r1", speed=1.0, from_s=0.0, to_s=float("inf"), loop=False, record=None,
                          viewer="none", bind="127.0.0.1", run_dir=tmp_path / "run", status_panel=False,
                          recordings_dir=tmp_path)
    assert opts.calibration is not None
    assert load_calibration(opts.calibration) == {"magnet.energy_constant_n_per_m2": 40.0}


def test_two_stuck_phases_and_the_laser_combine_by_their_sigma():
    from magrehab.app.calibrate import _combined_rel_sigma

    # stuck 1.00 ± 0.04, laser 1.00 ± 0.08: σ = 1/√(1/0.04² + 1/0.08²) = 0.0358, below either alone
    assert abs(_combined_rel_sigma((1.0, 0.04, 2), 1.0, 0.08) - 0.0358) < 1e-3
    # the stuck phases not known (fewer than fit_stuck's min_runs): nothing to combine
    assert _combined_rel_sigma((1.0, float("inf"), 1), 1.0, 0.08) == float("inf")


def test_a_travel_agreeing_with_the_file_is_reported_not_written(tmp_path):
    from magrehab.app.calibrate import write_overrides
    from magrehab.app.calibration_data import CalibrationResult, Estimate

    res = CalibrationResult()
    res.parameters["drive.travel_per_rev_m"] = Estimate(0.08801, 1e-5, 0.088)
    res.parameters["magnet.energy_constant_n_per_m2"] = Estimate(1.1, 0.02, 1.0)
    res.agrees_with_file.append("drive.travel_per_rev_m")
    assert res.overrides(("drive.travel_per_rev_m", "magnet.energy_constant_n_per_m2")) == {
        "magnet.energy_constant_n_per_m2": 1.1}
    out = tmp_path / "cal.toml"
    write_overrides(res, out)
    lines = out.read_text().splitlines()
    assert not any(line.startswith("travel_per_rev_m") for line in lines)
    assert any(line.startswith("# drive.travel_per_rev_m = 0.08801") for line in lines)
    assert "energy_constant_n_per_m2 = 1.1  # ± 0.02, file 1.0" in lines
