"""The plant process (``tailsitter sitl``): the RK4 plant behind a MAVLink HIL link.

Each control period the plant sends HIL_STATE_QUATERNION stamped with simulated time and waits for
the HIL_ACTUATOR_CONTROLS that echoes that ``time_usec`` (docs/conventions.md, "MAVLink" and
"The HIL link"). The vehicle starts held on a launcher at its launch state (the model has no
propeller wash, so it cannot take off) and is released by the first armed actuator output.

The launch state is the spawn state it is given (a pose and a velocity in the paper's frame, as a
PX4 simulator is given a spawn pose; ``tailsitter launch`` and ``regress`` pass the start of the
mission's reference, Xi[sigma_d(0)]), plus the eq (28) initial bias of ``seed`` (none with
``seed=None``). The plant knows no reference, mission or controller.

* Lockstep (default): the plant steps only when the answer for the current step has arrived. A
  lost message is resent after ``resend_timeout`` s of wall time; an answer for an older step
  (late, or the duplicate of a resend) is ignored; each is counted. While held on the launcher
  the loop is paced by the wall clock (nothing is simulated, so there is no point spinning).
* Real time (``speed`` given): one step every ``1 / (control_rate * speed)`` s of wall time;
  a step whose answer has not arrived holds the last input and counts as late.
* One peer (docs/hardening.md): the link reads only datagrams from the controller's address, and
  only answers from its system and component (1, 1) are taken.
* Its controller gone: after ``CONTROLLER_TIMEOUT`` s of wall time without an answer the plant
  says so on stderr, once. In lockstep it keeps waiting (and resending): simulated time stands
  still. In real time, once released, it then holds the fail-safe input (both motors off, elevons
  neutral), as an ESC stops its motor when its signal is lost, until answers come again.
* Its HEARTBEAT (1 Hz, and at once on the first answer after a silence and at the release) says
  whether it is released: MAV_MODE_FLAG_SAFETY_ARMED and MAV_STATE_ACTIVE once off the launcher,
  MAV_STATE_STANDBY on it. A controller started after the release reads it and refuses to arm.

The log (``.npz``): per released control step k, t = k / control_rate, the true state xi (before
the step), the input u applied (as received, before noise and limits), the HIL round trip (s; NaN:
no answer by the next tick, the input held) and, in real time, how late the state left after its
tick (``late``, s; NaN in lockstep): a plant that got no CPU sends late, its controller not to blame.
It is spooled to disk as the plant flies (``tailsitter.steplog``): the process's memory does not
grow with the flight's length.
"""

from __future__ import annotations

import json
import logging
import math
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from tailsitter_sitl.mavlink_bridge import wire
from tailsitter_sitl.mavlink_bridge.frames import HIL_STATE, HIL_TYPES, FrameReader
from tailsitter_sitl.mavlink_bridge.hil import AUTOPILOT_COMPID, AUTOPILOT_SYSID, PLANT_COMPID, PLANT_SYSID
from tailsitter_sitl.mavlink_bridge.link import Link
from tailsitter_sitl.sitl.ground import Ground, on_ground
from tailsitter_sitl.sitl.plant import Plant
from tailsitter_sitl.steplog import StepLog
from tailsitter_sitl.vehicle.airframe import Airframe
from tailsitter_sitl.vehicle.conventions import DEFAULT_CONTROL_RATE, DEFAULT_PHYSICS_RATE, period_usec
from tailsitter_sitl.vehicle.dynamics import GimbalLockError, NonFiniteError
from tailsitter_sitl.vehicle.geodesy import Home
from tailsitter_sitl.vehicle.kernels import all_finite
from tailsitter_sitl.vehicle.noise import NO_NOISE, PAPER_EQ28, streams

DEFAULT_PLANT_URL = "udpout:127.0.0.1:4560"
logger = logging.getLogger("tailsitter sitl")
SAFETY_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
HEARTBEAT_PERIOD = 1.0  # s of wall time
CONTROLLER_TIMEOUT = 0.5  # s of wall time without an answer: the controller is gone (module docstring)
FAILSAFE_INPUT = np.zeros(4)  # T1 = T2 = 0, delta1 = delta2 = 0
# MAV_TYPE 19 is MAV_TYPE_VTOL_DUOROTOR in this pymavlink (VTOL_TAILSITTER_DUOROTOR in newer ones).


