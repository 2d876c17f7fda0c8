"""mavlink_bridge/wire.py: the paper frame <-> MAVLink conversions, and their framing by pymavlink."""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from tailsitter_sitl.controller.flat import flat_state
from tailsitter_sitl.mavlink_bridge import wire
from tailsitter_sitl.missions.paths import get_path
from tailsitter_sitl.vehicle import frames
from tailsitter_sitl.vehicle.airframe import load_airframe
from tailsitter_sitl.vehicle.frames import rotation
from tailsitter_sitl.vehicle.geodesy import Home

HOME = Home()
AF = load_airframe()


def frame(h: wire.HilState):
    """Pack into a real MAVLink 2 frame and parse it back, as the wire does."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)
    buf = mav.hil_state_quaternion_encode(**h.as_kwargs()).pack(mav)
    assert len(buf) <= 76 and buf[0] == 0xFD  # MAVLink 2
    msg = mavlink.MAVLink(None).parse_buffer(buf)[0]
    assert msg.get_type() == "HIL_STATE_QUATERNION"
    return msg


def test_heading_east_level_quaternion():
    q = frames.ned_frd_quaternion(0.0, 0.0, 0.0)
    assert q == pytest.approx((math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)))


def test_quaternion_maps_frd_into_ned():
    psi, phi, theta = 0.4, -0.3, -1.2
    r_ned_frd = frames.quaternion_to_rotation(frames.ned_frd_quaternion(psi, phi, theta))
    nose_world = rotation(psi, phi, theta) @ [1.0, 0.0, 0.0]  # ENU
    assert r_ned_frd @ [1.0, 0.0, 0.0] == pytest.approx([nose_world[1], nose_world[0], -nose_world[2]])
    left_world = rotation(psi, phi, theta) @ [0.0, 1.0, 0.0]
    assert r_ned_frd @ [0.0, -1.0, 0.0] == pytest.approx([left_world[1], left_world[0], -left_world[2]])


def test_hover_pitch_is_nose_up():
    # theta = -90 deg (thrust axis up): MAVLink pitch +90 deg.
    w, x, y, z = frames.ned_frd_quaternion(0.0, 0.0, -math.pi / 2)
    pitch = math.asin(2 * (w * y - z * x))
    assert pitch == pytest.approx(math.pi / 2, abs=1e-6)


@pytest.mark.parametrize("t", [0.0, 2.5, 7.0, 9.9])
def test_state_round_trip_through_a_real_frame(t):
    xi = flat_state(get_path("ascending-turn").sigma(t), AF)
    xi[9:12] += [0.1, -0.2, 0.3]
    msg = frame(wire.state_to_hil(xi, 4000, HOME, np.array([1.0, 2.0, -9.0])))
    back = wire.hil_to_state(msg, HOME, psi_hint=float(xi[3]))
    assert back[0:3] == pytest.approx(xi[0:3], abs=0.01)  # degE7 ~ 1.1 cm, alt mm
    assert back[3:6] == pytest.approx(xi[3:6], abs=1e-6)  # float32 quaternion
    assert back[6:9] == pytest.approx(xi[6:9], abs=0.005)  # cm/s
    assert back[9:12] == pytest.approx(xi[9:12], abs=1e-6)
    assert msg.time_usec == 4000
    assert wire.specific_force_from_hil(msg) == pytest.approx([1.0, 2.0, -9.0], abs=0.01)


def test_axes_ned_and_frd():
    xi = np.zeros(12)
    xi[0:3] = [10.0, 20.0, 5.0]  # 10 m east, 20 m north, 5 m up
    xi[6:9] = [1.0, 2.0, 3.0]
    xi[9:12] = [0.1, 0.2, 0.3]
    h = wire.state_to_hil(xi, 0, HOME)
    assert (h.vx, h.vy, h.vz) == (200, 100, -300)  # north, east, down in cm/s
    assert (h.rollspeed, h.pitchspeed, h.yawspeed) == pytest.approx((0.1, -0.2, -0.3))
    assert h.alt == round((HOME.alt + 5.0) * 1000)
    assert h.lat > HOME.lat * 1e7 and h.lon > HOME.lon * 1e7
    assert h.true_airspeed == h.ind_airspeed == round(100 * math.sqrt(14))


def test_heading_unwraps_past_half_a_turn():
    xi = np.zeros(12)
    xi[3] = math.pi + 0.2  # a left turn past south... the wire carries it modulo 2 pi
    h = wire.state_to_hil(xi, 0, HOME)
    assert wire.hil_to_state(h, HOME, psi_hint=math.pi)[3] == pytest.approx(math.pi + 0.2)
    assert wire.hil_to_state(h, HOME, psi_hint=-math.pi)[3] == pytest.approx(-math.pi + 0.2)


def test_launcher_accelerometer_reads_minus_one_g_down():
    xi = np.zeros(12)
    f = wire.launcher_specific_force(xi, 9.80665)
    h = wire.state_to_hil(xi, 0, HOME, f)
    assert (h.xacc, h.yacc, h.zacc) == (0, 0, -1000)


def test_controls_round_trip_and_beyond_one():
    u = np.array([12.0, -50.0, 0.3, -0.9])  # -50 N and -0.9 rad are beyond the ux5 scales
    c = wire.input_to_controls(u, AF)
    assert len(c) == 16 and c[0] == pytest.approx(12 / 40) and c[1] == pytest.approx(-1.25)
    mav = mavlink.MAVLink(None)
    buf = mav.hil_actuator_controls_encode(4000, c, 129, 1).pack(mav)
    msg = mavlink.MAVLink(None).parse_buffer(buf)[0]
    assert wire.controls_to_input(msg.controls, AF) == pytest.approx(u, rel=1e-6)
    assert msg.flags == 1 and msg.mode & 128


def test_reference_setpoint_ned():
    s = get_path("ascending-turn").sigma(0.0)
    sp = wire.reference_to_ned(s)
    assert (sp["x"], sp["y"], sp["z"]) == pytest.approx((-50.0, 0.0, 0.0))  # y = -R: 50 m south
    assert sp["vy"] == pytest.approx(50 * math.pi / 10)  # heading east
    assert sp["yaw"] == pytest.approx(math.pi / 2)  # psi = 0 (east) is MAVLink yaw 90 deg


def _bits(values) -> list[str]:
    """Every number of ``values`` (nested), floats by their exact hex (so -0.0 and 0.0 differ)."""
    out: list[str] = []
    for v in values:
        if isinstance(v, (tuple, list)):
            out += _bits(v)
        elif isinstance(v, (float, np.floating)):
            out.append(float(v).hex())
        else:
            out.append(str(int(v)))
    return out


def test_the_compiled_conversions_are_their_python_sources_bit_for_bit():
    """The HIL link's conversions run compiled (numba, no fastmath); each gives the bits its own
    source gives run as Python (``.py_func``, or the plain function numba compiled), on random states,
    homes, forces and quaternions: the same IEEE operations in the same order."""
    from tailsitter_sitl.sitl.kernels import specific_force
    from tailsitter_sitl.vehicle import geodesy
    from tailsitter_sitl.vehicle.kernels import airframe_params

    rng = np.random.default_rng(11)
    prm = airframe_params(AF)
    for k in range(1500):
        home = (float(rng.uniform(-80, 80)), float(rng.uniform(-179, 179)), float(rng.uniform(-100, 3000)))
        xi = np.concatenate([rng.normal(0, 10 ** rng.uniform(-3, 4.5), 3), rng.uniform(-7, 7, 3),
                             rng.normal(0, 30, 3), rng.normal(0, 3, 3)])
        if k % 50 == 0:
            xi[:3] = 0.0  # at home: the projection's special case
        f = tuple(float(v) for v in rng.normal(0, 20, 3))
        fields = wire.hil_fields_jit(xi, *home, *f, bool(k % 7))
        assert _bits(fields) == _bits(wire.hil_fields_jit.py_func(xi, *home, *f, bool(k % 7)))
        h = wire.HilState(0, *fields)
        args = (*h.attitude_quaternion, h.lat, h.lon, h.alt, h.vx, h.vy, h.vz, h.rollspeed, h.pitchspeed,
                h.yawspeed, *home, float(rng.uniform(-20, 20)))
        args = tuple(float(a) for a in args)
        assert wire.hil_to_state_jit(*args).tobytes() == wire.hil_to_state_jit.py_func(*args).tobytes()
        n, e, d = (float(v) for v in xi[:3])
        geo = geodesy.ned_to_geodetic_at(n, e, d, *home)
        assert _bits(wire.ned_to_geodetic_jit(n, e, d, *home)) == _bits(geo)
        lat, lon, alt = geo
        back = geodesy.geodetic_to_ned_at(lat, lon, alt, *home)
        assert _bits(wire.geodetic_to_ned_jit(lat, lon, alt, *home)) == _bits(back)
        psi, phi, theta = (float(v) for v in xi[3:6])
        rows = frames.rotation_rows(psi, phi, theta)
        assert _bits(frames.rotation_rows_jit(psi, phi, theta)) == _bits(rows)
        nested = ((rows[3], -rows[4], -rows[5]), (rows[0], -rows[1], -rows[2]), (-rows[6], rows[7], rows[8]))
        quat = frames.rotation_to_quaternion(nested)
        assert _bits(frames.rotation_to_quaternion_jit(nested)) == _bits(quat)
        assert _bits(frames.ned_frd_quaternion_jit(psi, phi, theta)) == _bits(
            frames.ned_frd_quaternion_jit.py_func(psi, phi, theta))
        q = tuple(float(v) for v in rng.normal(size=4))
        hint = float(rng.uniform(-20, 20))
        assert _bits(frames.paper_angles_jit(*q, hint)) == _bits(frames.paper_angles_jit.py_func(*q, hint))
        a = q[0] * 9.0
        assert _bits([frames.unwrap_angle_jit(a, hint)]) == _bits([frames.unwrap_angle(a, hint)])
        u = rng.uniform(-5, 20, 4)
        x = np.concatenate([xi[:3], rng.uniform(-1.4, 1.4, 3), xi[6:]])
        got = specific_force(x, u, prm, AF.g, np.empty(12))
        assert _bits(got) == _bits(specific_force.py_func(x, u, prm, AF.g, np.empty(12)))
