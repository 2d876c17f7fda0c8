"""Scripted mission regressions: fly each mission with each allocated controller, check the tracking.

For every (mission, controller) case: start ``tailsitter controller`` and ``tailsitter sitl`` in
lockstep on free UDP ports, upload the mission over MAVLink as a ground station does (MISSION_COUNT,
MISSION_REQUEST_INT -> MISSION_ITEM_INT, MISSION_ACK), arm (COMMAND_LONG 400), start it
(MAV_CMD_MISSION_START 300, or DO_SET_MODE 176 to PX4 Auto/Mission), wait for MISSION_CURRENT
``mission_state`` COMPLETE (the last item reached by position) and for the plant, started with
``--steps N + 1``, to fly the mission's N steps to the reference's end and exit; stop both, and
measure the tracking from the plant's log against the mission's reference (docs/conventions.md, "Tracking
error"). The measured numbers are compared with bounds stored beside the missions
(``missions/files/bounds.toml``, docs/regress.md).

Only the processes' command lines and the MAVLink wire are used: the processes are started and
stopped by ``tailsitter.supervisor``, the ground station is ``mavlink_bridge.gcs.GroundStation``,
and the plant is given the mission's start as its ``--spawn`` state. Cheap to import (the command
line reads its defaults): numpy, pymavlink, the flat maps and the references are imported where used.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
import tomllib
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from tailsitter_sitl.controller.catalog import ALLOCATION, CONTROLLER_NAMES, allocation_error
from tailsitter_sitl.missions.catalog import FILES_DIR, PATH_NAMES
from tailsitter_sitl.supervisor import ChildDied, Spawner, Supervisor, free_udp_ports
from tailsitter_sitl.vehicle.airframe import Airframe, load_airframe
from tailsitter_sitl.vehicle.conventions import DEFAULT_CONTROL_RATE

if TYPE_CHECKING:
    from tailsitter_sitl.missions.items import MissionItem
    from tailsitter_sitl.missions.plan_io import Mission
    from tailsitter_sitl.missions.reference import MissionReference
    from tailsitter_sitl.zygote import Zygote

DEFAULT_BOUNDS = FILES_DIR / "bounds.toml"
DEFAULT_MARGIN = 3.0
DEFAULT_TIMEOUT = 120.0  # s of wall time per flight, from the controller's ready heartbeat to the end
MSE_KEYS = ("mse_p", "mse_v", "mse_q", "mse_omega")
ERROR_KEYS = ("max_position_error", "final_position_error")
METRICS = MSE_KEYS + ERROR_KEYS + ("dropped_steps",)
UNITS = {"mse_p": "m^2", "mse_v": "(m/s)^2", "mse_q": "rad^2", "mse_omega": "(rad/s)^2",
         "max_position_error": "m", "final_position_error": "m", "dropped_steps": "steps"}
START_COMMANDS = ("mission-start", "set-mode")  # mavlink_bridge.gcs.START_COMMANDS
STOP_ORDER = ("plant", "controller")  # the plant first: it writes its log while the link is up


class RegressError(Exception):
    """Bad regression input (a mission file, a bounds file, a selection): one line, exit 2."""


class FlightError(RuntimeError):
    """A case that could not be flown to its end: the one-line reason."""


# -- missions and cases ----------------------------------------------------------------------------
def shipped_missions(suffix: str = ".plan") -> list[Path]:
    """The shipped missions in one format (default the QGroundControl ``.plan`` files)."""
    return sorted(p for p in FILES_DIR.iterdir() if p.suffix == suffix)


def resolve_mission(arg: str | Path) -> Path:
    """A mission file argument: a path, or a shipped mission by name (``landing``, ``landing.waypoints``)."""
    p = Path(arg)
    if p.exists() or p.parent != Path("."):
        return p
    shipped = FILES_DIR / (p.name if p.suffix in (".plan", ".waypoints") else f"{p.name}.plan")
    return shipped if shipped.exists() else p


@dataclass(frozen=True)
class LoadedMission:
    file: Path
    key: str  # the bounds key: the file's stem (both formats of a mission share it)
    mission: Mission
    reference: MissionReference
    airframe: str | None = None  # the airframe it is flown with when not the run's (a VTOL mission)

    @property
    def items(self) -> list[MissionItem]:
        return self.mission.items


VTOL_AIRFRAME = "ux5-propwash"  # = missions.vtol.VTOL_AIRFRAME (tested; imported lazily: the CLI's start)
VTOL_CONTROLLERS = ("theta-dfl-nim", "theta-dfl-rim")  # the Psi-inverse is singular in hover


def load_mission(file: Path, airframe: Airframe) -> LoadedMission:
    """Read a ``.plan`` / ``.waypoints`` file and build its reference; ``RegressError`` if bad."""
    from tailsitter_sitl.missions.items import MissionError
    from tailsitter_sitl.missions.plan_io import MissionFileError, read_mission
    from tailsitter_sitl.missions.reference import build_reference
    from tailsitter_sitl.missions.vtol import airframe_for

    if not file.is_file():
        raise RegressError(f"{file}: no such mission file")
    name = None
    try:
        mission = read_mission(file)
        flown = airframe_for(mission.items, airframe)  # a VTOL mission needs a model that hovers
        if flown is not airframe:
            name, airframe = VTOL_AIRFRAME, flown
        ref = build_reference(mission.items, mission.home, airframe)
    except MissionFileError as exc:
        raise RegressError(str(exc)) from None
    except MissionError as exc:
        raise RegressError(f"{file}: {exc}") from None
    return LoadedMission(file, file.stem, mission, ref, name)


@dataclass(frozen=True)
class Case:
    mission: LoadedMission
    controller: str
    path: str | None  # the paper path the mission flies (table III), when known

    @property
    def name(self) -> str:
        return f"{self.mission.file.name}/{self.controller}"

    @property
    def slug(self) -> str:
        return f"{self.mission.file.name.replace('.', '-')}-{self.controller}"


def mission_path(key: str, bounds: Bounds) -> str | None:
    """The paper path a mission flies: ``path`` in its bounds table, else its name if it is one."""
    entry = bounds.missions.get(key, {})
    if isinstance(entry.get("path"), str):
        return entry["path"]
    return key if key in PATH_NAMES else None


def plan_cases(missions: list[LoadedMission], controllers: list[str] | None, bounds: Bounds) -> list[Case]:
    """Each mission with each controller table III allocates to its path (``controllers``:
    restrict to these; for a mission whose path is unknown they are flown as given)."""
    cases: list[Case] = []
    for m in missions:
        path = mission_path(m.key, bounds)
        if path is None and m.airframe == VTOL_AIRFRAME:  # hover: the Theta-inverse (docs/vtol.md)
            chosen = [c for c in controllers or VTOL_CONTROLLERS if c in VTOL_CONTROLLERS]
        elif path is None:
            if not controllers:
                raise RegressError(
                    f"{m.file}: cannot tell which paper path it flies (table III allocates controllers "
                    f"by path): name it after one ({', '.join(PATH_NAMES)}), set path = \"...\" in "
                    f"[missions.{m.key}] of the bounds file, or pass --controllers")
            chosen = list(controllers)
        elif controllers:
            chosen = [c for c in controllers if allocation_error(c, path) is None]
        else:
            chosen = list(ALLOCATION[path])
        cases += [Case(m, c, path) for c in chosen]
    if not cases:
        raise RegressError("no (mission, controller) pair to fly: table III allocates none of "
                           f"{', '.join(controllers or [])} to the missions given")
    return cases


# -- bounds ----------------------------------------------------------------------------------------
@dataclass
class Bounds:
    """The bounds file: ``[settings]`` and ``[missions.KEY]`` (``path``) with ``[missions.KEY.CTRL]``
    tables of metric = upper bound (and ``measured`` = the numbers they were derived from)."""

    file: Path
    settings: dict = field(default_factory=dict)
    missions: dict[str, dict] = field(default_factory=dict)

    def case(self, key: str, controller: str) -> dict | None:
        entry = self.missions.get(key, {}).get(controller)
        return entry if isinstance(entry, dict) else None


def load_bounds(file: Path, must_exist: bool = True) -> Bounds:
    if not file.exists():
        if must_exist:
            raise RegressError(f"--bounds {file}: no such file (create it with --update-bounds)")
        return Bounds(file)
    try:
        data = tomllib.loads(file.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise RegressError(f"--bounds {file}: {exc}") from None
    unknown = set(data) - {"settings", "missions"}
    if unknown:
        raise RegressError(f"--bounds {file}: unknown top-level key(s) {', '.join(sorted(unknown))}")
    missions = data.get("missions", {})
    for key, entry in missions.items():
        if not isinstance(entry, dict):
            raise RegressError(f"--bounds {file}: missions.{key} must be a table")
        for name, val in entry.items():
            if name == "path":
                if val not in PATH_NAMES:
                    raise RegressError(f"--bounds {file}: missions.{key}.path = {val!r} is not one of "
                                       f"{', '.join(PATH_NAMES)}")
                continue
            if name not in CONTROLLER_NAMES or not isinstance(val, dict):
                raise RegressError(f"--bounds {file}: missions.{key}.{name}: expected path = \"...\" or a "
                                   f"table named after a controller ({', '.join(CONTROLLER_NAMES)})")
            for metric, bound in val.items():
                if metric == "measured":
                    continue
                if metric not in METRICS:
                    raise RegressError(f"--bounds {file}: missions.{key}.{name}.{metric}: unknown metric "
                                       f"(use {', '.join(METRICS)})")
                if isinstance(bound, bool) or not isinstance(bound, (int, float)) or not bound >= 0:
                    raise RegressError(f"--bounds {file}: missions.{key}.{name}.{metric} = {bound!r} must "
                                       "be a number >= 0")
    return Bounds(file, data.get("settings", {}), missions)


def bound_from(measured: float, margin: float) -> float:
    """``measured * margin`` rounded up to two significant digits (0 stays 0)."""
    x = measured * margin
    if x <= 0:
        return 0.0
    step = 10.0 ** (math.floor(math.log10(x)) - 1)
    return float(f"{math.ceil(x / step - 1e-9) * step:.2g}")


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {v!r} to TOML")


def bounds_text(bounds: Bounds, command: str) -> str:
    lines = [
        "# Tracking bounds of `tailsitter regress` (docs/regress.md). One table per mission (the file's",
        "# stem, shared by its .plan and .waypoints) and controller: metric = upper bound; `measured` =",
        "# the lockstep run the bound was derived from (bound = measured x margin, rounded up to 2",
        "# significant digits). MSE per docs/conventions.md over the mission's N = duration x rate steps.",
        f"# Written by: {command}",
        "",
        "[settings]",
    ]
    lines += [f"{k} = {_toml_value(v)}" for k, v in bounds.settings.items()]
    for key in sorted(bounds.missions):
        entry = bounds.missions[key]
        lines += ["", f"[missions.{key}]"]
        if "path" in entry:
            lines.append(f"path = {_toml_value(entry['path'])}")
        for ctrl in CONTROLLER_NAMES:
            if ctrl not in entry:
                continue
            lines += ["", f"[missions.{key}.{ctrl}]"]
            for k, v in entry[ctrl].items():
                lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def update_bounds(bounds: Bounds, results: list[Result], margin: float, settings: dict) -> Bounds:
    """Bounds for every flown case from its measured numbers (other entries kept)."""
    missions = {k: dict(v) for k, v in bounds.missions.items()}
    for r in results:
        if r.metrics is None:
            continue
        key = r.case.mission.key
        entry = missions.setdefault(key, {})
        if r.case.path is not None:
            entry["path"] = r.case.path
        entry[r.case.controller] = {
            **{m: bound_from(r.metrics[m], margin) for m in MSE_KEYS + ERROR_KEYS},
            "dropped_steps": int(bound_from(r.metrics["dropped_steps"], margin)),
            "measured": {m: (float(f"{r.metrics[m]:.6g}") if m != "dropped_steps" else int(r.metrics[m]))
                         for m in METRICS},
        }
    return Bounds(bounds.file, {**settings, "margin": margin}, missions)


# -- the flight ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Settings:
    airframe: str | None = None
    control_rate: float = DEFAULT_CONTROL_RATE
    seed: int | None = 0  # None: --no-noise
    timeout: float = DEFAULT_TIMEOUT
    start: str = "mission-start"
    log_dir: Path = Path("runs")
    mcap: bool = False  # also have the controller write its MCAP flight log (controller --log)
    fork_server: bool = True  # start the children from a fork server (tailsitter.zygote) where there is fork

    def as_dict(self) -> dict:
        return {"airframe": self.airframe or "ux5", "control_rate": self.control_rate,
                "noise": self.seed is not None, **({"seed": self.seed} if self.seed is not None else {})}


@dataclass
class Result:
    case: Case
    status: str = "error"  # passed, failed (a bound breached), error (not flown to the end)
    reason: str | None = None
    metrics: dict[str, float] | None = None
    breaches: list[str] = field(default_factory=list)
    facts: dict = field(default_factory=dict)
    wall_s: float = 0.0

    def as_dict(self) -> dict:
        return {"mission": str(self.case.mission.file), "key": self.case.mission.key,
                "path": self.case.path, "controller": self.case.controller, "name": self.case.name,
                "status": self.status, "reason": self.reason, "metrics": self.metrics,
                "breaches": self.breaches, "facts": self.facts, "wall_s": self.wall_s}


def fly(case: Case, settings: Settings, spawner: Spawner | None = None) -> Result:
    """Fly one case end to end over MAVLink; the result carries the metrics (not yet checked).
    ``spawner`` starts its two processes (default: ``supervisor.spawn``, a fresh interpreter each)."""
    t_start = time.monotonic()
    res = Result(case)
    run_dir = settings.log_dir / case.slug
    run_dir.mkdir(parents=True, exist_ok=True)
    res.facts["log_dir"] = str(run_dir)
    try:
        _fly(case, settings, run_dir, res, spawner)
    except FlightError as exc:
        res.status, res.reason = "error", str(exc)
    res.wall_s = time.monotonic() - t_start
    return res


def _argvs(case: Case, settings: Settings, run_dir: Path, ports: list[int]) -> dict[str, list[str]]:
    """The controller's and the plant's command lines; the plant's launcher at the mission's start."""
    from tailsitter_sitl.launch import reference_spawn, spawn_option

    m = case.mission
    home = m.mission.home
    hil, gcs_port, api_port, source = ports
    common = ["--rate", repr(settings.control_rate), "--home", f"{home.lat!r},{home.lon!r},{home.alt!r}"]
    airframe = m.airframe or settings.airframe
    if airframe:
        common += ["--airframe", airframe]
    ctrl = ["controller", *common, "--controller", case.controller,
            "--hil-url", f"udpin:127.0.0.1:{hil}", "--hil-peer", f"127.0.0.1:{source}",
            "--gcs-url", f"udpout:127.0.0.1:{gcs_port}",
            "--api-url", f"udpout:127.0.0.1:{api_port}", "--stats", str(run_dir / "controller.json")]
    if settings.mcap:
        ctrl += ["--log", str(run_dir / "controller.mcap")]
    # Xi[sigma_d(0)] of the reference the controller builds from the uploaded mission, with the
    # airframe both use; the plant adds the eq (28) bias of the seed.
    spawn = reference_spawn(m.reference, load_airframe(airframe))
    plant = ["sitl", *common, spawn_option(spawn), "--url", f"udpout:127.0.0.1:{hil}",
             "--source-port", str(source),
             "--log", str(run_dir / "plant.npz")]
    plant += ["--no-noise"] if settings.seed is None else ["--seed", str(settings.seed)]
    # The plant flies exactly the mission's steps t = 0 .. duration and stops by itself: the case
    # ends when the mission's reference does, whenever the ground station hears it is complete.
    plant += ["--steps", str(mission_steps(m.reference, settings.control_rate) + 1)]
    return {"controller": ctrl, "plant": plant}


def mission_steps(ref: object, rate: float) -> int:
    """N: the control steps of the mission's reference (t = 0 .. (N - 1) / rate are measured)."""
    return int(round(float(ref.duration) * rate))  # type: ignore[attr-defined]


