"""The console entry point: a composed replay starts without typer, and its bad input is still one line, exit 2."""

from __future__ import annotations

import subprocess
import sys

from tests.support import ROOT

PROBE = """
import sys
sys.argv = ["magrehab", "replay", sys.argv[1]]
from magrehab.app.entry import main
try:
    main()
except SystemExit as e:
    print("exit", e.code, "typer" in sys.modules)
"""


def test_replay_of_a_missing_file_is_one_line_exit_2_without_typer(tmp_path) -> None:
    r = subprocess.run([sys.executable, "-c", PROBE, str(tmp_path / "nope.rrd")], capture_output=True, text=True,
                       cwd=ROOT, timeout=120, check=False)
    assert r.stdout.split() == ["exit", "2", "False"], r.stdout + r.stderr
    assert r.stderr.splitlines() == [f"magrehab: error: {tmp_path / 'nope.rrd'}: recording not found"]
