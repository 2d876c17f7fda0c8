"""A scripted ground station over pymavlink's ``mavutil``: the one MAVLink client of
``tailsitter launch``, ``tailsitter regress`` and the tests.

It talks to the autopilot exactly as a GCS does (system 255, component 190, HEARTBEAT at 1 Hz,
MAVLink 2 framing): MISSION_COUNT / MISSION_ITEM_INT uploads answering MISSION_REQUEST_INT,
downloads, COMMAND_LONG with COMMAND_ACK (resent with an incremented confirmation), PARAM_*, and
long STATUSTEXTs reassembled from their chunks (``statustexts``). Every MISSION_ITEM_REACHED
(``reached``) and MISSION_CURRENT (``progress``) is remembered whatever is being waited for.

A ``udpin`` URL is bound without SO_REUSEADDR (mavutil sets it; on Linux a second socket that sets
it too would bind the same port and take this one's datagrams): a port in use is an ``OSError``.

``wait_heartbeat`` is the start handshake (docs/launcher.md): the autopilot is ready at its first
HEARTBEAT whose ``system_status`` is not MAV_STATE_BOOT; BOOT heartbeats say "alive, starting" and
keep the wait going with no fixed limit (``on_boot`` is called at the first), ended only by a
silence of ``SILENCE_S`` s, the overall ``START_LIMIT_S`` or ``alive`` raising (a dead child).

``fly_mission`` is the scripted flight of ``launch`` and ``regress``: wait for the autopilot's
ready HEARTBEAT, upload (refused, incomplete or legacy MISSION_REQUEST: an error), arm (repeated every
0.2 s while DENIED, i.e. until the plant's first states have arrived), start with
MAV_CMD_MISSION_START (QGroundControl's "Start Mission") or DO_SET_MODE to PX4 Auto/Mission
(MAVSDK's ``start_mission``), and wait for MISSION_CURRENT ``mission_state`` COMPLETE (or
MISSION_ITEM_REACHED of the last item). ``alive``, if given, is called between reads while waiting
(at least every 0.1 s): it raises to abort a wait (a child process died, a deadline passed).
"""

from __future__ import annotations

import math
import os
import socket
import struct
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from tailsitter_sitl.mavlink_bridge.link import UNSIGNED_OK  # noqa: E402
from tailsitter_sitl.mavlink_bridge.statustext import Reassembler  # noqa: E402

if TYPE_CHECKING:
    from tailsitter_sitl.missions.items import MissionItem