class _PlantDone(Exception):
    """The plant flew its steps and exited cleanly (the flight's end, as the lockstep plant sees it)."""


PLANT_EXIT_S = 60.0  # s of wall time the plant has, after COMPLETE, to fly its remaining steps


def _fly(case: Case, settings: Settings, run_dir: Path, res: Result, spawner: Spawner | None) -> None:
    from tailsitter_sitl.mavlink_bridge.gcs import GcsError, GroundStation

    n_items = len(case.mission.items)
    sup = Supervisor(run_dir, tail_lines=2, spawner=spawner)
    ready: list[float] = []  # when the controller's ready HEARTBEAT came (the flight's clock starts)

    def alive() -> None:
        plant = sup.children.get("plant")
        if plant is not None and plant.poll() == 0:
            raise _PlantDone()
        sup.check()
        if ready and time.monotonic() > ready[0] + settings.timeout:
            raise FlightError(f"not finished within the {settings.timeout:g} s wall-time timeout "
                              f"(mission items reached: {len(gcs.reached)} of {n_items})")

    def start_plant(hb: object) -> None:  # at the first heartbeat: the controller holds the HIL port
        if "plant" not in sup.children:
            sup.start("plant", argvs["plant"])

    def on_ready(hb: object) -> None:
        start_plant(hb)
        ready.append(time.monotonic())
        res.facts["start_s"] = round(ready[0] - started, 3)

    # The ground station's port first, on a port of the kernel's choosing: a port picked free and
    # bound afterwards can be held for a moment by a child another flight's thread is forking (it
    # keeps the picking socket until its exec: "Address already in use", seen in regress --jobs 2).
    try:
        gcs = GroundStation("udpin:127.0.0.1:0", alive=alive)
    except OSError as exc:
        raise FlightError(f"cannot listen on UDP 127.0.0.1: {exc}") from None
    hil, api, source = free_udp_ports(3)  # (bound by the children, long after the pick)
    argvs = _argvs(case, settings, run_dir, [hil, gcs.port, api, source])
    res.facts["commands"] = [" ".join(["tailsitter", *argvs[k]]) for k in ("controller", "plant")]
    started = time.monotonic()
    try:
        sup.start("controller", argvs["controller"])
        try:
            res.facts["end"] = gcs.fly_mission(case.mission.items, settings.timeout, settings.start,
                                               on_boot=start_plant, on_ready=on_ready)
        except _PlantDone:  # (what the vehicle said before the plant's end may still be queued: read it)
            gcs.alive = None
            gcs.read_queued()
            res.facts["end"] = ("MISSION_CURRENT COMPLETE" if gcs.completed
                                else "the plant flew the mission's steps (no MISSION_CURRENT COMPLETE)")
        _wait_plant(sup, gcs)
    except (ChildDied, GcsError) as exc:
        raise FlightError(str(exc)) from None
    finally:
        sup.stop(STOP_ORDER)
        gcs.close()
    res.facts["items_reached"] = list(gcs.reached)  # MISSION_ITEM_REACHED seqs in arrival order
    res.facts["complete"] = str(res.facts["end"]).startswith("MISSION_CURRENT COMPLETE")
    res.facts["statustext"] = gcs.statustexts
    failed = sup.failure(STOP_ORDER)
    if failed is not None:
        raise FlightError(failed)
    _measure(case, settings, run_dir, res)


