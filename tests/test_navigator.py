"""mavlink_bridge/navigator.py without sockets: the flight state machine driven directly.

A fake port records what the navigator says (status texts, MISSION_CURRENT fields, items reached,
decoder rebranches); the "plant" is the reference's own flat state, fed at the control period.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as ml

from tailsitter_sitl.controller.flat import flat_state
from tailsitter_sitl.mavlink_bridge.heartbeat import MODE_HOLD, MODE_MISSION
from tailsitter_sitl.mavlink_bridge.navigator import Navigator
from tailsitter_sitl.mavlink_bridge.parameter import ParameterService
from tailsitter_sitl.mavlink_bridge.params import param_table
from tailsitter_sitl.missions.flight import BLOCK, LOITER, MISSION
from tailsitter_sitl.missions.items import MissionItem
from tailsitter_sitl.missions.missionfile import path_items
from tailsitter_sitl.missions.paths import get_path
from tailsitter_sitl.missions.reference import build_reference, enu_to_latlon_e7
from tailsitter_sitl.vehicle.airframe import load_airframe
from tailsitter_sitl.vehicle.frames import unwrap_angle
from tailsitter_sitl.vehicle.geodesy import Home

HOME = Home()
RATE = 250.0
PERIOD_US = 4000
AF = load_airframe()


class Port:
    """Everything the navigator sends out, in order."""

    def __init__(self) -> None:
        self.events: list[tuple] = []
        self.rebranched: list[float] = []

    def statustext(self, severity: int, text: str) -> None:
        self.events.append(("text", severity, text))

    def mission_current(self, seq: int, total: int, state: int, mode: int) -> None:
        self.events.append(("current", seq, total, state, mode))

    def item_reached(self, seq: int) -> None:
        self.events.append(("reached", seq))

    def rebranch(self, target_psi: float) -> float:
        self.rebranched.append(target_psi)
        return unwrap_angle(self.psi, target_psi)

    def texts(self) -> list[str]:
        return [e[2] for e in self.events if e[0] == "text"]

    def reached(self) -> list[int]:
        return [e[1] for e in self.events if e[0] == "reached"]

    def states(self) -> list[int]:
        return [e[3] for e in self.events if e[0] == "current"]

    def clear(self) -> None:
        self.events.clear()


class Log:
    def __init__(self) -> None:
        self.steps: list[tuple[float, np.ndarray]] = []
        self.paths: list[str] = []
        self.path_points: list[np.ndarray] = []

    def step(self, t, xi, u, xi_d, u_ff, internals) -> None:
        self.steps.append((t, np.array(xi)))

    def event(self, t, message, level=2, name="tailsitter") -> None:
        pass

    def reference_path(self, t, points, entity_id="reference") -> None:
        self.paths.append(entity_id)
        self.path_points.append(np.array(points))

    def close(self) -> None:
        pass


@dataclass
class Store:
    items: tuple[MissionItem, ...] = ()
    current: int = 0


class Rig:
    """A navigator, its port, its mission store and a plant that follows the reference exactly."""

    def __init__(self, controller: str = "open-loop", items: list[MissionItem] | None = None) -> None:
        self.port = Port()
        self.store = Store(tuple(items or ()))
        self.params = ParameterService(None, param_table(AF, RATE, controller))
        self.log = Log()
        self.nav = Navigator(AF, RATE, HOME, self.store, self.params, self.port, self.log)
        self.usec = 1_000_000  # the plant has been on the launcher for a second
        self.ref = build_reference(self.store.items, HOME, AF) if items else None
        self.psi_offset = 0.0  # what the decoder's branch adds to the measured heading
        self.offset = np.zeros(3)  # a plant that flies this far off the reference (m, world frame)

    def state(self) -> np.ndarray:
        f = self.nav.flight
        if f is None:  # on the launcher: the start of the planned reference
            xi = flat_state(self.ref.sigma(0.0), AF)
        else:
            xi = flat_state(f.reference.sigma(f.t + self.nav.dt), AF)
        xi[3] += self.psi_offset
        xi[0:3] += self.offset
        self.port.psi = float(xi[3])
        return xi

    def step(self, n: int = 1, every: int = 1) -> np.ndarray | None:
        """``n`` states ``every`` control periods apart; the last input."""
        u = None
        for _ in range(n):
            self.usec += every * PERIOD_US
            u = self.nav.control(self.usec, self.state())
        return u

    def fly_until(self, t: float, every: int = 25) -> None:
        while self.nav.flight.t < t:
            self.step(every=every)

    def release(self) -> None:
        self.nav.set_armed(True)
        assert self.nav.set_mode(MODE_MISSION)
        assert self.step() is not None


def _items(n: int = 4) -> list[MissionItem]:
    return path_items(get_path("ascending-turn"), HOME, n)


def _ahead(nav: Navigator, n: int = 6, first_s: float = 2.5) -> tuple[MissionItem, ...]:
    """A DO_CHANGE_SPEED to the current speed and ``n`` waypoints straight ahead of the reference,
    one per second of flight (as tests/test_gcs_inflight.py uploads in flight)."""
    s = nav.setpoint()
    p, v = np.asarray(s.p[0]), np.array([s.p[1][0], s.p[1][1], 0.0])
    speed = float(np.linalg.norm(v))
    items = [MissionItem(seq=0, frame=ml.MAV_FRAME_MISSION, command=ml.MAV_CMD_DO_CHANGE_SPEED, param1=1.0,
                         param2=speed, param3=-1.0)]
    for k in range(1, n + 1):
        lat, lon, z = enu_to_latlon_e7(p + v * (first_s + (k - 1)), HOME)
        items.append(MissionItem(seq=k, frame=ml.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                 command=ml.MAV_CMD_NAV_WAYPOINT, param4=math.nan, x=lat, y=lon, z=z))
    return tuple(items)


@pytest.fixture(scope="module")
def flown():
    """One whole mission flown from the release to its end (shared: building it takes a while)."""
    rig = Rig(items=_items())
    rig.release()
    rig.fly_until(rig.nav.flight.duration + 0.5)
    return rig


def test_launcher_until_armed_and_mission_mode():
    rig = Rig(items=_items())
    assert rig.step() is None and rig.nav.flight is None  # disarmed: actuators off
    rig.nav.set_armed(True)
    assert rig.step() is None and rig.nav.flight is None  # armed in Hold: still on the launcher
    assert "Armed: on the launcher until Mission starts" in rig.port.texts()
    assert not rig.nav.live
    rig.port.clear()
    assert rig.nav.set_mode(MODE_MISSION)
    assert rig.nav.live
    release_usec = rig.usec + PERIOD_US
    u = rig.step()
    assert u is not None and u.shape == (4,) and np.all(np.isfinite(u))
    f = rig.nav.flight
    assert f is not None and f.release_usec == release_usec and f.t == 0.0 and f.phase == MISSION
    texts = rig.port.texts()
    assert texts[0] == "Mode Mission"
    assert texts[1].startswith("Released from the launcher: open-loop, ")
    assert rig.port.events[-3:] == [  # item 0 is the start point: reached at the release
        ("current", 0, 4, ml.MISSION_STATE_ACTIVE, 1), ("reached", 0),
        ("current", 1, 4, ml.MISSION_STATE_ACTIVE, 1)]
    rig.step(3)
    assert rig.nav.flight.t == pytest.approx(3 / RATE)  # t counts from the release
    assert rig.log.paths == ["reference"]


def test_pause_loiters_and_resume_rejoins():
    rig = Rig(items=_items())
    rig.release()
    rig.fly_until(2.0)
    rig.port.clear()
    assert rig.nav.set_mode(MODE_HOLD)
    f = rig.nav.flight
    assert f.phase == LOITER and rig.nav.mode == MODE_HOLD
    assert f.switches[-1]["why"] == "pause"
    assert f.switches[-1]["t"] == pytest.approx(f.t + 1 / RATE)  # from the next step on
    texts = rig.port.texts()
    assert texts[0].startswith("Paused at item ") and texts[-1] == "Mode Hold"
    assert rig.nav.mission_progress()[2] == ml.MISSION_STATE_PAUSED
    assert ml.MISSION_STATE_PAUSED in rig.port.states()
    rig.step(50)
    assert rig.nav.flight.phase == LOITER  # keeps loitering
    rig.port.clear()
    assert rig.nav.set_mode(MODE_MISSION)
    f = rig.nav.flight
    if f.phase == LOITER:  # the join was deferred: it is retried while the loiter goes on
        assert "loitering until item" in rig.port.texts()[0]
        for _ in range(4000):
            rig.step()
            if f.phase == MISSION:
                break
    assert f.phase == MISSION and f.switches[-1]["why"] == "resume"
    assert any(t.startswith("Mission resume at item ") for t in rig.port.texts())
    assert rig.nav.mission_progress()[2] == ml.MISSION_STATE_ACTIVE
    assert [s["why"] for s in f.switches] == ["pause", "resume"]


def test_mission_uploaded_in_flight_is_flown_at_once():
    rig = Rig(items=_items())
    rig.release()
    rig.fly_until(3.0)
    new = _ahead(rig.nav)
    rig.nav.check_mission(new)  # the upload's check builds it from the current reference state
    rig.port.clear()
    rig.store.items, rig.store.current = new, 0  # what MissionService._commit does
    rig.nav.mission_changed()
    f = rig.nav.flight
    assert f.phase == MISSION and f.switches[-1]["why"] == "upload"
    assert f.switches[-1]["t"] == pytest.approx(f.t + 1 / RATE)
    assert rig.port.texts() == [f"New mission flown from item 0, t = {f.switches[-1]['t']:.3f} s"]
    assert f.reach_times and f.reached == 0 and not f.complete
    assert rig.port.events[-1][:3] == ("current", 0, len(new))
    assert rig.port.events[-1][3] == ml.MISSION_STATE_ACTIVE
    assert rig.log.paths == ["reference", "reference/1"]
    rig.fly_until(f.duration + 0.2)
    assert f.complete and rig.port.reached() == [s for s, _ in f.reach_times]


def test_realtime_check_outrun_by_the_flight_is_prepared_again_further_ahead():
    """Real time: an upload's check starts the new mission at a t0 ahead of the flight by the build
    time expected; when the flight is past t0 by the time the check is accepted, ``accept_check``
    says so (False: nothing switched) and the check is prepared again from further ahead
    (``lead_scale``), and that one is flown from its t0 with the progress found with it (reach
    times and targets, as the worker finds them)."""
    rig = Rig(items=_items())
    rig.nav.realtime = True
    rig.release()
    rig.fly_until(3.0)
    new = _ahead(rig.nav, first_s=6.0)
    t_late = rig.nav.flight.t
    late = rig.nav.prepare_check(new)
    assert late.in_flight and late.t0 > rig.nav.flight.t
    rig.nav.run_check(late)  # (as the worker does)
    assert late.reach is not None and [tg.seq for tg in late.targets] == [s for s, _ in late.reach]
    rig.step(int(round((late.t0 - rig.nav.flight.t) * RATE)) + 1)  # the flight passes t0 meanwhile
    n_switches = len(rig.nav.flight.switches)
    assert rig.nav.accept_check(late) is False and len(rig.nav.flight.switches) == n_switches
    again = rig.nav.prepare_check(new, lead_scale=2.0)
    f = rig.nav.flight
    assert again.t0 - f.t >= 2 * (late.t0 - t_late) - 2 / RATE  # twice the lead (on the step grid)
    rig.nav.run_check(again)
    assert rig.nav.accept_check(again) is True
    rig.store.items, rig.store.current = new, 0  # what MissionService._commit does
    rig.nav.mission_changed()
    assert f.switches[-1]["why"] == "upload" and f.switches[-1]["t"] == again.t0
    assert f.reach_times is again.reach and f.progress.targets is again.targets


def test_mission_cleared_in_flight_loiters():
    rig = Rig(items=_items())
    rig.release()
    rig.fly_until(1.0)
    rig.store.items = ()
    rig.nav.mission_changed()
    assert rig.nav.flight.phase == LOITER and rig.nav.mode == MODE_HOLD
    assert rig.port.events[-1] == ("current", 0, 0, ml.MISSION_STATE_NO_MISSION, 0)


def test_items_reached_in_order_then_complete(flown):
    nav, port = flown.nav, flown.port
    want = sorted(flown.ref.waypoint_times, key=lambda s: (flown.ref.waypoint_times[s], s))
    assert port.reached() == want == [0, 1, 2, 3]
    assert nav.flight.complete
    events = [e for e in port.events if e[0] == "reached" or (e[0] == "text" and "complete" in e[2])]
    assert events[-1][0] == "text" and events[-1][2].startswith("Mission complete at t = ")
    assert port.events[-1] == ("current", 3, 4, ml.MISSION_STATE_COMPLETE, 1)
    # each MISSION_ITEM_REACHED is followed by a MISSION_CURRENT naming the next item
    for i, e in enumerate(port.events):
        if e[0] == "reached" and e[1] != want[-1]:
            nxt = next(x for x in port.events[i:] if x[0] == "current")
            assert nxt[1] == want[want.index(e[1]) + 1]


def test_plant_restart_disarms():
    rig = Rig(items=_items())
    rig.release()
    rig.step(10)
    rig.port.clear()
    rig.nav.plant_restarted()
    nav = rig.nav
    assert not nav.armed and nav.flight is None and nav.mode == MODE_HOLD and not nav.live
    assert rig.port.texts() == ["Plant restarted: on the launcher, disarmed (flight ended)"]
    last = rig.port.events[-1]
    assert last[0] == "current" and last[2:] == (4, ml.MISSION_STATE_NOT_STARTED, 0)
    assert rig.step() is None  # back on the launcher


def test_refusals():
    rig = Rig()  # no mission
    nav = rig.nav
    assert nav.arm_refusal(link_alive=False, has_state=True) == "no plant state on the HIL link"
    assert nav.arm_refusal(link_alive=True, has_state=False) == "no mission to fly (upload one first)"
    assert nav.arm_refusal(link_alive=True, has_state=True, step_usec=4000.0) is None  # a takeoff: a loiter
    assert nav.takeoff(link_alive=True) == "arm first"
    assert not nav.set_mode(MODE_MISSION)
    assert rig.port.texts() == ["Mission start denied: no mission uploaded"]
    assert nav.mode == MODE_HOLD
    rig.params.params["CTRL_TYPE"].value = 2.0  # psi-dfl-nim, singular on landing (table III)
    rig.params.params["MIS_PATH"].value = 3.0  # landing
    assert nav.arm_refusal(link_alive=True, has_state=True, step_usec=4000.0).startswith(
        "psi-dfl-nim may not fly landing")
    nav.set_armed(True)
    assert nav.takeoff(link_alive=False) == "no plant state on the HIL link"


def test_takeoff_releases_into_a_loiter():
    rig = Rig(items=_items())
    rig.nav.set_armed(True)
    assert rig.nav.takeoff(link_alive=True) is None
    assert rig.step() is not None
    f = rig.nav.flight
    assert f.phase == LOITER and not f.started and math.isinf(f.duration)
    assert rig.port.texts()[-1] == "Released from the launcher into a loiter: open-loop"
    assert rig.nav.mission_progress()[2] == ml.MISSION_STATE_NOT_STARTED
    assert rig.nav.takeoff(link_alive=True) == "already in flight"


def test_release_rebranches_heading_to_the_reference():
    rig = Rig(items=_items())
    rig.psi_offset = -2 * math.pi  # the decoder started on another branch than the reference's
    rig.release()
    psi_d0 = float(rig.nav.flight.reference.sigma(0.0).psi[0])
    assert rig.port.rebranched == [psi_d0]
    t, xi = rig.log.steps[0]
    assert t == 0.0 and xi[3] == pytest.approx(psi_d0, abs=1e-9)  # the controller saw the shifted psi
    rig.psi_offset = 0.0  # the decoder now follows the stream on the shifted branch
    rig.step(3)
    assert rig.port.rebranched == [psi_d0]  # once


def test_no_rebranch_within_half_a_turn():
    rig = Rig(items=_items())
    rig.psi_offset = 0.5  # off, but within half a turn: left alone
    rig.release()
    assert rig.port.rebranched == []
    assert rig.log.steps[0][1][3] == pytest.approx(float(rig.nav.flight.reference.sigma(0.0).psi[0]) + 0.5)


@pytest.mark.parametrize("off", [0.0, 15.0])
def test_a_path_flight_completes_when_its_reference_ends_with_the_vehicle_near(off):
    """MIS_PATH (an analytic flat reference): complete at its end with the vehicle within NAV_ACC_RAD
    (10 m) of the reference's end point, and the text says so; 15 m off, no item is reached and
    the flight is not complete (15 m above: off every item by 15 m at least)."""
    rig = Rig(items=_items())
    rig.params.params["MIS_PATH"].value = 2.0  # ascending-turn
    rig.offset = np.array([0.0, 0.0, off])
    rig.release()
    assert rig.nav.flight.phase == "path"
    rig.fly_until(rig.nav.flight.duration + 0.2, every=5)
    texts = rig.port.texts()
    done = [t for t in texts if t.startswith("Mission complete")]
    if off == 0.0:
        assert rig.nav.flight.complete and rig.port.reached() == [0, 1, 2, 3]
        # (this plant is one step ahead of the reference: 0.25 m at 10 s)
        want = "Mission complete at t = 10.000 s: the path's reference ended with the vehicle 0.2"
        assert len(done) == 1 and done[0].startswith(want) and "(radius 10 m)" in done[0]
        assert rig.nav.mission_progress()[2] == ml.MISSION_STATE_COMPLETE
    else:
        assert not rig.nav.flight.complete and rig.port.reached() == [] and done == []
        late = [t for t in texts if t.startswith("Mission: item 0 not reached at t = ")]
        # item 0 is due at 2.5 s: told once, 2 s later
        assert len(late) == 1 and late[0].startswith("Mission: item 0 not reached at t = 4.5"), texts
        assert float(late[0].split("the vehicle is ")[1].split(" m")[0]) > 15.0
        assert rig.nav.mission_progress()[:3] == (0, 4, ml.MISSION_STATE_ACTIVE)


def test_a_failing_preparation_of_the_next_step_loses_no_log_or_progress():
    """finish_step prepares the next step's feed-forward (HoldCompensation.prepare) before the log;
    an error there is the next step's to raise (it computes it itself): this step is still logged."""
    rig = Rig(items=_items())
    rig.release()
    rig.step(3)
    f = rig.nav.flight

    def refuse(t: float) -> None:
        raise ValueError("sigma_d out of its domain")

    f.controller.prepare = refuse
    n = len(rig.log.steps)
    u = rig.step(2)
    assert u is not None and np.all(np.isfinite(u))
    assert len(rig.log.steps) == n + 2 and rig.log.steps[-1][0] == pytest.approx(f.t)


