"""The start handshake and one HIL port per pair, with real processes and real sockets.

* ``tailsitter controller`` announces itself with BOOT heartbeats (and a STATUSTEXT) before its
  loop's STANDBY ones; ``GroundStation.wait_heartbeat`` waits through BOOT for the ready one.
* A child that dies while booting is reported at once with its last error lines, not as a
  missing heartbeat; a BOOT stream that goes silent is reported as such.
* A HIL port in use is refused as exactly that by the controller and by ``tailsitter launch``; udpin
  sockets (the bridge's links and the scripted ground station) bind without SO_REUSEADDR, so a
  second one on the same port fails instead of taking the first one's datagrams.
"""

from __future__ import annotations

import os
import socket
import subprocess
import tempfile
import threading
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as ml

from tailsitter_sitl.launch import BOOT_LINE
from tailsitter_sitl.mavlink_bridge import gcs as gcs_module
from tailsitter_sitl.mavlink_bridge.gcs import GcsError, GroundStation
from tailsitter_sitl.mavlink_bridge.link import Link, LinkError
from tailsitter_sitl.supervisor import ChildDied, Supervisor, free_udp_ports, tailsitter


def _controller_argv(hil: int, gcs: int, api: int, *extra: str) -> list[str]:
    return ["controller", "--path", "ascending-turn", "--controller", "csfl",
            "--hil-url", f"udpin:127.0.0.1:{hil}", "--gcs-url", f"udpout:127.0.0.1:{gcs}",
            "--api-url", f"udpout:127.0.0.1:{api}", *extra]


def test_controller_boots_then_is_ready(tmp_path):
    hil, gcs, api = free_udp_ports(3)
    g = GroundStation(f"udpin:127.0.0.1:{gcs}")
    seen: list[int] = []
    with Supervisor(tmp_path) as sup:
        sup.start("controller", _controller_argv(hil, gcs, api))
        g.alive = sup.check
        orig = g.recv

        def recv(types=None, timeout=1.0, cond=None):  # record every heartbeat's status, in order
            m = orig(types, timeout, cond)
            if m is not None and m.get_type() == "HEARTBEAT":
                seen.append(m.system_status)
            return m

        g.recv = recv
        booted: list = []
        hb = g.wait_heartbeat(on_boot=booted.append)
        assert hb.system_status == ml.MAV_STATE_STANDBY and hb.type == 19
        assert seen[0] == ml.MAV_STATE_BOOT and booted and booted[0].system_status == ml.MAV_STATE_BOOT
        assert ml.MAV_STATE_BOOT not in seen[seen.index(ml.MAV_STATE_STANDBY):]  # BOOT only before
        assert any("booting" in t for t in g.statustexts)
        assert BOOT_LINE in sup.err("controller").read_text()
        g.params()  # the node's loop serves the ground station now
    g.close()


def test_a_controller_dying_while_booting_is_reported_at_once(tmp_path):
    hil, gcs, api = free_udp_ports(3)
    g = GroundStation(f"udpin:127.0.0.1:{gcs}")
    with Supervisor(tmp_path) as sup:
        sup.start("controller", _controller_argv(hil, gcs, api, "--log", "/nonexistent-dir/x.mcap"))
        g.alive = sup.check
        with pytest.raises(ChildDied, match=r"controller process exited with code 2: .*folder "
                                             r"/nonexistent-dir does not exist"):
            g.wait_heartbeat()
    g.close()


def test_a_boot_stream_that_goes_silent_is_given_up(monkeypatch):
    monkeypatch.setattr(gcs_module, "SILENCE_S", 0.5)
    port, = free_udp_ports(1)
    g = GroundStation(f"udpin:127.0.0.1:{port}")
    fake = Link(f"udpout:127.0.0.1:{port}", 1, 1)
    fake.send(fake.mav.heartbeat_encode(19, 0, 0, 12, ml.MAV_STATE_BOOT))  # one BOOT, then nothing
    try:
        with pytest.raises(GcsError, match="went silent while booting"):
            g.wait_heartbeat(timeout=30.0)
    finally:
        fake.close()
        g.close()