def _wait_plant(sup: Supervisor, gcs: object) -> None:
    """After COMPLETE: the plant flies its remaining steps (to the reference's end) and exits."""
    plant = sup.children["plant"]
    gcs.alive = None  # type: ignore[attr-defined]  # the plant's exit is awaited here, not an error
    until = time.monotonic() + PLANT_EXIT_S
    while plant.poll() is None:
        if "controller" in sup.children and sup.children["controller"].poll() is not None:
            sup.check()
        if time.monotonic() > until:
            raise FlightError(f"the plant did not finish the mission's steps within {PLANT_EXIT_S:g} s "
                              "after the mission was complete")
        gcs.recv(None, 0.05, cond=lambda m: False)  # type: ignore[attr-defined]  # reads the link meanwhile
    if plant.returncode != 0:
        sup.check()


def _measure(case: Case, settings: Settings, run_dir: Path, res: Result) -> None:
    """Tracking numbers from the plant's log (docs/conventions.md, "Tracking error")."""
    import numpy as np

    from tailsitter_sitl.controller.flat import flat_state
    from tailsitter_sitl.simulate import tracking_mse

    log = run_dir / "plant.npz"
    if not log.exists():
        raise FlightError(f"the plant wrote no log ({log})")
    data = np.load(log)
    plant = json.loads(str(data["summary"]))
    stats_file = run_dir / "controller.json"
    ctrl_stats = json.loads(stats_file.read_text()) if stats_file.exists() else {}
    ref = case.mission.reference
    dt = 1.0 / settings.control_rate
    n = mission_steps(ref, settings.control_rate)
    if hasattr(ref, "land_point"):  # a VTOL mission: tracked to its touch-down (then the ground holds it)
        n = int(round(float(ref.t_end) * settings.control_rate))  # type: ignore[attr-defined]
    t, xi = np.asarray(data["t"]), np.asarray(data["xi"])
    k = np.rint(t / dt).astype(int)
    in_window = (k >= 0) & (k < n)
    flown = len(set(k[in_window].tolist()))
    dropped = (n - flown) + int(plant.get("missed") or 0)
    res.facts.update(steps_expected=n, steps_logged=int(len(t)), plant=plant,
                     controller=ctrl_stats.get("hil", {}),
                     controller_errors=int(ctrl_stats.get("controller_errors", 0)))
    if plant.get("diverged"):
        raise FlightError(f"the flight diverged: {plant['diverged']}")
    if flown == 0:
        raise FlightError("the plant logged no step of the mission")
    if not res.facts.get("complete", True):
        why = [s for s in res.facts.get("statustext", []) if "not reached" in s or "missed" in s]
        raise FlightError(f"the mission was not complete at its end: {res.facts['end']}"
                          + (f" ({why[-1]})" if why else ""))
    if res.facts["controller_errors"]:
        raise FlightError(f"the controller reported {res.facts['controller_errors']} errors"
                          f" ({' | '.join(s for s in res.facts['statustext'] if 'rror' in s)[:200]})")
    sel = np.flatnonzero(in_window)
    tk = t[sel]
    af = load_airframe(case.mission.airframe or settings.airframe)
    xi_d = np.array([flat_state(ref.sigma(float(tt)), af) for tt in tk])
    mse = tracking_mse(xi[sel].copy(), xi_d)
    res.metrics = {f"mse_{s}": mse[s] for s in ("p", "v", "q", "omega")}
    e_p = np.linalg.norm(xi[sel, 0:3] - xi_d[:, 0:3], axis=1)
    res.metrics["max_position_error"] = float(np.max(e_p))
    res.metrics["final_position_error"] = float(e_p[-1])  # at the last step, t = (N - 1) / rate
    res.metrics["dropped_steps"] = float(dropped)
    res.status = "passed"