def launch_state(spawn, seed: int | None) -> np.ndarray:
    """The state on the launcher: ``spawn`` (12 values) plus the eq (28) initial bias of ``seed``."""
    xi = np.array(spawn, dtype=float)
    if xi.shape != (12,):
        raise ValueError(f"the spawn state needs 12 values, got shape {xi.shape}")
    if seed is None:
        return xi
    rng_state, _ = streams(seed)
    return PAPER_EQ28.sample_initial_state(xi, rng_state)


def _nan_stat(fn, a: np.ndarray, *args: float) -> float:
    """``fn(a, *args)`` in µs ignoring NaNs; NaN (no warning) when all are NaN."""
    finite = a[np.isfinite(a)]
    return float(fn(finite, *args) * 1e6) if len(finite) else float("nan")


@dataclass
class PlantStats:
    steps: int = 0  # released control steps flown
    held_steps: int = 0  # steps answered while on the launcher
    resent: int = 0  # state messages resent after a timeout (lockstep)
    late: int = 0  # answers that arrived for an older step (lockstep: ignored)
    missed: int = 0  # real time: steps whose answer was not there by the next tick
    missed_in_flight: int = 0  # ... of them that flew a logged step (from the release on, itself included)
    duplicates: int = 0  # second answers for the current step, ignored
    bad_packets: int = 0
    bad_inputs: int = 0  # answers with non-finite controls (the last input was held)
    release_usec: int | None = None
    flight_wall_s: float = 0.0
    diverged: str | None = None

    def summary(self, control_rate: float, rtt: np.ndarray | None = None) -> dict:
        """The counts, rates and the round-trip median / p99 of ``rtt`` (s per step; NaN = none)."""
        has_rtt = rtt is not None and len(rtt) > 0
        return {
            "steps": self.steps,
            "held_steps": self.held_steps,
            "resent": self.resent,
            "late": self.late,
            "missed": self.missed,
            "missed_in_flight": self.missed_in_flight,
            "duplicates": self.duplicates,
            "bad_packets": self.bad_packets,
            "bad_inputs": self.bad_inputs,
            "release_usec": self.release_usec,
            "flight_wall_s": self.flight_wall_s,
            "steps_per_s": self.steps / self.flight_wall_s if self.flight_wall_s > 0 else None,
            "realtime_factor": (self.steps / control_rate) / self.flight_wall_s
            if self.flight_wall_s > 0 else None,
            "rtt_median_us": _nan_stat(np.nanmedian, rtt) if rtt is not None and has_rtt else None,
            "rtt_p99_us": _nan_stat(np.nanpercentile, rtt, 99) if rtt is not None and has_rtt else None,
            "diverged": self.diverged,
        }


