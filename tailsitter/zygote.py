"""A fork server for the SITL's children: one warm process that has imported the plant and the
controller (and loaded their compiled kernels) forks each child instead of a new interpreter
starting and importing them again (docs/regress.md, "Fork server").

A ``tailsitter regress`` case starts two processes; a fresh one spends about 1.5 s of CPU importing
numpy, numba, scipy and pymavlink and loading the kernels before its first step, two thirds of a
short case's wall time, and on a 2-core machine the four starts of two cases at once queue for the
cores. Forked from the server, a child runs its first line of ``tailsitter_sitl.cli.main`` within
milliseconds, with the same modules, the same kernels and the same floats.

* The server is ``python -m tailsitter_sitl.zygote``, started by ``Zygote()`` with the children's
  environment (``supervisor.child_env``); it imports ``PRELOAD``, then says it is ready. It has no
  thread, so a fork copies a consistent interpreter. It dies with its parent (PR_SET_PDEATHSIG),
  and its children with it.
* The protocol runs over its stdin and stdout: length-prefixed pickles. A request is (id, argv,
  stderr path); the server answers ("spawned", id, pid) or ("failed", id, why), and ("exit", id,
  code) when it has reaped that child (SIGCHLD wakes its loop: no polling), ``code`` as Popen's
  ``returncode`` (negative: killed by that signal).
* A child: stdin and stdout on /dev/null, stderr to its file, the signal dispositions reset to
  their defaults, PR_SET_PDEATHSIG set, then ``cli.main(argv)``; its exit code, after the atexit
  handlers, as a fresh process's.
* ``Zygote.spawn`` returns a ``ForkedChild`` with the part of ``subprocess.Popen`` the supervisor
  uses (``pid``, ``returncode``, ``poll``, ``wait``, ``send_signal``, ``terminate``, ``kill``);
  signals go to the child's pid directly (the server only reaps it). Thread-safe: regress flies its
  cases on threads.

Nothing here imports numpy or the bridge in the parent: cheap to import.
"""

from __future__ import annotations

import atexit
import gc
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from tailsitter_sitl.supervisor import child_env, set_pdeathsig, tail, tailsitter

# What the children's commands import (``tailsitter sitl`` and ``tailsitter controller``, with every
# controller): loaded once in the server.
PRELOAD = ("tailsitter_sitl.cli", "tailsitter_sitl.launch", "tailsitter_sitl.plant_process",
           "tailsitter_sitl.mavlink_bridge.node", "tailsitter_sitl.flightlog", "tailsitter_sitl.steplog",
           "tailsitter_sitl.controller.registry", "tailsitter_sitl.controller.dfl",
           "tailsitter_sitl.controller.csfl")
_LEN = struct.Struct("<I")
PR_SET_NAME = 15
READY = "ready"
_PARSER: Any = None  # the server's ``cli.build_parser()``, made once (serve) and used by every child


class ZygoteError(RuntimeError):
    """The fork server could not start or answer (with its stderr's last lines)."""


# -- the wire between the two ----------------------------------------------------------------------
def _write(fd: int, obj: object) -> None:
    blob = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    data = _LEN.pack(len(blob)) + blob
    while data:
        n = os.write(fd, data)
        data = data[n:]


class _Reader:
    """Length-prefixed pickles from a file descriptor, as many as have arrived."""

    def __init__(self, fd: int) -> None:
        self.fd, self.buf, self.eof = fd, b"", False

    def read(self, timeout: float | None) -> list[Any]:
        """The messages complete after waiting up to ``timeout`` s for data (None: until some)."""
        r, _, _ = select.select([self.fd], [], [], timeout)
        if r:
            chunk = os.read(self.fd, 65536)
            if not chunk:
                self.eof = True
            self.buf += chunk
        out = []
        while len(self.buf) >= _LEN.size:
            (n,) = _LEN.unpack_from(self.buf)
            if len(self.buf) < _LEN.size + n:
                break
            out.append(pickle.loads(self.buf[_LEN.size:_LEN.size + n]))
            self.buf = self.buf[_LEN.size + n:]
        return out


