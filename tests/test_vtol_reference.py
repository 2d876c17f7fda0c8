"""VTOL missions compiled into one flat reference (missions/vtol.py, docs/vtol.md): from rest on the
ground to rest on the ground, continuous to p'''' and psi'' across the phases, feasible, the
Theta-inverse regular and the Psi-inverse singular along it; bad VTOL missions refused with a typed
result; flown in process by the Theta-DFL onto the plant's ground."""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from tailsitter_sitl.controller.flat import flat_input, flat_state
from tailsitter_sitl.controller.registry import make_controller, singular_point
from tailsitter_sitl.missions.items import MissionError, MissionItem
from tailsitter_sitl.missions.plan_io import read_mission
from tailsitter_sitl.missions.reference import build_reference
from tailsitter_sitl.missions.vtol import (
    CLIMB,
    DESCENT,
    FW,
    LAND_SPEED,
    PHASES,
    SHIPPED_NAME,
    TRANSITION_FW,
    TRANSITION_MC,
    build_vtol_reference,
    shipped_items,
)
from tailsitter_sitl.sitl.ground import Ground
from tailsitter_sitl.sitl.plant import Plant
from tailsitter_sitl.vehicle.airframe import load_airframe
from tailsitter_sitl.vehicle.conventions import TAIL_SIT_HEIGHT
from tailsitter_sitl.vehicle.geodesy import Home
from tailsitter_sitl.vehicle.noise import PAPER_EQ28, streams

AF = load_airframe("ux5-propwash")
HOME = Home()
ITEMS = shipped_items(HOME)
REF = build_vtol_reference(ITEMS, HOME, AF)
RATE = 250.0


def test_the_shipped_plan_file_is_the_mission_of_missions_vtol():
    from pathlib import Path

    m = read_mission(Path(__file__).resolve().parent.parent / "missions" / "files" / f"{SHIPPED_NAME}.plan")
    assert [it.command for it in m.items] == [it.command for it in ITEMS]
    assert [(it.x, it.y) for it in m.items] == [(it.x, it.y) for it in ITEMS]


def test_the_phases_in_order_and_the_items_reached_in_order():
    assert [ph.name for ph in REF.phases] == list(PHASES)
    for a, b in zip(REF.phases[:-1], REF.phases[1:]):
        assert a.t1 == b.t0 and a.t1 > a.t0
    times = [REF.waypoint_times[it.seq] for it in ITEMS]
    assert times == sorted(times) and times[-1] == REF.t_end


def test_it_starts_and_ends_at_rest_nose_up_on_the_ground():
    for t, where in ((0.0, REF.takeoff_point), (REF.t_end, REF.land_point)):
        xi = flat_state(REF.sigma(t), AF)
        np.testing.assert_allclose(xi[0:3], where, atol=1e-9)
        assert xi[2] == pytest.approx(TAIL_SIT_HEIGHT)
        assert math.degrees(xi[5]) == pytest.approx(-90.0, abs=1e-9)
        if t == 0.0:
            np.testing.assert_allclose(xi[6:12], 0.0, atol=1e-12)
        else:  # touch-down at the landing speed, straight down
            np.testing.assert_allclose(xi[6:9], [0.0, 0.0, -LAND_SPEED], atol=1e-9)


@pytest.mark.parametrize("k", range(len(PHASES) - 1))
def test_continuous_to_p4_and_psi2_across_each_phase_boundary(k):
    """p .. p'''' and psi .. psi'' equal on both sides of each boundary (to the spline's rounding)."""
    t = REF.phases[k].t1
    a, b = REF.sigma(t - 1e-9), REF.sigma(t + 1e-9)
    np.testing.assert_allclose(a.p, b.p, atol=1e-6)
    np.testing.assert_allclose(a.psi, b.psi, atol=1e-6)


