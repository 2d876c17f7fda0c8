"""Compile (or load) every kernel a plant or controller process needs, in the launching process,
before its children start: a cold compile takes about 30 s (docs/performance.md)."""

from __future__ import annotations

import importlib
import sys
import time
from collections.abc import Callable

from tailsitter_sitl.vehicle.jit import cache_warm

# The modules whose import compiles every kernel of the two SITL processes.
KERNEL_MODULES = tuple(f"tailsitter_sitl.{m}" for m in ("sitl.plant", "controller.flat", "controller.dfl",
                                                               "mavlink_bridge.wire"))


def warm(log: Callable[[str], None] | None = None) -> float:
    """Import the kernel modules here; say so through ``log`` when the cache is cold. Returns the
    wall time, s."""
    start = time.monotonic()
    if log is not None and not all(m in sys.modules for m in KERNEL_MODULES) and not cache_warm():
        log("compiling the numba kernels into their cache (first run only, about 30 s)")
    for name in KERNEL_MODULES:
        importlib.import_module(name)
    return time.monotonic() - start
