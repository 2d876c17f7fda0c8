"""The mission check's worker process: an uploaded mission is built and checked beside the loop.

A thread was not enough (issue 10): the build holds the GIL in long numpy and scipy calls, and the
loop then waited for it while plant states arrived. So the controller forks one worker process when
its loop starts (``MissionService.start_worker``, before any flight: the fork copies the page tables
of a large process, a stall the loop must not take in flight). The worker has the same code and the
same navigator (airframe, home, laws) as at the fork; each check goes to it pickled
(``MissionCheck``: the items, the start state, the parameters it needs), ``Navigator.run_check``
runs there, and its results come back (the reference, the join, the error, the log's path line, the
wall time). A switch in flight (``SwitchBuild``) and the loiter a takeoff would fly (``LoiterBuild``,
submitted at the arming) are built there the same way. The loop polls for them from its tick,
never blocks on them.

Both ways go in pieces, never whole on the loop. A 1,000-item result is about 3.7 MB pickled, and
one C ``pickle.loads`` of it holds the GIL for 6-34 ms (quiet machine to load 8), beyond a control
period; the pure-Python unpickler (which lets the loop take the GIL back) took 135-165 ms of the
loop's CPU share for it, and the real-time loop missed ticks all along (tests/test_upload_realtime.py);
pickling a 1,000-item check on the loop took 3.5 ms. So both are pickled split (``split_dumps``):
every list, tuple or dict longer than ``PIECE_ITEMS`` goes in pieces of that many items (a check's
1,000 items, a tuple, pickled whole held the GIL for 12.7 ms) and every numpy array larger than
PIECE_BYTES in a piece of its own whose data the loaded array uses where it lies (``_array_piece``:
read-only, no copy; copying a 1,000-item spline's 2.4 MB table took 1.6-2.1 ms of a real-time loop),
each its own pickle, loaded one by one with C ``pickle.loads`` (``PieceLoader``). A result does not
carry the check's items back: the loop has them (``shared``: references by index, a run of them as
one; loading 1,000 items was 1.7 ms). Measured on a 1,000-item in-flight result (/tmp probe, quiet
machine): 2.3 ms to load in all, the largest piece 0.27-0.32 ms (before: about 6.1 ms and 0.48 ms; the
progress targets' numpy points were 3.1 ms of it: ``missions/progress.Target``). A sender thread
pickles and sends each check, yielding the GIL after every piece (``yield_gil``); the loop's
``submit`` only queues it. A reader thread reads each result's pieces (waiting on the pipe without
the GIL) and queues them with the check's key (sent first); the loop loads them itself,
LOAD_SLICE_S at a time from its tick, which runs right after an answer to the plant
(``Autopilot.run``), and a tick that loaded pieces does nothing more with them: the result is acted
on (a mission accepted, a switch flown) at the next tick. A reader thread that loaded them beside
the loop, yielding after each piece, still cost the loop a piece at each of its own GIL releases (a
2.3 ms answer, probe).
The worker runs at idle priority (``mavlink_bridge.priority``: SCHED_IDLE, CPU time the loop and
the plant do not want), its nice set to +10 for when it is raised. At nice +10 alone, a 1,000-item
build on one core of two still delayed the loop's answers: in 3 alternating pairs of real-time
upload runs, 4, 2 and 1 held inputs from the upload on at nice +10, 1, 0 and 0 at idle priority
(docs/performance.md). The loop's answers matter more than the build's speed (real time adapts its
lead to the measured build time; lockstep holds the plant meanwhile), but a build must not starve
on a busy machine: while a check is pending, ``poll`` samples the worker's CPU time every
STARVE_WINDOW_S, and when it got less than STARVED_SHARE of a core the worker goes back to normal
priority (at nice +10) until no check is pending. Where Linux would not allow that raise
(``priority.may_leave_idle``), it stays at normal priority at nice +10. The two threads stay at
normal priority: they hold the GIL while they pickle or take a piece, and one preempted there by
the normal tasks (at idle priority) kept the loop waiting for the GIL (a 42 ms gap, 10 inputs held
in a row, with the sender at idle priority: probe).

The worker closes every file descriptor it inherited but its pipe (the UDP sockets, the flight
log's pipes), so it can neither read a datagram nor keep a port or the log writer open, and it
exits when the pipe closes (the controller stopped or died). If it dies, the checks it held fail
with a MissionError (the MISSION_ACK says so) and the next check starts a new worker.
"""

