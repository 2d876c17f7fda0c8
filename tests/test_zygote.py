"""The fork server (``tailsitter.zygote``): a forked child is a fresh process's equal (its stderr, its
exit code, its signals, its death with the server) and flies a regression case to the same floats."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest

from tailsitter_sitl.rig import tailsitter
from tailsitter_sitl.supervisor import free_udp_ports
from tailsitter_sitl.zygote import Zygote

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="the fork server needs os.fork")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_forked_child_has_its_stderr_exit_code_and_signals(tmp_path):
    with Zygote(tmp_path / "server.err") as z:
        bad = z.spawn(["sitl", "--rate", "-5"], tmp_path / "bad.err")
        assert bad.wait(60) == 2  # a usage error: exit 2, the message on its own stderr
        said = (tmp_path / "bad.err").read_text()
        assert "error" in said and "--rate" in said
        hil, source = free_udp_ports(2)
        argv = ["sitl", "--url", f"udpout:127.0.0.1:{hil}", "--source-port", str(source)]
        plant = z.spawn(argv, tmp_path / "plant.err")  # waits for a controller that never comes
        assert plant.pid != os.getpid() and plant.poll() is None
        with pytest.raises(subprocess.TimeoutExpired):
            plant.wait(0.2)
        plant.send_signal(signal.SIGTERM)  # as Supervisor.stop: a clean stop
        assert plant.wait(60) in (0, -signal.SIGTERM)
        other = z.spawn(argv, tmp_path / "other.err")
        other.kill()
        assert other.wait(60) == -signal.SIGKILL
        assert not _alive(other.pid)
        assert (tmp_path / "server.err").read_text().strip() == ""


def test_a_spawn_before_the_server_is_ready_waits_for_it_and_parses_as_a_fresh_process(tmp_path):
    """``Zygote(wait=False)`` (regress starts it while it warms the kernels): the first spawn waits for
    the server's ready message; the child parses with the server's one parser, word for word as a
    fresh interpreter does."""
    argv = ["sitl", "--rate", "fast"]  # an error of the parser itself (its --rate type)
    fresh = subprocess.run(tailsitter(*argv), capture_output=True, text=True, timeout=120)
    with Zygote(tmp_path / "server.err", wait=False) as z:
        child = z.spawn(argv, tmp_path / "bad.err")
        assert child.wait(60) == fresh.returncode == 2
        first = (tmp_path / "bad.err").read_text()
        again = z.spawn(argv, tmp_path / "again.err")  # the same parser, once more: nothing carried over
        assert again.wait(60) == 2
    assert first == (tmp_path / "again.err").read_text() == fresh.stderr
    assert "argument --rate" in first and "fast" in first


def test_children_die_with_the_server(tmp_path):
    z = Zygote(tmp_path / "server.err")
    try:
        hil, source = free_udp_ports(2)
        child = z.spawn(["sitl", "--url", f"udpout:127.0.0.1:{hil}", "--source-port", str(source)],
                        tmp_path / "plant.err")
        assert _alive(child.pid)
        z.proc.kill()  # the server killed outright: its children get SIGTERM (PR_SET_PDEATHSIG)
        z.proc.wait()
        deadline = time.monotonic() + 60.0  # (a safety limit: the wait is on the process's exit)
        while _alive(child.pid):
            assert time.monotonic() < deadline, "the child outlived its fork server"
            time.sleep(0.02)
    finally:
        z.close()


def test_a_case_flown_from_the_fork_server_is_the_case_flown_by_fresh_processes(tmp_path):
    """Lockstep: the same floats whichever way the two processes were started."""
    out = {}
    for way, extra in (("forked", []), ("fresh", ["--no-fork-server"])):
        proc = subprocess.run(tailsitter("regress", "--json", "--controllers", "psi-dfl-rim",
                                         "ascending-turn", "--log-dir", str(tmp_path / way), *extra),
                              capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr
        (case,) = json.loads(proc.stdout)["cases"]
        assert case["status"] == "passed", case["reason"]
        out[way] = case
    assert out["forked"]["metrics"] == out["fresh"]["metrics"]  # every float, bit for bit
    for k in ("steps", "missed"):
        assert out["forked"]["facts"]["plant"][k] == out["fresh"]["facts"]["plant"][k], k
    assert (tmp_path / "forked" / "fork-server.err").exists()
    assert not (tmp_path / "fresh" / "fork-server.err").exists()
