"""Process priorities (Linux scheduling policies) for the work beside a real-time loop.

What runs beside the loop and the plant in a process of its own (the flight log's writer, the
mission check's worker) runs at idle priority, SCHED_IDLE: it gets only CPU time that no normal task
wants, and a normal task that wakes takes its CPU at once. At nice +10 (SCHED_OTHER) a mission build
still took a core's time slice from the loop (docs/performance.md). A task put at idle priority may
starve on a machine whose cores are busy, so the owner raises it back to normal while it lags; Linux
allows that only with CAP_SYS_NICE or an RLIMIT_NICE of 20 or more (``may_leave_idle``), and where
it does not, the work stays at normal priority (with a positive nice) instead. A thread that holds
the GIL is never put at idle priority: preempted there by a normal task, it keeps the loop waiting.
"""

from __future__ import annotations

import os


def may_leave_idle() -> bool:
    """Whether this process may put a process back from SCHED_IDLE to normal priority: Linux allows
    it with CAP_SYS_NICE or an RLIMIT_NICE that allows nice 0 (>= 20), and refuses it otherwise (a
    user's default: RLIMIT_NICE 0). Only then should work run at idle priority: work that could not
    be raised again would starve on a busy machine."""
    try:
        import resource

        cur = resource.getrlimit(resource.RLIMIT_NICE)[0]
        if cur == resource.RLIM_INFINITY or cur >= 20:
            return True
    except (ImportError, AttributeError, OSError, ValueError):
        pass
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("CapEff:"):
                    return bool(int(line.split()[1], 16) >> 23 & 1)  # CAP_SYS_NICE
    except (OSError, ValueError, IndexError):
        pass
    return False


def set_idle(pid: int, idle: bool) -> bool:
    """Put process (or thread id) ``pid`` at idle priority (SCHED_IDLE) or back to normal
    (SCHED_OTHER); whether it was done (False where the system has no such policy, or refuses)."""
    policy = getattr(os, "SCHED_IDLE" if idle else "SCHED_OTHER", None)
    if policy is None or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(pid, policy, os.sched_param(0))
    except OSError:
        return False
    return True


def cpu_seconds(pid: int | None) -> float | None:
    """The CPU time process ``pid``'s main thread has run (s, /proc/PID/schedstat), or None where
    it cannot be read (not Linux, gone, no pid)."""
    if pid is None:
        return None
    try:
        with open(f"/proc/{pid}/schedstat", "rb") as fh:
            return int(fh.read().split()[0]) * 1e-9
    except (OSError, ValueError, IndexError):
        return None