class PlantProcess:
    """The plant and its end of the HIL link."""

    def __init__(
        self,
        airframe: Airframe,
        spawn: np.ndarray,
        url: str = DEFAULT_PLANT_URL,
        control_rate: float = DEFAULT_CONTROL_RATE,
        physics_rate: float = DEFAULT_PHYSICS_RATE,
        seed: int | None = 0,
        home: Home | None = None,
        speed: float | None = None,
        resend_timeout: float = 0.05,
        max_steps: int | None = None,
        spool_dir: Path | None = None,
        source_port: int = 0,
    ) -> None:
        self.airframe = airframe
        self.home = home or Home()
        self.control_rate = control_rate
        self.dt = 1.0 / control_rate
        self.period_us = period_usec(control_rate)
        self.speed = speed
        self.resend_timeout = resend_timeout
        self.max_steps = max_steps
        if seed is None:
            uncertainty, rng = NO_NOISE, None
        else:
            uncertainty, rng = PAPER_EQ28, streams(seed)[1]
        # the propwash model spawned at rest on its tail stands on the ground (docs/vtol.md): a
        # ground plane, no launcher bias; spawned in flight (the appendix-A paths) it is launched
        ground = Ground() if airframe.model == "propwash" and on_ground(spawn, Ground()) else None
        start = launch_state(spawn, None if ground is not None else seed)
        self.plant = Plant(airframe, start, physics_rate, uncertainty, rng, ground=ground)
        self._ground_events = 0  # ground events already logged
        self.plant.substeps(self.dt)  # validate the rates now
        self.launch_state = self.plant.xi.copy()
        self.link = Link(url, PLANT_SYSID, PLANT_COMPID, frames=FrameReader(HIL_TYPES),
                         source_port=source_port)
        self.stats = PlantStats()
        self.stop_requested = False  # set by SIGTERM / SIGINT (run_plant): the loops end between steps
        self.released = False
        self.u_last = np.zeros(4)
        self._applied_usec = -1  # time_usec of the newest answer applied
        self._late = None
        self._unlogged: tuple | None = None  # the last step's log row, written after the next send
        self._late_s = math.nan  # real time: s the current state left after its tick (the log's ``late``)
        self.k = 0  # simulated step index: time_usec = k * period_us
        self.log = StepLog(spool_dir)  # per released step, on disk (module docstring)
        self._next_hb = 0.0
        self._answer_wall = time.perf_counter()  # wall time of the last answer taken
        self._silent = True  # no answer yet, or none for CONTROLLER_TIMEOUT (said once)
        self._ever_answered = False

    # -- messages -------------------------------------------------------------------------
    def _specific_force(self) -> np.ndarray | tuple[float, float, float]:
        if not self.released or self.plant.landed:  # held by the launcher or the ground
            return wire.launcher_specific_force(self.plant.xi, self.airframe.g)
        return self.plant.specific_force()

    def _state_packet(self) -> bytes:
        fields = wire.hil_fields(self.plant.xi, self.k * self.period_us, self.home, self._specific_force())
        return HIL_STATE.pack(self.link.mav, *fields)  # pymavlink's bytes (mavlink_bridge/frames.py)

    def _heartbeat(self, now: float, force: bool = False) -> None:
        if now >= self._next_hb or force:
            self._next_hb = now + HEARTBEAT_PERIOD
            released = self.released
            status = mavlink.MAV_STATE_ACTIVE if released else mavlink.MAV_STATE_STANDBY
            self.link.send(self.link.mav.heartbeat_encode(
                mavlink.MAV_TYPE_VTOL_DUOROTOR, mavlink.MAV_AUTOPILOT_INVALID,
                SAFETY_ARMED if released else 0,
                0, status))
        if not self._silent and now - self._answer_wall > CONTROLLER_TIMEOUT:
            self._silent = True
            what = ("waiting for it, resending (lockstep: simulated time stands still)" if self.speed is None
                    else "holding the fail-safe input (motors off, elevons neutral)" if self.released
                    else "holding on the launcher")
            logger.warning(f"no answer from the controller for {CONTROLLER_TIMEOUT:g} s: {what}")

    def _answered(self, now: float) -> None:
        """An answer was taken: the controller is there (say so after a silence)."""
        self._answer_wall = now
        if self._silent:
            self._silent = False
            self._heartbeat(now, force=True)  # tells a (new) controller at once whether we are released
            if self._ever_answered:  # (said after the heartbeat left: a reader of the line may act on it)
                logger.info("the controller answers again")
            self._ever_answered = True

    def _take(self, answers: list, want_usec: int) -> object | None:
        """The answer for ``want_usec`` among ``answers``; counts late and duplicate ones.

        The newest late answer (for an older step, but newer than any applied) is kept in
        ``self._late``: real time uses it as the freshest input when the current one is late.
        """
        hit = None
        for m in answers:
            if (m.get_type() != "HIL_ACTUATOR_CONTROLS" or m.get_srcSystem() != AUTOPILOT_SYSID
                    or m.get_srcComponent() != AUTOPILOT_COMPID):
                continue
            if m.time_usec == want_usec and hit is None:
                hit = m
            elif m.time_usec == want_usec:
                self.stats.duplicates += 1
            else:
                self.stats.late += 1
                newer = self._late is None or m.time_usec > self._late.time_usec
                if m.time_usec > self._applied_usec and newer:
                    self._late = m
        return hit

    def _apply(self, m: object, rtt: float) -> None:
        """Use the answer ``m`` for the current step: release, or step, or stay held."""
        u = wire.controls_to_input(m.controls, self.airframe)  # type: ignore[attr-defined]
        if not all_finite(u):  # a bad answer: hold the last input, say so once
            self.stats.bad_inputs += 1
            if self.stats.bad_inputs == 1:
                logger.warning(f"non-finite HIL_ACTUATOR_CONTROLS for time_usec "
                            f"{int(m.time_usec)} ({u.tolist()}): holding the last input")  # type: ignore[attr-defined]
            u = self.u_last
        armed = bool(m.mode & SAFETY_ARMED)  # type: ignore[attr-defined]
        answered = int(m.time_usec)  # type: ignore[attr-defined]
        self._applied_usec = max(self._applied_usec, answered)
        self._late = None
        if not self.released and armed:
            # t = 0 of the reference is the state this answer was computed for: the same
            # launcher state as now (in lockstep, this very step).
            self.released = True
            self.stats.release_usec = answered
            self._flight_start = time.perf_counter()
            logger.info(f"released from the launcher at time_usec {answered}")
            self._heartbeat(self._flight_start, force=True)
        if self.released:
            if not armed:
                u = np.zeros(4)
            release = self.stats.release_usec
            assert release is not None  # set at the release, just above
            k_ref = (self.k * self.period_us - release) // self.period_us
            self._unlogged = (k_ref * self.dt, self.plant.xi, u, rtt, self._late_s)  # logged after next send
            try:
                self.plant.step(u, self.dt)  # (a new state array: the one above stays as it was)
            except (NonFiniteError, GimbalLockError) as exc:
                self.stats.diverged = f"t = {k_ref * self.dt:.3f} s: {exc}"
                self._log_step()
                raise
            self.stats.steps += 1
            self.stats.flight_wall_s = time.perf_counter() - self._flight_start
        else:
            self.stats.held_steps += 1
        self.u_last = u
        self.k += 1

    def _log_step(self) -> None:
        """The last step's row and ground events on the log: after the next state was sent, so that
        they are off the critical path (the controller computes meanwhile)."""
        if self._unlogged is not None:
            self.log.append(*self._unlogged)
            self._unlogged = None
            self._log_ground()

    # -- loops ----------------------------------------------------------------------------
    def run(self) -> None:
        try:
            if self.speed is None:
                self._run_lockstep()
            else:
                self._run_realtime()
        finally:
            self._log_step()  # the last step's (no state is sent after it)

    def _done(self) -> bool:
        return self.stop_requested or (self.max_steps is not None and self.stats.steps >= self.max_steps)

    def _run_lockstep(self) -> None:
        import select

        sock = self.link.sock
        wall0 = time.perf_counter()
        while not self._done():
            want = self.k * self.period_us
            pkt = self._state_packet()
            t_send = time.perf_counter()
            self.link.send_bytes(pkt)
            self._log_step()
            deadline = t_send + self.resend_timeout
            hit = None
            while hit is None:
                if self.stop_requested:
                    return
                now = time.perf_counter()
                self._heartbeat(now)
                if now >= deadline:
                    self.link.send_bytes(pkt)
                    self.stats.resent += 1
                    deadline = now + self.resend_timeout
                r, _, _ = select.select([sock], [], [], max(0.0, deadline - now))
                if r:  # one datagram per select (another queued one makes the next select return at once)
                    hit = self._take(self.link.recv(1), want)
            self.stats.bad_packets = self.link.bad_packets
            now = time.perf_counter()
            self._answered(now)
            self._apply(hit, now - t_send)
            if not self.released:  # on the launcher: pace by the wall clock
                lag = wall0 + self.k * self.dt - time.perf_counter()
                if lag > 0:
                    time.sleep(lag)
            else:
                wall0 = time.perf_counter() - self.k * self.dt

    def _run_realtime(self) -> None:
        import select

        sock = self.link.sock
        period = self.dt / float(self.speed)  # type: ignore[arg-type]
        next_tick = time.perf_counter()
        while not self._done():
            if time.perf_counter() > next_tick + 1.0:  # fell far behind (e.g. suspended): resync
                next_tick = time.perf_counter()
            want = self.k * self.period_us
            t_send = time.perf_counter()
            self.link.send_bytes(self._state_packet())
            self._late_s = t_send - next_tick  # (this tick's time: a plant that got no CPU sends late)
            self._log_step()
            next_tick += period
            hit = None
            while True:
                now = time.perf_counter()
                self._heartbeat(now)
                if now >= next_tick:
                    break
                r, _, _ = select.select([sock], [], [], next_tick - now)
                if r:
                    got = self._take(self.link.recv(), want)
                    if got is not None and hit is None:
                        hit = got
                        rtt = time.perf_counter() - t_send
                        self._answered(t_send + rtt)
            self.stats.bad_packets = self.link.bad_packets
            if hit is not None:
                self._apply(hit, rtt)
                continue
            self.stats.missed += 1
            if self._late is not None:  # the freshest input, computed for an earlier state
                self._answered(time.perf_counter())
                self._apply(self._late, float("nan"))  # (may be the release: a flight step)
            elif not self.released:
                self.stats.held_steps += 1
                self.k += 1
            else:  # nothing new: hold the last input
                self._apply_held()
            self.stats.missed_in_flight += int(self.released)  # this tick flew a step (rtt NaN)

    def _apply_held(self) -> None:
        gone = self._silent  # the controller silent for CONTROLLER_TIMEOUT: the fail-safe input
        u = FAILSAFE_INPUT if gone else self.u_last

        class _Held:
            controls = wire.input_to_controls(u, self.airframe)
            mode = SAFETY_ARMED
            time_usec = self._applied_usec

        self._apply(_Held(), float("nan"))

    # -- output ---------------------------------------------------------------------------
    def _log_ground(self) -> None:
        """The plant's new ground events (touch-down, lift-off, hard, tip-over) on its log."""
        events = self.plant.ground_events
        for ev in events[self._ground_events:]:
            level = logging.WARNING if ev.kind in ("hard", "tip-over") else logging.INFO
            logger.log(level, f"ground: {ev.describe()}")
        self._ground_events = len(events)

    def summary(self) -> dict:
        out = self.stats.summary(self.control_rate, self.log.column("rtt"))
        if self.plant.ground is not None:  # docs/vtol.md
            out["ground"] = {"landed": self.plant.landed, "min_tail_height": self.plant.min_tail_height,
                             "events": [vars(ev) for ev in self.plant.ground_events]}
        return out

    def write_log(self, path: Path) -> None:
        """The ``.npz`` log: t, xi, u, rtt, launch_state, summary (JSON), as ``np.savez`` wrote it."""
        self.log.write_npz(path, launch_state=self.launch_state, summary=json.dumps(self.summary()))


def run_plant(proc: PlantProcess, log: Path | None, stats_json: bool = False) -> int:
    """Run until SIGINT/SIGTERM (or ``max_steps``); write the log; 0 on a clean stop."""

    def request_stop(signum: int, frame: object) -> None:
        proc.stop_requested = True  # only a flag: the loop ends between two steps, never inside one

    signal.signal(signal.SIGTERM, request_stop)
    signal.signal(signal.SIGINT, request_stop)
    code = 0
    mode = "lockstep" if proc.speed is None else f"real time x{proc.speed:g}"
    logger.info(f"on the launcher, sending states to {proc.link.url} ({mode}, {proc.control_rate:g} Hz)")
    try:
        proc.run()
    except KeyboardInterrupt:
        pass
    except (NonFiniteError, GimbalLockError) as exc:
        logger.error(f"flight diverged: {exc}")
        code = 1
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        if log is not None:
            proc.write_log(log)
        if stats_json:
            print(json.dumps(proc.summary()), flush=True)
        proc.link.close()
        proc.log.close()
    return code
