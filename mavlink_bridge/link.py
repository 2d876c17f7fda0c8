"""UDP MAVLink 2 endpoints named by pymavlink URLs (``udpin:HOST:PORT``, ``udpout:HOST:PORT``).

A thin, fast transport: one non-blocking socket, pymavlink's MAVLink 2 parser and packer, and a
count of malformed packets (ignored). Who may talk on a link (docs/hardening.md, "Peers"):

* ``udpout`` sends to its address and reads only datagrams *from* that address; anything else is
  dropped unparsed and counted (``foreign``). Its own socket is bound to 127.0.0.1 when the address
  is a loopback one, so it is not reachable from the machine's other interfaces.
* ``udpin`` listens (on 127.0.0.1 when the URL gives no host) and *locks* onto one peer: the first
  address that sends a message ``accept`` takes (any valid message by default). Datagrams from
  other addresses are then dropped unparsed and counted, until the locked peer has been silent for
  ``release_after`` s; the next accepted sender then takes the lock (``relocks`` counts it).
  Given a ``peer`` (``--hil-peer``: ``tailsitter launch`` gives its plant's address), a udpin link
  is pinned to that address from the start and for good, as a udpout link is to its own.
* ``source_port``: a udpout link sends from that port (the plant, so that its controller can be
  pinned to it); ``0`` (the default) lets the system pick one.
* Signing (``sign``): MAVLink 2 signing with a 32-byte key. Incoming frames without a valid
  signature (unsigned, wrong key, or a replayed time stamp) are dropped by pymavlink's parser and
  counted in ``signing_rejects``; only HEARTBEAT and RADIO_STATUS may come unsigned, as ArduPilot
  accepts them. Outgoing frames are signed.
"""

from __future__ import annotations

import hashlib
import ipaddress
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from tailsitter_sitl.mavlink_bridge.frames import FrameReader

MAX_DATAGRAM = 65535
RELEASE_AFTER = 1.0  # s of silence of a udpin link's locked peer before another may take it
SIGNING_EPOCH = 1420070400  # 2015-01-01 UTC: MAVLink 2 signing time stamps count 10 µs from it
UNSIGNED_OK = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS})


class LinkError(ValueError):
    """A bad endpoint URL, or a socket that cannot be opened."""


