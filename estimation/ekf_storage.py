"""Where one EKF keeps its arrays: filterpy's ``x``, ``P``, ``F``, ``Q`` and the kernels' constants, as views
into one flat float64 vector (numpy only: no numba here).

A compiled kernel called with one flat vector costs a fraction of one called with five arrays (numba checks and
unpacks every array argument, ~0.5 µs for each 2-D one), and the dual estimator's two filters sit side by
side in one vector (``DUAL_LEN``), so that one call predicts and fuses the encoder for both.
"""

from __future__ import annotations

import numpy as np

N_STATES = 5
N_CONSTANTS = 30  # ekf_kernels' C_* indices
S_X, S_P, S_F, S_Q, S_C = 0, 5, 30, 55, 80  # offsets of x (5×1), P, F, Q (5×5, row-major), the constants
FILTER_LEN = S_C + N_CONSTANTS
DUAL_LEN = 2 * FILTER_LEN  # the sensor-based filter's vector, then the sensorless one's


def views(storage: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(x, P, F, Q, constants) of one filter's ``FILTER_LEN`` vector, all views (writes go to the vector)."""
    if storage.shape != (FILTER_LEN,) or storage.dtype != np.float64 or not storage.flags.c_contiguous:
        raise ValueError(f"an EKF's storage is a contiguous float64 vector of {FILTER_LEN}")
    square = (N_STATES, N_STATES)
    return (storage[S_X:S_P].reshape(N_STATES, 1), storage[S_P:S_F].reshape(square),
            storage[S_F:S_Q].reshape(square), storage[S_Q:S_C].reshape(square), storage[S_C:FILTER_LEN])