GCS_SYSID = 255
GCS_COMPID = 190  # QGroundControl's ids
PX4_MAIN_MODE_AUTO, PX4_AUTO_SUB_MODE_MISSION = 4, 4  # PX4's custom modes (not in the common dialect)
START_COMMANDS = ("mission-start", "set-mode")
RETRY_RESULTS = (mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
POLL_S = 0.1
SILENCE_S = 60.0  # s without any HEARTBEAT (BOOT or not) after which a starting autopilot is given up
START_LIMIT_S = 600.0  # s from the start of the wait to the ready HEARTBEAT, whatever it says
# s an upload waits for its MISSION_ACK once every item was sent, while the autopilot's HEARTBEAT
# keeps coming: it checks the mission (reference, limits, singular sets) before it answers, which
# took 1-2 s of CPU for the VTOL mission and several s on a loaded machine (docs/vtol.md).
CHECK_LIMIT_S = 120.0


class GcsError(RuntimeError):
    """A refused or unanswered exchange: the one-line reason."""


def enum_name(enum: str, value: int) -> str:
    """``NAME (value)`` of a common-dialect enum entry, else the number."""
    entry = mavlink.enums.get(enum, {}).get(value)
    return f"{entry.name} ({value})" if entry is not None else str(value)


class GroundStation:
    def __init__(self, url: str, target_system: int = 1, target_component: int = 1,
                 alive: Callable[[], None] | None = None, signing_key: bytes | None = None) -> None:
        os.environ["MAVLINK20"] = "1"
        listen = url.startswith(("udpin:", "udp:"))
        kind, _, address = url.partition(":")
        host, _, port = address.rpartition(":")
        # udpin: mavutil's socket (SO_REUSEADDR) on a port of the kernel's choosing, then ours bound
        # exclusively to the port asked for (_exclusive)
        self.conn = mavutil.mavlink_connection(f"{kind}:{host}:0" if listen else url, source_system=GCS_SYSID,
                                               source_component=GCS_COMPID, dialect="common")
        if listen:
            _exclusive(self.conn, host, int(port))
        if signing_key is not None:  # MAVLink 2 signing, as MAVProxy's ``signing key`` sets it up
            self.conn.setup_signing(signing_key, sign_outgoing=True, link_id=1,
                                    allow_unsigned_callback=lambda _mav, msg_id: msg_id in UNSIGNED_OK)
        self.mav = self.conn.mav
        self.ts, self.tc = target_system, target_component
        self.alive = alive
        self.statustexts: list[str] = []  # whole texts (long ones reassembled from chunks)
        self._texts = Reassembler()
        self.reached: list[int] = []  # every MISSION_ITEM_REACHED seq, in order
        self.progress: list[tuple[int, int, int]] = []  # every MISSION_CURRENT (seq, total, state)
        self.completed = False  # a MISSION_CURRENT COMPLETE came from the vehicle
        self.last: dict[str, object] = {}
        self._next_hb = 0.0
        self._target_hb = -math.inf  # monotonic time of the autopilot's last HEARTBEAT
        self.tlog: SimTimeTlog | None = None

    @property
    def port(self) -> int:
        """The UDP port this ground station listens on (udpin; the kernel's choice for port 0)."""
        return int(self.conn.port.getsockname()[1])

    def open_tlog(self, path: str | os.PathLike[str]) -> None:
        """Record every frame this ground station sends and receives (``SimTimeTlog``)."""
        self.tlog = SimTimeTlog(path)
        self.mav.set_send_callback(self.tlog.frame)

    def close(self) -> None:
        self.conn.close()
        if self.tlog is not None:
            self.tlog.close()

    def _heartbeat(self) -> None:
        now = time.monotonic()
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            self.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def _from_target(self, m: Any) -> bool:
        return m.get_srcSystem() == self.ts and m.get_srcComponent() == self.tc

    def last_text(self) -> str:
        """`` (the last two STATUSTEXTs)`` for an error message, or ""."""
        return f" ({' | '.join(self.statustexts[-2:])})" if self.statustexts else ""

    def recv(self, types: str | tuple[str, ...] | None = None, timeout: float = 1.0,
             cond: Callable[[Any], bool] | None = None) -> Any:
        """The next message of ``types`` (and ``cond``) within ``timeout`` s, or None."""
        if isinstance(types, str):
            types = (types,)
        deadline = time.monotonic() + timeout
        next_alive = time.monotonic() + POLL_S
        while True:
            self._heartbeat()
            now = time.monotonic()
            left = deadline - now
            if left <= 0:
                return None
            if self.alive is not None and now >= next_alive:  # every POLL_S, the link busy or not (a
                self.alive()  # steady stream of telemetry hid a dead plant from the launcher)
                next_alive = now + POLL_S
            m = self.conn.recv_match(blocking=True, timeout=min(left, POLL_S))
            if m is None:
                continue
            kind = self._note(m)
            if (types is None or kind in types) and (cond is None or cond(m)):
                return m

    def _note(self, m: Any) -> str:
        """Remember what a received message says (the tlog, the last of its type, texts, progress)."""
        kind: str = m.get_type()
        if self.tlog is not None and kind != "BAD_DATA":
            if kind in SIM_TIME_TYPES and self._from_target(m):
                self.tlog.sim_time(m.time_usec)
            self.tlog.frame(m)
        self.last[kind] = m
        if kind == "HEARTBEAT" and self._from_target(m):
            self._target_hb = time.monotonic()
        if kind == "STATUSTEXT":
            text = self._texts.feed(m)
            if text is not None:
                self.statustexts.append(text)
        elif kind == "MISSION_ITEM_REACHED":
            self.reached.append(m.seq)
        elif kind == "MISSION_CURRENT":
            self.progress.append((m.seq, m.total, m.mission_state))
            if m.mission_state == mavlink.MISSION_STATE_COMPLETE and self._from_target(m):
                self.completed = True
        return kind

    def read_queued(self) -> None:
        """Read (and remember) every message already waiting on the link, without waiting for more."""
        while True:
            m = self.conn.recv_match(blocking=False)
            if m is None:
                return
            self._note(m)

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

    def wait_heartbeat(self, timeout: float = SILENCE_S, on_boot: Callable[[Any], None] | None = None,
                       start_limit: float = START_LIMIT_S) -> Any:
        """The autopilot's first ready HEARTBEAT (``system_status`` not MAV_STATE_BOOT).

        ``timeout``: s to the first HEARTBEAT of any kind; while BOOT heartbeats keep coming (none
        more than ``SILENCE_S`` s apart) the wait goes on up to ``start_limit`` s in all, calling
        ``on_boot(msg)`` at the first. ``alive`` is called at least every 0.1 s (a dead child)."""
        t0 = last = time.monotonic()
        booting = None
        while True:
            if booting is None:
                deadline = t0 + min(timeout, start_limit)
            else:
                deadline = min(last + SILENCE_S, t0 + start_limit)
            left = deadline - time.monotonic()
            m = self.recv("HEARTBEAT", max(0.0, left), cond=self._from_target) if left > 0 else None
            if m is None:
                if self.alive is not None:
                    self.alive()  # a dead process or a passed deadline says so first
                raise GcsError(self._no_ready(booting, time.monotonic() - t0, timeout, start_limit))
            if m.system_status != mavlink.MAV_STATE_BOOT:
                return m
            last = time.monotonic()
            if booting is None:
                booting = m
                if on_boot is not None:
                    on_boot(m)

    @staticmethod
    def _no_ready(booting: Any, waited: float, timeout: float, start_limit: float) -> str:
        if booting is None:
            return f"no autopilot HEARTBEAT within {min(timeout, start_limit):g} s"
        if waited >= start_limit - 0.05:
            return f"the autopilot was still booting (MAV_STATE_BOOT) after the {start_limit:g} s start limit"
        return (f"the autopilot went silent while booting: no HEARTBEAT for {SILENCE_S:g} s "
                f"(after {waited:.0f} s)")

    def command(self, command: int, *params: float, timeout: float = 2.0, retries: int = 3) -> int:
        """COMMAND_LONG ``command``; its COMMAND_ACK result (resent up to ``retries`` times, the
        confirmation field counting the resends)."""
        p = list(params) + [0.0] * (7 - len(params))
        for confirmation in range(retries):
            self.mav.command_long_send(self.ts, self.tc, command, confirmation, *p)
            ack = self.recv("COMMAND_ACK", timeout,
                            cond=lambda m: m.command == command and self._from_target(m))
            if ack is not None:
                return int(ack.result)
        raise GcsError(f"no COMMAND_ACK for {enum_name('MAV_CMD', command)} after {retries} tries")

    def arm(self, arm: bool = True) -> int:
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)

    def start_mission(self, how: str = "mission-start") -> int:
        """Start the mission as QGroundControl does (``mission-start``: MAV_CMD_MISSION_START) or as
        MAVSDK does (``set-mode``: DO_SET_MODE to PX4 Auto/Mission); the COMMAND_ACK result."""
        cmd, params = self.start_command(how)
        return self.command(cmd, *params)

    @staticmethod
    def start_command(how: str) -> tuple[int, tuple[float, ...]]:
        if how == "set-mode":
            return mavlink.MAV_CMD_DO_SET_MODE, (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                                                 float(PX4_MAIN_MODE_AUTO), float(PX4_AUTO_SUB_MODE_MISSION))
        if how == "mission-start":
            return mavlink.MAV_CMD_MISSION_START, (0.0, 0.0)
        raise ValueError(f"start {how!r}: use one of {', '.join(START_COMMANDS)}")

    def upload(self, items: list[MissionItem], timeout: float = 3.0, mission_type: int = 0,
               check: bool = False) -> int:
        """Upload ``items`` (MISSION_COUNT, each MISSION_REQUEST_INT answered with MISSION_ITEM_INT);
        the MISSION_ACK type (0 = accepted). ``check``: raise ``GcsError`` unless it is accepted after
        every item was asked for, with MISSION_REQUEST_INT (a legacy MISSION_REQUEST is an error)."""
        n = len(items)
        sent: set[int] = set()

        def want(m) -> bool:
            return m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK") and \
                self._from_target(m) and getattr(m, "target_system", GCS_SYSID) in (0, GCS_SYSID)

        self.mav.mission_count_send(self.ts, self.tc, n, mission_type)
        checking_since = None
        while True:
            m = self.recv(None, timeout, cond=want)
            if m is None and len(sent) == n and n:
                # Every item is there: the autopilot is checking the mission. Wait on while it is
                # alive (its HEARTBEAT within the timeout), up to CHECK_LIMIT_S. The last item is
                # not resent: the autopilot ignores it while checking and would answer a late one
                # with a DENIED that a next upload could take for its own answer.
                now = time.monotonic()
                checking_since = now if checking_since is None else checking_since
                if now - self._target_hb <= timeout and now - checking_since < CHECK_LIMIT_S:
                    continue
            if m is None:
                what = f"after item {max(sent)}" if sent else "to MISSION_COUNT"
                alive = "" if time.monotonic() - self._target_hb <= timeout else " (no HEARTBEAT either)"
                raise GcsError(f"mission upload: no answer {what} within {timeout:g} s{alive}")
            kind = m.get_type()
            if kind == "MISSION_ACK":
                if check and m.type != mavlink.MAV_MISSION_ACCEPTED:
                    raise GcsError(f"mission upload refused: MISSION_ACK "
                                   f"{enum_name('MAV_MISSION_RESULT', m.type)}{self.last_text()}")
                if check and len(sent) != n:
                    raise GcsError(f"mission upload: MISSION_ACK accepted after {len(sent)} of {n} items")
                return int(m.type)
            if kind == "MISSION_REQUEST" and check:
                raise GcsError(f"mission upload: the autopilot asked for item {m.seq} with "
                               "MISSION_REQUEST, not MISSION_REQUEST_INT")
            if not 0 <= m.seq < n:
                raise GcsError(f"mission upload: the autopilot asked for item {m.seq} of {n}")
            d = items[m.seq].as_dict()
            d["mission_type"] = mission_type
            self.mav.mission_item_int_send(self.ts, self.tc, **d)
            sent.add(m.seq)

    def download(self, timeout: float = 3.0) -> list:
        self.mav.mission_request_list_send(self.ts, self.tc, 0)
        cnt = self.recv("MISSION_COUNT", timeout)
        if cnt is None:
            raise GcsError("mission download: no MISSION_COUNT")
        out = []
        for seq in range(cnt.count):
            self.mav.mission_request_int_send(self.ts, self.tc, seq, 0)

            def is_seq(m: Any, s: int = seq) -> bool:
                return bool(m.seq == s)

            it = self.recv("MISSION_ITEM_INT", timeout, cond=is_seq)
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
        self.mav.param_set_send(self.ts, self.tc, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32)
        m = self.recv("PARAM_VALUE", timeout, cond=lambda m: m.param_id == name)
        if m is None:
            raise GcsError(f"no PARAM_VALUE for {name}")
        return m.param_value

    def wait_mission_state(self, state: int, timeout: float) -> Any:
        m = self.recv("MISSION_CURRENT", timeout, cond=lambda m: m.mission_state == state)
        if m is None:
            raise GcsError(f"mission_state {state} not reached within {timeout} s")
        return m

    # -- the scripted flight -----------------------------------------------------------------------
    def arm_when_ready(self, until: float) -> None:
        """Arm, repeated every 0.2 s while DENIED (or TEMPORARILY_REJECTED) until ``until``
        (time.monotonic()); ``GcsError`` if refused otherwise or still refused then."""
        while True:
            result = self.arm()
            if result == mavlink.MAV_RESULT_ACCEPTED:
                return
            if result in RETRY_RESULTS and time.monotonic() > until - 0.3 and self.alive is not None:
                # out of time while still DENIED: the caller's deadline says so (a timeout, not a refusal)
                self.recv(None, max(0.0, until - time.monotonic()) + 0.05, cond=lambda m: False)
                self.alive()
            if result not in RETRY_RESULTS or time.monotonic() > until - 0.3:
                raise GcsError(f"arming refused: {enum_name('MAV_RESULT', result)}{self.last_text()}")
            self.recv(None, 0.2, cond=lambda m: False)  # wait, reading what arrives

    def wait_mission_end(self, until: float, last_seq: int | None = None) -> str:
        """Wait until MISSION_CURRENT says COMPLETE (or, with ``last_seq``, MISSION_ITEM_REACHED of that
        item arrives, whichever comes first) or ``until`` passes (``GcsError``); which one ended it."""

        def finished(m) -> bool:
            if not self._from_target(m):
                return False
            if m.get_type() == "MISSION_CURRENT":
                return m.mission_state == mavlink.MISSION_STATE_COMPLETE
            return m.get_type() == "MISSION_ITEM_REACHED" and last_seq is not None and m.seq == last_seq

        while True:
            end = self.recv(("MISSION_CURRENT", "MISSION_ITEM_REACHED"), max(0.1, until - time.monotonic()),
                            cond=finished)
            if end is not None:
                return "MISSION_CURRENT COMPLETE" if end.get_type() == "MISSION_CURRENT" else \
                    f"MISSION_ITEM_REACHED {last_seq}"
            if self.alive is not None:
                self.alive()
            if time.monotonic() >= until:
                raise GcsError("the mission did not finish in time "
                               f"(mission items reached: {len(self.reached)})")

    def fly_mission(self, items: list[MissionItem], limit: float, start: str = "mission-start",
                    end_on_last_item: bool = False, on_boot: Callable[[Any], None] | None = None,
                    on_ready: Callable[[Any], None] | None = None) -> str:
        """The scripted flight (module docstring): the start handshake (``wait_heartbeat``, with
        ``on_boot``; ``on_ready`` is called with the ready HEARTBEAT), then upload, arm, start and
        the end within ``limit`` s of wall time from the ready HEARTBEAT on; how it ended."""
        hb = self.wait_heartbeat(SILENCE_S, on_boot)
        if on_ready is not None:
            on_ready(hb)
        until = time.monotonic() + limit
        self.upload(items, timeout=5.0, check=True)
        self.arm_when_ready(until)
        cmd, params = self.start_command(start)
        result = self.command(cmd, *params)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise GcsError(f"mission start ({enum_name('MAV_CMD', cmd)}) refused: "
                           f"{enum_name('MAV_RESULT', result)}{self.last_text()}")
        return self.wait_mission_end(until, items[-1].seq if end_on_last_item else None)


