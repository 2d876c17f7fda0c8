"""The HIL link, case by case (docs/hardening.md, "The HIL link"): range checks, the time window,
one peer each way. The test is the plant (a UDP socket, pymavlink framing) of a real controller
process, or the stray sender beside a real plant process.

Every "not answered" is shown by a handshake: the stray datagram goes first, then a real state
from the plant, whose answer arrives; an answer to the stray would have been sent before it.
"""

from __future__ import annotations

import json
import socket
import subprocess
import threading
import time

import numpy as np
import pytest
from _proc import udp_ports
from pymavlink.dialects.v20 import common as ml

from tailsitter_sitl.controller.flat import flat_state
from tailsitter_sitl.mavlink_bridge import wire
from tailsitter_sitl.mavlink_bridge.gcs import GroundStation
from tailsitter_sitl.missions.paths import get_path
from tailsitter_sitl.rig import Rig, free_udp_ports, tailsitter
from tailsitter_sitl.vehicle.airframe import load_airframe
from tailsitter_sitl.vehicle.geodesy import Home

AF = load_airframe()
PATH = get_path("ascending-turn")
XI0 = flat_state(PATH.sigma(0.0), AF)


class PlantEnd:
    """A plant's end of the controller's HIL link (ids 1/25 unless told otherwise)."""

    def __init__(self, port: int, sysid: int = 1, compid: int = 25) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(5.0)
        self.dest = ("127.0.0.1", port)
        self.mav = ml.MAVLink(None, sysid, compid)

    def state(self, usec: int, **fields) -> bytes:
        kw = wire.state_to_hil(XI0, usec, Home()).as_kwargs()
        kw.update(fields)
        return self.mav.hil_state_quaternion_encode(**kw).pack(self.mav)

    def send(self, pkt: bytes) -> None:
        self.sock.sendto(pkt, self.dest)

    def answer(self, usec: int):
        """The HIL_ACTUATOR_CONTROLS for ``usec`` (anything else received is returned in ``extra``)."""
        while True:
            data, _ = self.sock.recvfrom(65535)
            for m in ml.MAVLink(None).parse_buffer(data) or ():
                if m.get_type() == "HIL_ACTUATOR_CONTROLS" and m.time_usec == usec:
                    return m

    def exchange(self, usec: int, **fields):
        self.send(self.state(usec, **fields))
        return self.answer(usec)

    def pending(self) -> list:
        """Everything already waiting on the socket (never blocks)."""
        self.sock.setblocking(False)
        out = []
        try:
            while True:
                data, _ = self.sock.recvfrom(65535)
                out += ml.MAVLink(None).parse_buffer(data) or []
        except BlockingIOError:
            pass
        finally:
            self.sock.settimeout(5.0)
        return out

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(scope="module")
def face():
    rig = Rig(("--controller", "csfl", "--path", "ascending-turn"), plant=False)
    gcs = GroundStation(rig.gcs_url, alive=rig.children.check)
    plant = PlantEnd(rig.hil_port)
    try:
        gcs.wait_heartbeat()
        usec = 4000
        for _ in range(100):  # the node may still be taking the port over from the boot announcer
            try:
                plant.exchange(usec)
                break
            except TimeoutError:
                continue
        yield {"rig": rig, "gcs": gcs, "plant": plant, "usec": usec}
    finally:
        plant.close()
        gcs.close()
        rig.stop()


def _next(face) -> int:
    face["usec"] += 4000
    return face["usec"]


