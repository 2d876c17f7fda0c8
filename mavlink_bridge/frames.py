"""MAVLink 2 frames of the HIL link's two messages, packed and read without pymavlink's per-message
machinery, byte for byte as pymavlink does it (issue 10: the lockstep's per-step cost).

pymavlink packs a message by building a message object, then a header object, a bytearray and a
CRC object; it reads one by feeding the datagram through its stream parser (a buffer, a state
machine, then ``decode``). On the HIL link every datagram is one frame of one of two types, once
per control step on each side, so both ends use this instead:

* ``Codec.pack(mav, *fields)``: the frame pymavlink's ``msg.pack(mav)`` gives for the fields in
  their declared order (the payload's trailing zeros stripped, the header with ``mav``'s sequence
  and ids, CRC-16/MCRF4XX with the message's CRC_EXTRA). With signing on (``mav.signing.sign_outgoing``)
  it packs through pymavlink, which signs.
* ``FrameReader.read(data)``: the pymavlink message of a datagram that is exactly one unsigned
  MAVLink 2 frame of a type it knows, with a good CRC; None for anything else (signing on, a
  signed, truncated, concatenated or corrupt frame, another type), which then goes through
  pymavlink's parser as before, so every bad datagram is still counted and dropped there
  (docs/hardening.md). The message it returns is the one pymavlink's ``decode`` builds (same
  class, fields, header, ``get_msgbuf``); the range checks on its fields come after, unchanged.

The layouts are taken from pymavlink's own message classes (their ``unpacker``, ``orders``,
``lengths``, ``crc_extra``), not written out here; ``tests/test_hil_frames.py`` compares both
directions with pymavlink on random fields.
"""

from __future__ import annotations

import struct
from typing import Any

from pymavlink.dialects.v20 import common as mavlink
from pymavlink.generator import mavcrc

_V2_HEADER = struct.Struct("<BBBBBBBHB")  # as pymavlink's MAVLink_header.pack (MAVLink 2)
_CRC = struct.Struct("<H")
_HEADER_LEN, _CRC_LEN = 10, 2
MAGIC_V2 = 253


def _crc(buf: bytes) -> int:
    """CRC-16/MCRF4XX of ``buf`` (pymavlink's x25crc: fastcrc when it is installed)."""
    if mavcrc.mcrf4xx is not None:
        return int(mavcrc.mcrf4xx(buf, 0xFFFF))
    return int(mavcrc.x25crc(buf).crc)


class Codec:
    """Pack and read one message type (no char-array fields) as pymavlink does."""

    def __init__(self, msgtype: type) -> None:
        self.msgtype: Any = msgtype
        self.msgid: int = msgtype.id  # type: ignore[attr-defined]
        self.unpacker: struct.Struct = msgtype.unpacker  # type: ignore[attr-defined]
        self.crc_extra = bytes([msgtype.crc_extra])  # type: ignore[attr-defined]
        orders, lengths = msgtype.orders, msgtype.lengths  # type: ignore[attr-defined]
        if any(c == "s" for c in self.unpacker.format):
            raise ValueError(f"{msgtype.__name__}: char fields are not supported here")
        # declared field d sits at wire position orders[d]; wire position w holds lengths[w] values
        tips = [sum(lengths[:w]) for w in range(len(lengths))]
        self._read = [(tips[orders[d]], lengths[orders[d]]) for d in range(len(orders))]
        self._write = sorted(range(len(orders)), key=lambda d: orders[d])  # declared index per wire slot
        self._array_slots = [i for i, d in enumerate(self._write) if lengths[orders[d]] > 1][::-1]

    def payload(self, fields: tuple) -> bytes:
        """The full payload of the declared-order ``fields``."""
        flat = [fields[d] for d in self._write]
        for slot in self._array_slots:  # (from the last: the slots before it stay where they are)
            flat[slot:slot + 1] = flat[slot]
        return self.unpacker.pack(*flat)

    def pack(self, mav: Any, *fields: Any) -> bytes:
        """The frame ``msgtype(*fields).pack(mav)`` gives (signed through pymavlink when signing is on)."""
        if mav.signing.sign_outgoing:
            return self.msgtype(*fields).pack(mav)  # type: ignore[no-any-return]
        payload = self.payload(fields).rstrip(b"\0") or b"\0"  # MAVLink 2 truncation, as pymavlink's _pack
        m = self.msgid
        body = _V2_HEADER.pack(MAGIC_V2, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                               m & 0xFFFF, m >> 16) + payload
        return body + _CRC.pack(_crc(body[1:] + self.crc_extra))

    def message(self, data: bytes) -> Any:
        """The pymavlink message of ``data``, one unsigned frame of this type whose CRC was checked."""
        mlen = data[1]
        size = self.unpacker.size
        payload = data[_HEADER_LEN:_HEADER_LEN + mlen]
        if mlen < size:
            payload = payload + bytes(size - mlen)
        t = self.unpacker.unpack(payload[:size])
        fields = [t[tip] if n == 1 else list(t[tip:tip + n]) for tip, n in self._read]
        msg = self.msgtype(*fields)
        buf = bytearray(data)
        msg._signed = False
        msg._msgbuf = buf
        msg._payload = buf[6:-_CRC_LEN]  # (as pymavlink's decode slices it)
        msg._crc = data[-2] | data[-1] << 8
        msg._header = mavlink.MAVLink_header(self.msgid, 0, data[3], mlen, data[4], data[5], data[6])
        return msg


class FrameReader:
    """Reads the datagrams that are one good unsigned MAVLink 2 frame of the given types."""

    def __init__(self, msgtypes: tuple[type, ...]) -> None:
        self.codecs = {c.msgid: c for c in (Codec(t) for t in msgtypes)}

    def read(self, data: bytes, mav: Any) -> Any:
        """The message of ``data``, or None: let pymavlink parse it (module docstring)."""
        n = len(data)
        if (n < _HEADER_LEN + _CRC_LEN or data[0] != MAGIC_V2 or data[2] != 0
                or n != data[1] + _HEADER_LEN + _CRC_LEN or mav.signing.secret_key is not None):
            return None
        codec = self.codecs.get(data[7] | data[8] << 8 | data[9] << 16)
        if codec is None or _crc(data[1:-_CRC_LEN] + codec.crc_extra) != (data[-2] | data[-1] << 8):
            return None
        return codec.message(data)


HIL_STATE = Codec(mavlink.MAVLink_hil_state_quaternion_message)
HIL_CONTROLS = Codec(mavlink.MAVLink_hil_actuator_controls_message)
HIL_TYPES = (mavlink.MAVLink_hil_state_quaternion_message, mavlink.MAVLink_hil_actuator_controls_message,
             mavlink.MAVLink_heartbeat_message)
