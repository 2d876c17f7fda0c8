"""Each end of the HIL link on its own, with pymavlink framing real packets on the other end.

* The controller process, fed HIL_STATE_QUATERNION by the test: one answer per state echoing
  time_usec, a repeated state answered again with the same bytes, an older state ignored,
  SAFETY_ARMED only once armed and in Mission, LOCKSTEP flag.
* The plant process, answered by the test: HEARTBEAT, states stamped k * 4000 µs, held on the
  launcher until an armed answer, a state resent when no answer comes.
"""

import json
import socket
import subprocess
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as ml

from tailsitter_sitl.controller.flat import flat_state
from tailsitter_sitl.mavlink_bridge import wire
from tailsitter_sitl.mavlink_bridge.gcs import GroundStation
from tailsitter_sitl.missions.missionfile import path_items
from tailsitter_sitl.missions.paths import get_path
from tailsitter_sitl.rig import Rig, free_udp_ports, tailsitter
from tailsitter_sitl.vehicle.airframe import load_airframe
from tailsitter_sitl.vehicle.geodesy import Home

AF = load_airframe()
PATH = get_path("ascending-turn")


class FakePlantEnd:
    """The test's end of the controller's HIL link: a UDP socket and a pymavlink codec."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(2.0)
        self.dest = ("127.0.0.1", port)
        self.mav = ml.MAVLink(None, 1, 25)

    def state_bytes(self, usec: int) -> bytes:
        h = wire.state_to_hil(flat_state(PATH.sigma(0.0), AF), usec, Home())
        return self.mav.hil_state_quaternion_encode(**h.as_kwargs()).pack(self.mav)

    def exchange(self, pkt: bytes, expect: bool = True):
        self.sock.sendto(pkt, self.dest)
        try:
            data, _ = self.sock.recvfrom(65535)
        except TimeoutError:
            assert not expect, "no answer"
            return None, None
        msgs = ml.MAVLink(None).parse_buffer(data)
        return msgs[0], data

    def close(self) -> None:
        self.sock.close()


@pytest.fixture()
def controller_face():
    rig = Rig(("--path", "ascending-turn"), plant=False)
    end = FakePlantEnd(rig.hil_port)
    gcs = GroundStation(rig.gcs_url)
    try:
        gcs.wait_heartbeat(15.0)
        yield end, gcs
    finally:
        end.close()
        gcs.close()
        rig.stop()


def test_controller_answers_once_per_state(controller_face):
    end, gcs = controller_face
    first = None
    for _ in range(50):  # the controller may still be binding its socket
        first, raw = end.exchange(end.state_bytes(4000), expect=False)
        if first is not None:
            break
        time.sleep(0.1)
    assert first.get_type() == "HIL_ACTUATOR_CONTROLS" and first.time_usec == 4000
    assert first.flags & 1 and not first.mode & 128  # lockstep, disarmed
    assert list(first.controls) == [0.0] * 16
    again, raw2 = end.exchange(end.state_bytes(4000))  # a resent state: the cached answer again
    assert raw2 == raw
    ans, _ = end.exchange(end.state_bytes(8000))
    assert ans.time_usec == 8000
    end.sock.settimeout(0.3)
    stale, _ = end.exchange(end.state_bytes(4000), expect=False)  # older than the last: ignored
    assert stale is None
    end.sock.settimeout(2.0)
    assert gcs.upload(path_items(PATH, Home(), 3)) == 0
    end.exchange(end.state_bytes(12000))  # the link is alive: arming is allowed
    assert gcs.arm() == 0
    ans, _ = end.exchange(end.state_bytes(16000))
    assert not ans.mode & 128  # armed on the launcher: not live until Mission starts
    assert gcs.start_mission() == 0
    ans, _ = end.exchange(end.state_bytes(20000))
    assert ans.mode & 128 and ans.mode & 4 and ans.time_usec == 20000
    u = wire.controls_to_input(ans.controls, AF)
    from tailsitter_sitl.controller.registry import make_controller

    expected = make_controller("open-loop", PATH, AF, 250.0).step(0.0, flat_state(PATH.sigma(0.0), AF))
    assert u == pytest.approx(expected, rel=1e-5)  # t = 0 at the release
    # A restarted plant (its clock back at 0) is answered, disarmed, instead of being ignored.
    ans, _ = end.exchange(end.state_bytes(0))
    assert ans.time_usec == 0 and not ans.mode & 128
    assert gcs.wait_text("Plant restarted", 2.0)


def test_arming_reads_a_plant_heartbeat_queued_behind_resent_states(controller_face):
    """A controller started beside a flying plant (docs/hardening.md, "Restarts"): in lockstep the
    plant's resent states queue up while the controller starts, and its HEARTBEAT (released) comes
    behind them. The loop reads one HIL datagram per wake-up; an ARM served meanwhile must still
    see that HEARTBEAT, sent before the command, and be denied."""
    end, gcs = controller_face
    for _ in range(50):  # the controller may still be binding its socket
        first, _ = end.exchange(end.state_bytes(4000), expect=False)
        if first is not None:
            break
        time.sleep(0.1)
    assert first is not None
    assert gcs.upload(path_items(PATH, Home(), 3)) == 0
    usec = 4000
    for _ in range(12):  # the plant's step measured: nothing else refuses the arm
        usec += 4000
        end.exchange(end.state_bytes(usec))
    resent = end.state_bytes(usec)
    for _ in range(300):  # the queue a controller finds when it starts beside a waiting plant
        end.sock.sendto(resent, end.dest)
    released = end.mav.heartbeat_encode(ml.MAV_TYPE_VTOL_DUOROTOR, ml.MAV_AUTOPILOT_INVALID,
                                        ml.MAV_MODE_FLAG_SAFETY_ARMED, 0, ml.MAV_STATE_ACTIVE)
    end.sock.sendto(released.pack(end.mav), end.dest)
    n = len(gcs.statustexts)
    assert gcs.arm() == ml.MAV_RESULT_DENIED
    text = gcs.wait_text("Arming denied", 1.0, since=n)
    assert text is not None and "already off its launcher" in text


def test_plant_heartbeat_states_launcher_and_resend(tmp_path):
    port, = free_udp_ports(1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(120.0)  # a hang guard: the plant's start took over 10 s on a busy machine
    plant = subprocess.Popen(tailsitter("sitl", "--url", f"udpout:127.0.0.1:{port}", "--no-noise",
                                        "--resend-timeout", "0.1", "--steps", "3", "--log",
                                        str(tmp_path / "p.npz")),
                             stderr=subprocess.PIPE, text=True)
    mav = ml.MAVLink(None, 1, 1)
    seen_hb, states = False, []
    try:
        while len(states) < 2 or not seen_hb:
            data, addr = sock.recvfrom(65535)
            for m in ml.MAVLink(None).parse_buffer(data) or ():
                if m.get_type() == "HEARTBEAT":
                    seen_hb = True
                    assert (m.type, m.get_srcComponent()) == (19, 25)
                elif m.get_type() == "HIL_STATE_QUATERNION":
                    states.append((time.monotonic(), m))
        assert states[0][1].time_usec == 0 and states[1][1].time_usec == 0  # resent, unanswered
        assert states[1][0] - states[0][0] >= 0.05
        xi0 = flat_state(PATH.sigma(0.0), AF)
        held = wire.hil_to_state(states[0][1], Home())
        assert held[0:3] == pytest.approx(xi0[0:3], abs=0.01)
        s0 = states[0][1]
        assert 990 < np.linalg.norm([s0.xacc, s0.yacc, s0.zacc]) < 1010  # on the launcher: 1 g of reaction
        controls = wire.input_to_controls(np.zeros(4), AF)
        usec = 0
        sock.settimeout(1.0)
        for armed in (False, True, True, True):  # one held step, then the release and 3 steps
            sock.sendto(mav.hil_actuator_controls_encode(usec, controls, 1 | (128 if armed else 0), 1)
                        .pack(mav), addr)
            nxt = None
            while nxt is None:
                try:
                    data, _ = sock.recvfrom(65535)
                except TimeoutError:
                    break  # the plant stopped after its 3 steps
                for x in ml.MAVLink(None).parse_buffer(data) or ():
                    if x.get_type() == "HIL_STATE_QUATERNION" and x.time_usec > usec:
                        nxt = x
            if nxt is None:
                break
            assert nxt.time_usec == usec + 4000
            usec = nxt.time_usec
        assert usec == 12000
        plant.wait(10)
    finally:
        if plant.poll() is None:
            plant.kill()
        sock.close()
    assert plant.returncode == 0, plant.stderr.read()
    log = np.load(tmp_path / "p.npz")
    assert log["xi"].shape == (3, 12) and np.array_equal(log["xi"][0], log["launch_state"])
    assert np.isnan(log["late"]).all() and log["late"].shape == (3,)  # lockstep: no tick to be late for


@pytest.mark.parametrize("seed", [None, 3])
def test_plant_starts_at_its_spawn_state_plus_the_seed_bias(tmp_path, seed):
    """``--spawn`` is the launcher's state; the plant adds the eq (28) bias of ``--seed`` to it, as the
    in-process loop does to Xi[sigma_d(0)] (tailsitter.simulate.initial_state)."""
    from tailsitter_sitl.launch import reference_spawn, spawn_option
    from tailsitter_sitl.simulate import initial_state

    ref = get_path("acrobatic-turn")
    spawn = reference_spawn(ref, AF)
    port, = free_udp_ports(1)
    noise = ["--no-noise"] if seed is None else ["--seed", str(seed)]
    r = subprocess.run(tailsitter("sitl", "--url", f"udpout:127.0.0.1:{port}", spawn_option(spawn),
                                  *noise, "--steps", "0", "--log", str(tmp_path / "p.npz")),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    log = np.load(tmp_path / "p.npz")
    assert np.array_equal(log["launch_state"], initial_state(ref, AF, seed))
    assert log["xi"].shape == (0, 12)


def test_realtime_release_on_a_late_answer_is_a_flight_step_on_a_held_input(tmp_path):
    """In real time an armed answer that comes a tick late still releases the plant (the freshest
    input, for an older state): that step is flown, logged with rtt NaN, and counted in
    ``missed_in_flight``, like every later tick whose answer was not there (the launch summary's
    "M in flight" is the count of the log's NaN rows)."""
    port, = free_udp_ports(1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(120.0)  # a hang guard: the plant's start took over 10 s on a busy machine
    # a quarter of real time: a 16 ms tick, so the answers after the release are on time on a busy machine
    plant = subprocess.Popen(tailsitter("sitl", "--url", f"udpout:127.0.0.1:{port}", "--no-noise",
                                        "--realtime", "0.25", "--steps", "4", "--json", "--log",
                                        str(tmp_path / "p.npz")),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t_start = time.monotonic()
    mav = ml.MAVLink(None, 1, 1)
    controls = wire.input_to_controls(np.zeros(4), AF)

    def answer(usec: int, addr) -> None:
        sock.sendto(mav.hil_actuator_controls_encode(usec, controls, 1 | 128, 1).pack(mav), addr)

    try:
        late_sent, answered = False, -1
        while plant.poll() is None:
            try:
                data, addr = sock.recvfrom(65535)
            except TimeoutError:
                break
            for m in ml.MAVLink(None).parse_buffer(data) or ():
                if m.get_type() != "HIL_STATE_QUATERNION":
                    continue
                if not late_sent:
                    if m.time_usec >= 4000:  # the tick of state 0 is over: answer state 0 now, late
                        answer(0, addr)
                        late_sent, answered = True, m.time_usec  # (this tick's state stays unanswered)
                elif m.time_usec > answered:  # after the release: every state at once
                    answer(m.time_usec, addr)
                    answered = m.time_usec
            sock.settimeout(2.0)
        out, err = plant.communicate(timeout=30)
        lived = time.monotonic() - t_start
    finally:
        if plant.poll() is None:
            plant.kill()
        sock.close()
    assert plant.returncode == 0, err
    s = json.loads(out)
    rtt = np.load(tmp_path / "p.npz")["rtt"]
    assert s["release_usec"] == 0 and s["steps"] == 4 == len(rtt)
    assert np.isnan(rtt[0])  # the release step: flown on the late answer
    assert s["missed_in_flight"] == int(np.isnan(rtt).sum()) <= s["missed"], s
    late = np.load(tmp_path / "p.npz")["late"]  # each state left at or after its tick: a lag, not a clock
    assert late.shape == rtt.shape and np.all(late >= 0.0) and np.all(late < lived), late
