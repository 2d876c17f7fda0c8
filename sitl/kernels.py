"""Compiled (numba) RK4 hold of the plant: eq (1), eq (2) and eq (3) (``vehicle.kernels.xi_dot_into``)
integrated with the input held, clipped to the airframe's limits; the accelerometer's specific force.
Status codes as in ``vehicle.kernels``."""

from __future__ import annotations

from math import isinf, isnan

import numpy as np
from numba import njit

from tailsitter_sitl.vehicle.frames import rotation_rows_jit
from tailsitter_sitl.vehicle.jit import A1, F8, I1, I8, precompile
from tailsitter_sitl.vehicle.kernels import GIMBAL_LOCK, NON_FINITE, OK, xi_dot_into


@njit(cache=True, error_model="numpy")
def rk4_hold(xi: np.ndarray, u: np.ndarray, du: np.ndarray, lo: np.ndarray, hi: np.ndarray,
             saturated: np.ndarray, n: int, h: float, prm: np.ndarray, x: np.ndarray,
             applied: np.ndarray) -> tuple[int, float]:
    """The plant's hold: ``n`` RK4 steps of ``h`` from ``xi`` into ``x`` with the input
    ``applied`` = clip(u + du, lo, hi) held, counting the clipped channels in ``saturated``:
    (status, phi).

    On GIMBAL_LOCK, phi is that of the stage that met it; on DOMAIN or NON_FINITE ``x`` is all
    NaN (the caller keeps its last good state)."""
    for i in range(4):
        perturbed = u[i] + du[i]
        applied[i] = min(max(perturbed, lo[i]), hi[i])
        if applied[i] != perturbed:
            saturated[i] += 1
    k = np.empty((4, 12))
    x[:] = xi
    s = xi.copy()
    for _ in range(n):
        for stage in range(4):
            if stage > 0:
                c = h if stage == 3 else 0.5 * h
                for i in range(12):
                    s[i] = x[i] + c * k[stage - 1, i]
            st = xi_dot_into(s, applied, prm, k[stage])
            if st == GIMBAL_LOCK:
                return st, s[4]
            if st != OK:
                x[:] = np.nan
                return st, 0.0
        for i in range(12):
            x[i] = x[i] + (h / 6.0) * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])
            s[i] = x[i]
    for i in range(12):
        if isnan(x[i]) or isinf(x[i]):
            x[:] = np.nan
            return NON_FINITE, 0.0
    return OK, 0.0


@njit(cache=True, error_model="numpy")
def specific_force(xi: np.ndarray, u: np.ndarray, prm: np.ndarray, g: float, rate: np.ndarray
                   ) -> tuple[int, float, float, float]:
    """(status, f / m in body FLU) at ``xi`` with the input ``u`` applied: R^T (v' + g e_z), v' from
    eq (4)'s state derivative (``xi_dot_into``'s status; the force is zero unless OK)."""
    st = xi_dot_into(xi, u, prm, rate)
    if st != OK:
        return st, 0.0, 0.0, 0.0
    ax, ay, az = rate[6], rate[7], rate[8]
    az += g
    r = rotation_rows_jit(xi[3], xi[4], xi[5])
    return (OK, r[0] * ax + r[3] * ay + r[6] * az, r[1] * ax + r[4] * ay + r[7] * az,
            r[2] * ax + r[5] * ay + r[8] * az)


precompile([(rk4_hold, (A1, A1, A1, A1, A1, I1, I8, F8, A1, A1, A1)), (specific_force, (A1, A1, A1, F8, A1))])
