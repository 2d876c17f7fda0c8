"""The paper frame <-> MAVLink wire, in exactly one place each way (docs/conventions.md, "MAVLink").

* ``state_to_hil`` / ``hil_to_state``: the 12-state xi <-> HIL_STATE_QUATERNION fields (NED local
  frame, FRD body, quaternion mapping FRD vectors into NED, lat/lon/alt about a home point).
* ``input_to_controls`` / ``controls_to_input``: u = (T1, T2, delta1, delta2) <-> the normalised
  ``controls[0..3]`` of HIL_ACTUATOR_CONTROLS (scales from the airframe file).
* ``reference_to_ned``: a flat reference sigma(t) as a POSITION_TARGET_LOCAL_NED set-point.

Nothing here opens a socket or encodes a frame: the fields are plain numbers, so both the plant
process (``tailsitter/plant_process.py``) and the bridge (``mavlink_bridge/``) call these functions with
pymavlink doing the framing. Quantisation is that of the wire's integer fields (degE7, mm, cm/s,
mG) and float32 for the rest.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import asin, atan2, cos, pi, sin, sqrt

import numpy as np

from vehicle.airframe import Airframe
from vehicle.dynamics import rotation
from vehicle.geodesy import Home, geodetic_to_ned, ned_to_geodetic

G_MAVLINK = 9.80665  # m/s^2 per G of the accelerometer fields (not the model's g)
# ENU (paper world) -> NED, and FLU (paper body) -> FRD: both symmetric, so each is its own inverse.
P_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
D_FLU_FRD = np.diag([1.0, -1.0, -1.0])
INT16_MAX = 32767
UINT16_MAX = 65535


@dataclass(frozen=True)
class HilState:
    """The fields of HIL_STATE_QUATERNION (units as on the wire)."""

    time_usec: int
    attitude_quaternion: tuple[float, float, float, float]  # (w, x, y, z), FRD -> NED
    rollspeed: float  # rad/s, FRD
    pitchspeed: float
    yawspeed: float
    lat: int  # degE7
    lon: int  # degE7
    alt: int  # mm AMSL
    vx: int  # cm/s north
    vy: int  # cm/s east
    vz: int  # cm/s down
    ind_airspeed: int  # cm/s
    true_airspeed: int  # cm/s
    xacc: int  # mG, FRD specific force
    yacc: int
    zacc: int

    def as_kwargs(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _clamp_int16(v: float) -> int:
    return int(max(-INT16_MAX, min(INT16_MAX, round(v))))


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


def quaternion_to_rotation(q: tuple[float, float, float, float] | np.ndarray) -> np.ndarray:
    """The rotation matrix of the quaternion (w, x, y, z), normalised first."""
    w, x, y, z = (float(c) for c in q)
    n = sqrt(w * w + x * x + y * y + z * z)
    if not n > 0.0:
        raise ValueError(f"attitude quaternion {tuple(q)} has no length")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def attitude_quaternion(psi: float, phi: float, theta: float) -> tuple[float, float, float, float]:
    """The wire quaternion (FRD -> NED) of the paper's angles: R_ned_frd = P R diag(1, -1, -1)."""
    cps, sps, cph, sph, cth, sth = cos(psi), sin(psi), cos(phi), sin(phi), cos(theta), sin(theta)
    # Rows of R (vehicle.dynamics.rotation) ...
    r0 = (cps * cth - sps * sph * sth, -sps * cph, cps * sth + sps * sph * cth)
    r1 = (sps * cth + cps * sph * sth, cps * cph, sps * sth - cps * sph * cth)
    r2 = (-cph * sth, sph, cph * cth)
    # ... permuted and signed: P R diag(1, -1, -1) takes rows (1, 0, -2), columns (0, -1, -2).
    return rotation_to_quaternion((
        (r1[0], -r1[1], -r1[2]),
        (r0[0], -r0[1], -r0[2]),
        (-r2[0], r2[1], r2[2]),
    ))


def paper_angles(q: tuple[float, float, float, float] | np.ndarray, psi_hint: float = 0.0) -> np.ndarray:
    """(psi, phi, theta) of a wire quaternion; psi is unwrapped to the branch nearest ``psi_hint``."""
    r = P_ENU_NED @ quaternion_to_rotation(q) @ D_FLU_FRD  # body FLU -> world ENU
    phi = asin(max(-1.0, min(1.0, r[2, 1])))
    psi = atan2(-r[0, 1], r[1, 1])
    theta = atan2(-r[2, 0], r[2, 2])
    psi += 2.0 * pi * round((psi_hint - psi) / (2.0 * pi))
    return np.array([psi, phi, theta])