def test_each_step_evaluates_the_reference_once():
    """The next step's sigma_d (for the law) and the one after (for the hold's feed-forward) are
    computed off the critical path, and never twice: the reference's memo keeps the last four
    (it was cleared whole when full, and the law's and the feed-forward's sigma_d were computed
    again: 416 evaluations in 200 steps). The feed-forward's time was t + dt, the law's k dt: the
    same float in 184 of these 200 steps (in a third of the steps at other times), so a step
    evaluated sigma_d once, sometimes twice; it is now (k + 1) dt: once, always, and BLOCK steps of
    the grid at a time (``FlightReference``: the reference's ``sigma_many``)."""
    rig = Rig(controller="psi-dfl-rim", items=_items())
    rig.release()
    rig.step(5)
    seg = rig.nav.flight.reference.current.ref
    calls: list[float] = []
    original, original_many, control = type(seg).sigma, type(seg).sigma_many, rig.nav.control
    inside = [False]  # (the rig's plant asks the reference for its states too: not counted)

    def counted(self, t):
        if inside[0]:
            calls.append(t)
        return original(self, t)

    def counted_many(self, ts):
        if inside[0]:
            calls.extend(float(t) for t in ts)
        return original_many(self, ts)

    def navigating(*args):
        inside[0] = True
        try:
            return control(*args)
        finally:
            inside[0] = False

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(type(seg), "sigma", counted)
        mp.setattr(type(seg), "sigma_many", counted_many)
        mp.setattr(rig.nav, "control", navigating)
        n = 200
        rig.step(n)
    assert len(set(calls)) == len(calls)  # no time evaluated twice
    # one new time a step, the next step's feed-forward's, in blocks of BLOCK steps on the grid
    assert n - BLOCK <= len(calls) <= n + BLOCK, len(calls)
    assert all(round(t * RATE) * (1.0 / RATE) == t for t in calls)  # k dt, as the navigator stamps