from __future__ import annotations

import gc
import io
import itertools
import multiprocessing
import os
import pickle
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from tailsitter_sitl.mavlink_bridge.priority import cpu_seconds, may_leave_idle, set_idle
from tailsitter_sitl.missions.items import MissionError

WORKER_NICE = 10  # the worker's nice increment at normal priority (CFS weight about a tenth of the loop's)
LOAD_SLICE_S = 0.001  # s of a poll spent at most loading a result (at least one piece)
STARVE_WINDOW_S = 0.25  # s of wall time between two samples of the worker's CPU time, a check pending
STARVED_SHARE = 0.25  # of a core: a worker that got less in a window is starved (raised to normal)
PIECE_ITEMS = 64  # list items per piece of a split result (64 mission items load in about 0.3 ms)
PIECE_BYTES = 1 << 16  # a numpy array larger than this is a piece of its own, loaded without a copy
ARRAY_PIECE = b"NDA1"  # the first bytes of such a piece (a pickle's are 0x80, PROTO)
RESULT_FIELDS = ("ref", "join", "error", "path_points", "wall", "targets", "reach")


def _portable_error(exc: Exception | None) -> Exception | None:
    """The check's error as something that pickles and means the same to ``accept_check``."""
    if exc is None or isinstance(exc, MissionError):
        return exc
    return MissionError(None, f"check failed: {type(exc).__name__}: {exc}", mavlink.MAV_MISSION_ERROR)


class _Split:
    """What one ``split_dumps`` shares between its pieces: the pieces so far, the objects already
    made pieces (``known``), the ``pause`` after each piece, and the objects the receiver already
    has (``shared``: id -> index; sent as references, never pickled)."""

    def __init__(self, pause: Callable[[], None] | None, shared: tuple | list) -> None:
        self.pieces: list[bytes] = []
        self.known: dict[int, Any] = {}
        self.pause = pause
        self.shared = {id(x): i for i, x in enumerate(shared)}


class _SplitPickler(pickle.Pickler):
    """Pickles ``root`` with every list or tuple longer than PIECE_ITEMS (but ``root`` itself) as pieces of
    PIECE_ITEMS items and every numpy array larger than PIECE_BYTES as a piece, each a pickle of its
    own appended to ``pieces`` before the pickles that refer to them (so they load in order); an object
    met twice is one piece (``known``: one object again). A shared object is a reference to its index
    (``("shared", (i,))``), a list or tuple of consecutive shared ones (a mission's items from item k
    on) one reference to the run (``("run", (kind, i, n))``)."""

    def __init__(self, file: io.BytesIO, root: object, split: _Split) -> None:
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self.root, self.split = root, split

    def _shared_run(self, obj: list | tuple) -> tuple | None:
        shared = self.split.shared
        first = shared.get(id(obj[0]))
        if first is None:
            return None
        for j, x in enumerate(obj):
            if shared.get(id(x)) != first + j:
                return None
        return ("run", (type(obj).__name__, first, len(obj)))

    def persistent_id(self, obj: Any) -> Any:
        if obj is self.root:
            return None
        split = self.split
        if split.shared:
            i = split.shared.get(id(obj))
            if i is not None:
                return ("shared", (i,))
        kind = type(obj)
        if (kind is list or kind is tuple) and split.shared and len(obj) > 1:
            run = self._shared_run(obj)
            if run is not None:
                return run
        if (kind is list or kind is tuple) and len(obj) > PIECE_ITEMS:
            known = split.known.get(id(obj))
            if known is None:
                ids = tuple(_split(list(obj[i:i + PIECE_ITEMS]), split)
                            for i in range(0, len(obj), PIECE_ITEMS))
                known = split.known[id(obj)] = (obj, (kind.__name__, ids))  # (obj kept: its id stays its own)
            return known[1]
        if kind is dict and len(obj) > PIECE_ITEMS:  # (a mission's waypoint times): its items in pieces
            known = split.known.get(id(obj))
            if known is None:
                pairs = list(obj.items())
                ids = tuple(_split(pairs[i:i + PIECE_ITEMS], split)
                            for i in range(0, len(pairs), PIECE_ITEMS))
                known = split.known[id(obj)] = (obj, ("dict", ids))
            return known[1]
        if kind is np.ndarray and obj.nbytes > PIECE_BYTES:
            known = split.known.get(id(obj))
            if known is None:
                piece = _split_array(obj, split)
                known = split.known[id(obj)] = (obj, ("array", (piece,)))
            return known[1]
        return None


