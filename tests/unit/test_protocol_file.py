"""Protocol files: every kind of mistake gives one precise line; the shipped protocols load as documented."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest
from magrehab.contracts.errors import UserInputError
from magrehab.scheduler.protocol_file import (
    MAX_DWELL_S,
    MAX_REPEAT,
    DwellStep,
    MoveStep,
    TrajectoryProtocol,
    load_protocol,
)

PROTOCOLS = Path(__file__).resolve().parents[2] / "protocols"

GOOD = """\
name = "t"
repeat = 2
start_m = 0.30

[[step]]
kind = "move"
to_m = 0.40
speed_rpm = 15

[[step]]
kind = "dwell"
duration_s = 1.0

[[step]]
kind = "move"
to_m = 0.30
speed_mps = 0.03
"""


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "proto.toml"
    p.write_text(textwrap.dedent(text))
    return p


def _error(tmp_path: Path, params, text: str) -> str:
    p = _write(tmp_path, text)
    with pytest.raises(UserInputError) as exc:
        load_protocol(p, params)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith(f"{p}: ")
    return msg


def test_good_file_converts_to_si(tmp_path, params):
    proto = load_protocol(_write(tmp_path, GOOD), params)
    assert isinstance(proto, TrajectoryProtocol)
    assert proto.name == "t" and proto.repeat == 2 and proto.start_m == 0.30
    assert proto.steps == (
        MoveStep(to_m=0.40, speed_mps=params.rpm_to_mps(15)), DwellStep(duration_s=1.0),
        MoveStep(to_m=0.30, speed_mps=0.03),
    )
    assert proto.path == str(tmp_path / "proto.toml")
    assert proto.total_distance_m == pytest.approx(2 * 0.2)


def test_defaults_repeat_and_start(tmp_path, params):
    proto = load_protocol(_write(tmp_path, 'name = "d"\n[[step]]\nkind = "dwell"\nduration_s = 2\n'), params)
    assert proto.repeat == 1
    assert proto.start_m == params.rail.home_m
    assert proto.total_distance_m == 0.0
    assert proto.nominal_duration_s(params) == 2.0


def test_nominal_duration_trapezoid_and_triangle(tmp_path, params):
    accel = 0.9 * params.limits.max_accel_mps2  # motion_profile.PLAN_ACCEL_FRACTION
    speed = 0.03
    long_ = load_protocol(_write(tmp_path, f"""
        name = "long"
        start_m = 0.1
        [[step]]
        kind = "move"
        to_m = 0.4
        speed_mps = {speed}
        """), params)
    assert long_.nominal_duration_s(params) == pytest.approx(0.3 / speed + speed / accel)
    short = load_protocol(_write(tmp_path, f"""
        name = "short"
        start_m = 0.1
        [[step]]
        kind = "move"
        to_m = 0.102
        speed_mps = {speed}
        """), params)
    assert short.nominal_duration_s(params) == pytest.approx(2 * (0.002 / accel) ** 0.5)


MOVE = '[[step]]\nkind = "move"\nto_m = 0.4\nspeed_rpm = 15\n'


@pytest.mark.parametrize(("text", "fragments"), [
    ('name = "x"\nrepaet = 2\n' + MOVE, ["repaet: unknown key", "name, repeat, start_m, step"]),
    ('name = "x"\n[[step]]\nkind = "move"\nto_m = 0.4\nspeed_rpm = 15\nacel = 1\n',
     ["step[0].acel: unknown key", "kind, to_m, speed_rpm, speed_mps"]),
    ('name = "x"\n[[step]]\nkind = "dwell"\nduration_s = 1\nto_m = 0.3\n',
     ["step[0].to_m: unknown key", "kind, duration_s"]),
    (MOVE, ["name: missing key", "non-empty string"]),
    ('name = ""\n' + MOVE, ["name: expected a non-empty string, got ''"]),
    ('name = 3\n' + MOVE, ["name: expected a non-empty string, got 3"]),
    ('name = "x"\nrepeat = 0\n' + MOVE, [f"repeat: expected an integer in [1, {MAX_REPEAT}], got 0"]),
    ('name = "x"\nrepeat = 2.5\n' + MOVE, ["repeat: expected an integer", "got 2.5"]),
    ('name = "x"\nrepeat = true\n' + MOVE, ["repeat: expected an integer", "got True"]),
    ('name = "x"\nrepeat = 100000\n' + MOVE, ["repeat: expected an integer", "got 100000"]),
    ('name = "x"\nstart_m = "0.3"\n' + MOVE, ["start_m: expected a finite number (m), got '0.3'"]),
    ('name = "x"\nstart_m = 0.01\n' + MOVE, ["start_m: expected a position within the soft limits [0.04, 0.66] m",
                                           "got 0.01"]),
    ('name = "x"\n', ["missing key step", "at least one [[step]]"]),
    ('name = "x"\nstep = []\n', ["step: expected at least one [[step]] table, got none"]),
    ('name = "x"\nstep = 3\n', ["step: expected an array of [[step]] tables, got 3"]),
    ('name = "x"\n' + MOVE + '[[step]]\nto_m = 0.3\n', ["step[1].kind: missing key", '"move" or "dwell"']),
    ('name = "x"\n[[step]]\nkind = "jump"\n', ['step[0].kind: expected "move" or "dwell", got \'jump\'']),
    ('name = "x"\n[[step]]\nkind = "move"\nspeed_rpm = 15\n', ["step[0].to_m: missing key", "number (m)"]),
    ('name = "x"\n' + MOVE * 3 + '[[step]]\nkind = "move"\nto_m = 0.70\nspeed_rpm = 15\n',
     ["step[3].to_m: expected a position within the soft limits [0.04, 0.66] m, got 0.7"]),
    ('name = "x"\n[[step]]\nkind = "move"\nto_m = 0.03\nspeed_rpm = 15\n', ["step[0].to_m: expected a position"]),
    ('name = "x"\n[[step]]\nkind = "move"\nto_m = nan\nspeed_rpm = 15\n',
     ["step[0].to_m: expected a finite number (m), got nan"]),
    ('name = "x"\n[[step]]\nkind = "move"\nto_m = 0.4\n',
     ["step[0]: expected exactly one of speed_rpm or speed_mps, got neither"]),
    ('name = "x"\n[[step]]\nkind = "move"\nto_m = 0.4\nspeed_rpm = 15\nspeed_mps = 0.02\n',
     ["step[0]: expected exactly one of speed_rpm or speed_mps, got both"]),
    ('name = "x"\n[[step]]\nkind = "move"\nto_m = 0.4\nspeed_rpm = 0\n',
     ["step[0].speed_rpm: expected a speed > 0 and at most limits.max_speed_mps = 0.05 m/s (34.09 RPM)",
      "got 0 RPM = 0 m/s"]),
    ('name = "x"\n[[step]]\nkind = "move"\nto_m = 0.4\nspeed_rpm = 40\n',
     ["step[0].speed_rpm: expected a speed > 0 and at most", "got 40 RPM = 0.05867 m/s"]),
    ('name = "x"\n[[step]]\nkind = "move"\nto_m = 0.4\nspeed_mps = -0.01\n',
     ["step[0].speed_mps: expected a speed > 0 and at most limits.max_speed_mps", "got -0.01"]),
    ('name = "x"\n[[step]]\nkind = "move"\nto_m = 0.4\nspeed_mps = 0.06\n',
     ["step[0].speed_mps: expected a speed > 0", "got 0.06"]),
    ('name = "x"\n[[step]]\nkind = "move"\nto_m = 0.4\nspeed_mps = "fast"\n',
     ["step[0].speed_mps: expected a finite number (m/s), got 'fast'"]),
    ('name = "x"\n[[step]]\nkind = "dwell"\n', ["step[0].duration_s: missing key", "number (s)"]),
    ('name = "x"\n[[step]]\nkind = "dwell"\nduration_s = 0\n',
     [f"step[0].duration_s: expected a duration in (0, {MAX_DWELL_S:g}] s, got 0.0"]),
    ('name = "x"\n[[step]]\nkind = "dwell"\nduration_s = 36000\n',
     ["step[0].duration_s: expected a duration in (0, 600] s, got 36000.0"]),
])
def test_each_mistake_is_one_precise_line(tmp_path, params, text, fragments):
    msg = _error(tmp_path, params, text)
    for fragment in fragments:
        assert fragment in msg, msg


def test_missing_file_and_bad_toml(tmp_path, params):
    missing = tmp_path / "nope.toml"
    with pytest.raises(UserInputError, match="protocol file not found"):
        load_protocol(missing, params)
    msg = _error(tmp_path, params, 'name = "x\n')
    assert "invalid TOML" in msg


def test_soft_limits_come_from_the_platform(tmp_path, params):
    import dataclasses
    narrow = dataclasses.replace(params, rail=dataclasses.replace(params.rail, soft_limit_margin_m=0.1))
    lo, hi = narrow.rail.soft_limits_m
    msg = _error(tmp_path, narrow, 'name = "x"\nstart_m = 0.3\n[[step]]\nkind = "move"\nto_m = 0.65\n'
                 'speed_rpm = 15\n')
    assert f"step[0].to_m: expected a position within the soft limits [{lo:g}, {hi:g}] m" in msg


# The figures each shipped file states in its header comment.
SHIPPED = {
    "paper-15rpm.toml": (4.2, 241.6, 15),
    "paper-25rpm.toml": (4.2, 239.9, 25),
    "short-demo.toml": (0.6, 30.0, None),
    "calibration.toml": (2.72, 122.2, None),
}


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_protocols_load_with_documented_figures(params, name):
    distance_m, duration_s, rpm = SHIPPED[name]
    proto = load_protocol(PROTOCOLS / name, params)
    assert proto.total_distance_m == pytest.approx(distance_m)
    assert proto.nominal_duration_s(params) == pytest.approx(duration_s, abs=0.05)
    lo, hi = params.rail.soft_limits_m
    assert all(lo <= s.to_m <= hi for s in proto.steps if isinstance(s, MoveStep))
    if rpm is not None:
        assert {s.speed_mps for s in proto.steps if isinstance(s, MoveStep)} == {params.rpm_to_mps(rpm)}


def test_paper_protocols_mirror_the_paper(params):
    """About 4 minutes, a 30 cm range and about 4 m traversed (paper sec. V)."""
    for name in ("paper-15rpm.toml", "paper-25rpm.toml"):
        proto = load_protocol(PROTOCOLS / name, params)
        targets = [proto.start_m] + [s.to_m for s in proto.steps if isinstance(s, MoveStep)]
        assert max(targets) - min(targets) == pytest.approx(0.30)
        assert 3.5 <= proto.total_distance_m <= 4.5
        assert 225.0 <= proto.nominal_duration_s(params) <= 255.0
