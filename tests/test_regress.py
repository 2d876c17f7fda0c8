"""``tailsitter regress``: every shipped mission flown over MAVLink by each controller table III
allocates to its path (real processes, real UDP, lockstep), checked against missions/files/bounds.toml;
breached bounds, failures to fly and bad input give non-zero exits and JUnit failures.

The whole matrix (14 flights of 10 s simulated) is one ``tailsitter regress --jobs 2`` run shared by
the parametrized cases (about 35 s of wall time on 2 cores); meanwhile the same flights are computed
in-process (``tailsitter.simulate``) and the numbers compared.
"""

from __future__ import annotations

import json
import subprocess
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from tailsitter_sitl.controller.registry import ALLOCATION, make_controller
from tailsitter_sitl.missions.plan_io import read_mission
from tailsitter_sitl.missions.reference import build_reference
from tailsitter_sitl.regress import (
    DEFAULT_BOUNDS,
    FILES_DIR,
    METRICS,
    bound_from,
    load_bounds,
    load_mission,
    longest_first,
    mission_steps,
    plan_cases,
    resolve_mission,
)
from tailsitter_sitl.rig import tailsitter
from tailsitter_sitl.simulate import simulate
from tailsitter_sitl.vehicle.airframe import load_airframe

MATRIX = [(path, ctrl) for path, ctrls in ALLOCATION.items() for ctrl in ctrls]
VTOL_CASES = [("vtol-hop", "theta-dfl-nim"), ("vtol-hop", "theta-dfl-rim")]  # on ux5-propwash (docs/vtol.md)
RATE = 250.0


