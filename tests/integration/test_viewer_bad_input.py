"""Bad input around viewers and recordings: one line on stderr, exit 2, nothing started or written."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(MAGREHAB), *args], capture_output=True, text=True, timeout=120, check=False, cwd=cwd)


def _one_line_exit_2(r: subprocess.CompletedProcess) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    return lines[0]


@pytest.mark.integration
def test_a_bind_that_is_not_an_ip_is_refused_before_anything_starts(tmp_path: Path) -> None:
    run = tmp_path / "run"
    r = _run("session", "start", "--sim", "--viewer", "web", "--bind", "not-an-ip", "--duration", "5",
             "--no-status", "--run-dir", str(run), "--record", str(tmp_path / "s.rrd"), cwd=tmp_path)
    assert "--bind 'not-an-ip'" in _one_line_exit_2(r)
    assert "viewer" not in r.stdout  # no viewer URL printed as if it worked
    assert not (tmp_path / "s.rrd").exists() and not (run / "endpoints.json").exists()


@pytest.mark.integration
def test_the_viz_node_itself_refuses_a_bad_bind(tmp_path: Path) -> None:
    r = subprocess.run([str(ROOT / ".venv" / "bin" / "python"), "-m", "magrehab.nodes.viz", "--session", "s1",
                        f"--record={tmp_path / 'x.rrd'}", "--viewer=web", "--bind=300.1.2.3"],
                       capture_output=True, text=True, timeout=120, check=False, cwd=tmp_path)
    assert r.returncode == 2 and "--bind" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "x.rrd").exists()


@pytest.mark.integration
@pytest.mark.parametrize("content", [b"", b"this is a text file, not a recording\n", b"RRF2" + bytes(8)])
def test_recover_of_a_text_or_empty_file_is_one_line_exit_2_and_writes_nothing(tmp_path: Path, content: bytes) -> None:
    src = tmp_path / "notes.rrd"
    src.write_bytes(content)
    line = _one_line_exit_2(_run("recover", str(src), cwd=tmp_path))
    assert str(src) in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.rrd"]  # no .recovered.rrd, no .part left
