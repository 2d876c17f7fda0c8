"""The paper frame <-> MAVLink wire, in exactly one place each way (docs/conventions.md, "MAVLink").

* ``state_to_hil`` / ``hil_to_state``: the 12-state xi <-> HIL_STATE_QUATERNION fields (NED local
  frame, FRD body, quaternion mapping FRD vectors into NED, lat/lon/alt about a home point).
* ``input_to_controls`` / ``controls_to_input``: u = (T1, T2, delta1, delta2) <-> the normalised
  ``controls[0..3]`` of HIL_ACTUATOR_CONTROLS (scales from the airframe file).
* ``reference_to_ned``: a flat reference sigma(t) as a POSITION_TARGET_LOCAL_NED set-point.

Nothing here opens a socket or encodes a frame: the fields are plain numbers, so both the plant
process (``tailsitter/plant_process.py``) and the bridge (``mavlink_bridge/``) call these functions with
pymavlink doing the framing. The two that run every control step, ``hil_fields`` and ``hil_to_state``,
are compiled (``*_jit``, numba, no fastmath: the bits their own source gives run as Python,
tests/test_hil_wire.py; and those of the Python they replaced, on 100,000 random states:
docs/performance.md). Quantisation is that of the wire's integer fields (degE7, mm, cm/s, mG) and
float32 for the rest.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import sqrt
from typing import Any

import numpy as np
from numba import njit, types

from tailsitter_sitl.vehicle.airframe import Airframe
from tailsitter_sitl.vehicle.frames import (
    enu_to_ned,
    ned_frd_quaternion_jit,
    paper_angles_jit,
    rotation,
    unit_quaternion,
    yaw_ned,
)
from tailsitter_sitl.vehicle.geodesy import Home, geodetic_to_ned_at, ned_to_geodetic_at
from tailsitter_sitl.vehicle.jit import A1, F8, precompile

G_MAVLINK = 9.80665  # m/s^2 per G of the accelerometer fields (not the model's g)
INT16_MAX = 32767
UINT16_MAX = 65535

# The state the controller takes from the wire (docs/hardening.md, "Range checks"): what the plant
# can send, with room, and small enough that every telemetry field re-packed from it fits its type.
MAX_USEC = 1 << 40  # time_usec: about 12.7 days of simulated time
MAX_RANGE_M = 100_000.0  # horizontal distance from home, m
ALT_RANGE_M = (-1_000.0, 100_000.0)  # altitude above home, m
MAX_RATE = 100.0  # |body rate|, rad/s
QUATERNION_TOLERANCE = 1e-3  # | |q| - 1 | of the float32 attitude quaternion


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


_clamp_int16_jit = njit(cache=True)(_clamp_int16)
ned_to_geodetic_jit = njit(cache=True)(ned_to_geodetic_at)  # (the same source: the same bits)
geodetic_to_ned_jit = njit(cache=True)(geodetic_to_ned_at)


def state_to_hil(
    xi: np.ndarray,
    time_usec: int,
    home: Home,
    specific_force_body: np.ndarray | tuple[float, float, float] | None = None,
) -> HilState:
    """HIL_STATE_QUATERNION fields of the paper state ``xi`` at ``time_usec`` (``hil_fields``)."""
    return HilState(*hil_fields(xi, time_usec, home, specific_force_body))


@njit(cache=True)
def hil_fields_jit(xi: np.ndarray, lat0: float, lon0: float, alt0: float, fx: float, fy: float, fz: float,
                   has_force: bool) -> tuple:
    """``hil_fields`` after ``time_usec`` (compiled): xi, the home, the specific force (FLU, m/s^2)."""
    x, y, z, psi, phi, theta = xi[0], xi[1], xi[2], xi[3], xi[4], xi[5]
    vx, vy, vz, wx, wy, wz = xi[6], xi[7], xi[8], xi[9], xi[10], xi[11]
    lat, lon, alt = ned_to_geodetic_jit(y, x, -z, lat0, lon0, alt0)
    speed_cms = min(UINT16_MAX, round(100.0 * sqrt(vx * vx + vy * vy + vz * vz)))
    ax = ay = az = 0
    if has_force:
        k = 1000.0 / G_MAVLINK
        ax, ay, az = _clamp_int16_jit(k * fx), _clamp_int16_jit(-k * fy), _clamp_int16_jit(-k * fz)
    return (ned_frd_quaternion_jit(psi, phi, theta), wx, -wy, -wz,
            round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0),
            _clamp_int16_jit(100.0 * vy), _clamp_int16_jit(100.0 * vx), _clamp_int16_jit(-100.0 * vz),
            speed_cms, speed_cms, ax, ay, az)


def hil_fields(
    xi: np.ndarray,
    time_usec: int,
    home: Home,
    specific_force_body: np.ndarray | tuple[float, float, float] | None = None,
) -> tuple:
    """HIL_STATE_QUATERNION's fields, in the message's order, of the paper state ``xi`` at ``time_usec``
    (the plant packs them each step: ``mavlink_bridge.frames.HIL_STATE``; compiled: ``hil_fields_jit``).

    ``specific_force_body`` is the accelerometer's reading, (f / m) in the paper's body frame
    (FLU, m/s^2); it goes on the wire as FRD in mG of 9.80665 m/s^2 (zero when None).
    Airspeed: no wind and no air-density model, so indicated = true = |v|.
    """
    xi = np.ascontiguousarray(xi, dtype=np.float64)
    if xi.shape != (12,):
        raise ValueError(f"the state needs 12 values, got shape {xi.shape}")
    if specific_force_body is None:
        fx = fy = fz = 0.0
    else:
        f0, f1, f2 = specific_force_body
        fx, fy, fz = float(f0), float(f1), float(f2)
    fields = hil_fields_jit(xi, float(home.lat), float(home.lon), float(home.alt), fx, fy, fz,
                            specific_force_body is not None)
    return (int(time_usec),) + fields


def hil_state_problem(msg: object) -> str | None:
    """Why the fields of the HIL_STATE_QUATERNION ``msg`` cannot be decoded into a state (None:
    they can): time, attitude, rates and lat/lon against the limits above (the integer fields'
    ranges are the wire's own). ``state_problem`` checks the decoded position."""
    m = msg
    usec = m.time_usec  # type: ignore[attr-defined]
    if not 0 <= usec <= MAX_USEC:
        return f"time_usec {usec} outside [0, {MAX_USEC}]"
    q = m.attitude_quaternion  # type: ignore[attr-defined]
    rates = (m.rollspeed, m.pitchspeed, m.yawspeed)  # type: ignore[attr-defined]
    norm = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not (abs(norm - 1.0) <= QUATERNION_TOLERANCE):  # also NaN
        return f"attitude quaternion norm {norm:.6g} is not 1"
    if not (max(abs(r) for r in rates) <= MAX_RATE):  # also NaN
        return f"a body rate {max(rates, key=abs)} rad/s is beyond {MAX_RATE:g}"
    if not (-900_000_000 <= m.lat <= 900_000_000 and -1_800_000_000 <= m.lon <= 1_800_000_000):  # type: ignore[attr-defined]
        return f"lat/lon ({m.lat * 1e-7:.7f}, {m.lon * 1e-7:.7f}) out of range"  # type: ignore[attr-defined]
    return None


def state_problem(xi: np.ndarray) -> str | None:
    """Why a decoded state ``xi`` is out of the range the controller takes (None: it is not)."""
    dist = sqrt(float(xi[0]) ** 2 + float(xi[1]) ** 2)
    if not dist <= MAX_RANGE_M:
        return f"position {dist / 1000:.1f} km from home (limit {MAX_RANGE_M / 1000:g} km)"
    if not ALT_RANGE_M[0] <= float(xi[2]) <= ALT_RANGE_M[1]:
        return f"altitude {float(xi[2]):.1f} m above home outside [{ALT_RANGE_M[0]:g}, {ALT_RANGE_M[1]:g}] m"
    return None


@njit(cache=True)
def hil_to_state_jit(w: float, x: float, y: float, z: float, lat: float, lon: float, alt: float,
                     vx: float, vy: float, vz: float, p: float, q: float, r: float, lat0: float, lon0: float,
                     alt0: float, psi_hint: float) -> np.ndarray:
    """``hil_to_state`` of the fields (compiled); psi NaN when the quaternion has no length."""
    psi, phi, theta = paper_angles_jit(w, x, y, z, psi_hint)
    north, east, down = geodetic_to_ned_jit(lat * 1e-7, lon * 1e-7, alt * 1e-3, lat0, lon0, alt0)
    xi = np.empty(12)
    xi[0], xi[1], xi[2], xi[3], xi[4], xi[5] = east, north, -down, psi, phi, theta
    xi[6], xi[7], xi[8] = vy * 0.01, vx * 0.01, (0.0 - vz) * 0.01  # (an integer field: no -0.0)
    xi[9], xi[10], xi[11] = p, -q, -r
    return xi


def hil_to_state(msg: object, home: Home, psi_hint: float = 0.0) -> np.ndarray:
    """The paper state xi of a HIL_STATE_QUATERNION (a pymavlink message or a ``HilState``).

    The wire carries heading modulo a turn: psi is unwrapped to the branch nearest ``psi_hint``
    (pass the previous psi to follow a path that turns more than half a turn). Compiled:
    ``hil_to_state_jit``; ValueError for a quaternion without length.
    """
    m: Any = msg
    q = m.attitude_quaternion
    xi = hil_to_state_jit(float(q[0]), float(q[1]), float(q[2]), float(q[3]), float(m.lat), float(m.lon),
                          float(m.alt), float(m.vx), float(m.vy), float(m.vz), float(m.rollspeed),
                          float(m.pitchspeed), float(m.yawspeed), float(home.lat), float(home.lon),
                          float(home.alt), float(psi_hint))
    if xi[3] != xi[3]:
        unit_quaternion(q)  # its ValueError for a quaternion without length (zero, NaN)
    return xi  # type: ignore[no-any-return]


def specific_force_from_hil(msg: object) -> np.ndarray:
    """The accelerometer reading of a HIL_STATE_QUATERNION in the paper's body frame (FLU, m/s^2)."""
    k = G_MAVLINK / 1000.0
    return np.array([msg.xacc * k, -msg.yacc * k, -msg.zacc * k])  # type: ignore[attr-defined]


_ZEROS12 = (0.0,) * 12


def input_to_controls(u: np.ndarray, airframe: Airframe) -> list[float]:
    """HIL_ACTUATOR_CONTROLS.controls (16 floats) of u = (T1, T2, delta1, delta2).

    Values beyond [-1, 1] (inputs past the scale) and negative thrust are sent as they are; the
    plant applies the airframe's limits. Channels 4..15 are zero.
    """
    t1, t2, d1, d2 = np.asarray(u, dtype=np.float64).tolist()
    ts, ds = airframe.thrust_scale, airframe.deflection_scale
    return [t1 / ts, t2 / ts, d1 / ds, d2 / ds, *_ZEROS12]


def controls_to_input(controls: list[float] | tuple[float, ...], airframe: Airframe) -> np.ndarray:
    """u = (T1, T2, delta1, delta2) of HIL_ACTUATOR_CONTROLS.controls."""
    ts, ds = airframe.thrust_scale, airframe.deflection_scale
    return np.array([controls[0] * ts, controls[1] * ts, controls[2] * ds, controls[3] * ds], dtype=float)


def reference_to_ned(sigma: object) -> dict[str, float]:
    """POSITION_TARGET_LOCAL_NED fields (x, y, z, vx.., afx.., yaw, yaw_rate) of a FlatOutput."""
    p = sigma.p  # type: ignore[attr-defined]
    psi = sigma.psi  # type: ignore[attr-defined]
    n0, e0, d0 = enu_to_ned(p[0])
    n1, e1, d1 = enu_to_ned(p[1])
    n2, e2, d2 = enu_to_ned(p[2])
    return {
        "x": n0, "y": e0, "z": d0, "vx": n1, "vy": e1, "vz": d1,
        "afx": n2, "afy": e2, "afz": d2, "yaw": yaw_ned(float(psi[0])), "yaw_rate": -float(psi[1]),
    }


def launcher_specific_force(xi: np.ndarray, g: float) -> np.ndarray:
    """Accelerometer reading (paper body frame) while held still on the launcher: g straight up."""
    r = rotation(float(xi[3]), float(xi[4]), float(xi[5]))
    return r.T @ np.array([0.0, 0.0, g])


precompile([(hil_fields_jit, (A1, F8, F8, F8, F8, F8, F8, types.boolean)), (hil_to_state_jit, (F8,) * 17)])
