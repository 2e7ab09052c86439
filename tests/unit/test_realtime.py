"""Real-time settings: with the kernel's autogroup on, --nice also sets the session group's nice (else it ranks
the loop only against its own session's processes); off, or refused, says so."""

from __future__ import annotations

from pathlib import Path

import pytest
from magrehab.nodes import realtime


@pytest.fixture
def proc(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Path, Path]:
    enabled, group = tmp_path / "sched_autogroup_enabled", tmp_path / "autogroup"
    monkeypatch.setattr(realtime, "AUTOGROUP_ENABLED", enabled)
    monkeypatch.setattr(realtime, "OWN_AUTOGROUP", group)
    return enabled, group


def test_autogroup_on_gets_the_nice_too(proc: tuple[Path, Path]) -> None:
    enabled, group = proc
    enabled.write_text("1\n")
    group.write_text("/autogroup-7 nice 0\n")
    assert realtime.autogroup_nice(5) == []
    assert group.read_text() == "5\n"


def test_autogroup_off_or_absent_is_left_alone(proc: tuple[Path, Path]) -> None:
    enabled, group = proc
    assert realtime.autogroup_nice(5) == []  # no such kernel knob
    enabled.write_text("0\n")
    assert realtime.autogroup_nice(5) == [] and not group.exists()


def test_a_refused_group_nice_is_one_note(proc: tuple[Path, Path]) -> None:
    enabled, group = proc
    enabled.write_text("1\n")
    group.mkdir()  # writing it fails like a refused write does
    (note,) = realtime.autogroup_nice(-5)
    assert note.startswith("--nice -5: this process only") and "autogroup" in note
