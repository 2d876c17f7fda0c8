"""Starting the real plant and controller processes on free ports (tests and benchmarks).

Nothing here fakes the wire: ``Rig`` runs ``tailsitter sitl`` and ``tailsitter controller`` as
subprocesses on 127.0.0.1 (``tailsitter.supervisor``) and hands out the URLs a ground station uses
to reach them.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

from tailsitter_sitl.supervisor import STOP_TIMEOUT, Child, Supervisor, free_udp_ports, tailsitter

if TYPE_CHECKING:
    from tailsitter_sitl.controller.base import Reference

__all__ = ["Rig", "free_udp_ports", "plant_argv", "tailsitter"]


def plant_argv(plant_args: tuple[str, ...]) -> list[str]:
    """``tailsitter sitl`` options, with a ``--path NAME`` or ``--mission FILE`` among them turned into
    the ``--spawn`` of that reference's start (and, for a mission, ``--home`` of its file unless
    given), as ``tailsitter launch`` does: the plant itself knows only a spawn state."""
    args = list(plant_args)
    opts = {}
    for opt in ("--path", "--mission", "--home", "--airframe"):
        if opt in args:
            i = args.index(opt)
            opts[opt] = args[i + 1]
            if opt in ("--path", "--mission"):
                del args[i:i + 2]
    if "--path" not in opts and "--mission" not in opts:
        return args
    from tailsitter_sitl.launch import home_arg, reference_spawn, spawn_option
    from tailsitter_sitl.missions.paths import get_path
    from tailsitter_sitl.vehicle.airframe import load_airframe

    af = load_airframe(opts.get("--airframe"))
    if "--mission" in opts:
        from tailsitter_sitl.missions.missionfile import read_mission_file
        from tailsitter_sitl.missions.reference import build_reference

        home = home_arg(opts["--home"]) if "--home" in opts else None
        mission = read_mission_file(Path(opts["--mission"]), home)
        if home is not None:
            mission.home = home
        else:
            h = mission.home
            args += [f"--home={h.lat!r},{h.lon!r},{h.alt!r}"]  # one word (a southern latitude)
        ref: Reference = build_reference(mission.items, mission.home, af)
    else:
        ref = get_path(opts["--path"])
    return args + [spawn_option(reference_spawn(ref, af))]


class Rig:
    """A plant and a controller process wired together on free ports.

    ``gcs_url`` / ``api_url`` are where a ground station listens (``udpin:...``); ``hil_url`` is
    the controller's HIL endpoint. ``plant_args`` / ``controller_args`` are extra CLI options
    (``plant_args`` may name a ``--path`` or ``--mission``: see ``plant_argv``); ``plant=False``
    starts the controller alone (``start_plant`` later). The controller takes HIL datagrams only
    from ``plant_source`` (127.0.0.1:``plant_port``), the port the plant sends from, as ``launch``
    pins them; ``plant=False`` leaves the HIL link unpinned (a test's own socket is the plant).
    """

    def __init__(self, controller_args: tuple[str, ...] = (), plant_args: tuple[str, ...] = (),
                 plant: bool = True, hil_port: int | None = None) -> None:
        self.dir = Path(tempfile.mkdtemp(prefix="tailsitter-rig-"))
        hil, gcs, api, source = free_udp_ports(4)
        self.plant_port = source if plant else 0
        self.hil_port = hil_port or hil
        self.gcs_url = f"udpin:127.0.0.1:{gcs}"
        self.api_url = f"udpin:127.0.0.1:{api}"
        self.hil_url = f"udpin:127.0.0.1:{self.hil_port}"
        self.plant_log = self.dir / "plant.npz"
        self.controller_stats = self.dir / "controller.json"
        self.plant_args = plant_argv(plant_args)
        self.children = Supervisor(self.dir)
        self.controller = self.children.start(
            "controller", ["controller", "--hil-url", self.hil_url, "--gcs-url", f"udpout:127.0.0.1:{gcs}",
                           "--api-url", f"udpout:127.0.0.1:{api}", "--stats", str(self.controller_stats),
                           *(["--hil-peer", f"127.0.0.1:{source}"] if plant else []), *controller_args])
        self.plant: Child | None = None
        if plant:
            self.start_plant()

    def start_plant(self, url: str | None = None) -> None:
        self.plant = self.children.start(
            "plant", ["sitl", "--url", url or f"udpout:127.0.0.1:{self.hil_port}",
                      "--source-port", str(self.plant_port),
                      "--log", str(self.plant_log), *self.plant_args])

    def wait_ready(self) -> None:
        """Wait (as long as the controller lives and boots) for its ready HEARTBEAT on the GCS link:
        for a third-party client that takes the first heartbeat, BOOT too, for a ready autopilot."""
        from tailsitter_sitl.mavlink_bridge.gcs import GroundStation

        g = GroundStation(self.gcs_url, alive=self.children.check)
        try:
            g.wait_heartbeat()
        finally:
            g.close()

    def stop(self, timeout: float = STOP_TIMEOUT) -> None:
        self.children.stop(["plant", "controller"], timeout)

    def log(self) -> dict:
        import numpy as np

        data = np.load(self.plant_log)
        out = {k: data[k] for k in data.files if k != "summary"}
        out["summary"] = json.loads(str(data["summary"]))
        return out

    def stats(self) -> dict:
        return json.loads(self.controller_stats.read_text())

    def stderr(self, which: str) -> str:
        return self.children.err(which).read_text()

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
