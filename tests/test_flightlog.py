"""MCAP flight logs: real files read back with mcap's readers, Foxglove schemas, crash safety, CLI."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from tailsitter_sitl.flightlog import (
    SEND_EVERY,
    STATE_FIELDS,
    TOPIC_CONTROLLER,
    TOPIC_ERROR,
    TOPIC_EVENTS,
    TOPIC_INPUT,
    TOPIC_PATHS,
    TOPIC_POSE,
    TOPIC_REF_POSE,
    TOPIC_REFERENCE,
    TOPIC_STATE,
    TOPIC_TF,
    FlightLog,
    attitude_quaternion,
    read_log,
)

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
CLI = (PY, "-m", "tailsitter_sitl.cli")


def _rot(psi: float, phi: float, theta: float) -> np.ndarray:
    cz, sz, cx, sx, cy, sy = (math.cos(psi), math.sin(psi), math.cos(phi), math.sin(phi), math.cos(theta),
                              math.sin(theta))
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return rz @ rx @ ry


def _quat_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def test_attitude_quaternion_is_the_papers_rotation() -> None:
    """foxglove.Quaternion (x, y, z, w) of R = rot_z(psi) rot_x(phi) rot_y(theta), FLU -> ENU."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        psi, phi, theta = rng.uniform(-3, 3), rng.uniform(-1.4, 1.4), rng.uniform(-3, 3)
        q = attitude_quaternion(psi, phi, theta)
        assert np.linalg.norm(q) == pytest.approx(1.0)
        assert np.allclose(_quat_matrix(*q), _rot(psi, phi, theta), atol=1e-12)
    # hover, nose up (theta = -90 deg): the body x axis points up in the world
    assert np.allclose(_quat_matrix(*attitude_quaternion(0.0, 0.0, -math.pi / 2)) @ [1, 0, 0], [0, 0, 1])


def _write_sample(path: Path, n: int = 300) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    xi = rng.normal(size=(n, 12))
    xi_d = xi + rng.normal(scale=0.1, size=(n, 12))
    xi_d[:, 3] = xi[:, 3] + 2 * math.pi - 0.05  # a wrapped angle error of +0.05 rad
    u = rng.normal(size=(n, 4))
    with FlightLog(path, epoch_ns=1_700_000_000 * 10**9, metadata={"path": "test"}) as log:
        log.reference_path(0.0, xi_d[:, :3])
        for k in range(n):
            log.step(k / 250, xi[k], u[k], xi_d[k], u[k] * 0.5, {"lambda": float(k), "k2": -1.5})
        log.event(n / 250, "end", level=3)
    return xi, xi_d, u