def check(res: Result, bounds: Bounds) -> Result:
    """Compare a flown case with its bounds: any breach (or missing bounds) fails it."""
    if res.metrics is None:
        return res
    entry = bounds.case(res.case.mission.key, res.case.controller)
    where = f"{bounds.file} [missions.{res.case.mission.key}.{res.case.controller}]"
    if entry is None:
        res.status = "failed"
        res.reason = f"no bounds for {res.case.mission.key} / {res.case.controller} in {bounds.file} " \
                     "(record them with --update-bounds)"
        return res
    for metric in METRICS:
        if metric in entry and not res.metrics[metric] <= entry[metric]:
            res.breaches.append(f"{metric} = {res.metrics[metric]:.6g} > bound {entry[metric]:.6g} "
                                f"{UNITS[metric]} ({where})")
    if res.breaches:
        res.status = "failed"
        res.reason = "; ".join(res.breaches)
    return res


def _fork_server(log_dir: Path) -> Zygote:
    """One warm process forks every flight's two processes (docs/regress.md, "Fork server"); made on
    the main thread, which lives as long as the run (its PR_SET_PDEATHSIG). Not yet waited for."""
    from tailsitter_sitl.zygote import Zygote

    log_dir.mkdir(parents=True, exist_ok=True)
    return Zygote(log_dir / "fork-server.err", wait=False)


