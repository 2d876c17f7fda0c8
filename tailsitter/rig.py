"""Starting the real plant and controller processes on free ports (tests and benchmarks).

Nothing here fakes the wire: ``Rig`` runs ``tailsitter sitl`` and ``tailsitter controller`` as
subprocesses on 127.0.0.1 and hands out the URLs a ground station uses to reach them.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def free_udp_ports(n: int) -> list[int]:
    """``n`` distinct UDP ports free on 127.0.0.1 right now."""
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def tailsitter(*argv: str) -> list[str]:
    return [sys.executable, "-m", "tailsitter.cli", *argv]


class Rig:
    """A plant and a controller process wired together on free ports.

    ``gcs_url`` / ``api_url`` are where a ground station listens (``udpin:...``); ``hil_url`` is
    the controller's HIL endpoint. ``plant_args`` / ``controller_args`` are extra CLI options;
    ``plant=False`` starts the controller alone (``start_plant`` later).
    """

    def __init__(self, controller_args: tuple[str, ...] = (), plant_args: tuple[str, ...] = (),
                 plant: bool = True, hil_port: int | None = None) -> None:
        self.dir = Path(tempfile.mkdtemp(prefix="tailsitter-rig-"))
        hil, gcs, api = free_udp_ports(3)
        self.hil_port = hil_port or hil
        self.gcs_url = f"udpin:127.0.0.1:{gcs}"
        self.api_url = f"udpin:127.0.0.1:{api}"
        self.hil_url = f"udpin:127.0.0.1:{self.hil_port}"
        self.plant_log = self.dir / "plant.npz"
        self.controller_stats = self.dir / "controller.json"
        self.plant_args = plant_args
        env = dict(os.environ, MAVLINK20="1", PYTHONUNBUFFERED="1")
        self.env = env
        self.controller = subprocess.Popen(
            tailsitter("controller", "--hil-url", self.hil_url, "--gcs-url", f"udpout:127.0.0.1:{gcs}",
                       "--api-url", f"udpout:127.0.0.1:{api}", "--stats", str(self.controller_stats),
                       *controller_args),
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=(self.dir / "controller.err").open("w"), env=env)
        self.plant: subprocess.Popen | None = None
        if plant:
            self.start_plant()

    def start_plant(self, url: str | None = None) -> None:
        self.plant = subprocess.Popen(
            tailsitter("sitl", "--url", url or f"udpout:127.0.0.1:{self.hil_port}", "--log",
                       str(self.plant_log), *self.plant_args),
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=(self.dir / "plant.err").open("w"), env=self.env)

    def stop(self, timeout: float = 10.0) -> None:
        from tailsitter.launch import stop_processes

        stop_processes([p for p in (self.plant, self.controller) if p is not None], timeout)

    def log(self) -> dict:
        data = np.load(self.plant_log)
        out = {k: data[k] for k in data.files if k != "summary"}
        out["summary"] = json.loads(str(data["summary"]))
        return out

    def stats(self) -> dict:
        return json.loads(self.controller_stats.read_text())

    def stderr(self, which: str) -> str:
        return (self.dir / f"{which}.err").read_text()

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
