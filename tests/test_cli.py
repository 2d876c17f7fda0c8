"""The tailsitter command line as a user runs it: real subprocesses, exit codes, outputs."""

import csv
import json
import subprocess
import sys

import pytest

from tailsitter_sitl.simulate import CSV_COLUMNS


def run(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "tailsitter_sitl.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_sim_json_and_csv(tmp_path):
    out = tmp_path / "run.csv"
    r = run("sim", "--path", "take-off", "--controller", "open-loop", "--no-noise", "--duration", "1",
            "--json", "--csv", str(out))
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    for key in ("path", "controller", "seed", "mse", "steps", "wall_s"):
        assert key in summary
    assert summary["path"] == "take-off" and summary["seed"] is None and summary["steps"] == 250
    assert set(summary["mse"]) == {"p", "v", "q", "omega"}
    assert summary["mse"]["p"] < 1e-4
    rows = list(csv.reader(out.open()))
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == 251
    assert float(rows[1][0]) == 0.0 and float(rows[2][0]) == pytest.approx(0.004)
    assert float(rows[1][7]) == pytest.approx(1.0)  # take-off starts at vx = 1 m/s


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["sim", "--path", "loop-the-loop"], ["loop-the-loop", "acrobatic-turn", "take-off"]),
        (["sim", "--controller", "pid"], ["pid", "open-loop", "csfl"]),
        (["sim", "--duration", "nan"], ["duration", "positive"]),
        (["sim", "--seed", "-3"], ["seed"]),
        (["sim", "--seed", "1", "--no-noise"], ["not allowed"]),
        (["sim", "--airframe", "/nonexistent/af.toml"], ["/nonexistent/af.toml", "not found"]),
        (["sim", "--rate", "300"], ["not a multiple"]),
        (["fly"], ["fly"]),
        (["controller", "--hil-peer", "nonsense"], ["--hil-peer", "'nonsense'", "expected HOST:PORT"]),
        (["controller", "--hil-peer", "127.0.0.1:99999"], ["--hil-peer", "port 99999 out of range"]),
        (["controller", "--hil-peer", "999.1.1.1:5"], ["--hil-peer", "'999.1.1.1'", "not an IPv4"]),
        (["sitl", "--source-port", "70000"], ["--source-port", "0..65535", "70000"]),
    ],
)
def test_bad_input_one_line_exit_2(args, words):
    r = run(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for w in words:
        assert w in lines[0]


def test_bad_airframe_parameter(tmp_path):
    from tailsitter_sitl.vehicle.airframe import DEFAULT_AIRFRAME

    bad = tmp_path / "bad.toml"
    bad.write_text(DEFAULT_AIRFRAME.read_text().replace("k1 = 4.29e-2", "k1 = inf"))
    r = run("sim", "--airframe", str(bad), "--duration", "0.1")
    assert r.returncode == 2 and "aero.k1" in r.stderr and str(bad) in r.stderr


def test_saturation_counted_with_realistic_airframe():
    r = run("sim", "--path", "landing", "--no-noise", "--duration", "1", "--airframe",
            "ux5-realistic", "--json")
    summary = json.loads(r.stdout)
    # The landing needs negative total thrust for t < 1.04 s: every step of that second clips.
    assert summary["saturated_steps"]["T1"] == 250 and summary["saturated_steps"]["T2"] == 250


def test_model_mismatch_plant_and_controller_airframes(tmp_path):
    """The plant and the controller load different airframe files: a 10 % heavier model than the
    plant makes the same controller track measurably worse (the mismatch is really applied)."""
    from tailsitter_sitl.vehicle.airframe import DEFAULT_AIRFRAME

    heavy = tmp_path / "heavy.toml"
    heavy.write_text(DEFAULT_AIRFRAME.read_text().replace("m = 2.5 ", "m = 2.75 ").replace(
        'name = "ux5"', 'name = "ux5-heavy"'))
    args = ["sim", "--path", "ascending-turn", "--controller", "csfl", "--no-noise", "--duration", "3",
            "--json"]
    same = json.loads(run(*args).stdout)
    r = run(*args, "--controller-airframe", str(heavy))
    assert r.returncode == 0, r.stderr
    mism = json.loads(r.stdout)
    assert mism["controller_airframe"] == "ux5-heavy" and mism["plant_airframe"] == "ux5"
    assert mism["max_position_error"] > 100 * same["max_position_error"]
    assert mism["max_position_error"] < 5.0  # and the loop still holds it
