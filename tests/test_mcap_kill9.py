"""Logs survive ``kill -9`` of either process of a real launch (docs/logs.md, "Crash safety").

A scripted lockstep ``tailsitter launch`` flies; once its log holds 1 s of flight, the controller
(or the plant) and its MCAP writer process are killed with SIGKILL. The file must then open with
mcap's standard ``make_reader(...).iter_messages()`` (no summary: read linearly), hold every step
from t = 0 with no gap up to at least what was seen before the kill, end on a chunk boundary, and
be the flight the physics says (positions follow the velocities).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from tailsitter_sitl.rig import free_udp_ports, tailsitter

RATE = 250.0


def _ports() -> list[str]:
    hil, gcs, api = free_udp_ports(3)
    return ["--hil-port", str(hil), "--gcs-url", f"udpout:127.0.0.1:{gcs}",
            "--api-url", f"udpout:127.0.0.1:{api}"]


def _states(f: Path) -> list[dict]:
    with f.open("rb") as fh:
        return [json.loads(m.data) for _, ch, m in make_reader(fh).iter_messages() if ch.topic == "/state"]


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(p) for p in text.split()]


def _holds_log(pid: int, log: Path) -> bool:
    """Whether process ``pid`` has the log file (or its ``.part`` while it is first written) open."""
    names = {log.name, f".{log.name}.part"}
    try:
        fds = list(Path(f"/proc/{pid}/fd").iterdir())
    except OSError:
        return False
    for fd in fds:
        try:
            if Path(os.readlink(fd)).name in names:
                return True
        except OSError:
            continue
    return False


def _cmdline(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
    except OSError:
        return []


@pytest.mark.parametrize("victim, log", [("controller", "flight.mcap"), ("sitl", "plant.mcap")],
                         ids=["controller", "plant"])
def test_kill_9_mid_flight_leaves_a_log_make_reader_opens(tmp_path: Path, victim: str, log: str) -> None:
    f = tmp_path / log
    argv = tailsitter("launch", "--no-noise", "--controller", "csfl", "--duration", "60",
                      "--log-dir", str(tmp_path), "--json", *_ports())
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, MAVLINK20="1"), start_new_session=True)
    try:
        seen: list[dict] = []
        deadline = time.monotonic() + 300
        # The handshake is the log itself: it is a complete MCAP file after every chunk, so it is
        # read until 1 s of flight is in (polled: the file offers no notification).
        while time.monotonic() < deadline and proc.poll() is None:
            if f.exists():
                try:
                    seen = _states(f)
                except McapError:  # read while a commit extends the file (page by page): polled again
                    seen = []
                if seen and seen[-1]["t"] >= 1.0:
                    break
            time.sleep(0.1)
        assert seen and seen[-1]["t"] >= 1.0, f"the flight did not get going: {proc.poll()}"
        pid = next(p for p in _children(proc.pid) if victim in _cmdline(p)[3:4])
        # The log's writer: the child holding the log file open (the controller's mission-check
        # worker, its other child, holds no file: mavlink_bridge/check_worker.py).
        writers = [c for c in _children(pid) if _holds_log(c, f)]
        assert len(writers) == 1, "the log's writer process"
        os.kill(writers[0], signal.SIGKILL)  # the writer first: else it closes the file with a summary
        os.kill(pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 1, err  # the launcher reports the dead child
    assert "SIGKILL" in err or "-9" in err or "signal 9" in err, err

    with f.open("rb") as fh:
        reader = make_reader(fh)
        assert reader.get_summary() is None  # the killed writer never wrote one: read linearly
    states = _states(f)
    t = np.array([m["t"] for m in states])
    assert np.allclose(t, np.arange(len(t)) / RATE, atol=1e-9)  # from t = 0, no step missing
    assert t[-1] >= seen[-1]["t"] - 1e-9  # nothing that had been read before the kill is lost
    assert abs(t[-1] * 2 - round(t[-1] * 2)) < 1e-9  # ends on a flush (every 0.5 s): whole chunks only
    p = np.array([[m["x"], m["y"], m["z"]] for m in states])
    v = np.array([[m["vx"], m["vy"], m["vz"]] for m in states])
    assert np.all(np.linalg.norm(v, axis=1) > 5.0)  # flying (the ascending turn is at 5 pi m/s)
    # Positions follow the velocities (trapezoid over one 4 ms step; the wire quantises to 1 cm).
    step = p[1:] - p[:-1] - 0.5 * (v[1:] + v[:-1]) / RATE
    assert np.max(np.abs(step)) < (0.03 if victim == "controller" else 1e-3)
    with f.open("rb") as fh:
        poses = sum(1 for _ in make_reader(fh).iter_messages(topics=["/vehicle/pose"]))
    # The controller's log has a pose per step; the plant's (lean) one every 0.04 s (10 steps).
    assert poses == (len(states) if victim == "controller" else (len(states) + 9) // 10)


def test_plant_mcap_in_a_missing_folder_is_refused_before_anything_runs(tmp_path: Path) -> None:
    r = subprocess.run(tailsitter("sitl", "--mcap", str(tmp_path / "no" / "plant.mcap")), capture_output=True,
                       text=True, timeout=120, env=dict(os.environ, MAVLINK20="1"))
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip() == f"tailsitter: error: --mcap {tmp_path / 'no' / 'plant.mcap'}: folder " \
                               f"{tmp_path / 'no'} does not exist"
