"""The mission check's results cross from the worker process in pieces (mavlink_bridge/check_worker.py):
``split_loads(split_dumps(x))`` is ``x`` (values, shared objects, a real mission reference), and no
piece holds a long list or a large array whole, so that no one ``pickle.loads`` on the controller's
reader thread holds the GIL for long."""

import io
import math
import os
import pickle
import subprocess
import sys
import time

import numpy as np
import pytest

from tailsitter_sitl.mavlink_bridge.check_worker import (
    ARRAY_PIECE,
    PIECE_BYTES,
    PIECE_ITEMS,
    WORKER_NICE,
    CheckWorker,
    split_dumps,
    split_loads,
)
from tailsitter_sitl.mavlink_bridge.priority import may_leave_idle
from tailsitter_sitl.missions.items import MAV_CMD_NAV_WAYPOINT, MissionItem
from tailsitter_sitl.missions.reference import build_reference, enu_to_latlon_e7
from tailsitter_sitl.vehicle.airframe import load_airframe
from tailsitter_sitl.vehicle.geodesy import Home

HOME = Home()


def _line(n: int) -> list[MissionItem]:
    items = []
    for k in range(n):
        lat, lon, z = enu_to_latlon_e7(np.array([15.0 * (k + 1), 0.0, 30.0]), HOME)
        items.append(MissionItem(seq=k, frame=6, command=MAV_CMD_NAV_WAYPOINT, param4=math.nan, x=lat, y=lon,
                                 z=z))
    return items


def _longest_list_and_largest_array(piece: bytes) -> tuple[int, int]:
    """The longest list and the largest array (bytes) a piece holds itself (the pieces it refers to
    loaded as None)."""
    if piece.startswith(ARRAY_PIECE):  # one array's data, out of band
        return 0, split_loads([piece]).nbytes
    unpickler = pickle.Unpickler(io.BytesIO(piece))
    unpickler.persistent_load = lambda pid: None
    longest = largest = 0
    todo, seen = [unpickler.load()], set()
    while todo:
        obj = todo.pop()
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        if isinstance(obj, np.ndarray):
            largest = max(largest, obj.nbytes)
        elif isinstance(obj, (list, tuple)):
            longest = max(longest, len(obj))
            todo.extend(obj)
        elif isinstance(obj, dict):
            longest = max(longest, len(obj))
            todo.extend(obj.values())
        elif hasattr(obj, "__dict__"):
            todo.extend(vars(obj).values())
    return longest, largest


def test_values_and_shared_objects_survive():
    shared = list(range(1000))
    obj = {"a": shared, "b": shared, "floats": [0.5 * i for i in range(300)], "short": [1, 2, 3],
           "nested": [[i] * 3 for i in range(200)], "array": np.arange(100_000, dtype=float),
           "small": np.ones(3), "items": _line(150), "none": None,
           "tuple": tuple(_line(100)), "pair": (1.0, 2.0), "times": {k: 0.25 * k for k in range(300)}}
    pieces = split_dumps(obj)
    back = split_loads(pieces)
    assert back["a"] == shared and back["a"] is back["b"]  # one list again, not two copies
    assert back["floats"] == obj["floats"] and back["short"] == [1, 2, 3] and back["nested"] == obj["nested"]
    assert np.array_equal(back["array"], obj["array"]) and np.array_equal(back["small"], obj["small"])
    assert [repr(i) for i in back["items"]] == [repr(i) for i in obj["items"]]  # (NaN param4: by repr)
    assert back["none"] is None and back["pair"] == (1.0, 2.0)
    assert type(back["tuple"]) is tuple and back["times"] == obj["times"]
    assert list(back["times"]) == list(range(300))  # (in its order)
    assert [repr(i) for i in back["tuple"]] == [repr(i) for i in obj["tuple"]]
    # 1000 / 64 pieces for the shared list (once), 300 / 64, 200 / 64, 150 / 64, 100 / 64 (the
    # tuple), 300 / 64 (the dict's items), the array, the root
    assert len(pieces) == 16 + 5 + 4 + 3 + 2 + 5 + 1 + 1


