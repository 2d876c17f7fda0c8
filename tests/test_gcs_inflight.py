"""In flight over real UDP, pymavlink as the ground station: takeoff into a loiter, upload + start
while loitering, pause / resume, a new upload in flight; each switch without an input jump.

One lockstep flight (plant + controller processes, csfl, no noise). The controller's MCAP log
(``--log``) gives the commanded inputs and the tracking error per step, its stats file the
switch times.
"""

import dataclasses
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as ml

from tailsitter_sitl.flightlog import read_log, table
from tailsitter_sitl.mavlink_bridge.gcs import GroundStation
from tailsitter_sitl.missions.items import MissionItem
from tailsitter_sitl.missions.missionfile import path_items
from tailsitter_sitl.missions.paths import get_path
from tailsitter_sitl.missions.plan_io import Mission, write_waypoints
from tailsitter_sitl.missions.reference import enu_to_latlon_e7
from tailsitter_sitl.rig import Rig
from tailsitter_sitl.vehicle.airframe import load_airframe

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

from tailsitter_sitl.vehicle.geodesy import Home

HOME = Home()
B_ITEMS = 26  # mission B's waypoints, one per second of flight; C is its last 6
PAUSED, ACTIVE, COMPLETE, NOT_STARTED = (ml.MISSION_STATE_PAUSED, ml.MISSION_STATE_ACTIVE,
                                         ml.MISSION_STATE_COMPLETE, ml.MISSION_STATE_NOT_STARTED)


def _ahead(gcs: GroundStation, n: int, first_s: float = 2.5, step_s: float = 1.0) -> list[MissionItem]:
    """A DO_CHANGE_SPEED to the current speed, then ``n`` waypoints straight ahead of the current
    reference (POSITION_TARGET_LOCAL_NED), one per second of flight (the reference builder needs
    them dense to start from a turning state: docs/ground-stations.md, "In flight")."""
    sp = gcs.recv("POSITION_TARGET_LOCAL_NED", 3.0)
    assert sp is not None
    p = np.array([sp.y, sp.x, -sp.z])  # NED -> the paper's ENU
    v = np.array([sp.vy, sp.vx, 0.0])
    assert np.linalg.norm(v) > 5.0
    speed = float(np.linalg.norm(v))
    items = [MissionItem(seq=0, frame=ml.MAV_FRAME_MISSION, command=ml.MAV_CMD_DO_CHANGE_SPEED, param1=1.0,
                         param2=speed, param3=-1.0)]
    for k in range(1, n + 1):
        q = p + v * (first_s + step_s * (k - 1))
        lat, lon, z = enu_to_latlon_e7(q, HOME)
        items.append(MissionItem(seq=k, frame=ml.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                 command=ml.MAV_CMD_NAV_WAYPOINT, param4=math.nan, x=lat, y=lon, z=z))
    return items


def _further_on(items: list[MissionItem], first: int) -> list[MissionItem]:
    """``items[0]`` (the DO_CHANGE_SPEED), then ``items[first:]`` renumbered from 1: the same line
    further on, so that while the lockstep flight runs on as the ground station acts on
    wall time, the new mission's item 1 is still ahead and joined along a straight line."""
    return [items[0]] + [dataclasses.replace(it, seq=k) for k, it in enumerate(items[first:], start=1)]


