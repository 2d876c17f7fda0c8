"""Frames, rotations, quaternions and angle wraps: the one place each is written (docs/conventions.md).

* The paper's attitude: R = rot_z(psi) rot_x(phi) rot_y(theta) maps body FLU coordinates to world
  ENU coordinates (eq (1); docs/errata.md, C1).
* MAVLink's: NED world, FRD body. ENU <-> NED swaps x and y and flips z (``P_ENU_NED``); FLU <-> FRD
  flips y and z (``D_FLU_FRD``). Both matrices are symmetric and their own inverse.
* Quaternions are (w, x, y, z) with w >= 0 unless a function says otherwise.
* Wraps: ``wrap_angle`` maps to [-pi, pi); ``unwrap_angle`` picks the branch nearest a hint.

``rotation_rows`` is plain Python; ``rotation_rows_jit`` is the same source compiled by numba for
the kernels (same IEEE operations in the same order, so the same bits); so are
``rotation_to_quaternion_jit`` and ``unwrap_angle_jit``. The HIL link's, every step, are compiled
only: ``ned_frd_quaternion_jit`` (``ned_frd_quaternion`` calls it) and ``paper_angles_jit``
(``mavlink_bridge.wire.hil_to_state``); tests/test_hil_wire.py checks them against their sources.
"""

from __future__ import annotations

from math import asin, atan2, cos, pi, sin, sqrt

import numpy as np
from numba import njit

from tailsitter_sitl.vehicle.jit import F8, precompile

TWO_PI = 2.0 * pi
P_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
D_FLU_FRD = np.diag([1.0, -1.0, -1.0])

Rows = tuple[float, float, float, float, float, float, float, float, float]


def rotation_rows(psi: float, phi: float, theta: float) -> Rows:
    """R = rot_z(psi) rot_x(phi) rot_y(theta), row-major: body FLU -> world ENU (eq (1))."""
    cps, sps, cph, sph, cth, sth = cos(psi), sin(psi), cos(phi), sin(phi), cos(theta), sin(theta)
    return (
        cps * cth - sps * sph * sth, -sps * cph, cps * sth + sps * sph * cth,
        sps * cth + cps * sph * sth, cps * cph, sps * sth - cps * sph * cth,
        -cph * sth, sph, cph * cth,
    )


rotation_rows_jit = njit(cache=True)(rotation_rows)


def rotation(psi: float, phi: float, theta: float) -> np.ndarray:
    """R = rot_z(psi) rot_x(phi) rot_y(theta) as a 3x3 array: body FLU -> world ENU (eq (1))."""
    return np.array(rotation_rows(psi, phi, theta)).reshape(3, 3)


