"""The mission microservice (MAVLink mission protocol, plain missions only).

* Upload: MISSION_COUNT -> MISSION_REQUEST_INT(seq) ... MISSION_ITEM_INT ... -> MISSION_ACK. Each
  request is repeated after ``timeout`` s, at most ``retries`` times, then the upload is cancelled
  (MAV_MISSION_OPERATION_CANCELLED). Items are collected aside and replace the stored mission
  only when the last one has arrived and the whole mission is valid: a bad item or a failed
  upload leaves the previous mission intact (MISSION_ACK with the error, and a STATUSTEXT).
* Download: MISSION_REQUEST_LIST -> MISSION_COUNT, MISSION_REQUEST_INT(seq) -> MISSION_ITEM_INT.
* MISSION_CLEAR_ALL, MISSION_SET_CURRENT (and MAV_CMD_DO_SET_MISSION_CURRENT).
* Fence and rally (any mission_type but 0, or 255 for clear): MAV_MISSION_UNSUPPORTED.

Sequence numbers follow PX4 (and MAVSDK): item 0 is the first waypoint, home is not an item
(except an item 0 that is the home position itself, as MAVProxy's ``wp load`` sends it: it is
kept, and not flown; ``Navigator.home_item``). A mission uploaded in flight replaces the one
being flown at once (``Navigator.check_mission`` builds it from the current reference state, and
a mission that cannot be flown from there is rejected, the old one kept).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from tailsitter_sitl.mavlink_bridge.check_worker import CheckWorker
from tailsitter_sitl.missions.items import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_LOITER_TURNS,
    MAV_CMD_NAV_LOITER_UNLIM,
    MAV_CMD_NAV_WAYPOINT,
    MissionError,
    MissionItem,
    check_sequence,
)

if TYPE_CHECKING:
    from tailsitter_sitl.mavlink_bridge.link import Link
    from tailsitter_sitl.mavlink_bridge.navigator import MissionCheck
    from tailsitter_sitl.mavlink_bridge.node import Autopilot

MAX_ITEMS = 1000
CHECK_TRIES = 4  # real time: checks of one upload that may fall behind the flight before it is refused
DEFAULT_TIMEOUT = 1.5  # s, the mission protocol's default
DEFAULT_RETRIES = 5
NAV_COMMANDS = (MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_LOITER_TURNS,
                mavlink.MAV_CMD_NAV_VTOL_TAKEOFF, mavlink.MAV_CMD_NAV_VTOL_LAND)  # VTOL: missions/vtol.py
SUPPORTED_COMMANDS = NAV_COMMANDS + (MAV_CMD_DO_CHANGE_SPEED, mavlink.MAV_CMD_DO_VTOL_TRANSITION)

logger = logging.getLogger("tailsitter controller")


def check_item(item: MissionItem) -> None:
    """Raise ``MissionError`` for an item this autopilot cannot fly."""
    if item.command not in SUPPORTED_COMMANDS:
        raise MissionError(item.seq, f"command {item.describe()} is not supported (supported: "
                           f"{', '.join(str(c) for c in SUPPORTED_COMMANDS)})",
                           mavlink.MAV_MISSION_UNSUPPORTED)
    if item.command in NAV_COMMANDS:
        item.require_position_frame()
        if not math.isfinite(item.z):
            raise MissionError(item.seq, "altitude z must be finite", mavlink.MAV_MISSION_INVALID_PARAM7)


def item_from_msg(msg) -> MissionItem:
    """A MissionItem from MISSION_ITEM_INT, or from the legacy float MISSION_ITEM."""
    if msg.get_type() == "MISSION_ITEM":
        x, y = msg.x, msg.y
        if not (math.isfinite(x) and math.isfinite(y)):
            raise MissionError(msg.seq, "latitude/longitude must be finite",
                               mavlink.MAV_MISSION_INVALID_PARAM5_X if not math.isfinite(x)
                               else mavlink.MAV_MISSION_INVALID_PARAM6_Y)
        kw = {f: getattr(msg, f) for f in ("seq", "frame", "command", "current", "autocontinue",
                                            "param1", "param2", "param3", "param4", "z",
                                            "mission_type")}
        if msg.command not in NAV_COMMANDS and math.isnan(msg.z):
            kw["z"] = 0.0
        return MissionItem(x=round(x * 1e7), y=round(y * 1e7), **kw)
    if msg.command not in NAV_COMMANDS and math.isnan(msg.z):
        # DO_* items carry no altitude; MAVSDK sends NaN there (MAVLink allows it), which
        # MissionItem refuses: store 0 instead.
        fields = {f: getattr(msg, f) for f in MissionItem.__dataclass_fields__}
        return MissionItem(**{**fields, "z": 0.0})
    return MissionItem.from_msg(msg)


@dataclass
class PendingCheck:
    """A complete upload whose check (``Navigator.prepare_check``) runs in the worker process."""

    link: Link
    sysid: int
    compid: int
    check: MissionCheck
    tries: int = 1


@dataclass
class Upload:
    link: Link
    sysid: int
    compid: int
    count: int
    deadline: float
    items: list[MissionItem] = field(default_factory=list)
    retries: int = 0


class MissionService:
    def __init__(
        self, ap: Autopilot, timeout: float = DEFAULT_TIMEOUT, retries: int = DEFAULT_RETRIES
    ) -> None:
        self.ap = ap
        self.items: tuple[MissionItem, ...] = ()
        self.current = 0
        self.timeout = timeout
        self.retries = retries
        self.uploads: dict[int, Upload] = {}  # keyed by id(link): one transfer per partner link
        self.checks: dict[int, PendingCheck] = {}  # complete uploads being checked, by id(link)
        self.worker: CheckWorker | None = None  # the check's process (start_worker), forked once
        self.stats = {"uploads": 0, "rejected": 0, "cancelled": 0, "downloads": 0, "check_retries": 0}

    # -- dispatch -------------------------------------------------------------------------------
    def handle(self, link: Link, msg, now: float) -> None:
        kind = msg.get_type()
        mtype = getattr(msg, "mission_type", 0)
        if kind == "MISSION_ACK":
            return
        if kind == "MISSION_SET_CURRENT":
            if not self.set_current(msg.seq):
                self.ap.statustext(mavlink.MAV_SEVERITY_WARNING,
                                   f"Mission: no item {msg.seq} (mission has {len(self.items)})")
            return
        if mtype != mavlink.MAV_MISSION_TYPE_MISSION and not (
            kind == "MISSION_CLEAR_ALL" and mtype == mavlink.MAV_MISSION_TYPE_ALL
        ):
            self._ack(link, msg, mavlink.MAV_MISSION_UNSUPPORTED, mtype)
            return
        if kind == "MISSION_COUNT":
            self._start_upload(link, msg, now)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._item(link, msg, now)
        elif kind == "MISSION_REQUEST_LIST":
            link.send(self.ap.mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                       len(self.items), 0))
            self.stats["downloads"] += 1
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if 0 <= msg.seq < len(self.items):
                it = self.items[msg.seq]
                d = it.as_dict()
                d["current"] = 1 if msg.seq == self.current else 0
                link.send(self.ap.mav.mission_item_int_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                              **d))
            else:
                self._ack(link, msg, mavlink.MAV_MISSION_INVALID_SEQUENCE)
        elif kind == "MISSION_CLEAR_ALL":
            self.uploads.pop(id(link), None)
            self.checks.pop(id(link), None)
            self._commit(())
            self._ack(link, msg, mavlink.MAV_MISSION_ACCEPTED, mtype)
            self.ap.statustext(mavlink.MAV_SEVERITY_INFO, "Mission cleared")

    def _ack(self, link: Link, msg, code: int, mtype: int = 0) -> None:
        self._ack_to(link, msg.get_srcSystem(), msg.get_srcComponent(), code, mtype)

    def _ack_to(self, link: Link, sysid: int, compid: int, code: int, mtype: int = 0) -> None:
        link.send(self.ap.mav.mission_ack_encode(sysid, compid, code, mtype))

    def _request(self, up: Upload) -> None:
        up.link.send(self.ap.mav.mission_request_int_encode(up.sysid, up.compid, len(up.items), 0))

    # -- upload ---------------------------------------------------------------------------------
    def _start_upload(self, link: Link, msg, now: float) -> None:
        self.checks.pop(id(link), None)  # a new upload supersedes one still being checked
        if msg.count > MAX_ITEMS:
            self._reject(link, msg, mavlink.MAV_MISSION_NO_SPACE,
                         f"{msg.count} items, at most {MAX_ITEMS}")
            return
        if msg.count == 0:
            self.uploads.pop(id(link), None)
            self._commit(())
            self._ack(link, msg, mavlink.MAV_MISSION_ACCEPTED)
            return
        up = Upload(link, msg.get_srcSystem(), msg.get_srcComponent(), msg.count, now + self.timeout)
        self.uploads[id(link)] = up
        self._request(up)

    def _item(self, link: Link, msg, now: float) -> None:
        up = self.uploads.get(id(link))
        if up is None:
            if id(link) not in self.checks:  # (else the last item again: its MISSION_ACK will come)
                self._ack(link, msg, mavlink.MAV_MISSION_DENIED)  # no upload in progress
            return
        expected = len(up.items)
        if msg.seq != expected:  # duplicate or out of order: ask again for the one we need
            self._request(up)
            up.deadline = now + self.timeout
            return
        try:
            item = item_from_msg(msg)
            check_item(item)
        except MissionError as exc:
            self.uploads.pop(id(link), None)
            self._reject(link, msg, exc.result, str(exc))
            return
        up.items.append(item)
        up.retries = 0
        up.deadline = now + self.timeout
        if len(up.items) < up.count:
            self._request(up)
            return
        del self.uploads[id(link)]
        items = tuple(up.items)
        try:
            check_sequence(items)
        except MissionError as exc:
            self._reject(link, msg, exc.result, str(exc))
            return
        self._submit(PendingCheck(link, up.sysid, up.compid, self.ap.navigator.prepare_check(items)))

    # -- the check, off the loop ------------------------------------------------------------------
    def worker_stats(self) -> dict | None:
        """The check worker's priority and restarts (the controller's stats), None before it runs."""
        w = self.worker
        return None if w is None else {"idle": w.idle, "raised": w.raised, "restarts": w.restarts}

    def start_worker(self) -> None:
        """Fork the check's worker process now (the node calls it before its loop: a fork copies the
        page tables of this large process, a stall that must not happen in flight)."""
        if self.worker is None:
            self.worker = CheckWorker(self.ap.navigator.run_check)
            self.ap.navigator.submit_build = self.worker.submit  # switches in flight built there too

    def _submit(self, pending: PendingCheck) -> None:
        """Run the check in the worker process (mavlink_bridge.check_worker); ``tick`` answers when
        it is done."""
        self.start_worker()
        self.checks[id(pending.link)] = pending
        self.worker.submit(pending.check)  # type: ignore[union-attr]

    def holds_plant(self) -> bool:
        """Whether a lockstep plant is held (its states not answered) for an in-flight check or a
        switch being built (``Navigator.holds_plant``)."""
        return any(p.check.hold for p in self.checks.values()) or self.ap.navigator.holds_plant()

    def _checked(self, pending: PendingCheck) -> None:
        try:
            accepted = self.ap.navigator.accept_check(pending.check)
        except MissionError as exc:
            self._reject_to(pending.link, pending.sysid, pending.compid, exc.result, str(exc))
            return
        items = pending.check.items
        if not accepted:  # the flight moved on while it was checked: again, from where it is now
            self.stats["check_retries"] += 1
            logger.info(f"mission check of {len(items)} items (try {pending.tries}, built in "
                        f"{pending.check.wall:.2f} s): the flight moved on meanwhile, checked again")
            if pending.tries >= CHECK_TRIES:
                self._reject_to(pending.link, pending.sysid, pending.compid, mavlink.MAV_MISSION_ERROR,
                                f"the check did not keep up with the flight ({pending.tries} tries)")
                return
            check = self.ap.navigator.prepare_check(items, lead_scale=2.0 ** pending.tries)
            self._submit(PendingCheck(pending.link, pending.sysid, pending.compid, check, pending.tries + 1))
            return
        self._commit(items)
        self.stats["uploads"] += 1
        self._ack_to(pending.link, pending.sysid, pending.compid, mavlink.MAV_MISSION_ACCEPTED)
        self.ap.statustext(mavlink.MAV_SEVERITY_INFO, f"Mission uploaded: {len(items)} items")

    def _tick_checks(self) -> None:
        if self.worker is not None:
            if self.worker.poll():  # it loaded a result for its share of this tick: act on it at the next
                return
            self.ap.navigator.poll_switch()
        for key, pending in list(self.checks.items()):
            if pending.check.done and self.checks.get(key) is pending:
                del self.checks[key]
                self._checked(pending)

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()

    def _reject(self, link: Link, msg, code: int, text: str) -> None:
        self._reject_to(link, msg.get_srcSystem(), msg.get_srcComponent(), code, text)

    def _reject_to(self, link: Link, sysid: int, compid: int, code: int, text: str) -> None:
        self.stats["rejected"] += 1  # the reason first, so a GCS shows it beside the refusal
        self.ap.statustext(mavlink.MAV_SEVERITY_ERROR, f"Mission rejected: {text}")  # whole: chunked
        self.ap.statustext(mavlink.MAV_SEVERITY_INFO, f"Previous mission kept ({len(self.items)} items)")
        self._ack_to(link, sysid, compid, code)

    def _commit(self, items: tuple[MissionItem, ...]) -> None:
        self.items = items
        self.current = 0
        self.ap.navigator.mission_changed()

    def tick(self, now: float) -> None:
        self._tick_checks()
        self.ap.navigator.prepare_release()  # (a takeoff's loiter, off the critical path)
        for key, up in list(self.uploads.items()):
            if now < up.deadline:
                continue
            up.retries += 1
            if up.retries > self.retries:
                del self.uploads[key]
                self.stats["cancelled"] += 1
                up.link.send(self.ap.mav.mission_ack_encode(up.sysid, up.compid,
                                                            mavlink.MAV_MISSION_OPERATION_CANCELLED, 0))
                self.ap.statustext(mavlink.MAV_SEVERITY_WARNING,
                                   f"Mission upload timed out at item {len(up.items)} of {up.count}; "
                                   f"previous mission kept ({len(self.items)} items)")
            else:
                up.deadline = now + self.timeout
                self._request(up)

    def set_current(self, seq: int) -> bool:
        """Make ``seq`` the current item; in flight in Mission mode the vehicle flies to it now."""
        if not 0 <= seq < len(self.items):
            return False
        before = self.current
        self.current = seq
        if not self.ap.navigator.current_changed(seq):
            self.current = before
            return False
        self.ap.navigator.send_mission_current()
        return True
