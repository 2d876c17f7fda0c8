"""The plant's per-step log, spooled to disk as it flies: memory stays flat however long the flight.

Each released control step appends one row (t, xi[12], u[4], rtt, late) to a small in-memory buffer
of ``CHUNK_ROWS`` rows; a full buffer is written to an anonymous temporary file (float64, row-major,
152 bytes a step) beside the final log. At the end ``write_npz`` streams the columns from that file
into the same ``.npz`` as before (``t``, ``xi`` (N, 12), ``u`` (N, 4), ``rtt``, ``late`` plus the extra
arrays given, e.g. ``launch_state`` and ``summary``): an uncompressed zip of ``.npy`` members,
written chunk by chunk (so neither flying nor writing holds the whole log), then renamed into
place. ``np.load`` reads it as any ``np.savez`` file. The spool file has no name: nothing is left
behind by a process that is killed.

``mirror(path)`` also writes the rows as an MCAP flight log (``tailsitter.flightlog``: /state the
true state, /input the input applied), handed to its writer process every ``MIRROR_S`` seconds of
flight: unlike the ``.npz`` (written at the end), it survives a ``kill -9`` of the plant up to its
last half second (docs/logs.md).
"""

from __future__ import annotations

import os
import tempfile
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from tailsitter_sitl.flightlog import FlightLog, Vehicle

CHUNK_ROWS = 4096  # rows buffered in memory (4096 x 152 B = 608 KB)
COLUMNS = {"t": (0, 1), "xi": (1, 13), "u": (13, 17), "rtt": (17, 18), "late": (18, 19)}  # name -> columns
WIDTH = 19
MIRROR_S = 0.5  # the MCAP mirror gets the rows every this many seconds of flight (one chunk each)


class StepLog:
    """Rows of (t, xi, u, rtt, late) spooled to a temporary file in ``spool_dir`` (default: the system's)."""

    def __init__(self, spool_dir: Path | str | None = None, chunk_rows: int = CHUNK_ROWS) -> None:
        self._file = tempfile.TemporaryFile(dir=spool_dir, prefix="plant-log-")  # noqa: SIM115 - closed in close()
        self._buf = np.empty((chunk_rows, WIDTH))
        self._n_buf = 0
        self.rows = 0  # rows logged in all
        self._mirror: FlightLog | None = None
        self._mirrored = 0  # rows of the buffer already handed to the mirror
        self._mirror_t = 0.0

    def mirror(self, path: Path | str, metadata: dict[str, str] | None = None,
               vehicle: Vehicle | None = None) -> None:
        """Also write the rows to ``path`` as an MCAP flight log, every ``MIRROR_S`` s of flight. Its
        writer process is forked now, before the flight: forked at the first hand-off (0.5 s into
        the flight) it stalled a real-time plant for 11.5 ms, four inputs held in a row."""
        from tailsitter_sitl.flightlog import FlightLog

        self._mirror = FlightLog(path, metadata=metadata, vehicle=vehicle)
        self._mirror.start()

    def _to_mirror(self) -> None:
        if self._mirror is not None and self._n_buf > self._mirrored:
            self._mirror.step_rows(self._buf[self._mirrored:self._n_buf, :17])
            self._mirrored = self._n_buf
            self._mirror_t = float(self._buf[self._n_buf - 1, 0])

    def append(self, t: float, xi: np.ndarray, u: np.ndarray, rtt: float, late: float = float("nan")) -> None:
        """One step: ``rtt`` s from the state's send to its answer (NaN: none by the next tick),
        ``late`` s the state left after its tick (real time; NaN in lockstep: no tick)."""
        row = self._buf[self._n_buf]
        row[0] = t
        row[1:13] = xi
        row[13:17] = u
        row[17] = rtt
        row[18] = late
        self._n_buf += 1
        self.rows += 1
        if self._mirror is not None and t - self._mirror_t >= MIRROR_S - 1e-9:
            self._to_mirror()
        if self._n_buf == len(self._buf):
            self.flush()

    def flush(self) -> None:
        if self._n_buf:
            self._to_mirror()
            self._file.write(self._buf[:self._n_buf].tobytes())
            self._n_buf = 0
            self._mirrored = 0

    def _chunks(self):
        """The logged rows, CHUNK_ROWS at a time (flushed first)."""
        self.flush()
        self._file.seek(0)
        step = len(self._buf) * WIDTH * 8
        while True:
            data = self._file.read(step)
            if not data:
                break
            yield np.frombuffer(data, dtype=np.float64).reshape(-1, WIDTH)
        self._file.seek(0, os.SEEK_END)

    def column(self, name: str) -> np.ndarray:
        """One column over the whole flight (e.g. ``rtt`` for its median; 8 bytes a step)."""
        a, b = COLUMNS[name]
        parts = [c[:, a:b] for c in self._chunks()]
        out = np.concatenate(parts) if parts else np.empty((0, b - a))
        return out[:, 0] if b - a == 1 else out

    def write_npz(self, path: Path | str, **extra: object) -> None:
        """The whole log as ``path`` (.npz: t, xi, u, rtt, late and ``extra``), written atomically."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
                for name, (a, b) in COLUMNS.items():
                    shape = (self.rows,) if b - a == 1 else (self.rows, b - a)
                    with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
                        np.lib.format.write_array_header_1_0(
                            f, {"descr": "<f8", "fortran_order": False, "shape": shape})
                        for chunk in self._chunks():
                            f.write(np.ascontiguousarray(chunk[:, a:b]).tobytes())
                for name, value in extra.items():
                    with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
                        np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)
            tmp.replace(path)
        finally:
            tmp.unlink(missing_ok=True)

    def close(self) -> None:
        self._to_mirror()
        if self._mirror is not None:
            self._mirror.close()
            self._mirror = None
        self._file.close()
