"""Helpers the test layers share: the repository's paths, the venv's Python and polling with a deadline."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PYTHON = ROOT / ".venv" / "bin" / "python"


def wait_for(pred: Callable[[], object], timeout_s: float, what: str) -> object:
    """Poll ``pred`` every 10 ms until it is truthy (its value is returned) or ``timeout_s`` passes."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