BAD = {  # field overrides -> the reason's words in the STATUSTEXT
    "altitude -2^31 mm": ({"alt": -(2**31)}, "altitude"),
    "latitude 91 deg": ({"lat": 910_000_000}, "lat/lon"),
    "200 km from home": ({"lat": round((Home().lat + 1.8) * 1e7)}, "km from home"),
    "quaternion norm 2": ({"attitude_quaternion": [2.0, 0.0, 0.0, 0.0]}, "norm"),
    "NaN quaternion": ({"attitude_quaternion": [float("nan"), 0.0, 0.0, 0.0]}, "norm"),
    "body rate 1e4 rad/s": ({"rollspeed": 1e4}, "body rate"),
    "infinite yaw rate": ({"yawspeed": float("inf")}, "body rate"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_state_is_answered_with_the_held_input_and_keeps_the_clock(face, case):
    fields, words = BAD[case]
    plant, gcs = face["plant"], face["gcs"]
    good = face["usec"]
    n = len(gcs.statustexts)
    bad_usec = _next(face)
    held = plant.exchange(bad_usec, **fields)
    assert held.time_usec == bad_usec and all(np.isfinite(held.controls))
    assert gcs.wait_text(words, 3.0, since=n) is not None, gcs.statustexts[n:]
    # The clock did not move: the same time stamp is taken when it comes with a good state...
    good_answer = plant.exchange(bad_usec)
    assert good_answer.time_usec == bad_usec
    # ... and the telemetry re-packed from the last good state is sane (the controller is alive).
    pos = gcs.recv("GLOBAL_POSITION_INT", 3.0)
    assert pos is not None and abs(pos.lat - round(Home().lat * 1e7)) < 10_000
    assert good < bad_usec


def test_time_stamps_outside_the_window_are_not_taken(face):
    plant, gcs = face["plant"], face["gcs"]
    last = face["usec"]
    for usec in (2**64 - 1, 2**40 + 1, last + 60_000_000):  # beyond the range, beyond the window
        ans = plant.exchange(usec)
        assert ans.time_usec == usec
    # The link's clock is still the last good one: its next state is answered as a new state.
    assert plant.exchange(_next(face)).time_usec == face["usec"]
    st = _stats_now(gcs)
    assert st is not None


def test_a_consistent_jump_of_the_clock_is_taken_after_a_run(face):
    """A real-time plant after a long stall: RESYNC_RUN consecutive states agreeing on a clock more
    than the window ahead re-synchronise the link (said in a STATUSTEXT); fewer do not."""
    from tailsitter_sitl.mavlink_bridge.hil import RESYNC_RUN, TIME_WINDOW_USEC

    plant, gcs = face["plant"], face["gcs"]
    n = len(gcs.statustexts)
    jump = face["usec"] + 2 * TIME_WINDOW_USEC
    for k in range(RESYNC_RUN):
        plant.exchange(jump + 4000 * k)
    assert gcs.wait_text("HIL clock re-synchronised", 3.0, since=n) is not None
    face["usec"] = jump + 4000 * (RESYNC_RUN - 1)
    # the new clock is the link's: a state just before it is now stale (not answered), the next
    # one is taken; everything received up to that answer is read
    stale = face["usec"] - 2000
    plant.send(plant.state(stale))
    usec = _next(face)
    plant.send(plant.state(usec))
    seen = []
    while usec not in seen:
        data, _ = plant.sock.recvfrom(65535)
        seen += [m.time_usec for m in ml.MAVLink(None).parse_buffer(data) or ()
                 if m.get_type() == "HIL_ACTUATOR_CONTROLS"]
    assert stale not in seen


def _stats_now(gcs: GroundStation):
    """A clean request answered (SYS_STATUS now)."""
    assert gcs.command(ml.MAV_CMD_REQUEST_MESSAGE, ml.MAVLINK_MSG_ID_SYS_STATUS) == ml.MAV_RESULT_ACCEPTED
    return gcs.recv("SYS_STATUS", 3.0)


def test_a_stray_plant_is_not_answered_and_cannot_restart_the_link(face):
    plant, gcs = face["plant"], face["gcs"]
    stray = PlantEnd(face["rig"].hil_port)
    wrong_ids = PlantEnd(face["rig"].hil_port, sysid=1, compid=1)
    try:
        last = face["usec"]
        stray.send(stray.state(0))  # a "restart" from another address
        stray.send(stray.state(last + 4000))
        stray.send(stray.state(2**40))  # a huge time stamp that would stall a naive clock
        usec = _next(face)
        assert plant.exchange(usec).time_usec == usec  # the handshake
        assert stray.pending() == []  # nothing was answered to the stray
        assert gcs.wait_text("Plant restarted", 0.0) is None
        # The same peer with another system/component id: ignored (and not answered).
        wrong_ids.sock.close()
        plant.send(wrong_ids.mav.hil_state_quaternion_encode(
            **wire.state_to_hil(XI0, usec + 4000, Home()).as_kwargs()).pack(wrong_ids.mav))
        usec2 = _next(face)
        assert plant.exchange(usec2).time_usec == usec2
        assert [m for m in plant.pending() if m.get_type() == "HIL_ACTUATOR_CONTROLS"] == []
    finally:
        stray.close()


def test_a_restart_is_recognised_from_the_locked_peer(face):
    plant, gcs = face["plant"], face["gcs"]
    n = len(gcs.statustexts)
    assert plant.exchange(0).time_usec == 0  # the same plant's clock back at 0: a restart
    assert gcs.wait_text("Plant restarted", 3.0, since=n) is not None
    face["usec"] = 0
    assert plant.exchange(_next(face)).time_usec == 4000


def test_a_stray_answer_cannot_release_or_redirect_the_plant(tmp_path):
    rig = Rig(("--controller", "csfl", "--path", "ascending-turn"),
              ("--path", "ascending-turn", "--no-noise"))
    gcs = GroundStation(rig.gcs_url, alive=rig.children.check)
    stray = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stray.bind(("127.0.0.1", 0))
    mav = ml.MAVLink(None, 1, 1)  # even with the controller's ids
    try:
        gcs.wait_heartbeat()
        assert gcs.recv("SYS_STATUS", 5.0, cond=lambda m: m.onboard_control_sensors_health != 0)
        port = udp_ports(rig.plant.pid).pop()
        armed = ml.MAV_MODE_FLAG_SAFETY_ARMED
        for k in range(0, 200):  # armed answers for every time stamp near the plant's clock
            stray.sendto(mav.hil_actuator_controls_encode(k * 4000, [1.0] * 16, armed, 1).pack(mav),
                         ("127.0.0.1", port))
        # The plant still talks to the controller: fresh states keep the link healthy for 2 s.
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0:
            st = gcs.recv("SYS_STATUS", 2.0)
            assert st is not None and st.onboard_control_sensors_health != 0
    finally:
        stray.close()
        gcs.close()
        rig.stop()
    summary = rig.log()["summary"]
    assert summary["steps"] == 0 and summary["release_usec"] is None  # never released
    assert "released" not in rig.stderr("plant")


def test_a_stray_with_the_plant_ids_cannot_take_the_hil_port_before_the_plant(tmp_path):
    """``tailsitter launch`` pins its controller's HIL link to its own plant's address (``--hil-peer``,
    ``--source-port``): a stray sending well-formed states with the plant's ids (1/25) to the HIL
    port from before the launch and all through it is never answered, and the launch flies its
    plant (unpinned, the stray took the port first: the plant was never answered, and the
    controller was armed and released on the stray's states)."""
    hil, gcs, api = free_udp_ports(3)
    stray = PlantEnd(hil)
    stop = threading.Event()

    def spam() -> None:
        k = 0
        while not stop.is_set():
            stray.send(stray.state(4000 * k))
            k += 1
            time.sleep(0.004)

    sender = threading.Thread(target=spam, daemon=True)
    sender.start()
    try:
        r = subprocess.run(tailsitter("launch", "--duration", "1", "--no-noise", "--json", "--timeout", "60",
                                      "--log-dir", str(tmp_path), "--hil-port", str(hil),
                                      "--gcs-url", f"udpout:127.0.0.1:{gcs}",
                                      "--api-url", f"udpout:127.0.0.1:{api}"),
                           capture_output=True, text=True, timeout=300)
    finally:
        stop.set()
        sender.join(2.0)
    answers = [m for m in stray.pending() if m.get_type() == "HIL_ACTUATOR_CONTROLS"]
    stray.close()
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s["status"] == "ok" and s["steps"] == 250
    ctrl = json.loads((tmp_path / "controller.json").read_text())
    # the stray's datagrams reached the pinned port and were dropped unparsed; how many depends on how
    # long the controller lived beside the stray (one every 4 ms): 96 once in a fresh-clone suite on a
    # quick machine, so no count is asked beyond that some came
    assert ctrl["hil_foreign"] > 0
    assert ctrl["hil"]["plant_restarts"] == 0 and answers == []
