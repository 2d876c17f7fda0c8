"""MCAP flight logs (docs/logs.md): state, reference, input, tracking error, controller internals and
events as JSON-schema channels, plus the vehicle pose and both paths in Foxglove's well-known schemas.

The file is written in chunks that are closed and handed to the OS every ``flush_every`` seconds of
simulated time, each commit leaving a complete MCAP file (a provisional footer without summary at its
end, ``_DirectStream``): if the writing process dies (even ``kill -9``) the file keeps every message up
to the last closed chunk and opens with mcap's ``make_reader(...).iter_messages()``. With ``live``, the
writer also serves the channels over the Foxglove WebSocket protocol (``tailsitter.foxglove_live``).
"""

from __future__ import annotations

import contextlib
import fcntl
import gc
import json
import math
import os
import pickle
import signal
import struct
import sys
import threading
import time
import traceback
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from tailsitter_sitl.log_schemas import (  # noqa: F401 - re-exported: the log's names are flightlog's too
    BODY_FRAME,
    CONTROLLER_SCHEMA,
    ERROR_SCHEMA,
    FRAME_TRANSFORM_SCHEMA,
    INPUT_FIELDS,
    INPUT_SCHEMA,
    LOCATION_FIX_SCHEMA,
    LOG_SCHEMA,
    POSE_IN_FRAME_SCHEMA,
    REFERENCE_SCHEMA,
    SCENE_UPDATE_SCHEMA,
    STATE_FIELDS,
    STATE_SCHEMA,
    TOPIC_CONTROLLER,
    TOPIC_ERROR,
    TOPIC_EVENTS,
    TOPIC_INPUT,
    TOPIC_LOCATION,
    TOPIC_MODEL,
    TOPIC_PATHS,
    TOPIC_POSE,
    TOPIC_REF_POSE,
    TOPIC_REFERENCE,
    TOPIC_SCHEMAS,
    TOPIC_STATE,
    TOPIC_TF,
    WORLD_FRAME,
)
from tailsitter_sitl.mavlink_bridge.priority import may_leave_idle, set_idle
from tailsitter_sitl.vehicle.frames import enu_flu_quaternion, wrap_angle
from tailsitter_sitl.vehicle.geodesy import Home, ned_to_geodetic
from tailsitter_sitl.vehicle_model import vehicle_entity

LIVE_EVERY = 0.04  # s of simulated time between two batches to the writer when serving live (25 Hz)
# ... and otherwise: a batch is pickled on the flying process's loop, so small ones often (25 steps at
# 250 Hz: about 1 ms) rather than a chunk's worth at once (up to 5 ms: a real-time loop's missed tick)
SEND_EVERY = 0.1
# The writer process runs at idle priority (SCHED_IDLE: only on CPU time nothing else wants, so a
# lockstep loop keeps both cores of a small machine) while it is at most WRITER_LAG_S of simulated
# time behind the flying process; further behind, the flying process raises it to normal priority
# until it is back within WRITER_CATCH_UP_S (and for the close), so its backlog stays bounded.
# Where the raise would be refused (no CAP_SYS_NICE, RLIMIT_NICE < 20) it stays at normal priority.
WRITER_LAG_S = 2.0
WRITER_CATCH_UP_S = 1.0  # (a flush interval, 0.5 s by default, is always on its way)


# ---- helpers -------------------------------------------------------------------------------------


def attitude_quaternion(psi: float, phi: float, theta: float) -> tuple[float, float, float, float]:
    """(x, y, z, w), Foxglove's order, of R = rot_z(psi) rot_x(phi) rot_y(theta): body FLU -> world ENU."""
    w, x, y, z = enu_flu_quaternion(psi, phi, theta)
    return x, y, z, w


def _dumps(msg: dict[str, Any]) -> bytes:
    """Strict JSON (orjson): a NaN or infinity (e.g. an undefined feed-forward) is written as null;
    floats as the shortest text that reads back to the same double."""
    return orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY)


MCAP_MAGIC = b"\x89MCAP0\r\n"
# A provisional end: a Footer with no summary (opcode 0x02, length 20, summary_start 0,
# summary_offset_start 0, crc 0) and the magic, 37 bytes. Once the next data is in the file its first
# 9 bytes become the head of a private record (opcode 0x80, length 28) that every reader skips.
_TAIL = struct.pack("<BQQQI", 0x02, 20, 0, 0, 0) + MCAP_MAGIC
_SKIP_HEAD = struct.pack("<BQ", 0x80, len(_TAIL) - 9)