def test_log_reads_back_with_mcaps_reader(tmp_path: Path) -> None:
    f = tmp_path / "flight.mcap"
    xi, xi_d, u = _write_sample(f)
    n = len(xi)
    with f.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        assert len(summary.chunk_indexes) >= 2  # flushed every 0.5 s of simulated time
        schemas = {s.name: s for s in summary.schemas.values()}
        channels = {c.topic: c for c in summary.channels.values()}
        # Foxglove's well-known schemas, by their exact names, JSON-encoded.
        for topic, name in ((TOPIC_POSE, "foxglove.PoseInFrame"), (TOPIC_REF_POSE, "foxglove.PoseInFrame"),
                            (TOPIC_TF, "foxglove.FrameTransform"), (TOPIC_PATHS, "foxglove.SceneUpdate"),
                            (TOPIC_EVENTS, "foxglove.Log")):
            ch = channels[topic]
            assert ch.message_encoding == "json"
            assert summary.schemas[ch.schema_id].name == name
        for s in schemas.values():
            assert s.encoding == "jsonschema"
            assert json.loads(s.data)["title"] == s.name
        line = json.loads(schemas["foxglove.SceneUpdate"].data)["properties"]["entities"]["items"]
        assert line["properties"]["lines"]["items"]["title"] == "foxglove.LinePrimitive"
        counts = summary.statistics.channel_message_counts
        for topic in (TOPIC_STATE, TOPIC_INPUT, TOPIC_REFERENCE, TOPIC_ERROR, TOPIC_CONTROLLER, TOPIC_POSE,
                      TOPIC_TF):
            assert counts[channels[topic].id] == n
        meta = list(reader.iter_metadata())
        assert meta[0].name == "tailsitter" and meta[0].metadata["path"] == "test"
        by_topic: dict[str, list] = {}
        for _, ch, msg in reader.iter_messages():
            by_topic.setdefault(ch.topic, []).append((msg.log_time, json.loads(msg.data)))
    states = by_topic[TOPIC_STATE]
    for k in (0, 17, n - 1):
        t_ns, m = states[k]
        assert t_ns == 1_700_000_000 * 10**9 + round(k / 250 * 1e9)
        assert [m[f] for f in STATE_FIELDS] == pytest.approx(xi[k].tolist(), abs=0)
        _, e = by_topic[TOPIC_ERROR][k]
        assert e["e_psi"] == pytest.approx(0.05, abs=1e-9)  # wrapped, not 0.05 - 2 pi
        assert e["e_x"] == pytest.approx(xi[k, 0] - xi_d[k, 0])
        assert e["position"] == pytest.approx(np.linalg.norm(xi[k, :3] - xi_d[k, :3]))
        _, ref = by_topic[TOPIC_REFERENCE][k]
        assert ref["T1_ff"] == pytest.approx(0.5 * u[k, 0])
        _, pose = by_topic[TOPIC_POSE][k]
        assert pose["frame_id"] == "world"
        p, o = pose["pose"]["position"], pose["pose"]["orientation"]
        assert [p["x"], p["y"], p["z"]] == pytest.approx(xi[k, :3].tolist())
        assert np.allclose(_quat_matrix(o["x"], o["y"], o["z"], o["w"]), _rot(*xi[k, 3:6]), atol=1e-12)
        _, tf = by_topic[TOPIC_TF][k]
        assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "base_link")
        assert tf["timestamp"] == {"sec": 1_700_000_000 + (k * 4_000_000) // 10**9,
                                   "nsec": (k * 4_000_000) % 10**9}
        _, c = by_topic[TOPIC_CONTROLLER][k]
        assert c == {"t": k / 250, "lambda": float(k), "k2": -1.5}
    # The reference path (one LINE_STRIP through every given point) and the flown path in pieces
    # that together hold the flown positions.
    scenes = [m for _, m in by_topic[TOPIC_PATHS]]
    ref_line = scenes[0]["entities"][0]
    assert ref_line["id"] == "reference" and ref_line["lines"][0]["type"] == 0
    assert len(ref_line["lines"][0]["points"]) == n
    flown = [e for s in scenes[1:] for e in s["entities"]]
    assert all(e["id"].startswith("flown/") and e["lines"][0]["type"] == 0 for e in flown)
    assert len({e["id"] for e in flown}) == len(flown)
    pts = [pt for e in flown for pt in e["lines"][0]["points"]]
    assert pts[0] == pytest.approx({"x": xi[0, 0], "y": xi[0, 1], "z": xi[0, 2]})
    assert pts[-1]["x"] == pytest.approx(xi[-1 - (n - 1) % 10, 0])  # sampled every 0.04 s = 10 steps
    (_, ev), = by_topic[TOPIC_EVENTS]
    assert ev["message"] == "end" and ev["level"] == 3


CRASH_WRITER = r"""
import sys, numpy as np
from tailsitter_sitl.flightlog import FlightLog
log = FlightLog(sys.argv[1], epoch_ns=0, flush_every=0.5, background=sys.argv[2] == "1")
last = None
k = 0
while True:
    t = k / 250
    xi = np.full(12, float(k))
    log.step(t, xi, np.zeros(4), xi, None, None)
    if log.flushed_until != last:
        last = log.flushed_until
        print(f"{last!r} {log.writer_pid}", flush=True)
    k += 1
"""