def rotation_to_quaternion(r) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the rotation matrix ``r`` (indexed r[i][j]; Shepperd's method), w >= 0."""
    r00, r01, r02 = r[0][0], r[0][1], r[0][2]
    r10, r11, r12 = r[1][0], r[1][1], r[1][2]
    r20, r21, r22 = r[2][0], r[2][1], r[2][2]
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 > r11 and r00 > r22:
        s = 2.0 * sqrt(1.0 + r00 - r11 - r22)
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 > r22:
        s = 2.0 * sqrt(1.0 + r11 - r00 - r22)
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * sqrt(1.0 + r22 - r00 - r11)
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    return float(w), float(x), float(y), float(z)


rotation_to_quaternion_jit = njit(cache=True)(rotation_to_quaternion)


def unit_quaternion(q: tuple[float, float, float, float] | np.ndarray) -> tuple[float, float, float, float]:
    """The quaternion (w, x, y, z) normalised; ValueError without length (zero, NaN)."""
    w, x, y, z = (float(c) for c in q)
    n = sqrt(w * w + x * x + y * y + z * z)
    if not n > 0.0:
        raise ValueError(f"attitude quaternion {tuple(q)} has no length")
    return w / n, x / n, y / n, z / n


def quaternion_to_rotation(q: tuple[float, float, float, float] | np.ndarray) -> np.ndarray:
    """The rotation matrix of the quaternion (w, x, y, z), normalised first; ValueError without length."""
    w, x, y, z = unit_quaternion(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def enu_flu_quaternion(psi: float, phi: float, theta: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of R(psi, phi, theta), body FLU -> world ENU, as q_z(psi) q_x(phi) q_y(theta)."""
    cz, sz = cos(psi / 2), sin(psi / 2)
    cx, sx = cos(phi / 2), sin(phi / 2)
    cy, sy = cos(theta / 2), sin(theta / 2)
    w1, x1, y1, z1 = cz * cx, cz * sx, sz * sx, sz * cx  # q_z q_x
    return (w1 * cy - y1 * sy, x1 * cy - z1 * sy, w1 * sy + y1 * cy, z1 * cy + x1 * sy)


@njit(cache=True)
def ned_frd_quaternion_jit(psi: float, phi: float, theta: float) -> tuple[float, float, float, float]:
    """(w, x, y, z), w >= 0, of the MAVLink attitude (FRD -> NED): P_ENU_NED R D_FLU_FRD (compiled)."""
    r = rotation_rows_jit(psi, phi, theta)
    # P R D takes R's rows (1, 0, -2) and columns (0, -1, -2).
    return rotation_to_quaternion_jit((
        (r[3], -r[4], -r[5]),
        (r[0], -r[1], -r[2]),
        (-r[6], r[7], r[8]),
    ))


def ned_frd_quaternion(psi: float, phi: float, theta: float) -> tuple[float, float, float, float]:
    """(w, x, y, z), w >= 0, of the MAVLink attitude (FRD -> NED): P_ENU_NED R D_FLU_FRD."""
    return ned_frd_quaternion_jit(float(psi), float(phi), float(theta))  # type: ignore[no-any-return]


@njit(cache=True)
def paper_angles_jit(w: float, x: float, y: float, z: float, psi_hint: float) -> tuple[float, float, float]:
    """(psi, phi, theta) of a MAVLink (FRD -> NED) quaternion (w, x, y, z), normalised first (NaNs when it
    has no length); psi on the branch nearest ``psi_hint``.

    From the entries of r = P_ENU_NED R(q) D_FLU_FRD (body FLU -> world ENU) that the angles need,
    in closed form (R as ``quaternion_to_rotation``): r[2, 1] = R[2, 1], r[0, 1] = -R[1, 1],
    r[1, 1] = -R[0, 1], r[2, 0] = -R[2, 0], r[2, 2] = R[2, 2]. The HIL decode runs it every step."""
    n = sqrt(w * w + x * x + y * y + z * z)
    if not n > 0.0:
        return np.nan, np.nan, np.nan
    w, x, y, z = w / n, x / n, y / n, z / n
    phi = asin(max(-1.0, min(1.0, 2 * (y * z + w * x))))
    psi = atan2(1 - 2 * (x * x + z * z), -(2 * (x * y - w * z)))
    theta = atan2(2 * (x * z - w * y), 1 - 2 * (x * x + y * y))
    return unwrap_angle_jit(psi, psi_hint), phi, theta


def mavlink_euler(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """MAVLink's roll, pitch, yaw (ZYX, FRD -> NED) of a (w, x, y, z) quaternion."""
    w, x, y, z = q
    roll = atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def enu_to_ned(p) -> tuple[float, float, float]:
    """(north, east, down) of a world ENU vector (x east, y north, z up)."""
    return float(p[1]), float(p[0]), -float(p[2])


def ned_to_enu(north: float, east: float, down: float) -> tuple[float, float, float]:
    """(x east, y north, z up) of a NED vector."""
    return east, north, -down


def flu_to_frd(v) -> tuple[float, float, float]:
    """A body FLU vector in FRD (its own inverse)."""
    return float(v[0]), -float(v[1]), -float(v[2])


def wrap_angle(a):
    """Angles (a float or an array) mapped to [-pi, pi)."""
    return (a + pi) % TWO_PI - pi


def unwrap_angle(a: float, hint: float) -> float:
    """``a`` shifted by whole turns to lie within half a turn of ``hint``."""
    return a + TWO_PI * round((hint - a) / TWO_PI)


unwrap_angle_jit = njit(cache=True)(unwrap_angle)


def yaw_ned(psi: float) -> float:
    """MAVLink yaw (from north, clockwise, in [-pi, pi)) of a heading psi (from east, counter-clockwise)."""
    return wrap_angle(pi / 2.0 - psi)


precompile([(ned_frd_quaternion_jit, (F8, F8, F8)), (paper_angles_jit, (F8, F8, F8, F8, F8))])
