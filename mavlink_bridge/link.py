"""UDP MAVLink 2 endpoints named by pymavlink URLs (``udpin:HOST:PORT``, ``udpout:HOST:PORT``).

A thin, fast transport: one non-blocking socket, pymavlink's MAVLink 2 parser and packer, and a
count of malformed packets (ignored). ``udpin`` listens and answers whoever last talked to it;
``udpout`` sends to its address and, once a peer talks back from another address, answers it.
"""

from __future__ import annotations

import socket
import struct
import time
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

MAX_DATAGRAM = 65535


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
    return Endpoint(kind, parts[1] or "0.0.0.0", port)


class Link:
    """One MAVLink 2 UDP endpoint speaking as (``sysid``, ``compid``)."""

    def __init__(self, url: str, sysid: int, compid: int) -> None:
        self.endpoint = parse_url(url)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        try:
            if self.endpoint.kind == "udpin":
                # No SO_REUSEADDR: on Linux two UDP sockets that both set it may bind one port, and
                # the second then takes the first one's datagrams (one HIL port, one pair).
                self.sock.bind((self.endpoint.host, self.endpoint.port))
                self.peer: tuple[str, int] | None = None
            else:
                self.peer = (self.endpoint.host, self.endpoint.port)
        except OSError as exc:
            self.sock.close()
            raise LinkError(f"endpoint {url}: cannot open: {exc}") from None
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.bad_packets = 0
        self.received = 0
        self.sent = 0
        self.tlog = None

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

    def recv(self) -> list:
        """Every message waiting on the socket (never blocks); malformed packets counted."""
        out: list = []
        while True:
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:  # e.g. ICMP port unreachable reported on a udpout socket
                continue
            self.peer = addr
            try:
                msgs = self.mav.parse_buffer(data)
            except mavlink.MAVError:
                self.bad_packets += 1
                self.mav.buf = bytearray()
                self.mav.buf_index = 0
                continue
            for m in msgs or ():
                if m.get_type() == "BAD_DATA":
                    self.bad_packets += 1
                else:
                    self.received += 1
                    out.append(m)
                    if self.tlog is not None:
                        self._record(m.get_msgbuf())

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
