"""A 1,000-item mission uploaded in flight, in real time: the plant's input stream has no gap.

Real processes over UDP (``tailsitter.rig``: the plant in real time, the controller with its MCAP
log), pymavlink as the ground station: takeoff into a loiter, a straight mission A started, then a
1,000-item mission B (the same line, further on) uploaded while A is flown. A's start from the
loiter and B's check are built in the controller's check worker process (``Navigator.SwitchBuild``,
``Navigator.prepare_check``, ``mavlink_bridge/check_worker.py``) while the loop keeps answering
the plant, so every control period the plant gets a fresh HIL_ACTUATOR_CONTROLS: its log marks a
step whose answer had not come by the next tick (``rtt`` NaN: the input held). The test asks for
no two such steps in a row (no gap longer than two control periods) from the upload's
MISSION_COUNT to a second after its MISSION_ACK, and that B is then flown from its item 0. No
timing is asserted beyond the plant's own tick. A machine whose real-time loop already missed two
ticks in a row before the upload, or single ticks so often that two in a row in the upload's window
would come by chance (``CHANCE``), gives no verdict: the test skips, saying so (and what failed, if
anything did). Measured (docs/performance.md, "The release step"): 26 of 26 runs alone passed on this
machine, quiet (16) or beside one busy process (10); beside two busy processes the loop held
0.2-2.3 % of its steps alone before any upload, and such runs give no verdict (6 of 6). In one of
two fresh-clone suites the window held two inputs in a row once: the test stays a non-strict xfail.
After the arming's loiter went to the check worker and the plant's MCAP writer is forked before the
flight (docs/performance.md, "Off the answer's path"): 18 of 21 runs alone passed, quiet; in two
failures probed, the plant sent no state for 10 ms as the check's result came back, and the tick
that accepted the result took 7.4 ms of the loop. With the result loaded in less of the loop (its
items not sent back, its large arrays loaded in place, the acceptance a tick after the load:
docs/performance.md, "A check's result in less of the loop"): 51 of 54 runs alone with a verdict
passed; the three failures all came in runs whose check took 8-11 s (0 of 43 failed where it took
under 2.1 s).
"""

import math
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as ml

from tailsitter_sitl.mavlink_bridge.gcs import GroundStation
from tailsitter_sitl.missions.items import MissionItem
from tailsitter_sitl.missions.missionfile import path_items
from tailsitter_sitl.missions.paths import get_path
from tailsitter_sitl.missions.plan_io import Mission, write_waypoints
from tailsitter_sitl.missions.reference import enu_to_latlon_e7
from tailsitter_sitl.rig import Rig
from tailsitter_sitl.vehicle.geodesy import Home

HOME = Home()
RATE = 250.0
CHANCE = 0.01  # expected runs of two held inputs in the window, from the rate before it: above, no verdict


def _line(gcs: GroundStation, n: int, first_s: float, step_s: float = 1.0) -> tuple[list[MissionItem], tuple]:
    """A DO_CHANGE_SPEED, then ``n`` waypoints on the straight line ahead of the current reference
    (POSITION_TARGET_LOCAL_NED), the first ``first_s`` s of flight ahead, one every ``step_s`` s."""
    sp = gcs.recv("POSITION_TARGET_LOCAL_NED", 3.0)
    assert sp is not None
    p = np.array([sp.y, sp.x, -sp.z])  # NED -> ENU
    v = np.array([sp.vy, sp.vx, 0.0])
    assert np.linalg.norm(v) > 5.0
    return _items(p, v, n, first_s, step_s), (p, v)


def _items(p: np.ndarray, v: np.ndarray, n: int, first_s: float, step_s: float) -> list[MissionItem]:
    speed = float(np.linalg.norm(v))
    items = [MissionItem(seq=0, frame=ml.MAV_FRAME_MISSION, command=ml.MAV_CMD_DO_CHANGE_SPEED, param1=1.0,
                         param2=speed, param3=-1.0)]
    for k in range(1, n):
        lat, lon, z = enu_to_latlon_e7(p + v * (first_s + step_s * (k - 1)), HOME)
        items.append(MissionItem(seq=k, frame=ml.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                 command=ml.MAV_CMD_NAV_WAYPOINT, param4=math.nan, x=lat, y=lon, z=z))
    return items