def _array_piece(arr: np.ndarray) -> bytes | None:
    """A large array as a piece that loads without a copy: ARRAY_PIECE, the length of its pickle's
    head and the offset of its data (16-byte aligned), the head (protocol 5, the data out of band),
    the data. None where the array has no one contiguous buffer (then: pickled whole)."""
    buffers: list[pickle.PickleBuffer] = []
    head = pickle.dumps(arr, protocol=5, buffer_callback=buffers.append)
    if len(buffers) != 1:
        return None
    try:
        raw = buffers[0].raw()
    except BufferError:  # (not contiguous)
        return None
    offset = -(-(16 + len(head)) // 16) * 16
    return b"".join((ARRAY_PIECE, len(head).to_bytes(4, "little"), offset.to_bytes(8, "little"), head,
                     bytes(offset - 16 - len(head)), raw))


def _split_array(arr: np.ndarray, split: _Split) -> int:
    piece = _array_piece(arr)
    if piece is None:
        return _split(arr, split)
    split.pieces.append(piece)
    if split.pause is not None:
        split.pause()
    return len(split.pieces) - 1


def _split(obj: Any, split: _Split) -> int:
    buf = io.BytesIO()
    _SplitPickler(buf, obj, split).dump(obj)
    split.pieces.append(buf.getvalue())
    if split.pause is not None:
        split.pause()
    return len(split.pieces) - 1


def split_dumps(obj: Any, pause: Callable[[], None] | None = None, shared: tuple | list = ()) -> list[bytes]:
    """``obj`` pickled in pieces (module docstring); the last piece is ``obj``'s own. ``pause`` is
    called after each piece (``yield_gil`` on a thread beside the loop). The objects of ``shared``
    (which the receiver has, in the same order: a check's own items) go as references to them."""
    split = _Split(pause, shared)
    _split(obj, split)
    return split.pieces


def yield_gil() -> None:
    """Let a thread waiting for the GIL (the loop) take it now, not after the switch interval (5 ms)."""
    time.sleep(0)


class PieceLoader:
    """Loads ``split_dumps``'s pieces one C ``pickle.loads`` at a time (``step``), in order: the
    object is ``result`` once ``done``."""

    def __init__(self, pieces: list[bytes], shared: tuple | list = (), key: Any = None) -> None:
        self.pieces, self.next, self.shared, self.key = pieces, 0, shared, key
        self.objs: list[Any] = []
        self._wholes: dict[tuple, list | tuple | dict] = {}

    @property
    def done(self) -> bool:
        return self.next >= len(self.pieces)

    @property
    def result(self) -> Any:
        return self.objs[-1]

    def _load(self, pid: Any) -> Any:
        kind, ids = pid
        if kind == "array":
            return self.objs[ids[0]]
        if kind == "shared":
            if not 0 <= ids[0] < len(self.shared):
                raise pickle.UnpicklingError(f"shared object {ids[0]} of {len(self.shared)}")
            return self.shared[ids[0]]
        if kind == "run":
            of, first, n = ids
            if of not in ("list", "tuple") or not (0 <= first and n > 0 and first + n <= len(self.shared)):
                raise pickle.UnpicklingError(f"shared run {ids} of {len(self.shared)}")
            run = self.shared[first:first + n]
            return list(run) if of == "list" else tuple(run)
        if kind not in ("list", "tuple", "dict"):
            raise pickle.UnpicklingError(f"unknown piece reference {kind!r}")
        whole = self._wholes.get((kind, ids))
        if whole is None:
            items = list(itertools.chain.from_iterable([self.objs[i] for i in ids]))  # (in C)
            whole = self._wholes[(kind, ids)] = (items if kind == "list" else tuple(items) if kind == "tuple"
                                                 else dict(items))
        return whole

    def step(self, until: float | None = None) -> bool:
        """Load the next piece, and more while ``time.perf_counter()`` is before ``until`` (None: all
        of them); whether all are loaded."""
        while not self.done:
            piece = self.pieces[self.next]
            if piece[:4] == ARRAY_PIECE:  # one array, its data used where it lies (read-only)
                view = memoryview(piece)
                head, offset = int.from_bytes(piece[4:8], "little"), int.from_bytes(piece[8:16], "little")
                if not 16 + head <= offset <= len(piece):
                    raise pickle.UnpicklingError(f"array piece {self.next}: head {head}, data at {offset} "
                                                 f"of {len(piece)} bytes")
                arr = pickle.loads(view[16:16 + head], buffers=[view[offset:]])
                if type(arr) is not np.ndarray:
                    raise pickle.UnpicklingError(f"array piece {self.next} holds a {type(arr).__name__}")
                self.objs.append(arr)
            else:
                unpickler = pickle.Unpickler(io.BytesIO(piece))
                unpickler.persistent_load = self._load  # type: ignore[assignment]
                self.objs.append(unpickler.load())
            self.next += 1
            if until is not None and time.perf_counter() >= until:
                break
        return self.done


def split_loads(pieces: list[bytes], shared: tuple | list = ()) -> Any:
    """The object of ``split_dumps``'s pieces (with the same ``shared``), loaded one piece per C
    ``pickle.loads``."""
    loader = PieceLoader(pieces, shared)
    loader.step()
    return loader.result


def _serve(run_check: Callable[[Any], None], conn: Any, idle: bool) -> None:
    try:  # below the loop's priority: on a busy machine the real-time loop gets the CPU first
        os.nice(WORKER_NICE)
    except OSError:
        pass
    if idle:
        set_idle(0, True)
    keep = conn.fileno()
    os.closerange(3, keep)
    os.closerange(keep + 1, os.sysconf("SC_OPEN_MAX"))
    while True:
        try:
            key, check = split_loads([conn.recv_bytes() for _ in range(conn.recv())])
        except (EOFError, OSError):
            os._exit(0)
        run_check(check)
        check.error = _portable_error(check.error)
        try:  # the check's items go back as references: the loop has them (1.7 ms of a 1,000-item load)
            pieces = split_dumps({name: getattr(check, name, None) for name in RESULT_FIELDS},
                                 shared=_shared_of(check))
        except Exception as exc:  # noqa: BLE001 - e.g. a result that does not pickle: said as the error
            error = MissionError(None, f"check result not sent: {exc}", mavlink.MAV_MISSION_ERROR)
            pieces = split_dumps({"ref": None, "join": None, "path_points": None, "wall": check.wall,
                                  "targets": None, "reach": None, "error": error})
        conn.send((key, len(pieces)))
        for piece in pieces:
            conn.send_bytes(piece)


def _shared_of(check: Any) -> tuple | list:
    """The objects both ends have of ``check``: its items (the loop keeps the check it sent)."""
    items = getattr(check, "items", ())
    return items if isinstance(items, (tuple, list)) else ()


def _read(conn: Any, results: queue.SimpleQueue) -> None:
    """The reader thread: each result's pieces read off the loop (the pipe waited on without the
    GIL) and queued whole with its key; the loop loads them itself, a slice at a time
    (``CheckWorker.poll``)."""
    while True:
        try:
            key, n = conn.recv()
            pieces = [conn.recv_bytes() for _ in range(n)]
        except (EOFError, OSError):
            return  # (the worker is gone: poll fails its checks)
        results.put(("pieces", (key, pieces)))


def _failed(check: Any, why: str) -> dict[str, Any]:
    """The result fields of a check that never reached the worker (``poll`` fails it with them)."""
    return {"ref": None, "join": None, "path_points": None, "targets": None, "reach": None,
            "wall": getattr(check, "wall", 0.0), "error": MissionError(None, why, mavlink.MAV_MISSION_ERROR)}


def _send(conn: Any, outbox: queue.SimpleQueue, results: queue.SimpleQueue) -> None:
    """The sender thread: each check pickled in pieces and sent off the loop (a 1,000-item check
    pickles in 3.5 ms, a missed tick in real time), the GIL yielded between pieces; None ends it."""
    while True:
        job = outbox.get()
        if job is None:
            return
        key, check = job
        try:
            pieces = split_dumps((key, check), yield_gil)
        except Exception as exc:  # noqa: BLE001 - e.g. a check that does not pickle: it fails, said
            results.put((key, _failed(check, f"check not sent to its worker: {exc}")))
            continue
        try:
            conn.send(len(pieces))
            for piece in pieces:
                conn.send_bytes(piece)
        except OSError as exc:  # the worker is gone (poll also sees it)
            results.put((key, _failed(check, f"check not sent to its worker: {exc}")))


class CheckWorker:
    """One forked process running ``run_check`` on the checks ``submit`` sends it."""

    def __init__(self, run_check: Callable[[Any], None]) -> None:
        self.run_check = run_check
        self.pending: dict[int, Any] = {}
        self._key = 0
        self.restarts = 0
        self.idle = may_leave_idle()  # idle priority only where a starved worker can be raised again
        self.raised = 0  # times the worker was starved and raised to normal priority
        self._start()

    def _start(self) -> None:
        self._loading: PieceLoader | None = None  # the result being loaded, a slice per poll
        self._gc_was_enabled = True
        self._raised = False
        self._sample: tuple[float, float | None] | None = None  # (wall, the worker's CPU time)
        ctx = multiprocessing.get_context("fork")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(self.run_check, child, self.idle),
                                name="mission-check", daemon=True)
        self.proc.start()
        child.close()
        self.results: queue.SimpleQueue = queue.SimpleQueue()
        self.reader = threading.Thread(target=_read, args=(self.conn, self.results),
                                       name="check-results", daemon=True)
        self.reader.start()
        if getattr(self, "outbox", None) is not None:
            self.outbox.put(None)  # (the sender of the worker that stopped)
        self.outbox: queue.SimpleQueue = queue.SimpleQueue()
        self.sender = threading.Thread(target=_send, args=(self.conn, self.outbox, self.results),
                                       name="check-sender", daemon=True)
        self.sender.start()

    def submit(self, check: Any) -> None:
        """Send ``check`` to the worker (``poll`` marks it done when its results are back)."""
        if not self.proc.is_alive():
            self._fail_pending("the check worker had stopped")
            self.restarts += 1
            self._start()
        self._key += 1
        self.pending[self._key] = check
        self.outbox.put((self._key, check))  # pickled and sent by the sender thread (a failure: a result)

    def poll(self, budget_s: float = LOAD_SLICE_S) -> bool:
        """On the loop (its tick, right after an answer to the plant): take every result that has
        come back, loading a result's pieces for about ``budget_s`` s at most, the rest at the
        next poll (never blocks). Whether it loaded any: a tick that did has spent its share, and
        the results it finished are acted on at the next one (``MissionService._tick_checks``)."""
        until = time.perf_counter() + budget_s
        loaded = False
        while True:
            if self._loading is not None:
                loaded = True
                if not self._load_some(until):
                    break
                continue
            try:
                key, fields = self.results.get_nowait()
            except queue.Empty:
                break
            if key == "pieces":
                key, pieces = fields
                check = self.pending.get(key)  # (None: failed meanwhile; its result is dropped)
                self._loading = PieceLoader(pieces, _shared_of(check) if check is not None else (), key)
            elif key is None:
                self._fail_pending(fields)
            else:
                self._finish(key, fields)
        if self.pending and not self.proc.is_alive():
            self._fail_pending(f"the check worker exited (code {self.proc.exitcode})")
        if self.idle:
            self._pace(time.monotonic())
        return loaded

    def _load_some(self, until: float) -> bool:
        """Load the current result's pieces until ``until``; whether the poll may go on (never after
        a result is finished: the next one at the next poll)."""
        loader = self._loading
        assert loader is not None
        if loader.next == 0:  # no collection inside the loading (it would walk all its objects)
            self._gc_was_enabled = gc.isenabled()
            gc.disable()
        try:
            done = loader.step(until)
        except Exception as exc:  # noqa: BLE001 - a result that does not unpickle: its check fails
            done = True
            self._loading = None
            self._fail(loader.key, f"a check result did not unpickle: {type(exc).__name__}: {exc}")
        if not done:
            return False
        if self._loading is not None:
            self._loading = None
            if isinstance(loader.result, dict):
                self._finish(loader.key, loader.result)
            else:
                self._fail(loader.key, f"a check result was a {type(loader.result).__name__}, not its fields")
        # A reference lives for the flight: frozen, as the node freezes its heap at the start, the
        # full collections on the loop do not walk its tens of thousands of objects.
        gc.freeze()
        if self._gc_was_enabled:
            gc.enable()
        return False

    def _finish(self, key: int, fields: dict[str, Any]) -> None:
        check = self.pending.pop(key, None)
        if check is not None:
            for name, value in fields.items():
                setattr(check, name, value)
            check.done = True

    def _pace(self, now: float) -> None:
        """While a check is pending, every STARVE_WINDOW_S: a worker that got less than
        STARVED_SHARE of a core is starved, and it and the threads go to normal priority; back to
        idle once no check is pending (module docstring)."""
        if not self.pending:
            self._sample = None
            if self._raised:
                self._set_raised(False)
            return
        if self._sample is None:
            self._sample = (now, cpu_seconds(self.proc.pid))
            return
        wall, cpu = self._sample
        if now - wall < STARVE_WINDOW_S:
            return
        cpu_now = cpu_seconds(self.proc.pid)
        self._sample = (now, cpu_now)
        got = None if cpu is None or cpu_now is None else cpu_now - cpu
        if not self._raised and got is not None and got < STARVED_SHARE * (now - wall):
            self._set_raised(True)
            self.raised += 1

    def _set_raised(self, raised: bool) -> None:
        self._raised = raised
        if self.proc.pid is not None:
            set_idle(self.proc.pid, not raised)

    def _fail(self, key: Any, why: str) -> None:
        check = self.pending.pop(key, None)
        if check is not None:
            check.error = MissionError(None, why, mavlink.MAV_MISSION_ERROR)
            check.done = True

    def _fail_pending(self, why: str) -> None:
        for check in self.pending.values():
            check.error = MissionError(None, why, mavlink.MAV_MISSION_ERROR)
            check.done = True
        self.pending.clear()

    def close(self) -> None:
        # The worker first, killed (it holds nothing worth a clean exit, and SIGTERM only sets the
        # stop flag of the controller it was forked from): its end closing ends the reader thread's
        # read, which closing this end under the thread would not.
        self.proc.kill()
        self.proc.join(timeout=2.0)
        self.outbox.put(None)
        self.sender.join(timeout=1.0)
        self.reader.join(timeout=1.0)
        self.conn.close()