def test_no_piece_holds_a_long_list_or_a_large_array():
    obj = {"items": _line(500), "checked": tuple(_line(1000)), "xs": [float(i) for i in range(5000)],
           "big": np.zeros(200_000), "times": {k: float(k) for k in range(1000)}}
    for piece in split_dumps(obj):
        longest, largest = _longest_list_and_largest_array(piece)
        assert longest <= PIECE_ITEMS
        assert largest <= max(PIECE_BYTES, 200_000 * 8)  # the big array is a piece of its own...
    pieces = split_dumps(obj)
    assert _longest_list_and_largest_array(pieces[-1])[1] <= PIECE_BYTES  # ... not in the root's


def test_a_large_array_loads_in_place_read_only():
    """An array larger than PIECE_BYTES is its own piece whose data the loaded array uses where it lies
    (no copy on the loop: a 2.4 MB spline table took 1.6-2.1 ms of a real-time loop to copy),
    aligned and read-only; one that is not contiguous is pickled whole; a damaged piece is an
    UnpicklingError, not a wrong array."""
    a = np.arange(100_000.0).reshape(1000, 100)
    obj = {"a": a, "f": np.asfortranarray(a), "strided": a[:, ::2]}
    pieces = split_dumps(obj)
    back = split_loads(pieces)
    assert np.array_equal(back["a"], a) and np.array_equal(back["f"], a)
    assert np.array_equal(back["strided"], a[:, ::2])
    assert back["f"].flags.f_contiguous
    data = next(p for p in pieces if p.startswith(ARRAY_PIECE) and len(p) > a.nbytes)
    assert np.shares_memory(back["a"], np.frombuffer(data, dtype=np.uint8)) or \
        np.shares_memory(back["f"], np.frombuffer(data, dtype=np.uint8))
    assert back["a"].flags.aligned and not back["a"].flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        back["a"][0, 0] = 1.0
    bad = [p[:8] + (len(p) + 1).to_bytes(8, "little") + p[16:] if p.startswith(ARRAY_PIECE) else p
           for p in pieces]
    with pytest.raises(pickle.UnpicklingError, match="array piece"):
        split_loads(bad)


def test_a_mission_reference_loads_as_built():
    ref = build_reference(_line(300), HOME, load_airframe())
    back = split_loads(split_dumps(ref))
    for t in np.linspace(ref.t0, ref.t_end + 30.0, 40):  # (past the end: the terminal loiter)
        a, b = ref.sigma(float(t)), back.sigma(float(t))
        assert np.array_equal(a.p, b.p) and np.array_equal(a.psi, b.psi)
    assert [repr(i) for i in back.items] == [repr(i) for i in ref.items]


def test_a_mission_item_pickles_as_its_fields():
    item = MissionItem(seq=7, frame=6, command=MAV_CMD_NAV_WAYPOINT, param1=2.0, param4=math.nan, x=1, y=-2,
                       z=30.5)
    back = pickle.loads(pickle.dumps(item))
    assert repr(back) == repr(item) and type(back) is MissionItem
    plain = MissionItem(seq=1, frame=6, command=MAV_CMD_NAV_WAYPOINT, x=5, y=6, z=7.0)
    again = pickle.loads(pickle.dumps(plain))
    assert again == plain and hash(again) == hash(plain)


def test_shared_items_go_as_references_and_come_back_as_the_receivers_own():
    """The worker sends a check's result with the check's items as references (``shared``): the
    loop gets its own item objects back (a mission's items from item k on as one run), never copies,
    and the pieces are a few bytes per item, not the items' fields."""
    items = tuple(_line(1000))
    obj = {"tail": list(items[10:]), "one": items[3], "mixed": [items[5], items[4], 1.5],
           "other": _line(2)}
    plain = sum(len(p) for p in split_dumps(obj))
    pieces = split_dumps(obj, shared=items)
    back = split_loads(pieces, shared=items)
    assert all(a is b for a, b in zip(back["tail"], items[10:], strict=True)) and type(back["tail"]) is list
    assert back["one"] is items[3] and back["mixed"][0] is items[5] and back["mixed"][1] is items[4]
    assert back["mixed"][2] == 1.5 and [repr(i) for i in back["other"]] == [repr(i) for i in obj["other"]]
    assert back["other"][0] is not items[0]  # not shared: pickled as its fields
    assert sum(len(p) for p in pieces) < plain / 20
    with pytest.raises(pickle.UnpicklingError, match="shared run"):  # the receiver has fewer
        split_loads(pieces, shared=items[:500])