def _gone(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat.rsplit(")", 1)[1].split()[0] in ("Z", "X")


def _crash(f: Path, background: bool, kill_writer: bool) -> tuple[float, int | None]:
    """Run CRASH_WRITER until it reported 5 flushes, SIGKILL it (and its writer process first, when
    ``kill_writer``), wait for the writer to end; the last flush reported and the writer's pid."""
    argv = [PY, "-c", CRASH_WRITER, str(f), "1" if background else "0"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    flushed, writer = [], None
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 60
        while len(flushed) < 5 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            t, pid = line.split()
            flushed.append(float(t))
            writer = None if pid == "None" else int(pid)
    finally:
        if kill_writer and writer is not None:
            os.kill(writer, signal.SIGKILL)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert len(flushed) >= 5, "the writer did not get going"
    assert (writer is not None) == background
    deadline = time.monotonic() + 60
    while writer is not None and not _gone(writer) and time.monotonic() < deadline:
        time.sleep(0.05)
    return flushed[-1], writer


def _states_to_the_break(f: Path) -> list[dict]:
    """The /state messages as mcap's standard reader reads them: ``make_reader(...).iter_messages()``
    (a killed writer's file must open with it, not only with the stream reader up to an EndOfFile)."""
    with f.open("rb") as fh:
        return [json.loads(msg.data) for _, ch, msg in make_reader(fh).iter_messages()
                if ch.topic == TOPIC_STATE]


@pytest.mark.parametrize("background, kill_writer", [(False, False), (True, False), (True, True)],
                         ids=["in-process", "writer-process", "writer-process-killed-too"])
def test_kill_9_keeps_every_completed_chunk(tmp_path: Path, background: bool, kill_writer: bool) -> None:
    f = tmp_path / "crash.mcap"
    last_reported, writer = _crash(f, background, kill_writer)
    # Without a summary (the writer never finished) the file still ends in a footer (no summary):
    # the standard reader reads it linearly, to the last chunk written.
    states = _states_to_the_break(f)
    ts = np.array([m["t"] for m in states])
    k = np.arange(len(ts))
    assert np.array_equal(ts, k / 250)  # contiguous from t = 0, nothing lost in between
    assert all(m["x"] == float(i) for i, m in zip(k, states))
    # Everything up to the last flush the writer reported is there...
    assert ts[-1] >= last_reported - 1e-12
    # ... and the file ends on a chunk boundary: the last step read is a flush step (every 0.5 s);
    # a writer that outlived the flying process closed it with every batch it got (every SEND_EVERY).
    boundary = SEND_EVERY if background and not kill_writer else 0.5
    assert abs(ts[-1] / boundary - round(ts[-1] / boundary)) < 1e-9
    assert read_log(f, (TOPIC_STATE,))[TOPIC_STATE] == states
    if background and not kill_writer:  # the writer outlived the flying process and closed the file
        with f.open("rb") as fh:
            summary = make_reader(fh).get_summary()
        assert summary is not None and summary.statistics.channel_message_counts[1] == len(states)


def test_cli_sim_log_and_plot(tmp_path: Path) -> None:
    log = tmp_path / "takeoff.mcap"
    png = tmp_path / "takeoff.png"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([*CLI, "sim", "--path", "take-off", "--no-noise", "--duration", "2",
                        "--log", str(log), "--json"], capture_output=True, text=True, cwd=ROOT, env=env,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    data = read_log(log)
    assert len(data[TOPIC_STATE]) == summary["steps"] == 500
    # Open loop without noise flies the take-off path: state and reference agree.
    last_state, last_ref = data[TOPIC_STATE][-1], data[TOPIC_REFERENCE][-1]
    assert last_state["t"] == last_ref["t"] == pytest.approx(1.996)
    assert abs(last_state["theta"] - last_ref["theta"]) < 1e-4
    assert max(m["position"] for m in data[TOPIC_ERROR]) < 1e-3
    # The reference feed-forward is the flat input: equal thrusts on the take-off (phi = 0).
    assert data[TOPIC_REFERENCE][0]["T1_ff"] == pytest.approx(data[TOPIC_REFERENCE][0]["T2_ff"])
    assert [e["message"] for e in data[TOPIC_EVENTS]][-1] == "end of flight"
    # A closed-loop controller's internals (its ``internals`` property) are on /controller.
    log2 = tmp_path / "csfl.mcap"
    r = subprocess.run([*CLI, "sim", "--path", "ascending-turn", "--controller", "csfl",
                        "--duration", "0.5", "--log", str(log2)], capture_output=True, text=True, cwd=ROOT,
                       env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    ctrl = read_log(log2, (TOPIC_CONTROLLER,))[TOPIC_CONTROLLER]
    assert len(ctrl) == 125 and all(isinstance(v, (int, float)) for v in ctrl[-1].values())
    assert len(ctrl[-1]) > 1  # t and at least one internal quantity
    r = subprocess.run([*CLI, "plot", str(log), "--out", str(png)], capture_output=True,
                       text=True, cwd=ROOT, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    r = subprocess.run([*CLI, "plot", str(tmp_path / "missing.mcap")], capture_output=True,
                       text=True, cwd=ROOT, env=env, timeout=120)
    assert r.returncode == 2 and "missing.mcap does not exist" in r.stderr
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    r = subprocess.run([*CLI, "plot", str(bad)], capture_output=True, text=True, cwd=ROOT,
                       env=env, timeout=120)
    assert r.returncode == 2 and "bad.mcap" in r.stderr and "MCAP" in r.stderr


def test_writer_process_writes_what_the_process_would(tmp_path: Path) -> None:
    """The writer process (the default) and the in-process writer give the same messages, byte for
    byte, in the same chunks; NaNs (an undefined feed-forward, an internal) are null in both."""
    # Each variant is written by a fresh process: the writer process forks only from a process with
    # no other thread (the suite's other tests may leave threads behind in this one).
    code = """
import math, sys
import numpy as np
from tailsitter_sitl.flightlog import FlightLog
path, background = sys.argv[1], sys.argv[2] == "1"
rng = np.random.default_rng(5)
with FlightLog(path, epoch_ns=1_700_000_000 * 10**9, background=background) as log:
    log.reference_path(0.0, rng.normal(size=(30, 3)))
    for k in range(300):
        xi, u = rng.normal(size=12), rng.normal(size=4)
        xi_d = None if k % 7 == 0 else xi + rng.normal(scale=0.1, size=12)
        u_ff = np.array([math.nan, 1.0, 2.0, 3.0]) if k == 3 else (None if k % 5 == 0 else u)
        log.step(k / 250, xi, u, xi_d, u_ff, {"lam": math.nan if k == 9 else float(k), "n": k})
        if k % 100 == 50:
            log.event(k / 250, f"event {k}")
    assert (log.writer_pid is not None) == background, log.writer_pid
"""

    def write(path: Path, background: bool) -> None:
        subprocess.run([sys.executable, "-c", code, str(path), "1" if background else "0"], check=True,
                       cwd=ROOT, timeout=300)

    def messages(path: Path) -> tuple[list, int]:
        with path.open("rb") as fh:
            reader = make_reader(fh)
            out = [(ch.topic, m.log_time, m.data) for _, ch, m in reader.iter_messages(log_time_order=False)]
            return out, len(reader.get_summary().chunk_indexes)
    write(tmp_path / "a.mcap", False)
    write(tmp_path / "b.mcap", True)
    a, b = messages(tmp_path / "a.mcap"), messages(tmp_path / "b.mcap")
    assert a == b and len(a[0]) > 2000 and a[1] >= 4
    assert all(b"NaN" not in d and b"nan" not in d for _, _, d in a[0])


def test_messages_are_strict_json(tmp_path: Path) -> None:
    """An undefined feed-forward (hover: no elevon authority) is null, not the non-JSON NaN."""
    f = tmp_path / "n.mcap"
    with FlightLog(f) as log:
        log.step(0.0, np.zeros(12), np.zeros(4), np.zeros(12), None, {"lam": math.nan})
    with f.open("rb") as fh:
        for _, ch, msg in make_reader(fh).iter_messages():
            assert b"NaN" not in msg.data and b"Infinity" not in msg.data, ch.topic
            data = json.loads(msg.data)
            if ch.topic == TOPIC_REFERENCE:
                assert data["T1_ff"] is None
            if ch.topic == TOPIC_CONTROLLER:
                assert data["lam"] is None


def test_bad_log_arguments(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        FlightLog(tmp_path / "no" / "such.mcap")
    with pytest.raises(ValueError, match="flush_every"):
        FlightLog(tmp_path / "x.mcap", flush_every=0)
    log = FlightLog(tmp_path / "y.mcap")
    with pytest.raises(ValueError, match="12 entries"):
        log.step(0.0, np.zeros(11), np.zeros(4))
    log.close()
    with pytest.raises(ValueError, match="closed"):
        log.step(0.0, np.zeros(12), np.zeros(4))


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux's")
def test_writer_runs_idle_and_is_raised_while_it_lags(tmp_path: Path) -> None:
    """The writer process runs at SCHED_IDLE (the loop keeps the cores); stopped so that it lags
    more than WRITER_LAG_S of flight, it is raised to SCHED_OTHER, and back to idle once it has
    caught up; the file is whole. (A fresh process: the writer forks only from one thread.)"""
    code = """
import json, os, signal, sys, time
import numpy as np
from tailsitter_sitl.flightlog import WRITER_LAG_S, FlightLog
log = FlightLog(sys.argv[1], epoch_ns=1_700_000_000 * 10**9)
xi, u, k, seen = np.zeros(12), np.zeros(4), 0, []
def fly(until):
    global k
    while k * 0.004 <= until:
        log.step(k * 0.004, xi, u)
        k += 1
fly(0.0)
pid = log.writer_pid
seen.append(os.sched_getscheduler(pid))
os.kill(pid, signal.SIGSTOP)  # it acknowledges no flush: the lag grows with the flight
fly(WRITER_LAG_S + 1.0)
seen.append(os.sched_getscheduler(pid))
os.kill(pid, signal.SIGCONT)
end = time.monotonic() + 120
while (log.flushed_until or 0.0) < WRITER_LAG_S + 0.5 and time.monotonic() < end:  # its acknowledgement
    time.sleep(0.01)
fly(WRITER_LAG_S + 2.0)
seen.append(os.sched_getscheduler(pid))
log.close()
print(json.dumps([seen, k]))
"""
    def run(prefix: tuple[str, ...], name: str) -> list[int]:
        path = tmp_path / name
        out = subprocess.run([*prefix, sys.executable, "-c", code, str(path)], check=True, cwd=ROOT,
                             timeout=300, capture_output=True, text=True).stdout
        seen, steps = json.loads(out)
        assert len(read_log(path, (TOPIC_STATE,))[TOPIC_STATE]) == steps
        return seen

    from tailsitter_sitl.mavlink_bridge.priority import may_leave_idle, set_idle

    idle, other = os.SCHED_IDLE, os.SCHED_OTHER
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:  # whether this machine lets a process go idle and back at all (a sandbox may refuse both)
        both = set_idle(child.pid, True) and set_idle(child.pid, False)
    finally:
        child.kill()
        child.wait()
    assert run((), "paced.mcap") == ([idle, other, idle] if may_leave_idle() and both else [other] * 3)
    # Without CAP_SYS_NICE (a user's RLIMIT_NICE of 0) Linux refuses the raise: the writer then
    # stays at normal priority all along, never stuck idle on a busy machine.
    drop = ("setpriv", "--bounding-set=-sys_nice", "--inh-caps=-sys_nice")
    if shutil.which("setpriv") and os.geteuid() == 0:
        assert run(("prlimit", "--nice=0:0", *drop), "unprivileged.mcap") == [other] * 3