# -- the parent's side -----------------------------------------------------------------------------
class ForkedChild:
    """A child forked by the server: what ``Supervisor`` uses of ``subprocess.Popen``."""

    def __init__(self, zygote: Zygote, rid: int, pid: int, argv: list[str]) -> None:
        self.zygote, self.rid, self.pid, self.args = zygote, rid, pid, argv
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            self.zygote.pump(0.0)
            self.returncode = self.zygote.codes.get(self.rid)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if self.zygote.lost:
                raise ZygoteError(f"the fork server exited; child {self.pid} is no longer watched")
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            self.zygote.pump(0.05 if left is None else min(left, 0.05))
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:  # exited meanwhile: its exit report is on its way
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class Zygote:
    """The fork server's handle (module docstring). Use as a context manager or ``close()``."""

    def __init__(self, err_path: Path, ready_limit: float = 600.0, wait: bool = True) -> None:
        """Start the server; with ``wait``, return once it is ready (else ``wait_ready`` does)."""
        self.err_path = Path(err_path)
        with self.err_path.open("w") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "tailsitter_sitl.zygote"], stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, stderr=err, env=child_env(), preexec_fn=set_pdeathsig)
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self._out = self.proc.stdin.fileno()
        self._in = _Reader(self.proc.stdout.fileno())
        self._lock = threading.Lock()
        self._replies: dict[int, tuple] = {}
        self.codes: dict[int, int] = {}  # request id -> exit code of the children reaped so far
        self._next_id = 0
        self.lost = False
        self.ready_limit = ready_limit
        self._ready = False
        if wait:
            self.wait_ready()

    def wait_ready(self) -> None:
        """Until the server has said it is ready (its imports done); ``ZygoteError`` if it exits."""
        deadline = time.monotonic() + self.ready_limit  # a safety limit: the wait is on the ready message
        while not self._ready:
            self.pump(0.05)  # (sets _ready; another thread's replies are kept for it, not dropped)
            if self._ready:
                return
            if self.proc.poll() is not None or self._in.eof or time.monotonic() > deadline:
                self.close()
                raise ZygoteError(f"the fork server did not start: {_tail(self.err_path)}")

    def pump(self, timeout: float) -> None:
        """Read the server's messages that have come (waiting up to ``timeout`` s for one)."""
        with self._lock:
            if self.lost:
                return
            for m in self._in.read(timeout):
                if m == (READY,):
                    self._ready = True
                elif m[0] == "exit":
                    self.codes[m[1]] = m[2]
                else:
                    self._replies[m[1]] = m
            if self._in.eof:
                self.lost = True

    def spawn(self, argv: list[str], err_path: Path) -> ForkedChild:
        """Fork ``tailsitter ARGV...`` with its stderr in ``err_path``."""
        if not self._ready:
            self.wait_ready()
        with self._lock:
            rid = self._next_id
            self._next_id += 1
            try:
                _write(self._out, (rid, list(argv), str(err_path)))
            except OSError as exc:
                self.lost = True
                raise ZygoteError(f"the fork server is gone ({exc}): {_tail(self.err_path)}") from None
        while rid not in self._replies:
            if self.lost or self.proc.poll() is not None:
                raise ZygoteError(f"the fork server exited: {_tail(self.err_path)}")
            self.pump(0.05)
        reply = self._replies.pop(rid)
        if reply[0] != "spawned":
            raise ZygoteError(f"the fork server could not start {' '.join(argv[:1])}: {reply[2]}")
        return ForkedChild(self, rid, reply[2], tailsitter(*argv))

    def close(self) -> None:
        """Stop the server (children still running get SIGTERM through their PR_SET_PDEATHSIG)."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for f in (self.proc.stdin, self.proc.stdout):
            if f is not None:
                f.close()

    def __enter__(self) -> Zygote:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _tail(path: Path) -> str:
    return tail(path) or "(no stderr)"


# -- the server ------------------------------------------------------------------------------------
def _child(argv: list[str], err_path: str) -> None:
    """In the forked child: the fresh process's file descriptors and signals, then the command."""
    code = 1
    try:
        null = os.open(os.devnull, os.O_RDWR)
        err = os.open(err_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
        os.dup2(null, 0)
        os.dup2(null, 1)
        os.dup2(err, 2)
        os.close(null)
        os.close(err)
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGCHLD, signal.SIGPIPE):
            signal.signal(sig, signal.SIG_DFL)
        signal.set_wakeup_fd(-1)
        signal.pthread_sigmask(signal.SIG_SETMASK, [])
        set_pdeathsig()
        _name(f"tailsitter-{argv[0] if argv else ''}")
        sys.argv = ["tailsitter", *argv]
        from tailsitter_sitl.cli import main

        try:
            code = main(argv, _PARSER)
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        except KeyboardInterrupt:
            code = 130
        except BaseException:  # as a fresh interpreter would: the traceback on stderr, exit 1
            import traceback

            traceback.print_exc()
            code = 1
        atexit._run_exitfuncs()
        for f in (sys.stdout, sys.stderr):
            try:
                f.flush()
            except (OSError, ValueError):
                pass
    finally:
        os._exit(code)


def _name(name: str) -> None:
    """The process's name in ps and top (Linux PR_SET_NAME, 15 bytes): its command line stays the
    server's."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_NAME, name.encode()[:15], 0, 0, 0)
    except (OSError, AttributeError):  # not Linux
        pass


def _reap(out_fd: int, children: dict[int, int]) -> None:
    """Report every child that has exited (``children``: pid -> request id)."""
    while children:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        rid = children.pop(pid, None)
        if rid is not None:
            _write(out_fd, ("exit", rid, os.waitstatus_to_exitcode(status)))


def serve() -> int:
    """The server's loop (module docstring)."""
    import importlib

    global _PARSER
    set_pdeathsig()
    for name in PRELOAD:
        importlib.import_module(name)
    from tailsitter_sitl.cli import build_parser

    _PARSER = build_parser()  # (it imports every subcommand's module: once, here)
    # What is loaded now lives as long as the server: frozen, so a child's first full collection
    # (the node's before its loop, Autopilot.run) walks only what the child made (87 ms otherwise).
    gc.collect()
    gc.freeze()
    in_fd, out_fd = sys.stdin.buffer.fileno(), sys.stdout.buffer.fileno()
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # (the wake-up fd makes select return)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    requests = _Reader(in_fd)
    children: dict[int, int] = {}  # pid -> request id
    _write(out_fd, (READY,))
    while True:
        try:
            r, _, _ = select.select([in_fd, wake_r], [], [])
        except InterruptedError:
            r = []
        if wake_r in r:
            os.read(wake_r, 4096)
        _reap(out_fd, children)
        if in_fd not in r:
            continue
        for rid, argv, err_path in requests.read(0.0):
            sys.stderr.flush()
            try:
                pid = os.fork()
            except OSError as exc:
                _write(out_fd, ("failed", rid, str(exc)))
                continue
            if pid == 0:
                os.close(wake_r)
                os.close(wake_w)
                _child(argv, err_path)
            children[pid] = rid
            _write(out_fd, ("spawned", rid, pid))
        if requests.eof:  # the parent closed its end: done (the children get SIGTERM as we exit)
            return 0


if __name__ == "__main__":
    sys.exit(serve())
