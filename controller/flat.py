"""The flat maps of the tailsitter, eqs (5)-(10): state Xi[sigma] and input Upsilon[sigma].

sigma = (x, y, z, psi) (eq 6). Both maps are analytic: the attitude and its time derivatives come
from the closed-form eqs (7)-(8) differentiated exactly (``tools/gen_flat.py``), the rest from
eqs (1)-(3) and (9). Where a map is undefined it raises ``SingularFlatMapError``.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import cos, sin, sqrt

import numpy as np

from controller import _flat_codegen as gen
from sitl.airframe import Airframe
from sitl.dynamics import body_rate_jet

# Below these magnitudes a map is treated as undefined (units: N for forces, m^2/s^2 for v_x |v|).
FORCE_EPS = 1e-9
AIRFLOW_EPS = 1e-9
SPEED_EPS = 1e-9


class SingularFlatMapError(ValueError):
    """The flat map is undefined at this point (f'_z = 0, a = 0 or v'''_x |v| = 0)."""


@dataclass(frozen=True)
class FlatOutput:
    """sigma and its derivatives at one instant: ``p[k]`` is the k-th derivative of p (k <= 4),
    ``psi[k]`` that of psi (k <= 2)."""

    p: np.ndarray  # shape (5, 3)
    psi: np.ndarray  # shape (3,)


@dataclass(frozen=True)
class AttitudeJet:
    """(psi, phi, theta) with first and second time derivatives, along a flat trajectory."""

    q: np.ndarray  # (psi, phi, theta)
    dq: np.ndarray
    ddq: np.ndarray


def _sign_fz(az: float, af: Airframe) -> float:
    fz = af.m * (az + af.g)
    if abs(fz) < FORCE_EPS:
        raise SingularFlatMapError(
            f"eq (7) undefined: f'_z = m (z'' + g) = {fz:.3g} N (vertical acceleration z'' = {az} "
            "m/s^2 equals -g)"
        )
    return 1.0 if fz > 0 else -1.0


def _check_speed(vx: float, vy: float, vz: float) -> None:
    if vx * vx + vy * vy + vz * vz < SPEED_EPS**2:
        raise SingularFlatMapError(
            f"eq (8) rates undefined at |v| = 0: the aerodynamic terms k |v| v are not "
            f"differentiable there (v = ({vx}, {vy}, {vz}) m/s)"
        )


def _check_theta(ax: float, ay: float, az: float, theta: float) -> None:
    if not np.isfinite(theta):
        raise SingularFlatMapError(f"eq (8) undefined at p'' = ({ax}, {ay}, {az})")


def attitude_jet(s: FlatOutput, af: Airframe) -> AttitudeJet:
    """Attitude and its first two derivatives from sigma up to p'''' and psi'' (eqs 7, 8)."""
    (vx, vy, vz), (ax, ay, az), (jx, jy, jz), (sx, sy, sz) = (s.p[k].tolist() for k in range(1, 5))
    psi, dpsi, ddpsi = s.psi.tolist()
    sgn = _sign_fz(az, af)
    _check_speed(vx, vy, vz)
    try:
        phi, theta, dphi, dtheta, ddphi, ddtheta = gen.attitude_accels(
            vx, vy, vz, ax, ay, az, psi, af.m, af.g, af.kL, sgn, jx, jy, jz, dpsi, sx, sy, sz, ddpsi
        )
    except (ZeroDivisionError, ValueError):
        raise SingularFlatMapError(f"eq (8) undefined at p' = {s.p[1]}, p'' = {s.p[2]}") from None
    _check_theta(ax, ay, az, theta)
    return AttitudeJet(
        np.array([psi, phi, theta]), np.array([dpsi, dphi, dtheta]), np.array([ddpsi, ddphi, ddtheta])
    )


def flat_state(s: FlatOutput, af: Airframe) -> np.ndarray:
    """Xi[sigma] (eq 10): the 12-state xi = (p, q, v, omega''') from p..p''' and psi, psi'."""
    (vx, vy, vz), (ax, ay, az), (jx, jy, jz) = (s.p[k].tolist() for k in range(1, 4))
    psi, dpsi = float(s.psi[0]), float(s.psi[1])
    sgn = _sign_fz(az, af)
    _check_speed(vx, vy, vz)
    try:
        phi, theta, dphi, dtheta = gen.attitude_rates(
            vx, vy, vz, ax, ay, az, psi, af.m, af.g, af.kL, sgn, jx, jy, jz, dpsi
        )
    except (ZeroDivisionError, ValueError):
        raise SingularFlatMapError(f"eq (8) undefined at p' = {s.p[1]}, p'' = {s.p[2]}") from None
    _check_theta(ax, ay, az, theta)
    cph, sph, cth, sth = cos(phi), sin(phi), cos(theta), sin(theta)
    x, y, z = s.p[0].tolist()
    return np.array(
        [
            x, y, z, psi, phi, theta, vx, vy, vz,
            -sth * cph * dpsi + cth * dphi,  # eq (1)
            sph * dpsi + dtheta,
            cth * cph * dpsi + sth * dphi,
        ]
    )


def flat_input(s: FlatOutput, af: Airframe) -> np.ndarray:
    """Upsilon[sigma] (eqs 8b, 9): u = (T1, T2, delta1, delta2) from p'..p'''' and psi..psi''."""
    jet = attitude_jet(s, af)
    _, phi, theta = jet.q.tolist()
    dpsi, dphi, dtheta = jet.dq.tolist()
    ddpsi, ddphi, ddtheta = jet.ddq.tolist()
    psi = float(s.psi[0])
    cps, sps, cph, sph, cth, sth = cos(psi), sin(psi), cos(phi), sin(phi), cos(theta), sin(theta)
    # Body rate, eq (1), and its time derivative.
    wx, wy, wz, dwx, dwy, dwz = body_rate_jet(phi, theta, dpsi, dphi, dtheta, ddpsi, ddphi, ddtheta)
    # Torque from eq (2).
    Ixx, Iyy, Izz = af.Ixx, af.Iyy, af.Izz
    tx = Ixx * dwx + (Izz - Iyy) * wy * wz
    ty = Iyy * dwy + (Ixx - Izz) * wz * wx
    tz = Izz * dwz + (Iyy - Ixx) * wx * wy
    # Body-frame force and velocity: first column of R (eq 8b: T = f'''_x + k_D v'''_x |v|).
    vx, vy, vz = s.p[1].tolist()
    ax, ay, az = s.p[2].tolist()
    r1x, r1y, r1z = cps * cth - sps * sph * sth, sps * cth + cps * sph * sth, -cph * sth
    V = sqrt(vx * vx + vy * vy + vz * vz)
    bx = r1x * vx + r1y * vy + r1z * vz
    m = af.m
    T = m * (r1x * ax + r1y * ay + r1z * (az + af.g)) + af.kD * bx * V
    q = bx * V
    if abs(q) < AIRFLOW_EPS:
        raise SingularFlatMapError(
            f"eq (9) undefined: v'''_x |v| = {q:.3g} m^2/s^2 (no chordwise airflow, the elevons "
            "have no authority)"
        )
    # Eq (9).
    dT = (af.k3 / af.k1 * tx - tz) / (2.0 * af.l)
    d1 = (ty / af.k2 - tx / af.k1) / (2.0 * q)
    d2 = (tx / af.k1 + ty / af.k2) / (2.0 * q)
    return np.array([0.5 * T + dT, 0.5 * T - dT, d1, d2])
