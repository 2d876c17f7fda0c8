"""Starting, watching and stopping the application's child processes: one implementation for
``tailsitter launch``, ``tailsitter regress`` and the tests' and benchmarks' ``tailsitter.rig.Rig``.

* A child is a ``tailsitter`` subcommand run by this interpreter (``python -m tailsitter.cli``)
  with MAVLink 2 framing and unbuffered output, stdin and stdout closed, stderr to a file; on Linux
  it is started with PR_SET_PDEATHSIG = SIGTERM, so it dies with its parent even when the parent is
  killed outright (no orphan keeps a UDP port).
* Stopping is SIGTERM (the plant writes its log, the controller its statistics, both exit 0), then
  SIGKILL for a child still running after the timeout (``STOP_TIMEOUT``, 30 s); children are
  stopped one after the other in the order given (the plant first, so it writes its log while the
  link is still up).
* A child that exits on its own is reported with its exit code and the last lines of its stderr.
* Free UDP ports on 127.0.0.1 never include the defaults 14550 (QGroundControl), 14540 (MAVSDK) and
  4560 (the HIL link), so runs on free ports work beside a ground station or a default launch. On
  Linux they are picked from PICK_LOW up to just below the kernel's ephemeral range, where no
  automatic bind (any socket's first send, a bind to port 0) ever lands: a port handed out stays
  free until its user binds it, however many sockets the machine's other runs open meanwhile.

Nothing here imports numpy or the bridge: cheap to import.
"""

from __future__ import annotations

import ctypes
import errno
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Protocol

RESERVED_PORTS = frozenset({14550, 14540, 4560})
PICK_LOW = 20000  # free ports are picked from here (above MAVLink's usual ports) to the ephemeral range
_RANDOM = random.SystemRandom()
PR_SET_PDEATHSIG = 1
# s a child may take to exit after SIGTERM before it is killed: the controller writes its statistics
# and closes its MCAP log, the plant writes its .npz; on a busy machine that took over 5 s.
STOP_TIMEOUT = 30.0
CLEAN_EXITS = (0, -signal.SIGTERM, -signal.SIGINT)  # exited by itself with 0, or stopped by a signal we sent


class ChildDied(RuntimeError):
    """A child process exited before it was asked to: the one-line reason."""


_GIVEN: set[int] = set()  # ports handed out by this process (parallel regressions never share one)
_GIVEN_LOCK = threading.Lock()


def _pick_range() -> range | None:
    """PICK_LOW to just below the kernel's ephemeral range (net.ipv4.ip_local_port_range), where no
    automatic bind lands; None where that range is unknown or leaves no room (then the kernel picks)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as fh:
            low = int(fh.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    return range(PICK_LOW, low) if low - PICK_LOW >= 1000 else None


def free_udp_ports(n: int) -> list[int]:
    """``n`` distinct UDP ports free on 127.0.0.1 right now, none of the defaults (RESERVED_PORTS) and
    none handed out before by this process (threads picking ports at once get different ones);
    below the ephemeral range where there is one (module docstring)."""
    pool = _pick_range()
    with _GIVEN_LOCK:
        while True:
            socks: list[socket.socket] = []
            ports: list[int] = []
            try:
                for _ in range(n):
                    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                    socks.append(s)
                    s.bind(("127.0.0.1", 0 if pool is None else _RANDOM.choice(pool)))
                    ports.append(s.getsockname()[1])
            except OSError as exc:  # a random pick in use (or picked twice): pick again
                if pool is None or exc.errno != errno.EADDRINUSE:
                    raise
                continue
            finally:
                for s in socks:
                    s.close()
            if not (RESERVED_PORTS | _GIVEN) & set(ports):
                if len(_GIVEN) > 10000:
                    _GIVEN.clear()
                _GIVEN.update(ports)
                return ports


def tailsitter(*argv: str) -> list[str]:
    """The command line running ``tailsitter ARGV...`` with this interpreter."""
    return [sys.executable, "-m", "tailsitter_sitl.cli", *argv]


def child_env() -> dict[str, str]:
    return dict(os.environ, MAVLINK20="1", PYTHONUNBUFFERED="1")


def set_pdeathsig() -> None:
    """SIGTERM to this process when its parent thread exits (run in a child between fork and exec)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:  # not Linux: the child outlives a parent killed outright
        pass