def _run(*argv: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(tailsitter("regress", *argv), capture_output=True, text=True, timeout=timeout)


def _cases(stdout: str) -> dict[tuple[str, str], dict]:
    out = {}
    for d in json.loads(stdout)["cases"]:  # --json: one object on stdout
        out[(d["key"], d["controller"])] = d
    return out


def _items_resolved(f: dict, n: int = 21) -> None:
    """Items reached by position, in order, the last one among them; the rest announced missed (the
    eq (28) initial bias of seed 0 puts the vehicle ~18 m off the first items: docs/missions.md)."""
    reached = f["items_reached"]
    assert reached == sorted(set(reached)) and reached[-1] == n - 1, reached
    missed = {int(t.split()[2]) for t in f["statustext"] if t.startswith("Mission: item ") and " missed" in t}
    assert missed | set(reached) == set(range(n)) and not missed & set(reached), (missed, reached)


def _in_process(path: str, ctrl: str) -> dict[str, float]:
    """The same flight in one process (no MAVLink): the mission's reference, seed 0."""
    af = load_airframe(None)
    m = read_mission(FILES_DIR / f"{path}.plan")
    ref = build_reference(m.items, m.home, af)
    res = simulate(ref, make_controller(ctrl, ref, af, RATE), af, ref.duration, 0, RATE)
    mse = res.mse()
    e_p = np.linalg.norm(res.xi[:, :3] - res.xi_d[:, :3], axis=1)
    return {"steps": res.steps, **{f"mse_{k}": v for k, v in mse.items()},
            "max_position_error": float(e_p.max()), "final_position_error": float(e_p[-1])}


@pytest.fixture(scope="module")
def matrix(tmp_path_factory):
    """One regress run over every shipped .plan (default selection), and the in-process numbers."""
    d = tmp_path_factory.mktemp("regress")
    junit = d / "junit.xml"
    proc = subprocess.Popen(tailsitter("regress", "--jobs", "2", "--json", "--junit", str(junit),
                                       "--log-dir", str(d / "logs")),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        local = {case: _in_process(*case) for case in MATRIX}  # while the flights run
        out, err = proc.communicate(timeout=1500)  # (the VTOL mission flies 110 s: 2 x ~110 s of wall time)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return {"code": proc.returncode, "stderr": err, "cases": _cases(out), "junit": junit, "local": local}


def test_matrix_is_table_iii_and_passes(matrix):
    assert matrix["code"] == 0, matrix["stderr"]
    everything = MATRIX + VTOL_CASES
    assert set(matrix["cases"]) == set(everything)  # every shipped mission x every allocated controller
    suite = ET.parse(matrix["junit"]).getroot().find("testsuite")
    counts = (suite.get("tests"), suite.get("failures"), suite.get("errors"))
    assert counts == (str(len(everything)), "0", "0")
    names = {tc.get("name") for tc in suite.iter("testcase")}
    assert names == {f"{p}.plan {c}" for p, c in everything}


@pytest.mark.parametrize("key, ctrl", VTOL_CASES)
def test_vtol_mission_flight(matrix, key, ctrl):
    """The VTOL mission: flown on ux5-propwash to its end (landed, disarmed), scored to the touch-down."""
    r = matrix["cases"][(key, ctrl)]
    assert r["status"] == "passed", r["reason"]
    f = r["facts"]
    assert f["end"] == "MISSION_CURRENT COMPLETE" and f["complete"]
    assert f["plant"]["ground"]["landed"] and f["plant"]["ground"]["min_tail_height"] >= -1e-9
    assert any(t.startswith("Landed at") for t in f["statustext"])


@pytest.mark.parametrize("path, ctrl", MATRIX)
def test_mission_flight(matrix, path, ctrl):
    r = matrix["cases"][(path, ctrl)]
    assert r["status"] == "passed", r["reason"]
    f = r["facts"]
    # the whole 10 s mission (t = 0 .. 10 s: 2501 states), the end seen on the wire, no step lost
    assert f["steps_expected"] == 2500 and f["steps_logged"] == 2501
    _items_resolved(f)
    assert f["end"] == "MISSION_CURRENT COMPLETE" and f["complete"]
    assert r["metrics"]["dropped_steps"] == 0 and f["plant"]["missed"] == 0 and f["controller_errors"] == 0
    # within the checked-in bounds
    bound = tomllib.loads(DEFAULT_BOUNDS.read_text())["missions"][path][ctrl]
    for m in METRICS:
        assert r["metrics"][m] <= bound[m], m
    # The MAVLink lockstep flight is the in-process flight up to the wire's quantisation (the
    # controller sees lat/lon in degE7 ~ 1.1 cm, velocity in cm/s). Measured differences: MSE up to
    # 3.2e-3 relative (psi-dfl-nim, acrobatic turn, q), 1e-3 typical for DFL, 1e-4 for CSFL; the max
    # error (the t = 0 bias) 4e-6; the final error up to 8.5 mm (3.5 % of 0.25 m, acrobatic turn,
    # psi-dfl-rim), at most 3.8 mm elsewhere. Tolerances: 1e-2; 1e-4; 10 % or 1 cm.
    local = matrix["local"][(path, ctrl)]
    assert local["steps"] == 2500
    for m in ("mse_p", "mse_v", "mse_q", "mse_omega"):
        assert r["metrics"][m] == pytest.approx(local[m], rel=1e-2), m
    assert r["metrics"]["max_position_error"] == pytest.approx(local["max_position_error"], rel=1e-4)
    assert r["metrics"]["final_position_error"] == pytest.approx(local["final_position_error"], rel=0.1,
                                                                  abs=0.01)
    # the eq (28) initial bias of seed 0 is there (10 m position std): MSE_p is tens of m^2
    assert 20 < r["metrics"]["mse_p"] < 100 and r["metrics"]["final_position_error"] < 0.5


def test_checked_in_bounds_cover_table_iii():
    b = load_bounds(DEFAULT_BOUNDS)
    assert b.settings["seed"] == 0 and b.settings["noise"] is True and b.settings["margin"] == 3.0
    for path, ctrls in ALLOCATION.items():
        entry = b.missions[path]
        assert entry["path"] == path
        assert set(entry) - {"path"} == set(ctrls)
        for c in ctrls:
            for m in METRICS:  # derived as documented: measured x 3, rounded up to 2 digits
                assert entry[c][m] == bound_from(entry[c]["measured"][m], 3.0)


def test_jobs_fly_the_longest_first():
    """--jobs N starts the cases with the most control steps first (the VTOL hop's 110 s before the
    turns' 10 s), ties in the given order; --jobs 1 keeps the given order."""
    af = load_airframe(None)
    missions = [load_mission(resolve_mission(k), af) for k in ("take-off", "vtol-hop", "landing")]
    cases = plan_cases(missions, None, load_bounds(DEFAULT_BOUNDS))
    steps = [mission_steps(c.mission.reference, RATE) for c in cases]
    order = longest_first(cases, RATE)
    assert [cases[i].mission.key for i in order[:2]] == ["vtol-hop", "vtol-hop"], order
    assert [steps[i] for i in order] == sorted(steps, reverse=True)
    ties = [i for i in order if cases[i].mission.key != "vtol-hop" and steps[i] == steps[order[2]]]
    assert ties == sorted(ties)  # stable among equals


def test_bound_rounding():
    assert bound_from(44.2742, 3.0) == 140.0
    assert bound_from(0.0441902, 3.0) == 0.14
    assert bound_from(0.04, 3.0) == 0.12
    assert bound_from(0.00334, 3.0) == 0.011
    assert bound_from(0.0, 3.0) == 0.0
    for x in (1e-7, 0.123456, 3.3333, 99.99, 12345.6):
        assert x * 3 <= bound_from(x, 3.0) <= x * 3 * 1.1


def test_update_then_breach(tmp_path):
    """--update-bounds records measured x margin; an impossibly tight bound is a JUnit failure, exit 1."""
    bounds = tmp_path / "bounds.toml"
    r = _run("landing", "--controllers", "csfl", "--update-bounds", "--bounds", str(bounds), "--json",
             "--log-dir", str(tmp_path / "a"))
    assert r.returncode == 0, r.stderr
    measured = _cases(r.stdout)[("landing", "csfl")]["metrics"]
    written = tomllib.loads(bounds.read_text())["missions"]["landing"]["csfl"]
    assert written["mse_p"] == bound_from(measured["mse_p"], 3.0) >= 3 * measured["mse_p"]
    assert written["measured"]["mse_p"] == pytest.approx(measured["mse_p"], rel=1e-5)

    text = bounds.read_text().replace(f"mse_q = {written['mse_q']!r}", "mse_q = 1e-09", 1)
    assert "mse_q = 1e-09" in text
    bounds.write_text(text)
    junit = tmp_path / "junit.xml"
    r = _run("landing", "--controllers", "csfl", "--bounds", str(bounds), "--junit", str(junit),
             "--log-dir", str(tmp_path / "b"))
    assert r.returncode == 1
    assert "mse_q" in r.stderr and "> bound 1e-09" in r.stderr
    assert "FAILED" in r.stdout  # the table
    tc = ET.parse(junit).getroot().find("testsuite/testcase")
    fail = tc.find("failure")
    assert fail is not None and fail.get("type") == "BoundBreached"
    msg = fail.get("message")
    assert msg.startswith("mse_q = ") and "> bound 1e-09 rad^2" in msg and "[missions.landing.csfl]" in msg
    assert float(msg.split()[2]) == pytest.approx(measured["mse_q"], rel=1e-5)  # the same flight again


def test_failure_to_fly_is_a_junit_error(tmp_path):
    # 10 s of flight in 0.05 s would need 200x real time (the compute alone runs at about 75x);
    # with 0.5 s the case passed in a fresh-clone suite of 2026-12-18 (0.7 s from its start)
    junit = tmp_path / "junit.xml"
    r = _run("take-off", "--controllers", "csfl", "--timeout", "0.05", "--junit", str(junit),
             "--log-dir", str(tmp_path))
    assert r.returncode == 1, r.stderr
    assert "wall-time timeout" in r.stderr
    err = ET.parse(junit).getroot().find("testsuite/testcase/error")
    assert err is not None and "0.05 s wall-time timeout" in err.get("message")


def test_missing_bounds_fail(tmp_path):
    """The .waypoints file started as MAVSDK does (DO_SET_MODE): flown to its end, but unbounded."""
    bounds = tmp_path / "bounds.toml"
    bounds.write_text('[missions.landing]\npath = "landing"\n')
    r = _run(str(FILES_DIR / "landing.waypoints"), "--controllers", "csfl", "--start", "set-mode",
             "--bounds", str(bounds), "--json", "--log-dir", str(tmp_path))
    assert r.returncode == 1 and "no bounds for landing / csfl" in r.stderr
    case = _cases(r.stdout)[("landing", "csfl")]
    assert case["status"] == "failed"
    _items_resolved(case["facts"])
    assert case["facts"]["steps_expected"] == 2500 and 20 < case["metrics"]["mse_p"] < 100


def _write(d: Path, name: str, text: str) -> Path:
    (d / name).write_text(text)
    return d / name


def _bad_plan(tmp_path: Path) -> Path:
    plan = json.loads((FILES_DIR / "landing.plan").read_text())
    plan["mission"]["items"][3]["command"] = 22  # MAV_CMD_NAV_TAKEOFF: not flyable
    p = tmp_path / "landing.plan"
    p.write_text(json.dumps(plan))
    return p


@pytest.mark.parametrize("make, argv, message", [
    (lambda d: d / "nope.plan", (), "no such mission file"),
    (lambda d: _write(d, "x.plan", "{not json"), (), "x.plan"),
    (lambda d: _write(d, "x.waypoints", "QGC WPL 110\n0\t1\t0\t16\n"), (), "line 2"),
    (_bad_plan, (), "MAV_CMD_NAV_TAKEOFF"),
    (lambda d: FILES_DIR / "landing.plan", ("--controllers", "psi-dfl-rim"), "no (mission, controller) pair"),
    (lambda d: FILES_DIR / "landing.plan", ("--controllers", "pid"), "unknown controller pid"),
    (lambda d: FILES_DIR / "landing.plan", ("--bounds", "/nonexistent/b.toml"), "no such file"),
])
def test_bad_input_is_one_line_exit_2(tmp_path, make, argv, message):
    r = _run(str(make(tmp_path)), *argv, "--log-dir", str(tmp_path / "logs"), timeout=60)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("tailsitter: error: ") and r.stderr.count("\n") == 1, r.stderr
    assert message in r.stderr
    assert not (tmp_path / "logs").exists()  # nothing flew: no log folder left (nor a fork server)


def test_unknown_path_needs_controllers(tmp_path):
    m = tmp_path / "my-survey.plan"
    m.write_text((FILES_DIR / "take-off.plan").read_text())
    r = _run(str(m), "--log-dir", str(tmp_path / "logs"), timeout=60)
    assert r.returncode == 2 and "cannot tell which paper path" in r.stderr
