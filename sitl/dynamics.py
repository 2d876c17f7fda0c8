"""The paper's 12-state tailsitter model, eqs (1)-(3), in the paper's frame (z up) and SI units.

State xi = (x, y, z, psi, phi, theta, vx, vy, vz, wx, wy, wz): position and velocity in the
world frame, yaw-roll-pitch angles (R = rot_z(psi) rot_x(phi) rot_y(theta), errata C1) and the
body rate omega''' in the body frame. Input u = (T1, T2, delta1, delta2) (errata C4).
"""

from __future__ import annotations

from math import cos, sin, sqrt

import numpy as np

from sitl.airframe import Airframe

STATE_NAMES = ("x", "y", "z", "psi", "phi", "theta", "vx", "vy", "vz", "wx", "wy", "wz")
INPUT_NAMES = ("T1", "T2", "d1", "d2")


class NonFiniteError(ValueError):
    """A state or input holds NaN or infinity."""


class GimbalLockError(ValueError):
    """cos(phi) = 0: the yaw-roll-pitch rates of eq (1) are undefined."""


def rotation(psi: float, phi: float, theta: float) -> np.ndarray:
    """R = rot_z(psi) rot_x(phi) rot_y(theta): body (x''') coordinates -> world coordinates."""
    cps, sps, cph, sph, cth, sth = cos(psi), sin(psi), cos(phi), sin(phi), cos(theta), sin(theta)
    return np.array(
        [
            [cps * cth - sps * sph * sth, -sps * cph, cps * sth + sps * sph * cth],
            [sps * cth + cps * sph * sth, cps * cph, sps * sth - cps * sph * cth],
            [-cph * sth, sph, cph * cth],
        ]
    )


def euler_rates(phi: float, theta: float, w: np.ndarray) -> tuple[float, float, float]:
    """(dpsi, dphi, dtheta) from the body rate omega''': the inverse of eq (1)."""
    cph = cos(phi)
    if abs(cph) < 1e-9:
        raise GimbalLockError(f"cos(phi) = {cph:.3g}: yaw-roll-pitch rates undefined at phi = {phi}")
    cth, sth = cos(theta), sin(theta)
    wx, wy, wz = float(w[0]), float(w[1]), float(w[2])
    dpsi = (-sth * wx + cth * wz) / cph
    return dpsi, cth * wx + sth * wz, wy - sin(phi) * dpsi


def euler_accels(
    phi: float, theta: float, rates: tuple[float, float, float], w: np.ndarray, dw: np.ndarray
) -> tuple[float, float, float]:
    """(ddpsi, ddphi, ddtheta): the time derivative of ``euler_rates`` given omega''' and its rate."""
    dpsi, dphi, dtheta = rates
    cph, sph, cth, sth = cos(phi), sin(phi), cos(theta), sin(theta)
    wx, wz = float(w[0]), float(w[2])
    dwx, dwy, dwz = float(dw[0]), float(dw[1]), float(dw[2])
    ddpsi = (-cth * dtheta * wx - sth * dwx - sth * dtheta * wz + cth * dwz) / cph + dpsi * sph / cph * dphi
    ddphi = -sth * dtheta * wx + cth * dwx + cth * dtheta * wz + sth * dwz
    ddtheta = dwy - cph * dphi * dpsi - sph * ddpsi
    return ddpsi, ddphi, ddtheta


def body_rate_jet(
    phi: float, theta: float, dpsi: float, dphi: float, dtheta: float,
    ddpsi: float, ddphi: float, ddtheta: float,
) -> tuple[float, float, float, float, float, float]:
    """(wx, wy, wz, dwx, dwy, dwz): the body rate of eq (1) and its time derivative, from the
    angle rates and accelerations (plain floats, for the controllers' hot path)."""
    cph, sph, cth, sth = cos(phi), sin(phi), cos(theta), sin(theta)
    wx = -sth * cph * dpsi + cth * dphi
    wy = sph * dpsi + dtheta
    wz = cth * cph * dpsi + sth * dphi
    dwx = (-sth * cph * ddpsi + (-cth * cph * dtheta + sth * sph * dphi) * dpsi
           + cth * ddphi - sth * dtheta * dphi)
    dwy = sph * ddpsi + cph * dphi * dpsi + ddtheta
    dwz = (cth * cph * ddpsi + (-sth * cph * dtheta - cth * sph * dphi) * dpsi
           + sth * ddphi + cth * dtheta * dphi)
    return wx, wy, wz, dwx, dwy, dwz