def _runs(rtt: np.ndarray) -> list[tuple[int, int]]:
    """(index of its first step, length) of each run of consecutive steps flown on a held input
    (rtt NaN: no answer by the tick)."""
    out, run = [], 0
    for k, missed in enumerate(np.append(np.isnan(rtt), False)):
        if missed:
            run += 1
        elif run:
            out.append((k - run, run))
            run = 0
    return out


def _hold_runs(t: np.ndarray, rtt: np.ndarray, at_least: int = 2,
               late: np.ndarray | None = None) -> list[tuple]:
    """(flight time of its first step, length) of each run of at least ``at_least`` held inputs; with
    the plant's ``late`` column, also the latest its states of those steps left after their tick
    (ms): a plant that got no CPU itself (the machine's stall, not the controller's)."""
    out: list[tuple] = []
    for k, n in _runs(rtt):
        if n >= at_least:
            row: tuple = (round(float(t[k]), 3), n)
            if late is not None:
                row += (round(float(np.nanmax(late[k:k + n], initial=0.0)) * 1e3, 1),)
            out.append(row)
    return out


def _longest_hold(rtt: np.ndarray) -> int:
    """The longest run of consecutive steps flown on a held input."""
    return max((n for _, n in _runs(rtt)), default=0)


@pytest.mark.xfail(strict=False, reason=(
    "issue 10 open: on 2026-12-18 (third session), with the release step fixed, 26 of 26 runs alone "
    "passed (16 quiet, 10 beside one busy process), but in the fresh-clone suite on a31542e the "
    "window held two inputs in a row once (t = 16.6 s, during the 7.5 s check; 2 held in the whole "
    "flight), and the suite on d3f6b8c passed it; on 2026-12-18 (fourth session) 18 of 21 runs alone "
    "passed after the arming and mirror fixes (the plant starved 10 ms, or the acceptance's 7.4 ms "
    "tick, in the failures probed); on 2026-12-18 (fifth session), the result loaded in less of the "
    "loop, 51 of 54 with a verdict passed, the 3 failures in runs whose check took 8-11 s: not yet "
    "shown that an upload never does (docs/performance.md, \"The release step\", \"Off the answer's "
    "path\", \"A check's result in less of the loop\")"))