def test_the_release_step_designs_no_gains_and_says_the_release_after_its_answer():
    """The step that releases the vehicle must answer within a control period. Its law's gains
    (two DAREs: 2.5 ms warm, 10.8 ms in a controller's first flight) were designed inside it, and
    its path sampled and its STATUSTEXT sent before the answer: 13-17 ms, 3 held inputs in real time
    at 250 Hz. The gains are now designed with the parameters (``Navigator.params_changed``,
    memoised: ``DFLGains.paper``), and the release is said by ``finish_step``, after the answer,
    its path after the next step's."""
    import tailsitter_sitl.controller.gains as gains

    gains._paper.cache_clear()  # (designed by the tests before: the navigator must design them itself)
    rig = Rig(controller="psi-dfl-rim", items=_items())
    rig.nav.set_armed(True)
    assert rig.nav.set_mode(MODE_MISSION)
    rig.port.clear()
    designed: list[float] = []
    original = gains.chain_lqr

    def counted(q, r, dt, order=4):
        designed.append(q)
        return original(q, r, dt, order)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(gains, "chain_lqr", counted)
        rig.usec += PERIOD_US
        u = rig.nav.compute(rig.usec, rig.state())  # what the HIL service sends at once
        assert u is not None and rig.nav.flight is not None and rig.nav.flight.t == 0.0
        assert designed == []  # designed before the release, not in its step
        assert rig.port.events == [] and rig.log.paths == []  # nothing said before the answer
        rig.nav.finish_step()
    texts = rig.port.texts()
    assert len(texts) == 1 and texts[0].startswith("Released from the launcher: psi-dfl-rim, ")
    assert ("current", 1, 4, ml.MISSION_STATE_ACTIVE, 1) in rig.port.events
    assert rig.log.paths == []  # its path (2 ms to sample) after the next step's answer
    rig.usec += PERIOD_US
    assert rig.nav.compute(rig.usec, rig.state()) is not None and rig.log.paths == []
    rig.nav.finish_step()
    assert rig.log.paths == ["reference"]
    # a tunable set from the ground designs its gains when it is set, not at the next release
    n = len(designed)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(gains, "chain_lqr", counted)
        gains._paper.cache_clear()
        rig.nav.params_changed()
        assert len(designed) == n + 2  # x/y and z chains, designed now
        rig.nav.params_changed()
        assert len(designed) == n + 2  # and once


