"""A scripted ground station over pymavlink's ``mavutil`` (used by ``tailsitter launch`` and tests).

It talks to the autopilot exactly as a GCS does: heartbeats, MISSION_COUNT / MISSION_ITEM_INT
uploads answering MISSION_REQUEST_INT, downloads, COMMAND_LONG with COMMAND_ACK, PARAM_*.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from mavlink_bridge.statustext import Reassembler  # noqa: E402
from missions.items import MissionItem  # noqa: E402

GCS_SYSID = 255
GCS_COMPID = 190


class GcsError(RuntimeError):
    pass


class GroundStation:
    def __init__(self, url: str, target_system: int = 1, target_component: int = 1) -> None:
        os.environ["MAVLINK20"] = "1"
        self.conn = mavutil.mavlink_connection(url, source_system=GCS_SYSID, source_component=GCS_COMPID,
                                               dialect="common")
        self.mav = self.conn.mav
        self.ts, self.tc = target_system, target_component
        self.statustexts: list[str] = []  # whole texts (long ones reassembled from chunks)
        self._texts = Reassembler()
        self.reached: list[int] = []  # every MISSION_ITEM_REACHED seq, in order
        self.progress: list[tuple[int, int, int]] = []  # every MISSION_CURRENT (seq, total, state)
        self.last: dict[str, object] = {}
        self._next_hb = 0.0

    def close(self) -> None:
        self.conn.close()

    def _heartbeat(self) -> None:
        now = time.monotonic()
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            ml = mavutil.mavlink
            self.mav.heartbeat_send(ml.MAV_TYPE_GCS, ml.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def recv(self, types: str | tuple[str, ...] | None = None, timeout: float = 1.0,
             cond: Callable[[Any], bool] | None = None) -> Any:
        """The next message of ``types`` (and ``cond``) within ``timeout`` s, or None."""
        if isinstance(types, str):
            types = (types,)
        deadline = time.monotonic() + timeout
        while True:
            self._heartbeat()
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            m = self.conn.recv_match(blocking=True, timeout=min(left, 0.2))
            if m is None:
                continue
            kind = m.get_type()
            self.last[kind] = m
            if kind == "STATUSTEXT":
                text = self._texts.feed(m)
                if text is not None:
                    self.statustexts.append(text)
            elif kind == "MISSION_ITEM_REACHED":
                self.reached.append(m.seq)
            elif kind == "MISSION_CURRENT":
                self.progress.append((m.seq, m.total, m.mission_state))
            if (types is None or kind in types) and (cond is None or cond(m)):
                return m

    def drain(self, seconds: float) -> None:
        """Read (and remember) everything that arrives for ``seconds``."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.recv(None, max(0.01, deadline - time.monotonic()))

    def wait_text(self, part: str, timeout: float = 2.0, since: int = 0) -> str | None:
        """The first whole STATUSTEXT (long ones reassembled from their chunks) that contains
        ``part``, among those from index ``since`` of ``statustexts`` on or arriving within
        ``timeout`` s; None if none does."""
        deadline = time.monotonic() + timeout
        while True:
            for text in self.statustexts[since:]:
                if part in text:
                    return text
            since = len(self.statustexts)
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self.recv("STATUSTEXT", left)

    def wait_heartbeat(self, timeout: float = 10.0) -> Any:
        m = self.recv("HEARTBEAT", timeout, cond=lambda m: m.get_srcComponent() == self.tc)
        if m is None:
            raise GcsError(f"no autopilot heartbeat within {timeout} s")
        return m

    def command(self, command: int, *params: float, timeout: float = 2.0, retries: int = 3) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        for _ in range(retries):
            self.mav.command_long_send(self.ts, self.tc, command, 0, *p)
            ack = self.recv("COMMAND_ACK", timeout, cond=lambda m: m.command == command)
            if ack is not None:
                return ack.result
        raise GcsError(f"no COMMAND_ACK for command {command}")

    def arm(self, arm: bool = True) -> int:
        return self.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)

    def start_mission(self) -> int:
        return self.command(mavutil.mavlink.MAV_CMD_MISSION_START, 0, 0)

    def upload(self, items: list[MissionItem], timeout: float = 3.0, mission_type: int = 0) -> int:
        """Upload ``items``; the MISSION_ACK type (0 = accepted)."""
        self.mav.mission_count_send(self.ts, self.tc, len(items), mission_type)
        while True:
            m = self.recv(("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"), timeout)
            if m is None:
                raise GcsError("mission upload: the autopilot stopped answering")
            if m.get_type() == "MISSION_ACK":
                return m.type
            d = items[m.seq].as_dict()
            d["mission_type"] = mission_type
            self.mav.mission_item_int_send(self.ts, self.tc, **d)

    def download(self, timeout: float = 3.0) -> list:
        self.mav.mission_request_list_send(self.ts, self.tc, 0)
        cnt = self.recv("MISSION_COUNT", timeout)
        if cnt is None:
            raise GcsError("mission download: no MISSION_COUNT")
        out = []
        for seq in range(cnt.count):
            self.mav.mission_request_int_send(self.ts, self.tc, seq, 0)
            it = self.recv("MISSION_ITEM_INT", timeout, cond=lambda m, s=seq: m.seq == s)
            if it is None:
                raise GcsError(f"mission download: no item {seq}")
            out.append(it)
        self.mav.mission_ack_send(self.ts, self.tc, 0, 0)
        return out

    def params(self, timeout: float = 3.0) -> dict[str, float]:
        self.mav.param_request_list_send(self.ts, self.tc)
        out: dict[str, float] = {}
        count = None
        while count is None or len(out) < count:
            m = self.recv("PARAM_VALUE", timeout)
            if m is None:
                raise GcsError(f"parameter list incomplete: {len(out)} of {count}")
            out[m.param_id] = m.param_value
            count = m.param_count
        return out

    def set_param(self, name: str, value: float, timeout: float = 2.0) -> float:
        """Send PARAM_SET; the value the autopilot answers with (the old one if refused)."""
        self.mav.param_set_send(self.ts, self.tc, name.encode(), value, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        m = self.recv("PARAM_VALUE", timeout, cond=lambda m: m.param_id == name)
        if m is None:
            raise GcsError(f"no PARAM_VALUE for {name}")
        return m.param_value

    def wait_mission_state(self, state: int, timeout: float) -> Any:
        m = self.recv("MISSION_CURRENT", timeout, cond=lambda m: m.mission_state == state)
        if m is None:
            raise GcsError(f"mission_state {state} not reached within {timeout} s")
        return m