class _Build:
    """A check whose items the worker builds into a mission reference (the result fields set)."""

    def __init__(self, items: tuple[MissionItem, ...]) -> None:
        self.items = items
        self.ref = self.join = self.error = self.path_points = self.targets = self.reach = None
        self.wall, self.done = 0.0, False


def _build(check: _Build) -> None:
    check.ref = build_reference(list(check.items), HOME, load_airframe())
    check.done = True


def test_a_reference_built_in_the_worker_comes_back_with_the_loops_items():
    """A real check through the worker process: the reference built there flies the submitted
    check's own item objects; a result that cannot be loaded fails its check alone, said."""
    worker = CheckWorker(_build)
    try:
        check, again = _Build(tuple(_line(300))), _Build(tuple(_line(100)))
        worker.submit(check)
        worker.submit(again)
        deadline = time.monotonic() + 120.0
        while worker.results.qsize() < 2 and time.monotonic() < deadline:  # both results back, unloaded
            time.sleep(0.005)
        again.items = again.items[:50]  # the loop's items no longer those sent: its result cannot load
        while not (check.done and again.done) and time.monotonic() < deadline:
            worker.poll()
        assert check.error is None, check.error
        assert all(a is b for a, b in zip(check.ref.items, check.items, strict=True))
        want = build_reference(list(check.items), HOME, load_airframe())
        for t in np.linspace(want.t0, want.t_end, 25):
            assert np.array_equal(check.ref.sigma(float(t)).p, want.sigma(float(t)).p)
        assert again.done and "did not unpickle" in str(again.error) and "shared run" in str(again.error)
    finally:
        worker.close()


class _Burn:
    """A check whose 'build' burns ``cpu_s`` of the worker's CPU time (the result fields set)."""

    def __init__(self, cpu_s: float) -> None:
        self.cpu_s = cpu_s
        self.ref = self.join = self.error = self.path_points = self.targets = self.reach = None
        self.wall, self.done = 0.0, False


def _burn(check: _Burn) -> None:
    start = time.process_time()
    while time.process_time() - start < check.cpu_s:
        pass
    check.wall = time.process_time() - start


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE") or not may_leave_idle(),
                    reason="idle priority and its undoing: Linux, with CAP_SYS_NICE or RLIMIT_NICE >= 20")
def test_the_worker_runs_idle_and_is_raised_while_starved():
    """The worker runs at SCHED_IDLE (its threads in the controller at normal priority: they hold
    the GIL); a worker sharing its only core with a busy process gets (almost) nothing at idle
    priority, so ``poll`` finds it starved, raises it to normal priority at nice +10, and the check
    completes; idle again after it."""
    worker = CheckWorker(_burn)
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        pid = worker.proc.pid
        for _ in range(200):  # (the worker sets its own policy as it starts: a handshake on it)
            if os.sched_getscheduler(pid) == os.SCHED_IDLE:
                break
            time.sleep(0.01)
        assert os.sched_getscheduler(pid) == os.SCHED_IDLE
        assert [os.sched_getscheduler(t) for t in (worker.reader.native_id, worker.sender.native_id)] == \
            [os.SCHED_OTHER] * 2
        assert os.getpriority(os.PRIO_PROCESS, worker.proc.pid) == WORKER_NICE
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(worker.proc.pid, {cpu})
        os.sched_setaffinity(hog.pid, {cpu})
        check = _Burn(0.3)
        worker.submit(check)
        deadline = time.monotonic() + 120.0  # (at idle priority beside the hog: ~0.3 % of a core, ~100 s)
        while not check.done and time.monotonic() < deadline:
            worker.poll()
            time.sleep(0.01)
        assert check.done and check.error is None, check.error
        assert worker.raised == 1 and check.wall >= 0.3
        worker.poll()  # nothing pending: back to idle
        assert os.sched_getscheduler(pid) == os.SCHED_IDLE
    finally:
        hog.kill()
        hog.wait()
        worker.close()