def early_fork_server(log_dir: Path) -> Zygote | None:
    """The fork server, started now, before the missions load, so that its imports run beside
    theirs (1.3-1.8 s that were spent before the first flight); None where there is no fork, or
    where the kernels' cache is cold (``run`` then compiles them first, then starts it: two
    processes never compile the same kernels). The caller closes it (a context manager)."""
    from tailsitter_sitl.vehicle.jit import cache_warm

    if not hasattr(os, "fork") or not cache_warm():
        return None
    return _fork_server(log_dir)


def run(cases: list[Case], settings: Settings, jobs: int = 1,
        on_result: Callable[[Result], None] | None = None, server: Zygote | None = None) -> list[Result]:
    """Fly every case (``jobs`` at a time: the longest first, ``longest_first``); results in the order
    of ``cases``. ``server``: a fork server already started (``early_fork_server``; the caller closes
    it), else one is made here (with ``settings.fork_server``)."""
    from tailsitter_sitl.vehicle.jit import cache_warm
    from tailsitter_sitl.warmup import warm

    lock = threading.Lock()
    with ExitStack() as stack:
        spawner = None
        # The numba kernels compile here, once, not in the first flight's processes (docs/performance.md).
        # With their cache warm, the fork server imports its modules meanwhile (no compile races).
        # An early server (``early_fork_server``) means a warm cache: this process's kernels (for the
        # metrics) then load where they are first used, beside the first flights (0.5 s before them).
        if server is None:
            if settings.fork_server and hasattr(os, "fork") and bool(cases) and cache_warm():
                server = stack.enter_context(_fork_server(settings.log_dir))
            warm(logging.getLogger("tailsitter regress").info)
        if settings.fork_server and hasattr(os, "fork") and cases:
            if server is None:
                server = stack.enter_context(_fork_server(settings.log_dir))
            server.wait_ready()
            spawner = server.spawn

        def one(case: Case) -> Result:
            r = fly(case, settings, spawner)
            if on_result is not None:
                with lock:
                    on_result(r)
            return r

        if jobs <= 1:
            return [one(c) for c in cases]
        order = longest_first(cases, settings.control_rate)
        with ThreadPoolExecutor(max_workers=jobs) as pool:
            flown = dict(zip(order, pool.map(one, [cases[i] for i in order])))
        return [flown[i] for i in range(len(cases))]