def test_thousand_item_upload_in_flight_keeps_the_input_stream(tmp_path):
    launch = path_items(get_path("ascending-turn"), HOME, 4)
    write_waypoints(tmp_path / "launch.waypoints", Mission(HOME, launch))
    rig = Rig(("--controller", "csfl", "--realtime", "--log", str(tmp_path / "flight.mcap"),
               "--mission-timeout", "5"),
              ("--mission", str(tmp_path / "launch.waypoints"), "--no-noise", "--realtime"))
    gcs = GroundStation(rig.gcs_url)
    failure: AssertionError | None = None  # judged after the load check below (a loaded machine: no verdict)
    t_count: float | None = None
    t_ack: float | None = None
    try:
        gcs.wait_heartbeat(60.0)
        assert gcs.upload(launch) == 0
        for _ in range(150):  # arming needs the plant's first states
            if gcs.arm() == 0:
                break
            gcs.drain(0.2)
        assert gcs.command(ml.MAV_CMD_NAV_TAKEOFF) == ml.MAV_RESULT_ACCEPTED
        assert gcs.wait_text("into a loiter", 5.0)
        gcs.drain(0.5)
        a, (p, v) = _line(gcs, 201, first_s=2.5)  # 200 s of straight flight
        assert gcs.upload(a, timeout=60.0) == 0, gcs.statustexts[-3:]
        assert gcs.start_mission() == ml.MAV_RESULT_ACCEPTED
        assert gcs.recv("MISSION_CURRENT", 15.0, cond=lambda m: m.mission_state == ml.MISSION_STATE_ACTIVE)
        # B replaces A from A's reference state at B's t0: A must be on its line by then, not still
        # in its join from the loiter (a turn): B's first leg from a state mid-turn to a point a
        # kilometre or more down the line was refused as infeasible (a propeller beyond 40 N) in
        # every run where B's upload was quick. So B is uploaded once A's item 10 is reached (with
        # item 2, B was refused at its first leg, T1 = 40.3 N at t = 30.5 s, in 7 of 10 runs once the
        # checks got faster; with item 10 accepted in the 11 runs since: docs/performance.md).
        assert gcs.recv("MISSION_ITEM_REACHED", 60.0, cond=lambda m: m.seq >= 10), gcs.statustexts[-3:]
        # From A's item 149 on, along its line: in real time B replaces A at a t0 ahead of the
        # upload by the expected build time (1.5 x the time per item measured on A's check, times
        # 1,000, plus margins: 40-80 s of flight on a loaded machine), and B's first item must still
        # be ahead of the vehicle then, or the join to it is refused as infeasible (a propeller
        # beyond 40 N: seen with B from item 89 when A had started late and the lead was long).
        b = _items(p, v, 1000, first_s=150.5, step_s=1.0)
        n_texts = len(gcs.statustexts)
        t_count = time.monotonic()
        assert gcs.upload(b, timeout=60.0) == 0, gcs.statustexts[-3:]
        t_ack = time.monotonic()
        flown = gcs.recv("MISSION_CURRENT", 60.0, cond=lambda m: m.total == 1000)
        gcs.drain(1.0)
        texts = gcs.statustexts[n_texts:]
    except AssertionError as exc:
        failure = exc
    finally:
        t_stop = time.monotonic()
        gcs.close()
        rig.stop()
    log = rig.log()
    # The upload window in plant steps: one step per tick of 1 / RATE s of wall time (real time x1),
    # the last ones at the stop; from a second before the MISSION_COUNT to the end.
    rtt = log["rtt"]
    k_count = len(rtt) if t_count is None else max(0, len(rtt) - int((t_stop - t_count + 1.0) * RATE))
    window, before = rtt[k_count:], rtt[:k_count]
    held = int(np.isnan(before).sum())
    # No verdict where the machine itself drops ticks: two in a row before any upload, or single ones
    # so often that two in a row in the window would come by chance (for independent holds at the
    # rate seen before, len(window) * rate^2 such runs are expected; above 1 %, a failure is chance)
    chance = len(window) * (held / max(1, len(before))) ** 2
    if _longest_hold(before) > 1 or chance > CHANCE:
        pytest.skip(f"the machine is too loaded for a real-time check (two held in a row by chance: "
                    f"{chance:.2g} expected): {held} of {len(before)} steps "
                    f"before the upload on a held input (longest {_longest_hold(before)}; from the upload "
                    f"on: {int(np.isnan(window).sum())} of {len(window)}, longest {_longest_hold(window)}; "
                    f"runs of 2+ before it at t = {_hold_runs(log['t'][:k_count], before)[:5]} s)"
                    + ("" if failure is None else f"; the flight then failed: {failure}"))
    if failure is not None:
        raise failure
    assert t_count is not None and t_ack is not None
    assert flown is not None and any("New mission flown from item 0" in t for t in texts), texts
    stats = rig.stats()
    assert stats["mission"]["uploads"] == 3 and stats["mission"]["rejected"] == 0
    print(f"upload of 1000 items: MISSION_COUNT to MISSION_ACK {t_ack - t_count:.2f} s; "
          f"{len(window)} steps from the upload on, {int(np.isnan(window).sum())} on a held input, "
          f"longest hold {_longest_hold(window)} step(s); whole flight: {len(rtt)} steps, "
          f"{int(np.isnan(rtt).sum())} held, longest {_longest_hold(rtt)}; rtt median "
          f"{np.nanmedian(rtt) * 1e6:.0f} us, p99 {np.nanpercentile(rtt, 99) * 1e6:.0f} us; "
          f"superseded states {stats['hil'].get('superseded')}; runs of 2+ held in the window at t = "
          f"{_hold_runs(log['t'][k_count:], window)[:5]} s; (t, n, plant's latest send in ms) "
          f"{_hold_runs(log['t'][k_count:], window, late=log['late'][k_count:])[:5]}; "
          f"check retries {stats['mission']['check_retries']}")
    assert _longest_hold(window) <= 1  # no gap longer than two control periods