@pytest.mark.parametrize("name", PHASES)
def test_each_derivative_is_the_rate_of_the_one_before(name):
    """Inside each phase, p^(k+1) and psi^(k+1) are the time derivatives of p^(k) and psi^(k):
    central differences of the reference's own values, at 40 times in the phase."""
    ph = next(ph for ph in REF.phases if ph.name == name)
    h = 1e-4
    for t in np.linspace(ph.t0, ph.t1, 42)[1:-1]:
        lo, hi, mid = REF.sigma(float(t) - h), REF.sigma(float(t) + h), REF.sigma(float(t))
        scale_p = 1.0 + np.abs(mid.p[1:]).max(axis=1, keepdims=True)
        np.testing.assert_allclose((hi.p[:-1] - lo.p[:-1]) / (2 * h) / scale_p, mid.p[1:] / scale_p,
                                   atol=1e-5, err_msg=f"{name}, t = {t}")
        np.testing.assert_allclose((hi.psi[:-1] - lo.psi[:-1]) / (2 * h), mid.psi[1:], atol=1e-5,
                                   err_msg=f"{name}, t = {t}")


def test_feasible_and_the_inverses_singular_sets():
    """Thrust and elevons within the airframe's limits; theta < 0 throughout (the Theta-inverse is
    singular only at theta = 0), hover at both ends (the Psi-inverse is singular there)."""
    ts = np.arange(0.0, REF.t_end, 0.05)
    xs = np.array([flat_state(REF.sigma(t), AF) for t in ts])
    us = np.array([flat_input(REF.sigma(t), AF) for t in ts])
    assert np.all(us >= np.array(AF.input_min)) and np.all(us <= np.array(AF.input_max))
    assert np.degrees(xs[:, 5]).max() < -3.0
    fw = [i for i, t in enumerate(ts) if REF.phase_at(t).name == FW]
    # the wing carries the weight: measured 8.9 deg at 16 m/s, 14.0 in the turn
    assert np.abs(np.degrees(xs[fw, 5])).max() < 15.0
    assert singular_point("theta-dfl-nim", REF, AF, 0.0, REF.t_end) is None
    assert singular_point("psi-dfl-nim", REF, AF, 0.0, REF.t_end) is not None


def item(seq, cmd, z=0.0, p1=0.0, x=0, y=0, frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT):
    return MissionItem(seq, frame, cmd, param1=p1, x=x, y=y, z=z)


def renumbered(items):
    return [MissionItem(**{**it.as_dict(), "seq": i}) for i, it in enumerate(items)]


@pytest.mark.parametrize("edit, result, text", [
    (lambda its: its[1:], mavlink.MAV_MISSION_INVALID, "starts with MAV_CMD_NAV_VTOL_TAKEOFF"),
    (lambda its: its[:-1], mavlink.MAV_MISSION_INVALID, "ends with MAV_CMD_NAV_VTOL_LAND"),
    (lambda its: its[:-1] + [MissionItem(**{**its[-1].as_dict(), "z": 10.0})],
     mavlink.MAV_MISSION_INVALID_PARAM7, "ground is at the home altitude"),
    (lambda its: its[:3] + [item(3, mavlink.MAV_CMD_DO_VTOL_TRANSITION, p1=3.0)] + its[3:],
     mavlink.MAV_MISSION_INVALID_PARAM1, r"MAV_VTOL_STATE_MC \(3\) right before the land item"),
    (lambda its: its[:2] + [item(2, mavlink.MAV_CMD_NAV_LOITER_UNLIM)] + its[2:],
     mavlink.MAV_MISSION_UNSUPPORTED, "not supported in a VTOL mission"),
    (lambda its: [MissionItem(**{**its[0].as_dict(), "z": 1.0})] + its[1:],
     mavlink.MAV_MISSION_INVALID_PARAM7, "take-off altitude"),
])
def test_bad_vtol_missions_are_refused_with_a_typed_result(edit, result, text):
    with pytest.raises(MissionError, match=text) as exc:
        build_reference(renumbered(edit(list(ITEMS))), HOME, AF)
    assert exc.value.result == result


def test_regress_and_missions_check_a_vtol_mission_on_the_model_that_hovers():
    from tailsitter_sitl import regress
    from tailsitter_sitl.missions.vtol import VTOL_AIRFRAME, airframe_for

    assert regress.VTOL_AIRFRAME == VTOL_AIRFRAME
    assert airframe_for(ITEMS, load_airframe("ux5")).name == AF.name
    assert airframe_for(ITEMS, AF) is AF


def test_the_paper_model_cannot_fly_a_vtol_mission():
    with pytest.raises(MissionError, match="can hover"):
        build_reference(ITEMS, HOME, load_airframe("ux5"))


def test_a_vtol_mission_is_not_joined_in_flight():
    with pytest.raises(MissionError, match="from the ground"):
        build_reference(ITEMS, HOME, AF, start=REF.sigma(40.0), t0=40.0)