def longest_first(cases: list[Case], rate: float) -> list[int]:
    """The cases' indices, the longest flight (most control steps) first, ties in their order: the
    longest-processing-time rule, so that ``--jobs N`` does not end on one long flight alone."""
    return sorted(range(len(cases)), key=lambda i: -mission_steps(cases[i].mission.reference, rate))


# -- reports ---------------------------------------------------------------------------------------
def _fmt(v: float | None) -> str:
    if v is None:
        return "-"
    if v == 0:
        return "0"
    return f"{v:.3g}" if 1e-3 <= abs(v) < 1e4 else f"{v:.2e}"


def table(results: Iterable[Result], bounds: Bounds | None) -> str:
    """Measured value / bound per metric, one row per case, then the reasons of failures."""
    short = {"max_position_error": "max_e_p", "final_position_error": "final_e_p", "dropped_steps": "dropped"}
    head = ["mission", "controller", *(short.get(m, m) for m in METRICS), "wall s", "result"]
    rows = [head]
    notes = []
    for r in results:
        entry = bounds.case(r.case.mission.key, r.case.controller) if bounds else None
        cells = [r.case.mission.file.name, r.case.controller]
        for m in METRICS:
            if r.metrics is None:
                cells.append("-")
                continue
            cell = _fmt(r.metrics[m])
            if entry is not None and m in entry:
                cell += ("!" if not r.metrics[m] <= entry[m] else "") + f"/{_fmt(entry[m])}"
            cells.append(cell)
        cells += [f"{r.wall_s:.1f}", r.status.upper() if r.status != "passed" else "ok"]
        rows.append(cells)
        if r.reason:
            notes.append(f"{r.case.name}: {r.reason}")
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    out = ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in rows]
    return "\n".join(out + notes)


