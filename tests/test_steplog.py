"""The plant's spooled log (tailsitter/steplog.py): the same .npz as np.savez wrote, flat memory."""

from __future__ import annotations

import json
import tracemalloc

import numpy as np

from tailsitter_sitl.steplog import StepLog


def _rows(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return [(k * 0.004, rng.normal(size=12), rng.normal(size=4), float(rng.random()), float(rng.random()))
            for k in range(n)]


def test_the_npz_is_the_one_np_savez_wrote(tmp_path):
    rows = _rows(53)
    log = StepLog(tmp_path, chunk_rows=8)  # several chunks and a partial one
    for r in rows:
        log.append(*r)
    summary = json.dumps({"steps": 53, "diverged": None})
    log.write_npz(tmp_path / "plant.npz", launch_state=np.arange(12.0), summary=summary)
    np.savez(tmp_path / "old.npz", t=np.array([r[0] for r in rows]), xi=np.array([r[1] for r in rows]),
             u=np.array([r[2] for r in rows]), rtt=np.array([r[3] for r in rows]),
             late=np.array([r[4] for r in rows]), launch_state=np.arange(12.0), summary=summary)
    new, old = np.load(tmp_path / "plant.npz"), np.load(tmp_path / "old.npz")
    assert new.files == old.files
    for k in old.files:
        assert new[k].dtype == old[k].dtype and new[k].shape == old[k].shape, k
        assert np.array_equal(new[k], old[k]), k
    assert json.loads(str(new["summary"])) == {"steps": 53, "diverged": None}
    assert np.array_equal(log.column("rtt"), old["rtt"]) and log.rows == 53
    log.append(*rows[0])  # still appendable after a write
    assert log.rows == 54
    log.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.npz", "plant.npz"]  # no spool file left


def test_an_empty_log_keeps_the_shapes(tmp_path):
    log = StepLog(tmp_path)
    log.write_npz(tmp_path / "plant.npz", summary="{}")
    d = np.load(tmp_path / "plant.npz")
    assert d["t"].shape == (0,) and d["xi"].shape == (0, 12) and d["u"].shape == (0, 4)
    log.close()


def test_memory_does_not_grow_with_the_flight(tmp_path):
    xi, u = np.ones(12), np.zeros(4)
    log = StepLog(tmp_path)
    tracemalloc.start()
    for k in range(20000):  # 80 s at 250 Hz: the old lists held about 8 MB by now
        log.append(k * 0.004, xi, u, 1e-4)
    held = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    assert held < 200_000  # a few kB of bookkeeping; the rows are on disk
    assert log.rows == 20000
    log.close()


def test_the_mcap_mirror_forks_its_writer_before_the_flight(tmp_path, monkeypatch):
    """``mirror`` forks the MCAP writer process at once: a hand-off in flight forks nothing (forked at
    the first one, 0.5 s into a flight, it stalled a real-time plant 11.5 ms: four held inputs)."""
    import os

    from tailsitter_sitl.flightlog import iter_log

    log = StepLog(tmp_path)
    log.mirror(tmp_path / "plant.mcap")

    def no_fork() -> int:
        raise AssertionError("forked in flight")

    monkeypatch.setattr(os, "fork", no_fork)
    xi, u = np.arange(12.0), np.arange(4.0)
    for k in range(400):  # 1.6 s at 250 Hz: three hand-offs
        log.append(k * 0.004, xi, u, 1e-4)
    monkeypatch.undo()
    log.write_npz(tmp_path / "plant.npz")
    log.close()
    states = [m for m in iter_log(tmp_path / "plant.mcap") if m.topic == "/state"]
    assert len(states) == 400 and states[-1].data["t"] == 399 * 0.004
