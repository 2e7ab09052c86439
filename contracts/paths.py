"""Where magrehab's files live: shipped protocols and scenarios are package data; recordings are the user's.

Shipped files are read with ``importlib.resources``, so a regular (non-editable) install finds them inside the
package. Recordings and session run directories never go into the install: they default to ``recordings/``
under the working directory, or to ``$MAGREHAB_RECORDINGS_DIR`` when it is set.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path


def _shipped(package: str) -> Path:
    return Path(str(resources.files(package)))


PROTOCOLS_DIR = _shipped("magrehab.protocols")
SCENARIOS_DIR = _shipped("magrehab.scenarios")
DEFAULT_PROTOCOL = PROTOCOLS_DIR / "paper-15rpm.toml"
RECORDINGS_DIR = Path(os.environ.get("MAGREHAB_RECORDINGS_DIR") or Path.cwd() / "recordings").absolute()
"""Recordings and session run directories: ``$MAGREHAB_RECORDINGS_DIR``, else ``./recordings``."""