def test_with_a_check_worker_the_takeoff_loiter_is_built_there():
    """With the check worker (a real forked process), the arming hands the takeoff's loiter to it
    (``LoiterBuild``): this process never runs ``loiter_from`` (10 ms of the loop at the arming, two
    held inputs in real time); a takeoff before it is back waits on the launcher, then flies the
    worker's loiter, the same floats as one built here."""
    import time

    from tailsitter_sitl.mavlink_bridge import navigator as nav_mod
    from tailsitter_sitl.mavlink_bridge.check_worker import CheckWorker
    from tailsitter_sitl.missions.flight import loiter_from

    rig = Rig(controller="csfl", items=_items())
    rig.step()  # on the launcher: the state is known
    here: list[str] = []
    real, real_points = nav_mod.loiter_from, nav_mod._path_points

    def counted(*a, **k):
        here.append("loiter_from")  # (in the worker's memory, after its fork, for the worker's calls)
        return real(*a, **k)

    def sampled(*a, **k):
        here.append("_path_points")
        return real_points(*a, **k)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(nav_mod, "loiter_from", counted)
        mp.setattr(nav_mod, "_path_points", sampled)
        worker = CheckWorker(rig.nav.run_check)
        try:
            rig.nav.submit_build = worker.submit
            rig.nav.set_armed(True)
            job = rig.nav._loiter_build
            assert job is not None and rig.nav._loiter_cache is None
            rig.nav.prepare_release()  # a tick meanwhile: the same launch state, not submitted again
            assert rig.nav._loiter_build is job and len(worker.pending) == 1
            # a takeoff at once: it waits on the launcher for the worker (no build in its step)
            assert rig.nav.takeoff(link_alive=True) is None
            assert rig.step(3) is None and rig.nav.flight is None
            until = time.monotonic() + 60.0
            while not job.done and time.monotonic() < until:
                worker.poll()
                time.sleep(0.005)
            assert job.done and job.error is None, job.error
            assert rig.step() is not None  # released the step after it came back
            rig.step(2)  # its /paths line is logged a step after the release
        finally:
            worker.close()
    assert here == []  # never built, nor its /paths line sampled (3.5 ms of a real-time loop), here
    assert rig.log.paths == ["reference"]
    f = rig.nav.flight
    assert f.phase == LOITER and f.reference.current.ref is job.ref
    fresh = loiter_from(rig.nav._launch_jet(rig.nav.last_xi), 0.0, AF)
    for t in (0.0, 1.3, 7.9):
        a, b = job.ref.sigma(t), fresh.sigma(t)
        assert np.array_equal(a.p, b.p) and np.array_equal(a.psi, b.psi)
    turn = fresh.t_entry + nav_mod._loiter_turn(fresh)  # the line drawn: one turn, as sampled here
    assert np.array_equal(rig.log.path_points[0], real_points(fresh, 0.0, turn))