class _DirectStream:
    """The MCAP file, kept a complete MCAP file after every commit (docs/logs.md, "Crash safety").

    Writes are buffered until ``commit()``; a commit writes, each step leaving a readable file:
    1. a provisional end (footer without summary + magic) after the new data's place;
    2. the new data, where the previous provisional end's bytes are followed by it;
    3. 9 bytes turning that previous end into a record readers skip.
    So a process killed at any point (even ``kill -9``) leaves a file that ``mcap.reader.make_reader``
    opens (no summary: it reads it linearly) with every committed chunk. ``tell()`` counts the
    provisional ends as part of the data, so the summary's offsets stay right. The MCAP writer may
    seek back within what it wrote since the last commit (it fills in a chunk's length after the chunk).
    """

    def __init__(self, path: Path) -> None:
        # Written under a temporary name until its first commit, then renamed: at ``path`` the file is
        # always a complete MCAP file, never an empty or half-written header.
        self._path = path
        self._part: Path | None = path.with_name(f".{path.name}.part")
        self._fd = os.open(self._part, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0  # logical position of the buffer's end
        self._cur = 0  # the writer's position (tell, seek): at the end but while it patches a length
        self._buf = bytearray()
        self._base = 0  # file offset of the buffer's first byte
        self._tail_at: int | None = None  # file offset of the provisional end before the buffer

    def write(self, data: bytes) -> int:
        at = self._cur
        if at == self._pos:  # appended (the common case)
            self._buf += data
        elif at >= self._base:  # the writer patching what it wrote since the last commit (a length)
            i = at - self._base
            self._buf[i:i + len(data)] = data
        else:
            raise OSError(f"MCAP stream: a write at {at}, before the last commit at {self._base}")
        self._cur = at + len(data)
        self._pos = max(self._pos, self._cur)
        return len(data)

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:
        base = {os.SEEK_SET: 0, os.SEEK_CUR: self._cur, os.SEEK_END: self._pos}[whence]
        self._cur = base + offset
        return self._cur

    def tell(self) -> int:
        return self._cur

    def flush(self) -> None:
        pass

    def _pwrite(self, data: bytes, offset: int) -> None:
        view = memoryview(data)
        while view:
            n = os.pwrite(self._fd, view, offset)
            view, offset = view[n:], offset + n

    def commit(self, final: bool = False) -> None:
        """Hand the buffer to the OS as above; ``final``: the buffer ends with the writer's own
        footer and magic, so no provisional end is added."""
        if self._fd < 0 or (not self._buf and not final):
            return
        if not final:
            self._pwrite(_TAIL, self._pos)
        self._pwrite(bytes(self._buf), self._base)
        if self._tail_at is not None:
            self._pwrite(_SKIP_HEAD, self._tail_at)
        self._buf.clear()
        if self._part is not None:
            os.replace(self._part, self._path)
            self._part = None
        if final:
            self._tail_at = None
            self._base = self._pos
        else:
            self._tail_at = self._pos
            self._pos += len(_TAIL)
            self._base = self._pos
        self._cur = self._pos

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


@dataclass(frozen=True)
class Vehicle:
    """What the log needs of the vehicle besides its state: the home (for /location, the Map panel)
    and the propeller arm and thrust limit (for the /vehicle/model entity)."""

    home: Home = field(default_factory=Home)
    arm: float = 0.2  # m, the airframe's l
    thrust_max: float = 40.0  # N, full opacity of a propeller disc
    lean: bool = False  # pose and /tf every trail_dt (25 Hz) instead of every step: the plant's log

    @classmethod
    def of(cls, airframe: Any, home: Home | None = None, lean: bool = False) -> Vehicle:
        return cls(home or Home(), float(airframe.l), float(getattr(airframe, "thrust_max", 40.0)), lean)


@dataclass
class _PathTrail:
    points: list[tuple[float, float, float]] = field(default_factory=list)
    last_sample: float = -math.inf
    segment: int = 0


# ---- the per-step messages -------------------------------------------------------------------------
# A control step writes 7-8 messages of fixed fields, each a dict of plain floats encoded by orjson
# (``_json_object``, ``_dumps``): about five times faster than %-templates of float reprs (15.0 against
# 3.1 µs for 13 floats, dict included), and the log's writer runs beside the lockstep loop on the same
# CPUs (docs/performance.md).

_STATE_KEYS = ("t",) + STATE_FIELDS
_INPUT_KEYS = ("t",) + INPUT_FIELDS
_REFERENCE_KEYS = ("t",) + STATE_FIELDS + tuple(f"{n}_ff" for n in INPUT_FIELDS)
_ERROR_KEYS = ("t",) + tuple(f"e_{n}" for n in STATE_FIELDS) + ("position", "attitude")
_NAN4 = (math.nan,) * 4
REFERENCE_COLOR = (0.1, 0.8, 0.2, 1.0)  # green
FLOWN_COLOR = (1.0, 0.3, 0.1, 1.0)  # orange


def _json_object(keys: tuple[str, ...], values: tuple) -> bytes:
    """The JSON object of ``keys`` and ``values`` (a non-finite value is null)."""
    return orjson.dumps(dict(zip(keys, values)))


def _pose(stamp: dict[str, int], frame: str, p: Sequence[float], q: Sequence[float]) -> dict[str, Any]:
    """A foxglove.PoseInFrame of position ``p`` (x, y, z) and quaternion ``q`` (x, y, z, w)."""
    return {"timestamp": stamp, "frame_id": frame,
            "pose": {"position": {"x": p[0], "y": p[1], "z": p[2]},
                     "orientation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}}}


# ---- the writer ----------------------------------------------------------------------------------


class _McapLog:
    """The MCAP file and its encoding: what ``FlightLog`` does, in this process (``background=False``,
    and until its writer process starts) or in its writer process."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None, flush_every: float,
                 trail_dt: float, epoch_ns: int | None, compression: str, vehicle: Vehicle | None = None,
                 live: tuple[str, int] | None = None) -> None:
        self.vehicle = vehicle or Vehicle()
        self.live_addr = live
        self.live: Any = None  # the LiveServer, once started
        self._live_tried = False
        if not (flush_every > 0 and math.isfinite(flush_every)):
            raise ValueError(f"flush_every must be a positive number of seconds, got {flush_every}")
        self.path = Path(path)
        if not self.path.parent.exists():
            raise FileNotFoundError(f"log {self.path}: folder {self.path.parent} does not exist")
        from foxglove import Channel, Context, Schema, open_mcap
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        comp = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}
        if compression not in comp:
            raise ValueError(f"compression must be one of {', '.join(comp)}, got {compression!r}")
        self._stream = _DirectStream(self.path)
        # The Foxglove SDK's MCAP writer (compiled): a third of the cost per message of mcap's Python
        # writer. One context per log, no compression threads (the writer process stays one thread).
        self._context = Context()
        options = MCAPWriteOptions(compression=comp[compression], profile="", chunk_size=4 * 1024 * 1024,
                                   compression_threads=0)
        self._w = open_mcap(self._stream, context=self._context,  # type: ignore[arg-type]  # a file-like
                            writer_options=options)
        self.epoch_ns = int(epoch_ns if epoch_ns is not None else time.time_ns() // 10**9 * 10**9)
        self.flush_every = float(flush_every)
        self.trail_dt = float(trail_dt)
        self.last_flush = -math.inf
        self.flushed_until: float | None = None  # simulated time of the last message on disk
        self.closed = False
        self._trail = _PathTrail()
        self.messages = 0
        schemas: dict[str, Any] = {}
        for schema in TOPIC_SCHEMAS.values():
            if schema["title"] not in schemas:
                schemas[schema["title"]] = Schema(name=schema["title"], encoding="jsonschema",
                                                  data=json.dumps(schema).encode())
        self._ch: dict[str, Any] = {
            topic: Channel(topic, message_encoding="json", schema=schemas[schema["title"]],
                           context=self._context)
            for topic, schema in TOPIC_SCHEMAS.items()
        }
        # each channel's compiled log call (what ``Channel.log`` calls for bytes, without its checks)
        self._logs = {topic: ch.base.log for topic, ch in self._ch.items()}
        meta = {
            "frame": "world = the paper's ENU frame (z up); base_link = body FLU",
            "epoch_ns": str(self.epoch_ns),
            **(metadata or {}),
        }
        self._w.write_metadata("tailsitter", {k: str(v) for k, v in meta.items()})
        self._w.flush()
        self._stream.commit()

    # -- low level --
    def _stamp(self, t: float) -> tuple[int, dict[str, int]]:
        ns = self.epoch_ns + int(round(t * 1e9))
        return ns, {"sec": ns // 10**9, "nsec": ns % 10**9}

    def _add(self, topic: str, ns: int, data: bytes) -> None:
        self._logs[topic](data, ns)
        self.messages += 1
        if self.live_addr is not None:
            if self.live is None:
                self.start_live()
            if self.live is not None:
                self.live.publish(topic, ns, data)

    def start_live(self) -> None:
        """Serve the channels over the Foxglove WebSocket protocol (tailsitter/foxglove_live.py), once;
        where the file is written (the writer process)."""
        if self.live_addr is None or self._live_tried:
            return
        self._live_tried = True
        from tailsitter_sitl.foxglove_live import start_live

        host, port = self.live_addr
        self.live = start_live(host, port, TOPIC_SCHEMAS, f"tailsitter-sitl ({self.path.name})")

    def _put(self, topic: str, t: float, msg: dict[str, Any]) -> None:
        ns, _ = self._stamp(t)
        self._add(topic, ns, _dumps(msg))

    def _flush(self, t: float) -> None:
        self._w.flush()  # closes the chunk (with its message indexes)
        self._stream.commit()  # and writes it to the file, which stays a complete MCAP file
        self.last_flush = t
        self.flushed_until = t

    def flush_due(self, t: float) -> bool:
        return t - self.last_flush >= self.flush_every - 1e-9

    # -- records --
    def event(self, t: float, message: str, level: int, name: str) -> None:
        _, stamp = self._stamp(t)
        self._put(TOPIC_EVENTS, t, {"timestamp": stamp, "level": int(level), "message": str(message),
                                    "name": name, "file": "", "line": 0})
        self._flush(t)  # events are rare and matter after a crash: flush them at once

    def line(self, t: float, entity_id: str, points: np.ndarray, rgba: tuple[float, float, float, float],
             thickness: float) -> None:
        _, stamp = self._stamp(t)
        r, g, b, a = rgba
        ent = {
            "timestamp": stamp,
            "frame_id": WORLD_FRAME,
            "id": entity_id,
            "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False,
            "metadata": [],
            "lines": [
                {
                    "type": 0,
                    "pose": {
                        "position": {"x": 0.0, "y": 0.0, "z": 0.0},
                        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                    },
                    "thickness": thickness,
                    "scale_invariant": False,
                    "points": [{"x": float(p[0]), "y": float(p[1]), "z": float(p[2])} for p in points],
                    "color": {"r": r, "g": g, "b": b, "a": a},
                    "colors": [],
                    "indices": [],
                }
            ],
        }
        self._put(TOPIC_PATHS, t, {"deletions": [], "entities": [ent]})

    def step(self, t: float, xi: list[float], u: list[float], xi_d: list[float] | None,
             u_ff: list[float] | None, internals: dict[str, float] | None) -> None:
        """One control step from plain floats (``FlightLog.step`` checks and converts them)."""
        ns = self.epoch_ns + int(round(t * 1e9))
        sec, nsec = divmod(ns, 10**9)
        add = self._add
        add(TOPIC_STATE, ns, _json_object(_STATE_KEYS, (t, *xi)))
        add(TOPIC_INPUT, ns, _json_object(_INPUT_KEYS, (t, *u)))
        tr = self._trail
        sample = t - tr.last_sample >= self.trail_dt - 1e-9
        if sample or not self.vehicle.lean:
            stamp = {"sec": sec, "nsec": nsec}
            q = attitude_quaternion(xi[3], xi[4], xi[5])
            pose = _pose(stamp, WORLD_FRAME, xi, q)
            add(TOPIC_POSE, ns, orjson.dumps(pose))
            p, r = pose["pose"]["position"], pose["pose"]["orientation"]
            add(TOPIC_TF, ns, orjson.dumps({"timestamp": stamp, "parent_frame_id": WORLD_FRAME,
                                            "child_frame_id": BODY_FRAME, "translation": p, "rotation": r}))
        if xi_d is not None:
            ff = u_ff if u_ff is not None else _NAN4
            add(TOPIC_REFERENCE, ns, _json_object(_REFERENCE_KEYS, (t, *xi_d, *ff)))
            e = [a - b for a, b in zip(xi, xi_d)]
            e[3:6] = [wrap_angle(v) for v in e[3:6]]
            position = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
            attitude = math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5])
            add(TOPIC_ERROR, ns, _json_object(_ERROR_KEYS, (t, *e, position, attitude)))
            q_d = attitude_quaternion(xi_d[3], xi_d[4], xi_d[5])
            add(TOPIC_REF_POSE, ns, orjson.dumps(_pose({"sec": sec, "nsec": nsec}, WORLD_FRAME, xi_d, q_d)))
        if internals:
            add(TOPIC_CONTROLLER, ns, _json_object(("t", *internals), (t, *internals.values())))
        # The flown path: one LINE_STRIP entity per flush interval (each starts where the last ended).
        if sample:
            tr.points.append((xi[0], xi[1], xi[2]))
            tr.last_sample = t
            self.model(t, xi, u)
        if self.flush_due(t):
            if len(tr.points) >= 2:
                self.line(t, f"flown/{tr.segment:05d}", np.array(tr.points), FLOWN_COLOR, 0.3)
                tr.segment += 1
                tr.points = tr.points[-1:]
            self._flush(t)

    def model(self, t: float, xi: list[float], u: list[float]) -> None:
        """The vehicle model on the body frame and the position as a fix (every ``trail_dt``)."""
        _, stamp = self._stamp(t)
        v = self.vehicle
        self._put(TOPIC_MODEL, t, {"deletions": [], "entities": [vehicle_entity(stamp, u, v.arm, v.thrust_max,
                                                                                 BODY_FRAME)]})
        lat, lon, alt = ned_to_geodetic(xi[1], xi[0], -xi[2], v.home)  # ENU (east, north, up) -> NED
        self._put(TOPIC_LOCATION, t, {"timestamp": stamp, "frame_id": BODY_FRAME, "latitude": lat,
                                      "longitude": lon, "altitude": alt, "position_covariance": [0.0] * 9,
                                      "position_covariance_type": 0})

    def rows(self, block: np.ndarray) -> None:
        """Steps from rows of (t, xi[12], u[4]) (a plant's log: no reference), then a flush."""
        for row in block.tolist():
            self.step(row[0], row[1:13], row[13:17], None, None, None)
        if len(block) and self.flushed_until != block[-1, 0]:
            self._flush(float(block[-1, 0]))

    def close(self) -> None:
        if self.closed:
            return
        tr = self._trail
        if len(tr.points) >= 2:
            self.line(tr.last_sample, f"flown/{tr.segment:05d}", np.array(tr.points), FLOWN_COLOR, 0.3)
        self._w.close()
        self._stream.commit(final=True)
        self._stream.close()
        self.closed = True
        if self.live is not None:
            self.live.close()

    def apply(self, record: tuple) -> None:
        """One record of ``FlightLog``'s stream: ("s", step args), ("e", event args), ("l", line args)."""
        kind = record[0]
        if kind == "s":
            self.step(*record[1:])
        elif kind == "e":
            self.event(*record[1:])
        elif kind == "l":
            self.line(*record[1:])
        elif kind == "r":
            self.rows(*record[1:])
        else:
            raise ValueError(f"log {self.path}: unknown record {kind!r}")


class _WriterProcess:
    """The log's writer process: forked from the flying process with the ``_McapLog`` as it stands,
    fed batches of records (pickled lists of plain floats) through a pipe, one batch per chunk.

    The flying process never waits for it: its end of the pipe is non-blocking and what does not fit
    waits in memory for the next write. The writer reports each flush (the simulated time, 8 bytes)
    on a second pipe. When the flying process dies, the writer sees the end of the pipe, writes what
    it received and closes the file with its summary. Its priority: ``pace`` (WRITER_LAG_S)."""

    def __init__(self, log: _McapLog) -> None:
        data_r, data_w = os.pipe()
        ack_r, ack_w = os.pipe()
        with contextlib.suppress(AttributeError, OSError):  # Linux: room for ~10 s of flight at 250 Hz
            fcntl.fcntl(data_w, fcntl.F_SETPIPE_SZ, 1 << 20)
        pid = os.fork()
        if pid == 0:  # the writer
            code = 1
            try:
                os.close(data_w)
                os.close(ack_r)
                _writer_main(log, data_r, ack_w)
                code = 0
            except BaseException:  # noqa: BLE001 - say why on stderr, exit 1
                traceback.print_exc()
            finally:
                os._exit(code)
        os.close(data_r)
        os.close(ack_w)
        log._stream.close()  # this process writes nothing more to the file
        os.set_blocking(data_w, False)
        os.set_blocking(ack_r, False)
        self.pid, self.path = pid, log.path
        self._data, self._ack = data_w, ack_r
        self._pending = bytearray()
        self.flushed_until = log.flushed_until
        self.failed = False
        self._may_idle = may_leave_idle()  # idle priority only where it can be undone
        self.idle = self._may_idle and set_idle(pid, True)
        self._first_t: float | None = None  # the simulated time of the first batch paced

    def pace(self, t: float) -> None:
        """The writer's priority for a flying process at simulated time ``t``: normal while it lags
        more than WRITER_LAG_S (until back within WRITER_CATCH_UP_S), else idle."""
        done = self.poll()
        if done is None:  # nothing acknowledged yet: lagging since the first batch
            done = self._first_t = t if self._first_t is None else self._first_t
        lag = t - done
        if self.idle and lag > WRITER_LAG_S:
            self.idle = not set_idle(self.pid, False)
        elif not self.idle and self._may_idle and lag <= WRITER_CATCH_UP_S:
            self.idle = set_idle(self.pid, True)

    def send(self, records: list) -> None:
        blob = pickle.dumps(records, protocol=pickle.HIGHEST_PROTOCOL)
        self._pending += struct.pack("<I", len(blob))
        self._pending += blob
        self.drain()

    def drain(self) -> None:
        while self._pending and not self.failed:
            try:
                n = os.write(self._data, self._pending)
            except BlockingIOError:
                return
            except OSError as exc:  # the writer died: keep flying, say so once
                self.failed = True
                print(f"tailsitter: log {self.path}: the writer process is gone ({exc}); "
                      "the file keeps what it wrote", file=sys.stderr, flush=True)
                return
            del self._pending[:n]

    def poll(self) -> float | None:
        """The simulated time of the last flush the writer reported."""
        while True:
            try:
                got = os.read(self._ack, 8 * 64)
            except BlockingIOError:
                break
            if not got:
                break
            whole = len(got) // 8 * 8
            if whole:
                self.flushed_until = struct.unpack_from("<d", got, whole - 8)[0]
        return self.flushed_until

    def finish(self) -> int:
        """Send the rest and the close, wait for the writer (at normal priority); its exit status."""
        if self.idle:
            self.idle = not set_idle(self.pid, False)
        os.set_blocking(self._data, True)
        self.send([("c",)])
        os.close(self._data)
        _, status = os.waitpid(self.pid, 0)
        self.poll()
        os.close(self._ack)
        return os.waitstatus_to_exitcode(status)


def _read_exact(fd: int, n: int) -> bytes | None:
    buf = bytearray()
    while len(buf) < n:
        got = os.read(fd, n - len(buf))
        if not got:
            return None
        buf += got
    return bytes(buf)


def _writer_main(log: _McapLog, data: int, ack: int) -> None:
    """The writer process: records in, the MCAP file out, until the close (or the pipe's end)."""
    gc.freeze()  # the flying process's heap, inherited: not walked by this process's collections
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C stops the flight; the writer ends on the pipe
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    keep = sorted({data, ack, log._stream._fd, 2})
    devnull = os.open(os.devnull, os.O_RDWR)
    os.dup2(devnull, 0)
    os.dup2(devnull, 1)
    lo = 3
    for fd in keep:  # no socket or pipe of the flying process stays open here
        if fd >= lo:
            os.closerange(lo, fd)
            lo = fd + 1
    os.closerange(lo, 1 << 16)
    os.set_blocking(ack, False)
    log.start_live()  # the live view's threads and sockets are this process's only
    while True:
        head = _read_exact(data, 4)
        blob = None if head is None else _read_exact(data, struct.unpack("<I", head)[0])
        if blob is None:  # the flying process died: close the file with what it sent
            set_idle(0, False)  # (nobody is left to raise it; allowed wherever it was lowered)
            print(f"tailsitter: log {log.path}: the flying process is gone; closing the log at "
                  f"t = {log.flushed_until}", file=sys.stderr, flush=True)
            log.close()
            return
        before = log.flushed_until
        for record in pickle.loads(blob):
            if record[0] == "c":
                log.close()
                return
            log.apply(record)
        if log.flushed_until != before:
            with contextlib.suppress(OSError):  # full (the flyer reads the last one), or the flyer is gone
                os.write(ack, struct.pack("<d", log.flushed_until))


def _record_time(record: tuple) -> float:
    """The simulated time of a record of ``FlightLog``'s stream (a block of rows: its last)."""
    if record[0] == "r":
        return float(record[1][-1, 0])
    return float(record[1])


class FlightLog:
    """Write one flight to ``path`` (MCAP, JSON messages). Use as a context manager or ``close()``.

    Log times are ``epoch_ns`` + t (simulated seconds, also in every message as ``t``); by default
    the epoch is the wall-clock second the log was opened.

    ``background`` (default): the encoding and the file are a writer process's, forked at the first
    record while this process has no other thread (``_WriterProcess``); a step here only checks its
    arguments and keeps their floats, and every ``flush_every`` s of simulated time (and at an event)
    the batch goes to the writer, which writes it as one chunk. ``flushed_until`` is the last flush
    the writer reported. ``background=False`` (or no ``os.fork``): all of it in this process.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        metadata: dict[str, str] | None = None,
        flush_every: float = 0.5,
        trail_dt: float = 0.04,
        epoch_ns: int | None = None,
        compression: str = "zstd",
        background: bool = True,
        vehicle: Vehicle | None = None,
        live: tuple[str, int] | None = None,
    ) -> None:
        self._log: _McapLog | None = _McapLog(path, metadata, flush_every, trail_dt, epoch_ns, compression,
                                              vehicle, live)
        self.live = live
        self._last_send = -math.inf
        self.path = self._log.path
        self.epoch_ns = self._log.epoch_ns
        self.flush_every = self._log.flush_every
        self.background = bool(background) and hasattr(os, "fork")
        self._writer: _WriterProcess | None = None
        self._batch: list[tuple] = []
        self._last_flush = -math.inf
        self._closed = False

    @property
    def flushed_until(self) -> float | None:
        """The simulated time of the last message known to be in the file."""
        if self._writer is not None:
            return self._writer.poll()
        return self._log.flushed_until if self._log is not None else None

    @property
    def writer_pid(self) -> int | None:
        return self._writer.pid if self._writer is not None else None

    def _start_writer(self) -> None:
        """Fork the writer process, if it is time (before the next record's flush is decided)."""
        if self._writer is None and self.background and not self._closed and threading.active_count() == 1:
            assert self._log is not None
            self._last_flush = self._log.last_flush
            self._writer = _WriterProcess(self._log)
            self._log = None

    def start(self) -> None:
        """Start the writer process (and the live view) now rather than at the first record, e.g. so
        that a ground station's user can connect Foxglove before the flight. Call it while this
        process has no other thread, else the log is written here."""
        self._start_writer()
        if self._writer is None and self._log is not None:
            self._log.start_live()

    def _record(self, record: tuple, flush: bool) -> None:
        if self._closed:
            raise ValueError(f"log {self.path} is closed")
        self._start_writer()
        if self._writer is None:
            assert self._log is not None
            self._log.apply(record)
            return
        self._batch.append(record)
        if flush:
            self._writer.send(self._batch)
            self._batch = []
            self._writer.pace(_record_time(record))
        elif self._writer._pending:
            self._writer.drain()

    # -- public --
    def event(self, t: float, message: str, level: int = 2, name: str = "tailsitter") -> None:
        """A foxglove.Log message on /events (level: 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL);
        flushed at once."""
        self._record(("e", float(t), str(message), int(level), str(name)), True)
        self._last_flush = float(t)

    def reference_path(self, t: float, points: np.ndarray, entity_id: str = "reference") -> None:
        """The reference path as a foxglove.SceneUpdate LINE_STRIP (green) on /paths."""
        pts = np.asarray(points, dtype=float)
        self._record(("l", float(t), str(entity_id), pts, REFERENCE_COLOR, 0.4), False)

    def step(
        self,
        t: float,
        xi: np.ndarray,
        u: np.ndarray,
        xi_d: np.ndarray | None = None,
        u_ff: np.ndarray | None = None,
        internals: dict[str, float] | None = None,
    ) -> None:
        """One control step: state, input, and (when given) reference, error and internals."""
        xa, ua = np.asarray(xi, dtype=float), np.asarray(u, dtype=float)
        xd = None if xi_d is None else np.asarray(xi_d, dtype=float)
        if xa.shape != (12,) or ua.shape != (4,) or (xd is not None and xd.shape != (12,)):
            raise ValueError(f"log {self.path}: step at t = {t}: xi and xi_d must have 12 entries and u 4, "
                             f"got {xa.shape}, {xd.shape if xd is not None else None}, {ua.shape}")
        t = float(t)
        if not math.isfinite(t) or self.epoch_ns + t * 1e9 < 0:
            raise ValueError(f"log {self.path}: time t = {t} is not a finite time after the epoch")
        ff = None if u_ff is None else np.asarray(u_ff, dtype=float).tolist()
        ints = {str(k): float(v) for k, v in internals.items()} if internals else None
        self._start_writer()
        flush = t - self._last_flush >= self.flush_every - 1e-9
        if flush:
            self._last_flush = t
        if not flush and t - self._last_send >= (LIVE_EVERY if self.live is not None else SEND_EVERY) - 1e-9:
            flush = True  # to the writer now (the chunks stay every flush_every: the writer decides them)
        if flush:
            self._last_send = t
        self._record(("s", t, xa.tolist(), ua.tolist(), None if xd is None else xd.tolist(), ff, ints), flush)

    def step_rows(self, block: np.ndarray) -> None:
        """Many steps at once, rows of (t, xi[12], u[4]), written as one chunk: the plant's mirror
        (``tailsitter.steplog``) hands over 0.5 s of flight at a time, so its loop pays one pickle."""
        b = np.array(block, dtype=float)
        if b.ndim != 2 or b.shape[1] < 17:
            raise ValueError(f"log {self.path}: rows must be (N, 17+): t, xi[12], u[4]; got {b.shape}")
        b = b[:, :17]
        if not np.all(np.isfinite(b[:, 0])) or (len(b) and self.epoch_ns + b[0, 0] * 1e9 < 0):
            raise ValueError(f"log {self.path}: row times must be finite times after the epoch")
        if len(b):
            self._record(("r", b), True)
            self._last_flush = float(b[-1, 0])

    def close(self) -> None:
        """Write the last chunk and the summary (indexes, statistics) and close the file (waits for the
        writer process)."""
        if self._closed:
            return
        self._closed = True
        if self._writer is None:
            assert self._log is not None
            self._log.close()
            return
        if self._batch:
            self._writer.send(self._batch)
            self._batch = []
        code = self._writer.finish()
        if code != 0 or self._writer.failed:
            raise OSError(f"log {self.path}: the writer process failed (exit code {code}); the file keeps "
                          "what it wrote up to its last flush")

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---- reading -------------------------------------------------------------------------------------


@dataclass
class LogMessage:
    topic: str
    schema: str
    log_time: int
    data: dict[str, Any]


class LogReadError(ValueError):
    """An MCAP flight log that cannot be read (named with the reason)."""


def iter_log(path: str | Path) -> Iterator[LogMessage]:
    """Every message of a log in file order, up to a truncation (a log whose writer died)."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    p = Path(path)
    try:
        fh = p.open("rb")
    except OSError as exc:
        raise LogReadError(f"log {p}: cannot be opened: {exc}") from None
    with fh:
        try:
            reader = NonSeekingReader(fh)
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                try:
                    data = json.loads(message.data)
                except ValueError:
                    raise LogReadError(
                        f"log {p}: message on {channel.topic} at {message.log_time} ns is not JSON"
                    ) from None
                yield LogMessage(channel.topic, schema.name if schema else "", message.log_time, data)
        except (McapError, EOFError) as exc:
            if "EndOfFile" in type(exc).__name__ or isinstance(exc, EOFError):
                return  # truncated after the last complete record: what was written is what we have
            raise LogReadError(f"log {p}: not a readable MCAP file: {type(exc).__name__}: {exc}") from None
        except Exception as exc:  # struct.error etc. on a record cut in the middle
            if type(exc).__name__ in ("error", "EndOfFile"):
                return
            raise


def read_log(path: str | Path, topics: tuple[str, ...] | None = None) -> dict[str, list[dict[str, Any]]]:
    """Messages by topic (``data`` dicts), optionally only ``topics``."""
    out: dict[str, list[dict[str, Any]]] = {}
    for m in iter_log(path):
        if topics is None or m.topic in topics:
            out.setdefault(m.topic, []).append(m.data)
    return out


def table(messages: list[dict[str, Any]], fields: tuple[str, ...]) -> np.ndarray:
    """The named fields of a topic's messages as an array (rows: messages)."""
    return np.array([[m.get(f, math.nan) for f in fields] for m in messages], dtype=float).reshape(
        -1, len(fields)
    )


# ---- recording a simulated flight ----------------------------------------------------------------


class SimRecorder:
    """``simulate(..., on_step=recorder)``: logs every control step of an in-process flight.

    The reference path is written once at the start (sampled every 0.1 s over ``duration``); the
    feed-forward Upsilon[sigma_d] goes with the reference; a controller with an ``internals``
    property (a dict of numbers; a method returning one works too) gets them logged on /controller.
    """

    def __init__(
        self,
        path: str | Path,
        reference: Any,
        controller: Any,
        airframe: Any,
        duration: float,
        metadata: dict[str, str] | None = None,
        **log_kw: Any,
    ) -> None:
        from tailsitter_sitl.controller.flat import SingularFlatMapError, flat_input

        self._flat_input = flat_input
        self._singular = SingularFlatMapError
        self.reference = reference
        self.controller = controller
        self.airframe = airframe
        log_kw.setdefault("vehicle", Vehicle.of(airframe))
        self.log = FlightLog(path, metadata=metadata, **log_kw)
        ts = np.append(np.arange(0.0, duration, 0.1), duration)
        self.log.reference_path(0.0, np.array([reference.sigma(float(t)).p[0] for t in ts]))
        self.log.event(0.0, f"start: {duration:g} s, controller {getattr(controller, 'name', '?')}")
        self.last_t = 0.0

    def __call__(self, t: float, xi: np.ndarray, xi_d: np.ndarray, u: np.ndarray) -> None:
        try:
            u_ff = self._flat_input(self.reference.sigma(t), self.airframe)
        except self._singular:
            u_ff = None
        value = getattr(self.controller, "internals", None)  # a dict property (or a method)
        if callable(value):
            value = value()
        internals = value if isinstance(value, dict) else None
        self.log.step(t, xi, u, xi_d, u_ff, internals)
        self.last_t = t

    def finish(self, diverged: str | None = None) -> None:
        """Log the end (or the divergence) and close the file."""
        if diverged:
            self.log.event(self.last_t, f"diverged at {diverged}", level=4)
        else:
            self.log.event(self.last_t, "end of flight")
        self.log.close()