def write_junit(results: list[Result], file: Path, suite: str = "tailsitter regress") -> None:
    """JUnit XML: one testcase per (mission, controller); <failure> names the breached bound with the
    measured value, <error> the reason a case could not be flown."""
    failures = sum(r.status == "failed" for r in results)
    errors = sum(r.status == "error" for r in results)
    root = ET.Element("testsuites", name=suite, tests=str(len(results)), failures=str(failures),
                      errors=str(errors), time=f"{sum(r.wall_s for r in results):.3f}")
    ts = ET.SubElement(root, "testsuite", name=suite, tests=str(len(results)), failures=str(failures),
                       errors=str(errors), skipped="0", time=f"{sum(r.wall_s for r in results):.3f}")
    for r in results:
        tc = ET.SubElement(ts, "testcase", classname=f"regress.{r.case.mission.key}",
                           name=f"{r.case.mission.file.name} {r.case.controller}", time=f"{r.wall_s:.3f}")
        if r.status == "failed":
            el = ET.SubElement(tc, "failure", message=r.reason or "",
                               type="BoundBreached" if r.breaches else "NoBounds")
            el.text = "\n".join(r.breaches) or (r.reason or "")
        elif r.status == "error":
            el = ET.SubElement(tc, "error", message=r.reason or "", type="FlightFailed")
            el.text = r.reason or ""
        out = ET.SubElement(tc, "system-out")
        out.text = json.dumps({"metrics": r.metrics, "log_dir": r.facts.get("log_dir"),
                               "steps_expected": r.facts.get("steps_expected"),
                               "items_reached": len(r.facts.get("items_reached", []))})
    ET.indent(root)
    file.parent.mkdir(parents=True, exist_ok=True)
    ET.ElementTree(root).write(file, encoding="utf-8", xml_declaration=True)
