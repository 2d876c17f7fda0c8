"""The telemetry streams are paced (mavlink_bridge/telemetry.py): a service tick sends at most
STREAMS_PER_TICK stream messages (all that were due at once took 1.5-3 ms of the loop, a late answer
to a real-time plant), the most overdue first, and each stream keeps its phase, so that it arrives at
the rate asked even when its interval is no multiple of the tick's. An in-process autopilot, its
ticks driven by a synthetic clock (100 Hz for 10 s), its messages read by a pymavlink ground
station on a real UDP socket after every tick."""

from pymavlink.dialects.v20 import common as ml

from tailsitter_sitl.mavlink_bridge.gcs import GroundStation
from tailsitter_sitl.mavlink_bridge.node import TICK, Autopilot, AutopilotConfig
from tailsitter_sitl.mavlink_bridge.telemetry import STREAMS_PER_TICK
from tailsitter_sitl.supervisor import free_udp_ports
from tailsitter_sitl.vehicle.airframe import load_airframe

RATES = {"SR_SYS_HZ": 15.0, "SR_EXT_HZ": 15.0, "SR_MIS_HZ": 15.0, "SR_HOME_HZ": 15.0}  # 66.7 ms apart
NAMES = {"SYS_STATUS", "EXTENDED_SYS_STATE", "MISSION_CURRENT", "HOME_POSITION"}
SECONDS = 10.0


def test_streams_are_paced_and_keep_their_rates():
    gcs = GroundStation("udpin:127.0.0.1:0")
    ap = Autopilot(AutopilotConfig(load_airframe(), hil_url=f"udpin:127.0.0.1:{free_udp_ports(1)[0]}",
                                   gcs_urls=(f"udpout:127.0.0.1:{gcs.port}",)))
    try:
        for name in ("SR_ATT_HZ", "SR_POS_HZ", "SR_GPS_HZ", "SR_TGT_HZ"):  # (no plant state: not sent)
            assert ap.params.set(name, 0.0) is None
        for name, hz in RATES.items():
            assert ap.params.set(name, hz) is None
        counts = {n: 0 for n in NAMES}
        per_tick = []
        t0 = 1000.0
        for k in range(int(SECONDS / TICK)):
            ap.telemetry.tick(t0 + k * TICK)
            n = 0
            while (m := gcs.conn.recv_match(blocking=False)) is not None:  # (loopback: already queued)
                if m.get_type() in counts:
                    counts[m.get_type()] += 1
                    n += 1
            per_tick.append(n)
    finally:
        ap.close()
        gcs.close()
    assert max(per_tick) == STREAMS_PER_TICK  # four due together: two now, two at the next tick
    for name, count in counts.items():  # 15 Hz for 10 s: 150 (one more for the one at t = 0)
        assert abs(count - 15.0 * SECONDS) <= 1, (name, count)
    assert ml.MAVLINK_MSG_ID_SYS_STATUS in ap.telemetry.next_due