def spawn(argv: list[str], err_path: Path) -> subprocess.Popen:
    """Start ``tailsitter ARGV...`` with its stderr in ``err_path`` (see the module docstring)."""
    with err_path.open("w") as err:
        return subprocess.Popen(tailsitter(*argv), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=err, env=child_env(), preexec_fn=set_pdeathsig)


class Child(Protocol):
    """What is used of a child: ``subprocess.Popen``, or ``tailsitter.zygote.ForkedChild``."""

    pid: int
    returncode: int | None

    def poll(self) -> int | None: ...

    def wait(self, timeout: float | None = None) -> int: ...

    def send_signal(self, sig: int) -> None: ...

    def kill(self) -> None: ...


Spawner = Callable[[list[str], Path], Child]


def stop(procs: Iterable[Child | None], timeout: float = STOP_TIMEOUT) -> None:
    """Stop each process in order: SIGTERM if it is running, wait up to ``timeout`` s, then SIGKILL."""
    for p in procs:
        if p is None:
            continue
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def tail(path: Path, n: int = 3) -> str:
    """The last ``n`` non-blank lines of a child's stderr file, joined by `` | `` ("" if unreadable)."""
    try:
        lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return " | ".join(lines[-n:])


class Supervisor:
    """The named children of one run, their stderr files in ``log_dir`` (``NAME.err``).

    ``check()`` raises ``ChildDied`` for a child that has exited; ``stop()`` stops them (by default
    in the reverse order of their start); ``failure()`` then names one that did not exit cleanly.
    Used as a context manager, it stops them on leaving.
    """

    def __init__(self, log_dir: Path, tail_lines: int = 3, spawner: Spawner | None = None) -> None:
        self.log_dir = Path(log_dir)
        self.tail_lines = tail_lines
        self.spawner: Spawner = spawner or spawn  # (a fork server's ``spawn``: tailsitter.zygote)
        self.children: dict[str, Child] = {}

    def err(self, name: str) -> Path:
        return self.log_dir / f"{name}.err"

    def start(self, name: str, argv: list[str]) -> Child:
        """Start ``tailsitter ARGV...`` as child ``name`` (a running child of that name is stopped first)."""
        old = self.children.get(name)
        if old is not None:
            stop([old])
        p = self.spawner(argv, self.err(name))
        self.children[name] = p
        return p

    def reason(self, name: str) -> str:
        p = self.children[name]
        return f"the {name} process exited with code {p.returncode}: {tail(self.err(name), self.tail_lines)}"

    def check(self) -> None:
        """Raise ``ChildDied`` if any child has exited."""
        for name, p in self.children.items():
            if p.poll() is not None:
                raise ChildDied(self.reason(name))

    def wait_line(self, name: str, text: str, limit: float = 600.0, poll: float = 0.05) -> None:
        """Wait until child ``name`` has written ``text`` to its stderr: as long as it lives (a
        ``ChildDied`` at once when it exits), up to the generous safety ``limit`` s."""
        deadline = time.monotonic() + limit
        while True:
            try:
                if text in self.err(name).read_text(errors="replace"):
                    return
            except OSError:
                pass
            self.check()
            if time.monotonic() > deadline:
                raise ChildDied(f"the {name} process did not say {text!r} within {limit:g} s")
            time.sleep(poll)

    def stop(self, order: Iterable[str] | None = None, timeout: float = STOP_TIMEOUT) -> None:
        names = list(order) if order is not None else list(reversed(self.children))
        names += [n for n in reversed(self.children) if n not in names]
        stop([self.children[n] for n in names if n in self.children], timeout)

    def failure(self, order: Iterable[str] | None = None) -> str | None:
        """After ``stop()``: why the first child (in ``order``) that did not exit cleanly failed, or None."""
        for name in order if order is not None else self.children:
            p = self.children.get(name)
            if p is not None and p.returncode is not None and p.returncode not in CLEAN_EXITS:
                return self.reason(name)
        return None

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