def state_to_hil(
    xi: np.ndarray,
    time_usec: int,
    home: Home,
    specific_force_body: np.ndarray | None = None,
) -> HilState:
    """HIL_STATE_QUATERNION fields of the paper state ``xi`` at ``time_usec``.

    ``specific_force_body`` is the accelerometer's reading, (f / m) in the paper's body frame
    (FLU, m/s^2); it goes on the wire as FRD in mG of 9.80665 m/s^2 (zero when None).
    Airspeed: no wind and no air-density model, so indicated = true = |v|.
    """
    x, y, z, psi, phi, theta, vx, vy, vz, wx, wy, wz = (float(v) for v in xi)
    lat, lon, alt = ned_to_geodetic(y, x, -z, home)
    speed_cms = min(UINT16_MAX, round(100.0 * sqrt(vx * vx + vy * vy + vz * vz)))
    if specific_force_body is None:
        acc = (0, 0, 0)
    else:
        fx, fy, fz = (float(v) for v in specific_force_body)
        k = 1000.0 / G_MAVLINK
        acc = (_clamp_int16(k * fx), _clamp_int16(-k * fy), _clamp_int16(-k * fz))
    return HilState(
        time_usec=int(time_usec),
        attitude_quaternion=attitude_quaternion(psi, phi, theta),
        rollspeed=wx,
        pitchspeed=-wy,
        yawspeed=-wz,
        lat=round(lat * 1e7),
        lon=round(lon * 1e7),
        alt=round(alt * 1000.0),
        vx=_clamp_int16(100.0 * vy),
        vy=_clamp_int16(100.0 * vx),
        vz=_clamp_int16(-100.0 * vz),
        ind_airspeed=speed_cms,
        true_airspeed=speed_cms,
        xacc=acc[0],
        yacc=acc[1],
        zacc=acc[2],
    )


def hil_to_state(msg: object, home: Home, psi_hint: float = 0.0) -> np.ndarray:
    """The paper state xi of a HIL_STATE_QUATERNION (a pymavlink message or a ``HilState``).

    The wire carries heading modulo a turn: psi is unwrapped to the branch nearest ``psi_hint``
    (pass the previous psi to follow a path that turns more than half a turn).
    """
    psi, phi, theta = paper_angles(msg.attitude_quaternion, psi_hint)  # type: ignore[attr-defined]
    north, east, down = geodetic_to_ned(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, home)  # type: ignore[attr-defined]
    return np.array(
        [
            east, north, -down, psi, phi, theta,
            msg.vy * 0.01, msg.vx * 0.01, -msg.vz * 0.01,  # type: ignore[attr-defined]
            msg.rollspeed, -msg.pitchspeed, -msg.yawspeed,  # type: ignore[attr-defined]
        ],
        dtype=float,
    )


def specific_force_from_hil(msg: object) -> np.ndarray:
    """The accelerometer reading of a HIL_STATE_QUATERNION in the paper's body frame (FLU, m/s^2)."""
    k = G_MAVLINK / 1000.0
    return np.array([msg.xacc * k, -msg.yacc * k, -msg.zacc * k])  # type: ignore[attr-defined]


def input_to_controls(u: np.ndarray, airframe: Airframe) -> list[float]:
    """HIL_ACTUATOR_CONTROLS.controls (16 floats) of u = (T1, T2, delta1, delta2).

    Values beyond [-1, 1] (inputs past the scale) and negative thrust are sent as they are; the
    plant applies the airframe's limits. Channels 4..15 are zero.
    """
    t1, t2, d1, d2 = (float(v) for v in u)
    ts, ds = airframe.thrust_scale, airframe.deflection_scale
    return [t1 / ts, t2 / ts, d1 / ds, d2 / ds] + [0.0] * 12


def controls_to_input(controls: list[float] | tuple[float, ...], airframe: Airframe) -> np.ndarray:
    """u = (T1, T2, delta1, delta2) of HIL_ACTUATOR_CONTROLS.controls."""
    ts, ds = airframe.thrust_scale, airframe.deflection_scale
    return np.array([controls[0] * ts, controls[1] * ts, controls[2] * ds, controls[3] * ds], dtype=float)


def position_to_ned(p: np.ndarray) -> tuple[float, float, float]:
    """(north, east, down) of a paper world vector (x east, y north, z up)."""
    return float(p[1]), float(p[0]), -float(p[2])


def yaw_ned(psi: float) -> float:
    """MAVLink yaw (from north, clockwise, in [-pi, pi)) of a nose heading psi (from east, CCW).

    Valid as the heading of the velocity or of the nose in level flight; ATTITUDE's yaw of a
    pitched-up tailsitter comes from the quaternion instead.
    """
    return (pi / 2.0 - psi + pi) % (2.0 * pi) - pi


def reference_to_ned(sigma: object) -> dict[str, float]:
    """POSITION_TARGET_LOCAL_NED fields (x, y, z, vx.., afx.., yaw, yaw_rate) of a FlatOutput."""
    p = sigma.p  # type: ignore[attr-defined]
    psi = sigma.psi  # type: ignore[attr-defined]
    n0, e0, d0 = position_to_ned(p[0])
    n1, e1, d1 = position_to_ned(p[1])
    n2, e2, d2 = position_to_ned(p[2])
    return {
        "x": n0, "y": e0, "z": d0, "vx": n1, "vy": e1, "vz": d1,
        "afx": n2, "afy": e2, "afz": d2, "yaw": yaw_ned(float(psi[0])), "yaw_rate": -float(psi[1]),
    }


def launcher_specific_force(xi: np.ndarray, g: float) -> np.ndarray:
    """Accelerometer reading (paper body frame) while held still on the launcher: g straight up."""
    r = rotation(float(xi[3]), float(xi[4]), float(xi[5]))
    return r.T @ np.array([0.0, 0.0, g])


def unwrap_angle(a: float, hint: float) -> float:
    """``a`` shifted by whole turns to lie within half a turn of ``hint``."""
    return a + 2.0 * pi * round((hint - a) / (2.0 * pi))