def _current(gcs: GroundStation, cond, timeout: float = 15.0):
    m = gcs.recv("MISSION_CURRENT", timeout, cond=cond)
    assert m is not None, gcs.statustexts[-4:]
    return m


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    d = tmp_path_factory.mktemp("inflight")
    launch = path_items(get_path("ascending-turn"), HOME, 4)
    write_waypoints(d / "launch.waypoints", Mission(HOME, launch))
    rig = Rig(("--controller", "csfl", "--log", str(d / "flight.mcap"), "--tlog", str(d / "gcs.tlog")),
              ("--mission", str(d / "launch.waypoints"), "--no-noise"))
    gcs = GroundStation(rig.gcs_url)
    seen: dict = {"rig": rig, "dir": d}
    try:
        gcs.wait_heartbeat(15.0)
        seen["params"] = gcs.params()
        n = len(gcs.statustexts)
        seen["bad_gain"] = gcs.set_param("CTRL_T_P", -1.0)  # refused: the old value comes back
        seen["gain"] = gcs.set_param("CTRL_T_P", 1.5)
        gcs.drain(0.1)
        seen["gain_texts"] = gcs.statustexts[n:]
        assert gcs.upload(launch) == 0
        for _ in range(75):  # arming needs the plant's first states
            if gcs.arm() == 0:
                break
            gcs.drain(0.2)
        seen["armed_gain"] = gcs.set_param("CTRL_T_P", 2.0)  # refused while armed
        assert gcs.command(ml.MAV_CMD_NAV_TAKEOFF) == ml.MAV_RESULT_ACCEPTED
        assert gcs.wait_text("into a loiter", 3.0)
        seen["loiter_state"] = _current(gcs, lambda m: m.total == 4).mission_state
        gcs.drain(0.3)
        # 1. upload + start while loitering; B is long so that it is still flown when C replaces it
        # (the lockstep runs about 6 times faster than the ground station's wall clock: a stall of
        # 0.5 s wall once let B end first, and C, built ahead of a state long gone, was refused)
        b = _ahead(gcs, B_ITEMS)
        assert gcs.upload(b) == 0, gcs.statustexts[-3:]
        assert gcs.start_mission() == ml.MAV_RESULT_ACCEPTED
        seen["start"] = _current(gcs, lambda m: m.mission_state == ACTIVE)
        assert gcs.recv("MISSION_ITEM_REACHED", 10.0, cond=lambda m: m.seq == 2) is not None
        # 2. pause, then resume
        assert gcs.command(ml.MAV_CMD_DO_PAUSE_CONTINUE, 0) == ml.MAV_RESULT_ACCEPTED
        seen["paused"] = _current(gcs, lambda m: m.mission_state == PAUSED)
        hb = gcs.recv("HEARTBEAT", 3.0, cond=lambda m: m.get_srcComponent() == 1 and m.custom_mode == 12)
        seen["paused_mode"] = hb.custom_mode
        gcs.drain(0.2)
        assert gcs.command(ml.MAV_CMD_DO_PAUSE_CONTINUE, 1) == ml.MAV_RESULT_ACCEPTED
        seen["resumed"] = _current(gcs, lambda m: m.mission_state == ACTIVE)
        assert gcs.recv("MISSION_ITEM_REACHED", 10.0, cond=lambda m: m.seq == seen["paused"].seq)
        seen["reached_b"] = list(gcs.reached)
        # 3. pause and resume again with modes: ArduPlane LOITER (MAVProxy), PX4 Mission (MAVSDK)
        assert gcs.command(ml.MAV_CMD_DO_SET_MODE, 1, 12) == ml.MAV_RESULT_ACCEPTED
        seen["paused2"] = _current(gcs, lambda m: m.mission_state == PAUSED)
        gcs.drain(0.2)
        n_paused = len(gcs.reached)
        assert gcs.command(ml.MAV_CMD_DO_SET_MODE, 129, 4, 4) == ml.MAV_RESULT_ACCEPTED
        seen["resumed2"] = _current(gcs, lambda m: m.mission_state == ACTIVE)
        # C's join starts on B's straight line, two items past the resumed one, not in the turn out
        # of the loiter: from there, about one run in ten (CI, and beside two busy processes) needed
        # a propeller beyond its 40 N (T1 = 42 N) and C was refused. The resumed item itself is no
        # handshake: the loiter may pass close to it, and it was reached 0.26 s of flight after the
        # resume, still in the turn (T1 = 46 N on C's first leg, beside two busy processes).
        past = seen["resumed2"].seq + 2
        if not any(s >= past for s in gcs.reached[n_paused:]):
            assert gcs.recv("MISSION_ITEM_REACHED", 15.0, cond=lambda m: m.seq >= past) is not None, \
                gcs.statustexts[-3:]
        # 4. a new upload in flight replaces the mission, flown from its item 0
        c = _further_on(b, B_ITEMS - 5)  # B's last 6 waypoints, at B's speed
        n_texts, n_reached = len(gcs.statustexts), len(gcs.reached)
        # An open question (docs/ground-stations.md): beside two busy processes C was refused as
        # infeasible in 2 of 11 runs even from B's line (C's first leg needing T1 = 47.55 N). A
        # refusal is the protocol's answer (MISSION_ACK error, B kept and flown on), so the test
        # checks it and sends C again after the next item, at most twice.
        seen["refused"] = 0
        while (result := gcs.upload(c)) != 0 and seen["refused"] < 2:
            assert result == ml.MAV_MISSION_INVALID, result  # refused by the check, not by the transfer
            assert gcs.wait_text(f"Previous mission kept ({B_ITEMS + 1} items)", 2.0, since=n_texts)
            assert _current(gcs, lambda m: m.total == B_ITEMS + 1).mission_state == ACTIVE  # B flown on
            seen["refused"] += 1
            assert gcs.recv("MISSION_ITEM_REACHED", 15.0) is not None, gcs.statustexts[-3:]
        assert result == 0, gcs.statustexts[-3:]
        seen["upload"] = _current(gcs, lambda m: m.mission_state == ACTIVE and m.total == 7)
        reached = []
        while True:
            m = gcs.recv(("MISSION_ITEM_REACHED", "MISSION_CURRENT"), 20.0)
            assert m is not None, gcs.statustexts[-4:]
            if m.get_type() == "MISSION_ITEM_REACHED":
                reached.append(m.seq)
            elif m.mission_state == COMPLETE:
                seen["complete"] = m
                break
        seen["reached_c"] = reached
        seen["reached_all"] = list(gcs.reached)
        seen["n_reached"] = n_reached
        seen["texts"] = gcs.statustexts[n_texts:]
        gcs.drain(0.3)  # a little of the terminal loiter
    finally:
        gcs.close()
        rig.stop()
    seen["stats"] = rig.stats()
    seen["log"] = read_log(d / "flight.mcap", ("/input", "/tracking_error", "/reference"))
    return seen