def body_rate(phi: float, theta: float, dpsi: float, dphi: float, dtheta: float) -> np.ndarray:
    """omega''' from the angle rates, eq (1)."""
    cph, sph, cth, sth = cos(phi), sin(phi), cos(theta), sin(theta)
    return np.array(
        [-sth * cph * dpsi + cth * dphi, sph * dpsi + dtheta, cth * cph * dpsi + sth * dphi]
    )


def xi_dot(xi: np.ndarray, u: np.ndarray, af: Airframe) -> np.ndarray:
    """The state derivative g(xi, u) of eq (4): eqs (1), (2) and (3) (errata C3)."""
    _, _, _, psi, phi, theta, vx, vy, vz, wx, wy, wz = xi.tolist()
    T1, T2, d1, d2 = u.tolist()
    cps, sps, cph, sph, cth, sth = cos(psi), sin(psi), cos(phi), sin(phi), cos(theta), sin(theta)
    # Columns 1 and 3 of R (column 2 carries no force: assumption 1).
    r1x, r1y, r1z = cps * cth - sps * sph * sth, sps * cth + cps * sph * sth, -cph * sth
    r3x, r3y, r3z = cps * sth + sps * sph * cth, sps * sth - cps * sph * cth, cph * cth
    V = sqrt(vx * vx + vy * vy + vz * vz)
    bx = r1x * vx + r1y * vy + r1z * vz  # v'''_x: chordwise airflow
    bz = r3x * vx + r3y * vy + r3z * vz  # v'''_z
    fbx = T1 + T2 - af.kD * bx * V  # f'''_x: thrust minus drag
    fbz = -af.kL * bz * V  # f'''_z: lift
    m = af.m
    ax = (r1x * fbx + r3x * fbz) / m
    ay = (r1y * fbx + r3y * fbz) / m
    az = (r1z * fbx + r3z * fbz) / m - af.g
    q = bx * V
    tx = af.k1 * q * (d2 - d1)
    ty = af.k2 * q * (d1 + d2)
    tz = af.k3 * q * (d2 - d1) + af.l * (T2 - T1)
    Ixx, Iyy, Izz = af.Ixx, af.Iyy, af.Izz
    dwx = (tx - (Izz - Iyy) * wy * wz) / Ixx
    dwy = (ty - (Ixx - Izz) * wz * wx) / Iyy
    dwz = (tz - (Iyy - Ixx) * wx * wy) / Izz
    if abs(cph) < 1e-9:
        raise GimbalLockError(f"cos(phi) = {cph:.3g}: yaw-roll-pitch rates undefined at phi = {phi}")
    dpsi = (-sth * wx + cth * wz) / cph
    dphi = cth * wx + sth * wz
    dtheta = wy - sph * dpsi
    return np.array([vx, vy, vz, dpsi, dphi, dtheta, ax, ay, az, dwx, dwy, dwz])


def check_finite(values: np.ndarray, names: tuple[str, ...], what: str) -> None:
    """Raise NonFiniteError naming the first non-finite component."""
    if values.shape != (len(names),):
        raise ValueError(f"{what} must have {len(names)} components {names}, got shape {values.shape}")
    if not np.all(np.isfinite(values)):
        bad = [f"{n}={v}" for n, v in zip(names, values.tolist()) if not np.isfinite(v)]
        raise NonFiniteError(f"non-finite {what}: {', '.join(bad)}")
