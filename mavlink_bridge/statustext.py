"""STATUSTEXT longer than its 50-byte field: MAVLink 2 chunks (``id``, ``chunk_seq``) and their
reassembly on the ground-station side.

The common dialect's rule: ``id`` 0 means the message is a single chunk; otherwise every chunk of
one logical message carries the same non-zero ``id`` and ``chunk_seq`` 0, 1, ..., and a chunk
whose text holds a null (i.e. is shorter than 50 bytes) is the last one. A text of a multiple of
50 bytes therefore ends with an empty chunk. The text is sent as ASCII (a character outside it
becomes "?"): MAVLink char fields are decoded as ASCII by pymavlink and MAVProxy.
"""

from __future__ import annotations

TEXT_BYTES = 50  # STATUSTEXT.text
MAX_CHUNKS = 256  # chunk_seq is a uint8


def chunks(text: str, msg_id: int) -> list[tuple[bytes, int, int]]:
    """(text bytes, id, chunk_seq) for each STATUSTEXT that carries ``text``; ``msg_id`` (1..65535)
    is used only when the text needs more than one chunk."""
    data = text.encode("ascii", errors="replace")
    if len(data) <= TEXT_BYTES:
        return [(data, 0, 0)]
    if not 1 <= msg_id <= 0xFFFF:
        raise ValueError(f"STATUSTEXT id must be in 1..65535, got {msg_id}")
    out: list[tuple[bytes, int, int]] = []
    start = 0
    while start < len(data):
        end = min(start + TEXT_BYTES, len(data))
        out.append((data[start:end], msg_id, len(out)))
        start = end
    if len(out[-1][0]) == TEXT_BYTES:
        out.append((b"", msg_id, len(out)))  # the null that ends the message
    if len(out) > MAX_CHUNKS:
        raise ValueError(f"STATUSTEXT of {len(data)} bytes needs more than {MAX_CHUNKS} chunks")
    return out


class Reassembler:
    """Joins the chunks of long STATUSTEXT messages, per sender and id (a ground station's side).

    ``feed(msg)`` returns the whole text once its last chunk arrived (at once for a single-chunk
    message), else None. A chunk out of order restarts that message: its text is given as far as
    it was received, marked with "[...]" where a chunk was lost, rather than silently dropped.
    """

    def __init__(self) -> None:
        self._parts: dict[tuple[int, int, int], list[str]] = {}

    def feed(self, msg) -> str | None:
        text = msg.text
        msg_id = getattr(msg, "id", 0)
        if not msg_id:
            return text
        key = (msg.get_srcSystem(), msg.get_srcComponent(), msg_id)
        parts = self._parts.setdefault(key, [])
        if msg.chunk_seq != len(parts):
            parts.append("[...]")
        parts.append(text)
        if len(text.encode()) < TEXT_BYTES:
            del self._parts[key]
            return "".join(parts)
        return None