def test_mission_current_through_the_switches(flight):
    assert flight["loiter_state"] == NOT_STARTED  # loitering after the takeoff, nothing started
    assert flight["start"].seq in (0, 1) and flight["start"].total == B_ITEMS + 1  # item 0: the speed
    paused = flight["paused"]
    assert paused.seq >= 3 and flight["paused_mode"] == 12  # ArduPlane LOITER in the heartbeat
    assert flight["resumed"].seq == paused.seq  # resumed where it paused
    # Resumed where it paused; the ground station acts on wall time while the lockstep flight runs
    # faster, so an item may be reached at the instant of the mode change: one item later at most.
    assert flight["paused2"].seq > paused.seq
    assert flight["paused2"].seq <= flight["resumed2"].seq <= flight["paused2"].seq + 1
    b = flight["reached_all"][:flight["n_reached"]]  # mission B, through two pauses
    assert b == sorted(set(b)) and b[:paused.seq] == list(range(paused.seq))  # each item once, in order
    assert flight["upload"].seq in (0, 1)  # the new mission starts at its item 0
    assert flight["reached_c"][-6:] == [1, 2, 3, 4, 5, 6] and flight["reached_c"][0] in (0, 1)
    assert flight["complete"].seq == 6
    assert any("New mission flown from item 0" in t for t in flight["texts"])
    kinds = [s["why"] for s in flight["stats"]["switches"]]
    assert kinds == ["start", "pause", "resume", "pause", "resume", "upload"]


def _jumps(t: np.ndarray, u: np.ndarray, switch_t: list[float], window: int = 25):
    """(|u(t_s) - u(t_s - dt)|, the largest such change on the other steps within ``window``)."""
    du = np.abs(np.diff(u, axis=0))  # du[i] = |u(t[i+1]) - u(t[i])|
    out = []
    for ts in switch_t:
        i = int(np.searchsorted(t, ts - 1e-9)) - 1  # the step into the switch
        assert abs(t[i + 1] - ts) < 1e-6  # the switch time is a control step
        near = np.delete(du[max(0, i - window): i + window + 1], min(i, window), axis=0)
        out.append((ts, du[i], near.max(axis=0)))
    return out