@dataclass(frozen=True)
class Endpoint:
    kind: str  # "udpin" or "udpout"
    host: str
    port: int

    @property
    def url(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


def parse_url(url: str) -> Endpoint:
    """``udpin:HOST:PORT`` or ``udpout:HOST:PORT`` (pymavlink's spelling; ``udp:`` = ``udpin:``)."""
    parts = url.split(":")
    if len(parts) != 3 or parts[0] not in ("udpin", "udpout", "udp"):
        raise LinkError(f"endpoint {url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    kind = "udpin" if parts[0] == "udp" else parts[0]
    try:
        port = int(parts[2])
    except ValueError:
        raise LinkError(f"endpoint {url!r}: port {parts[2]!r} is not a number") from None
    if not 0 < port < 65536:
        raise LinkError(f"endpoint {url!r}: port {port} out of range 1..65535")
    host = parts[1] or "127.0.0.1"
    try:
        host = socket.gethostbyname(host)  # a name, or a dotted quad checked (999.1.1.1 is refused)
    except (OSError, UnicodeError):
        raise LinkError(f"endpoint {url!r}: host {parts[1]!r} is not an IPv4 address or a known name"
                        ) from None
    return Endpoint(kind, host, port)


def is_loopback(host: str) -> bool:
    return ipaddress.ip_address(host).is_loopback


def passphrase_key(passphrase: str) -> bytes:
    """The 32-byte signing key of a passphrase: its SHA-256, as MAVProxy's ``signing setup`` and
    ``signing key`` derive it."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def read_key_file(path: Path | str) -> bytes:
    """The signing key in ``path``: 64 hex digits (the key itself) or a passphrase (one line)."""
    try:
        text = Path(path).read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise LinkError(f"signing key file {path}: cannot read: {exc}") from None
    if not text:
        raise LinkError(f"signing key file {path}: empty (write a passphrase or 64 hex digits)")
    if len(text) == 64 and all(c in "0123456789abcdefABCDEF" for c in text):
        return bytes.fromhex(text)
    return passphrase_key(text)


def signing_timestamp(now: float | None = None) -> int:
    """MAVLink 2 signing time stamp (10 µs since 2015-01-01) of wall time ``now``."""
    t = time.time() if now is None else now
    return int(max(0.0, t - SIGNING_EPOCH) * 100_000)


class Link:
    """One MAVLink 2 UDP endpoint speaking as (``sysid``, ``compid``)."""

    def __init__(self, url: str, sysid: int, compid: int,
                 accept: Callable[[mavlink.MAVLink_message], bool] | None = None,
                 release_after: float = RELEASE_AFTER, sign: bytes | None = None,
                 frames: FrameReader | None = None, peer: tuple[str, int] | None = None,
                 source_port: int = 0) -> None:
        self.endpoint = parse_url(url)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        ep = self.endpoint
        try:
            if ep.kind == "udpin":
                # No SO_REUSEADDR: on Linux two UDP sockets that both set it may bind one port, and
                # the second then takes the first one's datagrams (one HIL port, one pair).
                self.sock.bind((ep.host, ep.port))
                self.peer: tuple[str, int] | None = peer
            else:
                if is_loopback(ep.host):  # not reachable from the machine's other interfaces
                    self.sock.bind(("127.0.0.1", source_port))
                elif source_port:
                    self.sock.bind(("", source_port))
                self.peer = (ep.host, ep.port)
        except OSError as exc:
            self.sock.close()
            raise LinkError(f"endpoint {url}: cannot open: {exc}") from None
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.accept = accept
        self.release_after = release_after
        self.pinned = ep.kind == "udpout" or peer is not None  # its peer is given, for good
        self.locked = self.pinned
        self.peer_heard = float("-inf")  # monotonic time of the last datagram from the peer
        self.bad_packets = 0
        self.foreign = 0  # datagrams from an address other than the peer, dropped unparsed
        self.relocks = 0  # times a udpin link's lock passed to a new peer after a silence
        self.received = 0
        self.sent = 0
        self.tlog: Any = None  # an open binary file while recording
        # The HIL link's reader of one-frame datagrams (mavlink_bridge/frames.py); what it does not
        # take (signing on, a bad or unknown frame) goes through pymavlink's parser.
        self.frames = frames
        if sign is not None:
            self.setup_signing(sign)

    def setup_signing(self, key: bytes, link_id: int = 0) -> None:
        """MAVLink 2 signing with ``key`` (32 bytes): outgoing frames signed, incoming checked."""
        if len(key) != 32:
            raise LinkError(f"signing key must be 32 bytes, got {len(key)}")
        sg = self.mav.signing
        sg.secret_key, sg.sign_outgoing, sg.link_id = bytes(key), True, link_id
        sg.timestamp = signing_timestamp()
        sg.allow_unsigned_callback = lambda _mav, msg_id: msg_id in UNSIGNED_OK

    def disable_signing(self) -> None:
        sg = self.mav.signing
        sg.secret_key, sg.sign_outgoing, sg.allow_unsigned_callback = None, False, None

    @property
    def signing(self) -> bool:
        return self.mav.signing.secret_key is not None

    @property
    def signing_rejects(self) -> int:
        return self.mav.signing.reject_count

    def open_tlog(self, path: Path) -> None:
        """Record every message sent or received here as a MAVLink telemetry log (``.tlog``): each
        frame prefixed by the 8-byte big-endian wall-clock time in µs (as MAVProxy writes them)."""
        self.tlog = open(path, "wb", buffering=0)  # noqa: SIM115 - closed in close()

    def _record(self, frame: bytes) -> None:
        if self.tlog is not None:
            self.tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(frame))

    def fileno(self) -> int:
        return self.sock.fileno()

    @property
    def url(self) -> str:
        return self.endpoint.url

    def recv(self, limit: int | None = None) -> list:
        """Every message waiting on the socket from the link's peer (never blocks); malformed
        packets and datagrams from other addresses counted and dropped (module docstring).

        ``limit``: read at most that many datagrams (the rest stay queued for the next call). A
        lockstep loop reads one per ``select``: it saves the read that would find the queue empty."""
        out: list = []
        now: float | None = None
        reads = 0
        while limit is None or reads < limit:
            reads += 1
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:  # e.g. ICMP port unreachable reported on a udpout socket
                continue
            if now is None:
                now = time.monotonic()
            if addr == self.peer:
                self.peer_heard = now
            elif self.locked and (self.pinned or now - self.peer_heard < self.release_after):
                self.foreign += 1
                continue
            fast = None if self.frames is None else self.frames.read(data, self.mav)
            msgs = [fast] if fast is not None else self._parse(data)
            if addr != self.peer:  # a udpin link without a (live) peer: the first accepted sender locks it
                taken = [m for m in msgs if self.accept is None or self.accept(m)]
                if not taken:
                    self.foreign += 1
                    continue
                self.relocks += self.peer is not None
                self.peer, self.locked, self.peer_heard = addr, True, now
            for m in msgs:
                self.received += 1
                out.append(m)
                if self.tlog is not None:
                    self._record(m.get_msgbuf())
        return out

    def _parse(self, data: bytes) -> list:
        """The valid messages of one datagram (bad frames counted)."""
        try:
            msgs = self.mav.parse_buffer(data) or []
        except mavlink.MAVError:  # a bad CRC or signature (robust parsing raises on some frames)
            self.bad_packets += 1
            self.mav.buf = bytearray()
            self.mav.buf_index = 0
            return []
        good = [m for m in msgs if m.get_type() != "BAD_DATA" and not m.get_type().startswith("UNKNOWN_")]
        self.bad_packets += len(msgs) - len(good)
        if len(self.mav.buf) > self.mav.buf_index:  # a datagram ends inside a frame: truncated
            self.bad_packets += 1  # (UDP: a frame never spans two datagrams, so it is dropped)
            self.mav.buf = bytearray()
            self.mav.buf_index = 0
        return good

    def send(self, msg: mavlink.MAVLink_message) -> bytes | None:
        """Pack and send ``msg``; returns the bytes sent (None when there is no peer yet)."""
        buf = msg.pack(self.mav)
        if self.peer is None:
            return None
        self.send_bytes(buf)
        return buf

    def send_bytes(self, buf: bytes) -> None:
        if self.peer is None:
            return
        try:
            self.sock.sendto(buf, self.peer)
            self.sent += 1
            if self.tlog is not None:
                self._record(buf)
        except OSError:  # no listener yet (ICMP unreachable) or a full buffer: UDP is lossy
            pass

    def close(self) -> None:
        self.sock.close()
        if self.tlog is not None:
            self.tlog.close()
            self.tlog = None
