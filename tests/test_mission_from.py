"""An in-flight mission's reference (``missions.flight.mission_from``): from the current reference
state, the spline's own first leg; where that leg cannot be flown, the first waypoint joined along a
turn and a line (knots every JOIN_DT s).

The start below is a reference state a real-time flight handed over (tests/test_upload_realtime.py,
2026-12-18): the join from a loiter onto a straight mission, not yet settled (jerk 0.07 m/s^3, snap
1.3 m/s^4), and a new mission along the same line, 2.1 km ahead at 15.25 m/s. One 9th-order leg
carries that snap for seconds: T1 = 40.3 N ten seconds in, beyond the ux5's 40 N, and the upload
was refused; with the join's knots it is flown."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as ml

from tailsitter_sitl.controller.flat import FlatOutput, flat_input
from tailsitter_sitl.missions.flight import mission_from
from tailsitter_sitl.missions.geometry import item_position
from tailsitter_sitl.missions.items import MissionError, MissionItem
from tailsitter_sitl.missions.reference import build_reference, enu_to_latlon_e7
from tailsitter_sitl.vehicle.airframe import load_airframe
from tailsitter_sitl.vehicle.geodesy import Home

HOME = Home()
AF = load_airframe("ux5")
T0 = 16.82
UNSETTLED = FlatOutput(np.array([[149.6714, 134.9449, 5.2176], [6.7742, 10.1426, 0.0018],
                                 [-0.1418, 0.1602, -0.025], [0.0485, -0.0545, 0.0084],
                                 [0.8797, -0.9938, 0.1551]]), np.array([0.9819, 0.0171, -0.0061]))
FIRST = np.array([1313.1622, 1881.532, 5.2139])  # item 1, then one every 15.25 m along the line
STEP = np.array([8.4546, 12.6893, 0.0])


def _line(n: int = 20, speed: float = 15.25) -> list[MissionItem]:
    items = [MissionItem(seq=0, frame=ml.MAV_FRAME_MISSION, command=ml.MAV_CMD_DO_CHANGE_SPEED, param1=1.0,
                         param2=speed, param3=-1.0)]
    for k in range(1, n + 1):
        lat, lon, z = enu_to_latlon_e7(FIRST + STEP * (k - 1), HOME)
        items.append(MissionItem(seq=k, frame=ml.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                 command=ml.MAV_CMD_NAV_WAYPOINT, param4=math.nan, x=lat, y=lon, z=z))
    return items


def test_an_unsettled_start_whose_first_leg_cannot_be_flown_is_joined_along_the_way():
    items = _line()
    with pytest.raises(MissionError) as plain:  # the premise: the spline's own first leg
        build_reference(items, HOME, AF, start=UNSETTLED, t0=T0, cruise_speed=15.25)
    assert plain.value.seq == 1 and "T1 = 40." in str(plain.value)
    ref = mission_from(items, 0, HOME, AF, UNSETTLED, T0)
    s0 = ref.sigma(T0)  # continuous with the flight up to p'''' and psi''
    assert np.allclose(s0.p, UNSETTLED.p, rtol=0, atol=1e-9)
    assert np.allclose(s0.psi, UNSETTLED.psi, rtol=0, atol=1e-12)
    lo, hi = np.asarray(AF.input_min), np.asarray(AF.input_max)
    t_end = ref.waypoint_times[len(items) - 1]
    worst = 0.0
    for t in np.arange(T0, t_end, 0.05):  # every input within the airframe's limits (eq (13)-(15))
        u = flat_input(ref.sigma(float(t)), AF)
        assert np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9), (t, u)
        worst = max(worst, float(u[0]))
    assert worst < 40.0
    for it in items[1:]:  # and through every waypoint, at its time
        p = ref.sigma(ref.waypoint_times[it.seq]).p[0]
        assert np.linalg.norm(p - item_position(it, HOME)) < 1e-6, it.seq
    assert np.linalg.norm(ref.sigma(t_end).p[1]) == pytest.approx(15.25, rel=0.02)


def test_a_first_leg_that_can_be_flown_keeps_the_spline_of_before():
    settled = FlatOutput(np.vstack([UNSETTLED.p[:2], np.zeros((3, 3))]), np.array([0.9819, 0.0, 0.0]))
    items = _line()
    plain = build_reference(items, HOME, AF, start=settled, t0=T0, cruise_speed=15.25)
    ref = mission_from(items, 0, HOME, AF, settled, T0)
    for t in (T0, T0 + 0.004, T0 + 30.0, ref.waypoint_times[5]):  # the same floats: no join tried
        a, b = ref.sigma(t), plain.sigma(t)
        assert np.array_equal(a.p, b.p) and np.array_equal(a.psi, b.psi)