def test_a_takeoff_flies_the_loiter_built_on_the_launcher():
    """Armed in Hold, the mission service's tick builds the loiter a takeoff would fly
    (``Navigator.prepare_release``: 4.5 ms that were spent in the step that releases the vehicle);
    the release then flies that very object, the same floats as one built in its step."""
    from tailsitter_sitl.missions.flight import loiter_from

    rig = Rig(controller="csfl", items=_items())
    rig.step()  # on the launcher: the state is known
    rig.nav.set_armed(True)  # builds it (a takeoff may follow before any tick)
    built = rig.nav._loiter_cache[1]
    rig.nav.prepare_release()  # from the tick: the same launch state, kept
    assert rig.nav._loiter_cache[1] is built
    assert rig.nav.takeoff(link_alive=True) is None
    assert rig.step() is not None
    f = rig.nav.flight
    assert f.phase == LOITER and f.reference.current.ref is built
    fresh = loiter_from(rig.nav._launch_jet(rig.nav.last_xi), 0.0, AF)
    for t in (0.0, 1.3, 7.9):
        a, b = built.sigma(t), fresh.sigma(t)
        assert np.array_equal(a.p, b.p) and np.array_equal(a.psi, b.psi)
    # another launch state (a plant restarted elsewhere): not the kept loiter
    other = rig.nav.last_xi.copy()
    other[0] += 50.0
    assert rig.nav._launch_loiter(other) is not built