def test_hil_port_in_use_is_said_so(tmp_path):
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", 0))
    port = holder.getsockname()[1]
    _, gcs, api = free_udp_ports(3)
    try:
        r = subprocess.run(tailsitter(*_controller_argv(port, gcs, api)), capture_output=True, text=True,
                           timeout=300)
        assert r.returncode == 2 and f"HIL port {port} is in use" in r.stderr, r.stderr
        r = subprocess.run(tailsitter("launch", "--hil-port", str(port), "--log-dir", str(tmp_path),
                                      "--gcs-url", f"udpout:127.0.0.1:{gcs}", "--api-url",
                                      f"udpout:127.0.0.1:{api}"),
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert f"HIL port {port} is in use" in r.stderr
    finally:
        holder.close()


def test_a_second_launch_on_a_running_pair_s_port_fails_and_leaves_it_alone(tmp_path):
    hil, gcs, api = free_udp_ports(3)
    _, gcs2, api2 = free_udp_ports(3)
    with Supervisor(tmp_path) as sup:
        first = sup.start("controller", _controller_argv(hil, gcs, api))
        sup.wait_line("controller", BOOT_LINE)  # it holds the port from here on
        with tempfile.TemporaryDirectory() as tmp:
            argv = tailsitter("launch", "--hil-port", str(hil), "--log-dir", tmp, "--gcs-url",
                              f"udpout:127.0.0.1:{gcs2}", "--api-url", f"udpout:127.0.0.1:{api2}")
            r = subprocess.run(argv, capture_output=True, text=True, timeout=300)
            assert r.returncode == 2 and f"HIL port {hil} is in use" in r.stderr, r.stderr
            assert not (Path(tmp) / "plant.err").exists()  # no plant was started against it
        r = subprocess.run(tailsitter(*_controller_argv(hil, gcs2, api2)), capture_output=True, text=True,
                           timeout=300)
        assert r.returncode == 2 and f"HIL port {hil} is in use" in r.stderr, r.stderr
        assert first.poll() is None


def test_udpin_links_are_exclusive():
    port, = free_udp_ports(1)
    a = Link(f"udpin:127.0.0.1:{port}", 1, 1)
    try:
        with pytest.raises(LinkError, match="cannot open"):
            Link(f"udpin:127.0.0.1:{port}", 1, 1)
        reuse = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # as pymavlink's mavutil binds
        reuse.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        with pytest.raises(OSError):
            reuse.bind(("127.0.0.1", port))
        reuse.close()
        out = Link(f"udpout:127.0.0.1:{port}", 1, 25)
        out.send(out.mav.heartbeat_encode(6, 8, 0, 0, 0))
        got = []
        for _ in range(50):
            got += a.recv()
            if got:
                break
            threading.Event().wait(0.02)
        assert [m.get_type() for m in got] == ["HEARTBEAT"]  # the one listener gets it
        out.close()
    finally:
        a.close()


def test_ground_station_udpin_is_exclusive():
    port, = free_udp_ports(1)
    g = GroundStation(f"udpin:127.0.0.1:{port}")
    try:
        with pytest.raises(OSError):
            GroundStation(f"udpin:127.0.0.1:{port}")
        with pytest.raises(LinkError):
            Link(f"udpin:127.0.0.1:{port}", 1, 1)
        fake = Link(f"udpout:127.0.0.1:{port}", 1, 1)
        fake.send(fake.mav.heartbeat_encode(19, 0, 0, 12, ml.MAV_STATE_STANDBY))
        assert g.wait_heartbeat(timeout=30.0).system_status == ml.MAV_STATE_STANDBY
        fake.close()
    finally:
        g.close()


def test_ground_station_udpin_binds_its_port_once(monkeypatch):
    """A fork of this process while the ground station sets up its socket (a parallel regression
    starting a child) holds copies of its sockets until the child's exec: the port asked for is
    bound once, by the final socket, so the copy cannot hold it (a close and re-bind failed so)."""
    import time

    from tailsitter_sitl.mavlink_bridge import gcs as gcs_module

    real = gcs_module.mavutil.mavlink_connection
    children = []

    def connect_then_fork(*args, **kwargs):
        conn = real(*args, **kwargs)
        pid = os.fork()
        if pid == 0:  # the child: holds every inherited socket for a while, as before an exec
            time.sleep(1.0)
            os._exit(0)
        children.append(pid)
        return conn

    monkeypatch.setattr(gcs_module.mavutil, "mavlink_connection", connect_then_fork)
    port, = free_udp_ports(1)
    try:
        g = GroundStation(f"udpin:127.0.0.1:{port}")
        assert g.conn.port.getsockname() == ("127.0.0.1", port)
        g.close()
    finally:
        for pid in children:
            os.waitpid(pid, 0)


def test_free_ports_differ_across_threads():
    got: list[list[int]] = []
    lock = threading.Lock()

    def pick() -> None:
        for _ in range(20):
            p = free_udp_ports(3)
            with lock:
                got.append(p)

    threads = [threading.Thread(target=pick) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    flat = [p for ports in got for p in ports]
    assert len(flat) == 240 and len(set(flat)) == 240


def test_ground_station_on_port_zero_listens_where_it_says():
    """regress binds each flight's ground station first, on a port of the kernel's choosing, and tells
    the controller that port (GroundStation.port): datagrams sent there reach it, and no other socket
    can take the port while it is open."""
    g = GroundStation("udpin:127.0.0.1:0")
    try:
        port = g.port
        assert port > 0 and g.conn.port.getsockname() == ("127.0.0.1", port)
        other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        with pytest.raises(OSError):
            other.bind(("127.0.0.1", port))
        mav = ml.MAVLink(None, 1, 1)
        beat = mav.heartbeat_encode(ml.MAV_TYPE_FIXED_WING, ml.MAV_AUTOPILOT_GENERIC, 0, 0, ml.MAV_STATE_BOOT)
        other.sendto(beat.pack(mav), ("127.0.0.1", port))
        other.close()
        assert g.recv("HEARTBEAT", 5.0) is not None
    finally:
        g.close()
