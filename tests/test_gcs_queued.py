"""The scripted ground station reads what is already queued on its link without waiting: regress
decides a flight's end from it once the plant has exited (a busy machine leaves the vehicle's
MISSION_CURRENT COMPLETE unread behind telemetry: "no MISSION_CURRENT COMPLETE" was reported for a
mission the controller had completed, regress --jobs 2 beside two busy processes)."""

import socket

from pymavlink.dialects.v20 import common as ml

from tailsitter_sitl.mavlink_bridge.gcs import GroundStation


def _frames(sysid: int, n_telemetry: int) -> list[bytes]:
    mav = ml.MAVLink(None, srcSystem=sysid, srcComponent=1)
    out = [ml.MAVLink_attitude_message(k, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(mav) for k in range(n_telemetry)]
    out.append(ml.MAVLink_mission_current_message(20, 21, ml.MISSION_STATE_COMPLETE).pack(mav))
    out.append(ml.MAVLink_mission_item_reached_message(20).pack(mav))
    return out


def test_read_queued_reads_everything_waiting_and_notes_the_completion():
    gcs = GroundStation("udpin:127.0.0.1:0")
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for other in _frames(7, 3)[-2:-1]:  # COMPLETE from another system: not the vehicle's
                tx.sendto(other, ("127.0.0.1", gcs.port))
            gcs.read_queued()
            assert not gcs.completed and gcs.progress == [(20, 21, ml.MISSION_STATE_COMPLETE)]
            for frame in _frames(1, 200):  # the vehicle's: 200 telemetry frames ahead of its COMPLETE
                tx.sendto(frame, ("127.0.0.1", gcs.port))
            assert not gcs.completed
            gcs.read_queued()  # (loopback UDP: a datagram is queued when sendto returns)
        assert gcs.completed and gcs.reached == [20]
        assert gcs.last["ATTITUDE"].time_boot_ms == 199
        gcs.read_queued()  # nothing waiting: returns at once
    finally:
        gcs.close()