def test_inputs_continuous_and_tracking_bounded(flight):
    log = flight["log"]
    t = table(log["/input"], ("t",))[:, 0]
    assert len(t) > 2000 and np.allclose(np.diff(t), 0.004)  # every control step logged
    switch_t = [s["t"] for s in flight["stats"]["switches"]]
    # A floor of 0.05 % of each actuator's range (ux5: 0.04 N, 0.6 mrad): in the loiter the input
    # alternates by about 0.01 N from step to step, and a switch that shifts that alternation's
    # phase (the second resume in a fresh-clone run of 2026-12-18: 0.0234 N against a largest
    # nearby change of 0.0093 N) is no jump; a restart from the wrong state moves it by 0.1-1 N.
    af = load_airframe()
    span = np.array([af.thrust_max - af.thrust_min] * 2 + [af.deflection_max - af.deflection_min] * 2)
    floor = 5e-4 * span  # N, N, rad, rad
    # The commanded input: no jump beyond the normal step-to-step change around the switch.
    u = table(log["/input"], ("T1", "T2", "delta1", "delta2"))
    for ts, jump, normal in _jumps(t, u, switch_t):
        assert np.all(jump <= 2.0 * normal + floor), (ts, jump, normal)
    # The reference's feed-forward Upsilon[sigma_d]: continuous (to the 4th derivative) at the switch.
    ff = table(log["/reference"], ("T1_ff", "T2_ff", "delta1_ff", "delta2_ff"))
    for ts, jump, normal in _jumps(t, ff, switch_t):
        assert np.all(jump <= 2.0 * normal + floor), (ts, jump, normal)
    e = table(log["/tracking_error"], ("position", "attitude"))
    # csfl, no noise: measured 7 mm and 0.02 deg when run alone. The switch instants depend on the
    # wall-clock timing of the ground station's commands; under machine load one run in about ten
    # switched where the join is harder and peaked at 0.60 m and 0.055 rad (3.2 deg) before settling
    # (an open question, see the issue note). The bound says "bounded, no divergence".
    assert e[:, 0].max() < 2.0 and e[:, 1].max() < 0.2, (e[:, 0].max(), e[:, 1].max())  # m, rad


def test_gains_are_parameters(flight):
    p = flight["params"]
    assert {"CTRL_T_P", "CTRL_T_Q", "DFL_Q_XY", "DFL_Q_Z", "DFL_R", "DFL_T_PSI", "RIM_ALPHA"} <= set(p)
    assert (p["CTRL_T_P"], p["DFL_Q_Z"], p["RIM_ALPHA"]) == (1.0, 1e6, 100.0)  # the paper's tuning
    assert flight["bad_gain"] == 1.0 and any("must be a positive number" in t or "outside" in t
                                             for t in flight["gain_texts"])
    assert flight["gain"] == 1.5 and flight["armed_gain"] == 1.5  # set while disarmed; refused armed
    assert flight["stats"]["controller_params"] == {"t_p": 1.5, "t_q": pytest.approx(0.1)}


def test_tlog_reads_back_with_pymavlink(flight):
    tlog = flight["dir"] / "gcs.tlog"
    conn = mavutil.mavlink_connection(str(tlog), dialect="common")
    kinds: dict[str, int] = {}
    stamps = []
    while True:
        m = conn.recv_match()
        if m is None:
            break
        kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
        stamps.append(m._timestamp)
    # both directions: the autopilot's stream and what the ground station sent
    assert kinds["HEARTBEAT"] >= 2 and kinds["MISSION_ITEM_INT"] >= 4 + 7 + 7
    assert kinds["MISSION_REQUEST_INT"] >= 4 + 7 + 7 and kinds["COMMAND_ACK"] >= 4
    assert kinds["MISSION_ITEM_REACHED"] >= 10 and "BAD_DATA" not in kinds
    assert np.all(np.diff(stamps) >= 0) and stamps[-1] - stamps[0] < 120
    dump = Path(sys.executable).with_name("mavlogdump.py")
    r = subprocess.run([sys.executable, str(dump), "--types", "MISSION_ITEM_REACHED", str(tlog)],
                       capture_output=True, text=True, timeout=60, env=dict(os.environ, MAVLINK20="1"))
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("MISSION_ITEM_REACHED") == kinds["MISSION_ITEM_REACHED"]
