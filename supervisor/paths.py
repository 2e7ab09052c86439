"""Where the project's shipped files live (protocols, scenarios) relative to the installed code."""

from __future__ import annotations

from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parent.parent
PROTOCOLS_DIR = PROJECT_ROOT / "protocols"
SCENARIOS_DIR = PROJECT_ROOT / "scenarios"
RECORDINGS_DIR = PROJECT_ROOT / "recordings"
DEFAULT_PROTOCOL = PROTOCOLS_DIR / "paper-15rpm.toml"