def _exclusive(conn: Any, host: str, port: int) -> None:
    """Give a mavutil ``udpin`` connection a socket bound to ``host:port`` without SO_REUSEADDR
    (``OSError`` if the port is held by another socket, with or without it), in place of its own.

    The port is bound once, by this socket: its own (on a port the kernel chose) is closed after.
    Closing it first and binding the port again would race any fork of this process in between (a
    child holds the inherited socket until its exec: a parallel regression's ``Popen`` made the
    re-bind fail with "Address already in use")."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        conn.port.close()
        raise
    sock.setblocking(False)
    conn.port.close()
    conn.port = sock
    conn.fd = sock.fileno()


SIM_TIME_TYPES = ("GPS_RAW_INT", "HOME_POSITION")  # their time_usec is the HIL state's: simulated time


class SimTimeTlog:
    """A MAVLink telemetry log (``.tlog``, as MAVProxy writes it: each frame after an 8-byte big-endian
    time stamp in µs) of one ground station's link, both directions, stamped in simulated time:
    ``epoch_us`` (the wall-clock second it was opened) + the autopilot's simulated time, the largest
    ``time_usec`` of its GPS_RAW_INT and HOME_POSITION (the plant's clock; 0 until the first
    state) seen so far. So the stamps step with the autopilot's reports (5 Hz of wall time by
    default) and never go back (docs/logs.md)."""

    MAX_USEC = 2**62  # a time_usec beyond this is not a simulated time: ignored

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.epoch_us = int(time.time()) * 1_000_000
        self.sim_usec = 0
        self._f = open(path, "wb", buffering=0)  # noqa: SIM115 - closed in close()

    def sim_time(self, usec: int) -> None:
        if isinstance(usec, int) and 0 <= usec < self.MAX_USEC:
            self.sim_usec = max(self.sim_usec, usec)

    def frame(self, m: Any) -> None:
        if not self._f.closed:
            self._f.write(struct.pack(">Q", self.epoch_us + self.sim_usec) + bytes(m.get_msgbuf()))

    def close(self) -> None:
        self._f.close()
