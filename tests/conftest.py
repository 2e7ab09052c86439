"""Fixtures every test layer shares. Layers: unit/ (pure cores, no I/O), integration/ (real Zenoh sessions, real
pseudo-terminals, real .rrd files), fuzz/ (decoders and loaders under random input), soak/ (whole sessions for
minutes). tests/ is on sys.path (this file's folder), so ``support`` is importable from every layer."""

from __future__ import annotations

import pytest
from magrehab.contracts.config import PlatformParams, load_platform


@pytest.fixture(scope="session")
def params() -> PlatformParams:
    """The shipped platform file, loaded once (frozen: safe to share)."""
    return load_platform()


DEPLOYMENTS = {"composed": (), "isolated": ("--isolate",)}
"""``session start`` flags of each deployment: the control loop (default), one process per component."""


@pytest.fixture(params=sorted(DEPLOYMENTS))
def deployment(request: pytest.FixtureRequest) -> tuple[str, tuple[str, ...]]:
    """(name, extra ``session start`` flags): a test using it runs against both deployments."""
    return request.param, DEPLOYMENTS[request.param]