def test_flown_in_process_from_the_ground_to_the_ground_with_input_noise():
    """Theta-DFL+NIM, eq (28) input noise seed 3, the plant's ground: tracks within 0.25 m until the
    touch-down (measured 0.05 m), touches down at about LAND_SPEED within 5 cm of the land point,
    never below; the motors cut at the touch-down (the navigator cuts them 0.5 s later, at its land
    detector's)."""
    ctrl = make_controller("theta-dfl-nim", REF, AF, RATE)
    plant = Plant(AF, flat_state(REF.sigma(0.0), AF), 1000.0, PAPER_EQ28, streams(3)[1], ground=Ground())
    assert plant.landed
    err = 0.0
    phases_seen = []
    for k in range(int((REF.t_end + 1.0) * RATE)):
        t = k / RATE
        if t <= REF.t_end:
            err = max(err, float(np.linalg.norm(plant.xi[0:3] - REF.sigma(t).p[0])))
        name = REF.phase_at(t).name
        if not phases_seen or phases_seen[-1] != name:
            phases_seen.append(name)
        down = any(e.kind == "touchdown" and e.t > REF.phases[-1].t0 for e in plant.ground_events)
        plant.step(np.zeros(4) if down else ctrl.step(t, plant.xi), 1.0 / RATE)
    assert phases_seen == [CLIMB, TRANSITION_FW, FW, TRANSITION_MC, DESCENT]
    assert err < 0.25, err
    downs = [e for e in plant.ground_events if e.kind == "touchdown" and e.t > REF.phases[-1].t0]
    assert plant.landed and len(downs) == 1 and downs[0].t > REF.t_end - 1.0
    assert abs(downs[0].sink - LAND_SPEED) < 0.1 and "hard" not in [e.kind for e in plant.ground_events]
    assert np.linalg.norm(plant.xi[0:2] - REF.land_point[0:2]) < 0.05
    assert plant.min_tail_height >= -1e-12


def test_the_states_of_each_phase_and_the_land_detector():
    """EXTENDED_SYS_STATE's pairs by phase (docs/vtol.md, "The states"); the detector from measured
    states: landed at rest at the tail-sitting height for 0.5 s, not at rest or 0.5 m above it."""
    from tailsitter_sitl.mavlink_bridge.vtol_state import LAND_DETECT_S, LandDetector, VtolFlight

    v = VtolFlight(REF)
    mid = {ph.name: 0.5 * (ph.t0 + ph.t1) for ph in REF.phases}
    m = mavlink
    assert v.states(None, True) == (m.MAV_VTOL_STATE_MC, m.MAV_LANDED_STATE_ON_GROUND)
    air = m.MAV_LANDED_STATE_IN_AIR
    assert [v.states(mid[n], False) for n in PHASES] == [
        (m.MAV_VTOL_STATE_MC, m.MAV_LANDED_STATE_TAKEOFF), (m.MAV_VTOL_STATE_TRANSITION_TO_FW, air),
        (m.MAV_VTOL_STATE_FW, air), (m.MAV_VTOL_STATE_TRANSITION_TO_MC, air),
        (m.MAV_VTOL_STATE_MC, m.MAV_LANDED_STATE_LANDING)]
    assert v.states(mid[CLIMB], True) == (m.MAV_VTOL_STATE_MC, m.MAV_LANDED_STATE_ON_GROUND)
    xi = flat_state(REF.sigma(REF.t_end), AF)
    xi[6:12] = 0.0
    u = np.ones(4)
    assert v.output(REF.t_end, xi, False, u) is u  # not landed: the law's input
    assert np.all(v.output(REF.t_end, xi, True, u) == 0.0) and v.landed_at == REF.t_end  # idle
    assert not v.disarm_due(REF.t_end + 1.9) and v.disarm_due(REF.t_end + 2.0)
    d = LandDetector()
    d.update(0.0, xi + np.r_[0, 0, 1.0, [0] * 9])
    assert not d.landed
    for k in range(int(LAND_DETECT_S * 250)):
        assert not d.update(1.0 + k / 250, xi)
    assert d.update(1.0 + LAND_DETECT_S, xi)
    moving = xi.copy()
    moving[8] = -0.3
    assert not d.update(2.0, moving)
