"""filterpy's ``ExtendedKalmanFilter``, imported without the scipy that filterpy's package pulls in at start-up.

``import filterpy`` runs every filterpy subpackage's ``__init__``: scipy.linalg, scipy.stats, scipy.sparse,
scipy.optimize, scipy.ndimage… 0.8 s on an idle machine, 3–4 s on a loaded one, before the first estimate, in
every process that estimates (the control process, the estimator node, replay, evaluate, calibrate). The
filter needs none of it to predict: only filterpy's own ``update`` and ``log_likelihood`` (which CouplingEKF
does not call) use ``scipy.linalg.inv`` and ``filterpy.stats.logpdf``.

So ``filterpy/kalman/EKF.py`` is executed from the installed package with those two deferred (each imports
the real module on first use) and ``filterpy/common/helpers.py`` (numpy only) loaded beside it. The class is
filterpy's own code (the same file, every method unchanged); nothing is left in ``sys.modules`` (a later
``import filterpy`` is the plain one). Where scipy or filterpy is already imported, or the package is laid
out differently, this is the plain import.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

EKF_MODULE = "filterpy.kalman.EKF"


class _DeferredModule(types.ModuleType):
    """Stands for ``name``; the first attribute read imports the real module."""

    def __getattr__(self, attr: str) -> Any:
        return getattr(importlib.import_module(self.__name__), attr)


def _deferred_function(module: str, name: str) -> Callable[..., Any]:
    def call(*args: Any, **kwargs: Any) -> Any:
        return getattr(importlib.import_module(module), name)(*args, **kwargs)

    call.__name__ = call.__qualname__ = name
    return call


def _module_from_file(name: str, source: Path) -> types.ModuleType:
    spec = importlib.util.spec_from_file_location(name, source)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {source}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _load_without_scipy() -> type | None:
    if any(name in sys.modules for name in ("scipy", "filterpy", EKF_MODULE)):
        return None  # already paid for: the plain import is free
    spec = importlib.util.find_spec("filterpy")  # locates the package without running its __init__
    if spec is None or not spec.submodule_search_locations:
        return None
    package = Path(next(iter(spec.submodule_search_locations)))
    # filterpy.common's helpers (numpy only) are used by the constructor and __repr__: loaded for real.
    helpers = _module_from_file("filterpy.common.helpers", package / "common" / "helpers.py")
    scipy = types.ModuleType("scipy")
    scipy.linalg = linalg = _DeferredModule("scipy.linalg")  # type: ignore[attr-defined]
    stats = types.ModuleType("filterpy.stats")
    stats.logpdf = _deferred_function("filterpy.stats", "logpdf")  # type: ignore[attr-defined]
    common = types.ModuleType("filterpy.common")
    common.pretty_str, common.reshape_z = helpers.pretty_str, helpers.reshape_z  # type: ignore[attr-defined]
    stand_ins = {"scipy": scipy, "scipy.linalg": linalg, "filterpy.stats": stats, "filterpy.common": common}
    sys.modules.update(stand_ins)
    try:
        module = _module_from_file(EKF_MODULE, package / "kalman" / "EKF.py")
    finally:
        for name, stand_in in stand_ins.items():
            if sys.modules.get(name) is stand_in:
                del sys.modules[name]
    cls = getattr(module, "ExtendedKalmanFilter", None)
    return cls if isinstance(cls, type) else None


def extended_kalman_filter() -> type:
    """filterpy's ExtendedKalmanFilter class (see the module docstring for how it is imported)."""
    try:
        cls = _load_without_scipy()
    except Exception:  # any surprise in filterpy's layout: the plain import below
        cls = None
    if cls is None:
        from filterpy.kalman import ExtendedKalmanFilter

        cls = ExtendedKalmanFilter
    return cls
