"""``tailsitter launch``: a scripted flight end to end over MAVLink, clean stops, clear errors."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tailsitter_sitl.flightlog import read_log
from tailsitter_sitl.missions.missionfile import read_mission_file
from tailsitter_sitl.missions.plan_io import MissionFileError
from tailsitter_sitl.rig import free_udp_ports, tailsitter


def _ports() -> list[str]:
    hil, gcs, api = free_udp_ports(3)
    return ["--hil-port", str(hil), "--gcs-url", f"udpout:127.0.0.1:{gcs}",
            "--api-url", f"udpout:127.0.0.1:{api}"]


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_scripted_launch_flies_and_summarises(tmp_path):
    argv = tailsitter("launch", "--duration", "1", "--json", "--log-dir", str(tmp_path), *_ports())
    r = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["status"] == "ok" and s["mode"] == "lockstep" and s["steps"] == 250
    assert set(s["mse"]) == {"p", "v", "q", "omega"}
    assert s["plant"]["steps_per_s"] > 0 and s["plant"]["rtt_p99_us"] > 0
    assert s["controller"]["complete"] and s["controller"]["mission"]["uploads"] == 1
    assert (tmp_path / "plant.npz").exists() and (tmp_path / "mission.waypoints").exists()
    plan = json.loads((tmp_path / "mission.plan").read_text())
    assert plan["fileType"] == "Plan" and len(plan["mission"]["items"]) == 5


def test_human_summary(tmp_path):
    r = subprocess.run(tailsitter("launch", "--duration", "0.5", "--no-noise", "--log-dir", str(tmp_path),
                                  *_ports()), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert re.search(r"MSE  p=\S+  v=\S+  q=\S+  omega=\S+", r.stdout)
    assert "steps/s" in r.stdout and "resent" in r.stdout and str(tmp_path) in r.stdout


@pytest.mark.parametrize("argv, message", [
    (["--rate", "300"], "whole number of µs"),
    (["--gcs-url", "tcp:1.2.3.4"], "udpin:HOST:PORT"),
    (["--path", "loop-the-loop"], "invalid choice"),
    (["--hil-port", "70000"], "out of range"),
    (["--path", "take-off", "--controller", "psi-dfl-nim"], "may not fly take-off"),
])
def test_usage_errors(argv, message):
    r = subprocess.run(tailsitter("launch", *argv), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1


def _start_interactive(tmp_path):
    p = subprocess.Popen(tailsitter("launch", "--interactive", "--log-dir", str(tmp_path), *_ports()),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    m = re.search(r"plant \(pid (\d+)\) and controller \(pid (\d+)\)", line)
    assert m, line + p.stderr.read()
    deadline = time.monotonic() + 30
    while "on the launcher" not in _read(tmp_path / "plant.err") and time.monotonic() < deadline:
        time.sleep(0.1)  # wait until the plant is up (imports are slow on a loaded machine)
    return p, int(m.group(1)), int(m.group(2))


def _read(path) -> str:
    try:
        return path.read_text()
    except OSError:
        return ""


def test_ctrl_c_stops_both_without_orphans(tmp_path):
    p, plant, ctrl = _start_interactive(tmp_path)
    time.sleep(0.5)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    assert _gone(plant) and _gone(ctrl)
    assert "flight: 0 control steps" in out  # never released: nobody armed it
    assert (tmp_path / "plant.npz").exists()


def test_a_crashed_controller_stops_the_plant(tmp_path):
    p, plant, ctrl = _start_interactive(tmp_path)
    os.kill(ctrl, signal.SIGKILL)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 1
    assert "controller process exited with code -9" in err
    assert _gone(plant)


def test_standalone_processes_reject_bad_input():
    r = subprocess.run(tailsitter("sitl", "--url", "udpout:127.0.0.1:0"), capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "out of range" in r.stderr
    r = subprocess.run(tailsitter("controller", "--controller", "pid"), capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "invalid choice" in r.stderr


STOP_TICKS = 25  # control periods the stop may take to reach a real-time plant through the launcher


def test_realtime_launch_with_speed_factor(tmp_path):
    argv = tailsitter("launch", "--realtime", "4", "--duration", "1", "--json", "--log-dir", str(tmp_path),
                      "--controller", "open-loop", *_ports())  # cheap enough for 4x real time under load
    r = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    # The controller's t = 0 is the state it first answered armed; the plant is released when that
    # answer is applied, a tick or more later when it came late (114 ticks once on a starved
    # machine), and its log starts there while the flight ends at the controller's t = 1 s. The
    # stop reaches the plant through the launcher (the MISSION_CURRENT COMPLETE to its ground station,
    # then a signal) a few ticks after the controller's end: 0-3 ticks measured, and at 4x a tick is
    # 1 ms of wall time, which a busy machine's scheduling alone can take several times over (3 ticks
    # failed the old allowance of 2 in a fresh-clone run); STOP_TICKS allows 25 (25 ms), still far
    # from a plant stopped early. So the log holds the 250 steps less the release's lag, not a fixed count.
    lag = (s["plant"]["release_usec"] - s["controller"]["release_usec"]) // 4000
    assert s["mode"] == "realtime" and 0 <= lag < 250
    assert 250 - lag - STOP_TICKS <= s["steps"] <= 250, (s["steps"], lag)
    assert s["plant"]["realtime_factor"] < 4.4  # paced by the wall clock: never faster than asked
    assert s["plant"]["resent"] == 0  # real time never resends: a late answer holds the input
    # every tick missed from the release on (the release itself when its armed answer came late) is
    # one step of the plant's log flown on a held input (rtt NaN); the ones before it (the
    # launcher's, the controller still booting) are not flight steps
    import numpy as np

    rtt = np.load(tmp_path / "plant.npz")["rtt"]
    pl = s["plant"]
    assert pl["missed_in_flight"] == int(np.isnan(rtt).sum()) <= pl["missed"], pl


FILES = Path(__file__).resolve().parents[1] / "missions" / "files"


@pytest.mark.parametrize("name", ["ascending-turn.plan", "landing.waypoints"])
def test_launch_flies_a_mission_file_and_logs_mcap_and_tlog(tmp_path, name):
    argv = tailsitter("launch", "--mission", str(FILES / name), "--duration", "1", "--no-noise", "--json",
                      "--controller", "open-loop", "--log-dir", str(tmp_path), *_ports())
    r = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["status"] == "ok" and s["steps"] == 250 and s["mission"] == str(FILES / name)
    assert s["controller"]["mission"]["items"] == 21  # the .waypoints home row is not an item
    assert s["mse"]["p"] < 1e-8  # open loop, no noise: the file's reference, from its start state
    log = read_log(s["log"])
    # The states of the 250 flown steps (t = 0.004 .. 1 s) and, when it arrives before the stop,
    # the final one (1.004 s); at t = 0 the launcher state released on, plus one more for each
    # launcher state the wall-clock-paced launcher sent before the first armed answer landed
    # (docs/conventions.md, "Reference clock"; under load, up to 6 seen).
    ts = [m["t"] for m in log["/state"]]
    flown = [t for t in ts if t > 0]
    assert s["log"] == str(tmp_path / "flight.mcap")
    assert len(flown) in (250, 251) and flown == sorted(flown) and flown[-1] <= 1.0045
    assert 1 <= len(ts) - len(flown) <= 10 and all(t == 0 for t in ts[:len(ts) - len(flown)])
    assert {"/reference", "/input", "/tracking_error", "/events", "/vehicle/pose", "/paths"} <= set(log)
    assert max(m["position"] for m in log["/tracking_error"]) < 0.05  # HIL quantisation only
    assert any("Released from the launcher" in m["message"] for m in log["/events"])
    assert s["tlog"] == str(tmp_path / "flight.tlog") and Path(s["tlog"]).stat().st_size > 100


def test_mission_files_home_row_and_the_legacy_reading(tmp_path):
    m = read_mission_file(FILES / "landing.waypoints")
    assert len(m.items) == 21 and m.items[0].seq == 0 and (m.home.lat, m.home.lon) == (47.397742, 8.545594)
    legacy = tmp_path / "legacy.waypoints"  # row i = item i, no home row (what tailsitter/regress.py writes)
    rows = ["QGC WPL 110"] + ["\t".join(str(v) for v in (
        it.seq, 0, it.frame, it.command, it.param1, it.param2, it.param3, it.param4,
        f"{it.x * 1e-7:.7f}", f"{it.y * 1e-7:.7f}", it.z, it.autocontinue)) for it in m.items]
    legacy.write_text("\n".join(rows) + "\n")
    old = read_mission_file(legacy, m.home)
    assert [(it.seq, it.command, it.x, it.y) for it in old.items] == \
        [(it.seq, it.command, it.x, it.y) for it in m.items]
    bad = tmp_path / "bad.waypoints"
    bad.write_text(legacy.read_text().replace("\t16\t", "\tsixteen\t", 1))
    with pytest.raises(MissionFileError, match="line 2: COMMAND must be an integer"):
        read_mission_file(bad)
    r = subprocess.run(tailsitter("launch", "--mission", str(bad)), capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "COMMAND must be an integer" in r.stderr


def test_sitl_takes_a_spawn_state_not_a_reference():
    r = subprocess.run(tailsitter("sitl", "--path", "landing"), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "unrecognized arguments: --path" in r.stderr
    for bad in ("1,2,3", "0,0,0,0,0,0,nan", "0,0,0,0,0,0,1,2,3,4", "a,b,c,d,e,f"):
        r = subprocess.run(tailsitter("sitl", "--spawn", bad), capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "spawn must be 6, 9 or 12 finite numbers" in r.stderr, bad


def test_spawn_argument_and_default():
    from tailsitter_sitl.controller.flat import flat_state
    from tailsitter_sitl.launch import DEFAULT_SPAWN, reference_spawn, spawn_arg, spawn_option, spawn_text
    from tailsitter_sitl.missions.paths import get_path
    from tailsitter_sitl.vehicle.airframe import load_airframe

    assert spawn_arg("1,2,3,0.1,0.2,0.3") == (1.0, 2.0, 3.0, 0.1, 0.2, 0.3) + (0.0,) * 6
    assert spawn_arg("1,2,3,0,0,0,15,0,0") == (1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 15.0) + (0.0,) * 5
    af = load_airframe()
    xi0 = reference_spawn(get_path("landing"), af)
    assert spawn_arg(spawn_text(xi0)) == xi0  # written exactly
    assert spawn_option((-1.0,) + xi0[1:]).startswith("--spawn=-1.0,")  # one word: not an option
    # a bare plant sits where a bare controller's default path starts
    start = flat_state(get_path("ascending-turn").sigma(0.0), af)
    assert max(abs(a - b) for a, b in zip(DEFAULT_SPAWN, start)) < 1e-12


def test_cli_modules_import_no_compiled_code():
    code = ("import sys, tailsitter_sitl.launch, tailsitter_sitl.regress_cli; "
            "heavy = ('numba', 'scipy', 'matplotlib', 'numpy', *('tailsitter_sitl.' + m for m in ("
            "'controller.registry', 'controller.flat', 'missions.paths', 'missions.reference', "
            "'sitl.plant', 'vehicle.kernels'))); "
            "print([m for m in heavy if m in sys.modules])")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr


def test_default_controller_is_a_closed_loop_one_table_iii_allows():
    from tailsitter_sitl.controller.catalog import ALLOCATION, CLOSED_LOOP
    from tailsitter_sitl.launch import default_controller

    for path, allowed in ALLOCATION.items():
        assert default_controller(path) in allowed and default_controller(path) in CLOSED_LOOP
    assert default_controller("ascending-turn") == "psi-dfl-rim"
    assert default_controller("acrobatic-turn") == "psi-dfl-rim"
    assert default_controller("landing") == default_controller("take-off") == "theta-dfl-rim"
    assert default_controller(None) == default_controller("my-own-mission") == "csfl"


def test_a_bare_launch_flies_closed_loop_with_a_sane_mse(tmp_path):
    r = subprocess.run(tailsitter("launch", "--json", "--log-dir", str(tmp_path), *_ports()),
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["controller_name"] == "psi-dfl-rim" and s["path"] == "ascending-turn"
    assert s["status"] == "ok" and s["steps"] == 2500 and s["controller"]["controller_errors"] == 0
    # seed 0's eq (28) initial bias (about 17 m off) caught up: 63 m^2 measured (open loop: ~800)
    assert s["mse"]["p"] < 200 and s["mse"]["q"] < 0.1
    assert "is booting (MAV_STATE_BOOT" in r.stderr and "controller ready" in r.stderr


def test_a_path_without_controller_picks_an_allowed_one(tmp_path):
    r = subprocess.run(tailsitter("launch", "--path", "landing", "--duration", "0.5", "--no-noise", "--json",
                                  "--log-dir", str(tmp_path), *_ports()),
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["controller_name"] == "theta-dfl-rim" and s["status"] == "ok" and s["steps"] == 125
    assert s["mse"]["p"] < 1e-3  # no noise: on the path from its start
