"""Either process killed with SIGKILL in flight and started again (docs/hardening.md, "Restarts").

* The controller: the plant says on stderr that its controller is gone (in lockstep it waits,
  in real time it holds the fail-safe input); a new controller on the same port reads the plant's
  HEARTBEAT (released) and refuses to arm, saying why, instead of treating a flying plant as one
  on its launcher.
* The plant: the controller says the HIL link is lost (a CRITICAL STATUSTEXT); a new plant is
  recognised as a restart (its clock back at 0, from a new address after the old one went
  silent): the vehicle is disarmed, on the launcher, and flies again.
"""

from __future__ import annotations

import signal
import time

import pytest
from pymavlink.dialects.v20 import common as ml

from tailsitter_sitl.mavlink_bridge.gcs import GroundStation
from tailsitter_sitl.missions.missionfile import path_items
from tailsitter_sitl.missions.paths import get_path
from tailsitter_sitl.rig import Rig
from tailsitter_sitl.vehicle.geodesy import Home

ITEMS = path_items(get_path("ascending-turn"), Home(), 3)


def _controller_argv(rig: Rig) -> list[str]:
    gcs, api = rig.gcs_url.rsplit(":", 1)[1], rig.api_url.rsplit(":", 1)[1]
    return ["controller", "--hil-url", rig.hil_url, "--gcs-url", f"udpout:127.0.0.1:{gcs}",
            "--api-url", f"udpout:127.0.0.1:{api}", "--stats", str(rig.controller_stats),
            "--controller", "csfl", "--path", "ascending-turn", "--hil-peer", f"127.0.0.1:{rig.plant_port}"]


def _kill(rig: Rig, name: str) -> None:
    """SIGKILL child ``name`` and forget it (the supervisor's liveness checks are of the others)."""
    p = rig.children.children.pop(name)
    p.send_signal(signal.SIGKILL)
    p.wait()


def _fly(rig: Rig, gcs: GroundStation) -> None:
    gcs.wait_heartbeat()
    assert gcs.upload(ITEMS) == 0
    gcs.arm_when_ready(time.monotonic() + 30.0)
    assert gcs.start_mission() == ml.MAV_RESULT_ACCEPTED
    rig.children.wait_line("plant", "released from the launcher", 60.0)


@pytest.mark.parametrize("realtime", [False, True], ids=["lockstep", "realtime"])
def test_controller_killed_in_flight_and_restarted(realtime):
    plant_args = ("--path", "ascending-turn", "--no-noise") + (("--realtime",) if realtime else ())
    ctrl_args = ("--controller", "csfl", "--path", "ascending-turn") + (("--realtime",) if realtime else ())
    rig = Rig(ctrl_args, plant_args)
    gcs = GroundStation(rig.gcs_url, alive=rig.children.check)
    try:
        _fly(rig, gcs)
        _kill(rig, "controller")
        gone = "holding the fail-safe input (motors off, elevons neutral)" if realtime else "waiting for it"
        rig.children.wait_line("plant", f"no answer from the controller for 0.5 s: {gone}", 30.0)
        argv = _controller_argv(rig) + (["--realtime"] if realtime else [])
        rig.controller = rig.children.start("controller", argv)
        gcs.wait_heartbeat()
        rig.children.wait_line("plant", "the controller answers again", 60.0)
        # The plant's heartbeat (sent at once on the first answer) says it is released.
        n = len(gcs.statustexts)
        for _ in range(50):
            result = gcs.arm()
            if result == ml.MAV_RESULT_DENIED and gcs.wait_text("already off its launcher", 0.5, since=n):
                break
        assert result == ml.MAV_RESULT_DENIED
        text = gcs.wait_text("Arming denied", 1.0, since=n)
        assert text is not None and "restart the plant" in text
        hb = gcs.recv("HEARTBEAT", 3.0, cond=lambda m: m.get_srcComponent() == 1)
        assert not hb.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED
    finally:
        gcs.close()
        rig.stop()


def test_plant_killed_in_flight_and_restarted():
    rig = Rig(("--controller", "csfl", "--path", "ascending-turn"),
              ("--path", "ascending-turn", "--no-noise"))
    gcs = GroundStation(rig.gcs_url, alive=rig.children.check)
    try:
        _fly(rig, gcs)
        n = len(gcs.statustexts)
        _kill(rig, "plant")
        assert gcs.wait_text("HIL link lost: no plant state for 1 s", 10.0, since=n) is not None
        assert gcs.last["STATUSTEXT"].severity == ml.MAV_SEVERITY_CRITICAL or any(
            "HIL link lost" in t for t in gcs.statustexts[n:])
        rig.start_plant()
        assert gcs.wait_text("Plant restarted: on the launcher, disarmed (flight ended)", 30.0, since=n)
        hb = gcs.recv("HEARTBEAT", 3.0, cond=lambda m: m.get_srcComponent() == 1)
        assert not hb.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED
        # and it flies again from the new plant's launcher
        gcs.arm_when_ready(time.monotonic() + 30.0)
        assert gcs.start_mission() == ml.MAV_RESULT_ACCEPTED
        rig.children.wait_line("plant", "released from the launcher", 60.0)
    finally:
        gcs.close()
        rig.stop()
    assert rig.stats()["hil"]["plant_restarts"] == 1
