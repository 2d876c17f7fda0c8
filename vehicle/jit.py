"""Compile the numba kernels once per machine, and one process at a time.

Every kernel is compiled for its signature when its module is imported (``precompile``), from
numba's on-disk cache (``cache=True``: ``__pycache__/*.nbi, *.nbc`` beside the module) when it
is current, else compiled and saved there. A file lock serialises this across processes: of
several processes started together on a cold cache (the test suite, ``tailsitter launch``, the
campaign's workers) one compiles while the others wait and then load its result, instead of
every one compiling the same code at once. Without ``fcntl`` (Windows) there is no lock: numba's
cache writes are atomic, concurrent compiles only cost time.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from numba import types

fcntl: Any
try:
    import fcntl
except ImportError:  # pragma: no cover - not on POSIX
    fcntl = None

# Argument types of the kernels' signatures.
F8 = types.float64
I8 = types.int64
A1 = types.float64[::1]  # C-contiguous 1-d float array
A2 = types.float64[:, ::1]  # C-contiguous 2-d float array
I1 = types.int64[::1]

LOCK_NAME = "tailsitter-sitl-numba.lock"
LOCK_TIMEOUT = 300.0  # s


def lock_path() -> Path:
    """The lock file: in NUMBA_CACHE_DIR when set, else in this package's ``__pycache__``."""
    env = os.environ.get("NUMBA_CACHE_DIR")
    return (Path(env) if env else Path(__file__).resolve().parent / "__pycache__") / LOCK_NAME


def _open_lock() -> int | None:
    fallback = Path(tempfile.gettempdir()) / f"{getattr(os, 'getuid', lambda: 0)()}-{LOCK_NAME}"
    for path in (lock_path(), fallback):
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            return os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError:
            continue
    return None


_held = threading.local()  # .depth: nesting of _compile_lock in this thread
_threads = threading.Lock()


@contextmanager
def _compile_lock() -> Iterator[None]:
    """Exclusive across processes (flock) and threads; re-entrant within a thread."""
    if getattr(_held, "depth", 0):
        _held.depth += 1
        try:
            yield
        finally:
            _held.depth -= 1
        return
    with _threads:
        fd = _open_lock() if fcntl is not None else None
        deadline = time.monotonic() + LOCK_TIMEOUT
        while fd is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:  # a stuck holder: compile unlocked
                    os.close(fd)
                    fd = None
                else:
                    time.sleep(0.02)
            except OSError:  # a file system without locks
                os.close(fd)
                fd = None
        _held.depth = 1
        try:
            yield
        finally:
            _held.depth = 0
            if fd is not None:
                os.close(fd)  # releases the lock


def precompile(kernels: Sequence[tuple[Any, tuple]]) -> None:
    """Compile (or load from the cache) each (numba dispatcher, argument types) pair."""
    with _compile_lock():
        _drop_stale_caches()
        for dispatcher, args in kernels:
            dispatcher.compile(args)


# Every source file compiled into a kernel. numba's cache checks only the file of the function
# it caches, not the kernels it calls (inlined from other files): after any of these changes, the
# caches of all of them are dropped and rebuilt.
KERNEL_SOURCES = ("controller/_flat_codegen.py", "controller/flat_kernels.py", "controller/kernels.py",
                  "controller/dfl_kernels.py", "vehicle/kernels.py", "sitl/kernels.py", "vehicle/frames.py",
                  "vehicle/geodesy.py", "mavlink_bridge/wire.py", "vehicle/jit.py")
_checked = False


def _sources_digest(root: Path) -> str:
    h = hashlib.sha256()
    for rel in KERNEL_SOURCES:
        h.update(rel.encode() + b"\0" + (root / rel).read_bytes())
    return h.hexdigest()


def _drop_stale_caches() -> None:
    """Once per process, under the lock: delete the kernels' numba caches if any kernel source
    changed since they were written (a digest of KERNEL_SOURCES kept beside the lock file)."""
    global _checked
    if _checked:
        return
    _checked = True
    root = Path(__file__).resolve().parents[1]
    try:
        digest = _sources_digest(root)
    except OSError:  # an installed copy without some source: nothing to compare
        return
    stamp = lock_path().parent / "tailsitter-kernels.sha256"
    try:
        if stamp.read_text() == digest:
            return
    except OSError:
        pass
    for rel in KERNEL_SOURCES:
        folder = cache_folder(root / rel)
        for f in folder.glob(f"{Path(rel).stem}.*.nb[ic]"):
            try:
                f.unlink()
            except OSError:
                pass
    try:
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(digest)
    except OSError:
        pass


def cache_folder(source: Path) -> Path:
    """The folder where numba caches the kernels defined in ``source``, by numba's own rule: beside
    it in ``__pycache__``, or under NUMBA_CACHE_DIR in a subfolder named after its directory."""
    env = os.environ.get("NUMBA_CACHE_DIR")
    if not env:
        return source.parent / "__pycache__"
    from numba.core.caching import _CacheLocator

    return Path(env) / _CacheLocator.get_suitable_cache_subpath(str(source))


def cache_warm(sources: Sequence[str] = KERNEL_SOURCES) -> bool:
    """Whether numba's cache holds an index for every kernel source (a cheap guess that a start
    loads the kernels instead of compiling them; the digest check may still drop them)."""
    root = Path(__file__).resolve().parents[1]
    for rel in sources:
        if rel == "vehicle/jit.py":  # no kernels of its own
            continue
        if not any(cache_folder(root / rel).glob(f"{Path(rel).stem}.*.nbi")):
            return False
    return True
