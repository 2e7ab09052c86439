"""Start-up cost of the estimator: a fresh interpreter importing the estimator node, against the baseline of
one importing only numpy (measured in the same run, the best of five each), and against the plain
``import filterpy.kalman`` the estimator no longer needs at start-up (estimation/filterpy_ekf.py).

Prints ONE JSON line. Wall time of whole interpreter runs (start-up is wall time); ``ratio`` = estimator
node / numpy alone. Every process that estimates (control process, estimator node, replay, evaluate) pays it
before its first estimate; replay's end-to-end speed and the session start include it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PYTHON = ROOT / ".venv" / "bin" / "python"
RUNS = 5


def best_wall_s(code: str) -> float:
    best = float("inf")
    for _ in range(RUNS):
        t0 = time.perf_counter()
        subprocess.run([str(PYTHON if PYTHON.exists() else sys.executable), "-c", code], check=True,
                       capture_output=True)
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    numpy_s = best_wall_s("import numpy")
    node_s = best_wall_s("import magrehab.nodes.estimator")
    filterpy_s = best_wall_s("import numpy, filterpy.kalman")
    print(json.dumps({
        "bench": "startup", "numpy_only_s": round(numpy_s, 3), "estimator_node_import_s": round(node_s, 3),
        "plain_filterpy_import_s": round(filterpy_s, 3), "ratio_estimator_node_to_numpy": round(node_s / numpy_s, 2),
        "ratio_plain_filterpy_to_numpy": round(filterpy_s / numpy_s, 2), "load_1min": os.getloadavg()[0]}))


if __name__ == "__main__":
    main()
