"""Whether the EKF runs its numba kernels (``ekf_kernels``) or the pure-Python path, decided once per process.

numba is imported here, on the first ``kernels()`` call (``DualEstimator`` and ``CouplingEKF`` make it, when
built, so before any loop starts), never at ``import magrehab.estimation``. The kernels are compiled for their
signatures at that import, or loaded from numba's cache (``estimation/__pycache__``; numba's user cache when
that folder is not writable). The pure-Python path is used, with the reason in ``status()``, when
``MAGREHAB_JIT=0``, numba is not installed, or numba fails here (no writable cache, a compiler error).
Both paths give the same estimates to the last bits of P (tests/unit/test_ekf_jit.py).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from types import ModuleType
from typing import Any

JIT_ENV = "MAGREHAB_JIT"
_REFRESH_SKIP_TESTED = "0.68."


@dataclass(frozen=True)
class JitStatus:
    enabled: bool
    reason: str  # why not, or "numba <version>"
    load_s: float  # wall time of the first kernels() call: numba's import and the kernels' load (or compile)


_loaded: tuple[ModuleType | None, JitStatus] | None = None


def _load() -> tuple[ModuleType | None, str]:
    if os.environ.get(JIT_ENV, "1").strip() == "0":
        return None, f"{JIT_ENV}=0"
    # numba's first compile or cache load imports numba.np.arraymath, which probes scipy's BLAS at import:
    # scipy.linalg, most of the start-up cost where scipy is not yet imported. The kernels use no BLAS, so the
    # probe is made to fail for the duration (numba then sums np.convolve/np.correlate in a loop of its own in
    # this process; every other BLAS use imports scipy when it is compiled, as usual).
    block_scipy = "scipy" not in sys.modules
    if block_scipy:
        sys.modules["scipy"] = None  # type: ignore[assignment]  # ``import scipy…`` raises ImportError
    try:
        return _import_kernels()
    finally:
        if block_scipy and "scipy" in sys.modules and sys.modules["scipy"] is None:
            del sys.modules["scipy"]


@contextmanager
def _cache_loads_without_context_refresh(numba: ModuleType) -> Iterator[None]:
    """numba refreshes its whole typing and lowering context (hundreds of registries) before loading anything
    from its cache, which is half the cost of a cached load. A loaded kernel needs only numba's runtime (NRT,
    for its array arguments): that is initialised, and the refresh skipped, for the version this was tested
    with (pyproject.toml's range; tests/unit/test_ekf_jit.py loads and runs the kernels this way). A cache
    miss still compiles with the full refresh (numba's compiler does its own)."""
    if not numba.__version__.startswith(_REFRESH_SKIP_TESTED):
        yield
        return
    from numba.core import caching
    from numba.core.registry import cpu_target
    from numba.core.runtime import rtsys

    rtsys.initialize(cpu_target.target_context)
    original = caching.Cache.load_overload

    def load_overload(self: Any, sig: Any, target_context: Any) -> Any:
        with self._guard_against_spurious_io_errors():
            return self._load_overload(sig, target_context)

    caching.Cache.load_overload = load_overload
    try:
        yield
    finally:
        caching.Cache.load_overload = original


def _import_kernels() -> tuple[ModuleType | None, str]:
    try:
        import numba
    except ImportError:
        return None, "numba is not installed"
    try:
        import numpy as np

        with _cache_loads_without_context_refresh(numba):
            from magrehab.estimation import ekf_kernels as k

        x, p = np.zeros((5, 1)), np.eye(5)
        consts = np.ones(k.N_CONSTANTS)
        k.propagate(x, p, np.eye(5), np.zeros((5, 5)), consts, 1e-3, 0.0, False)  # runs: the cache was sound
        k.update(x, p, 0, 0.0, 1.0, 1.0, False)
        k.propagate_encoder(x, p, np.eye(5), np.zeros((5, 5)), consts, 1e-3, 0.0, False, 0.0, 1.0)
        dual, n = np.zeros(k.FILTER_LEN * 2), k.FILTER_LEN
        dual[k.S_P:k.S_F] = dual[k.S_F:k.S_Q] = np.eye(5).ravel()
        dual[k.S_C:n] = consts
        dual[n:] = dual[:n]
        k.dual_propagate_encoder(dual, np.zeros(k.ENCODER_OUT_LEN), 1e-3, 0.0, False, False, 0.0, 1.0)
        k.read_out(dual, np.zeros(k.READ_OUT_LEN))
    except Exception as exc:  # any numba failure here: the pure-Python path, which is always correct
        first = (str(exc).strip().splitlines() or [""])[0]
        return None, f"numba failed: {type(exc).__name__}: {first[:160]}"
    return k, f"numba {numba.__version__}"


def kernels() -> ModuleType | None:
    """The compiled ``ekf_kernels`` module, or None for the pure-Python path (see ``status()`` for why)."""
    global _loaded
    if _loaded is None:
        t0 = time.perf_counter()
        module, reason = _load()
        _loaded = module, JitStatus(module is not None, reason, time.perf_counter() - t0)
    return _loaded[0]


def status() -> JitStatus:
    kernels()
    assert _loaded is not None
    return _loaded[1]
