"""``session status|pause|resume|stop|reset`` are parsed without typer (its per-parameter pydantic adapters cost
~0.3 s of imports); anything else, ``--help`` and any argument they do not take fall through to typer."""

from __future__ import annotations

from pathlib import Path

import pytest
from magrehab.app import cli


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> list[tuple]:
    seen: list[tuple] = []

    def status(session, endpoints, watch) -> None:
        seen.append(("status", session, endpoints, watch))
        raise SystemExit(0)

    def operator(action, session, endpoints) -> None:
        seen.append((action, session, endpoints))
        raise SystemExit(0)

    monkeypatch.setattr(cli, "_status", status)
    monkeypatch.setattr(cli, "_operator", operator)
    return seen


@pytest.mark.parametrize(("argv", "expected"), [
    (["session", "status"], ("status", None, None, False)),
    (["session", "status", "--session", "s1", "--watch"], ("status", "s1", None, True)),
    (["session", "status", "--endpoints=run/endpoints.json"], ("status", None, Path("run/endpoints.json"), False)),
    (["session", "stop", "--session", "s1"], ("stop", "s1", None)),
    (["session", "reset", "--endpoints", "e.json"], ("reset", None, Path("e.json"))),
])
def test_operator_commands_take_the_fast_path(calls: list[tuple], argv: list[str], expected: tuple) -> None:
    with pytest.raises(SystemExit):
        cli._operator_fast_path(argv)
    assert calls == [expected]


@pytest.mark.parametrize("argv", [
    ["session", "status", "--help"], ["session", "stop", "--watch"], ["session", "status", "--bogus"],
    ["session", "status", "--session"], ["session", "start", "--sim"], ["session"], ["evaluate", "x"],
    ["session", "pause", "--sess", "s1"],
])
def test_everything_else_falls_through_to_typer(calls: list[tuple], argv: list[str],
                                                capsys: pytest.CaptureFixture[str]) -> None:
    cli._operator_fast_path(argv)
    assert calls == []
    assert capsys.readouterr() == ("", "")  # typer says what is wrong, once
