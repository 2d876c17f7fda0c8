"""The HIL microservice: HIL_STATE_QUATERNION in, one HIL_ACTUATOR_CONTROLS out per state.

The answer echoes the state's ``time_usec``; ``mode`` carries MAV_MODE_FLAG_SAFETY_ARMED while
the actuators are live (armed and the mission running: the launcher releases on it) and
``flags`` bit 0 (LOCKSTEP) in lockstep. A state repeated by the plant after a timeout is answered
again from a cache (the controller is not stepped twice); a state older than the last one
answered is ignored. Both are counted. In lockstep, while a mission uploaded in flight is checked
(``MissionService.holds_plant``), states are not answered: the plant waits (resending), flight time
stands still, and the newest state is answered from ``tick`` once the check is done. The answer
goes out first; the navigator's ``finish_step`` (the flight log, the mission progress) follows it.
In real time, when the loop finds several states queued (it fell behind the plant's clock: a loaded
machine), only the newest is flown and answered (``newest``; the others counted as ``superseded``),
so the answers are current again at once instead of late for as long as the queue lasts. Both
ends pack and read the link's frames with ``mavlink_bridge.frames`` (pymavlink's bytes and
messages, without its per-message objects; pymavlink's parser for anything else).

Heading: the wire carries psi modulo a turn. The decoder unwraps it along the state stream
itself: the first state (and the first after a plant restart) on the principal branch, each
later one on the branch nearest the previous psi. At the release the navigator may shift that
branch by whole turns, once (``rebranch``), to within half a turn of the reference's psi_d(0), so
the controller's psi is consistent with its reference (``mavlink_bridge.navigator``).

The decoded state -- ``xi`` (paper frame), its ``usec`` and the wire ``attitude`` quaternion -- is
the one the telemetry service reports; nothing else reads the raw message.

What is taken (docs/hardening.md, "The HIL link"):

* One peer: the link locks onto the first address that sends a state or HEARTBEAT with the plant's
  ids (1, 25); other addresses are dropped by the link, other ids here (``foreign_ids``).
* Range checks before use: ``wire.hil_state_problem`` (time, attitude, rates, lat/lon) and
  ``wire.state_problem`` (position within 100 km of home and -1..100 km of altitude), so every
  telemetry field re-packed from the state fits its type. A state that fails is answered with the
  held input (its time stamp echoed) and neither becomes the state nor moves the link's clock.
* A time window: a state more than ``TIME_WINDOW_USEC`` ahead of the last one is not taken, unless
  ``RESYNC_RUN`` such states in a row agree (a real-time plant after a long stall).
* A plant restart: a new address after the locked one was silent for the link's release time, or
  the locked peer's clock back at 0 on a state whose fields pass the checks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from tailsitter_sitl.mavlink_bridge import wire
from tailsitter_sitl.mavlink_bridge.frames import HIL_CONTROLS
from tailsitter_sitl.vehicle.frames import unwrap_angle

if TYPE_CHECKING:
    from tailsitter_sitl.mavlink_bridge.node import Autopilot

HIL_FLAG_LOCKSTEP = mavlink.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
MODE_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
MODE_CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
MODE_AUTO = mavlink.MAV_MODE_FLAG_AUTO_ENABLED
HIL_TIMEOUT = 1.0  # s without a state: the plant link is down
STEP_RUNS = 8  # consecutive equal time_usec steps that measure the plant's step
AUTOPILOT_SYSID, AUTOPILOT_COMPID = 1, 1  # the controller, whose answers the plant takes
PLANT_SYSID = 1
PLANT_COMPID = mavlink.MAV_COMP_ID_USER1  # 25: the simulator, not the autopilot (component 1)
TIME_WINDOW_USEC = 10_000_000  # a state more than 10 s of simulated time ahead of the last is not taken
RESYNC_RUN = 25  # ... unless this many consecutive such states agree (a real-time plant after a stall)


def is_plant(msg: object) -> bool:
    """Whether ``msg`` comes from the plant's system and component (the HIL link's accept test)."""
    return (msg.get_srcSystem() == PLANT_SYSID and msg.get_srcComponent() == PLANT_COMPID  # type: ignore[attr-defined]
            and msg.get_type() in ("HIL_STATE_QUATERNION", "HEARTBEAT"))  # type: ignore[attr-defined]


@dataclass
class HilStats:
    states: int = 0
    answered: int = 0
    duplicates: int = 0  # repeated states answered again from the cache
    stale: int = 0  # states older than the last one answered, ignored
    controller_errors: int = 0
    plant_restarts: int = 0
    bad_states: int = 0  # states with non-finite fields: answered with the held input
    held: int = 0  # lockstep: states (and resends) held while an upload in flight was checked
    out_of_window: int = 0  # states whose time_usec jumped beyond TIME_WINDOW_USEC (not taken)
    resyncs: int = 0  # clock re-synchronisations after RESYNC_RUN consistent jumped states
    foreign_ids: int = 0  # messages on the HIL link from another system/component, ignored
    superseded: int = 0  # real time: states queued behind a newer one when read, not flown

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class HilService:
    def __init__(self, ap: Autopilot) -> None:
        self.ap = ap
        self.stats = HilStats()
        self.last_usec: int | None = None
        self.last_answer: bytes | None = None
        self.xi: np.ndarray | None = None  # the last good state, decoded
        self.usec: int | None = None  # its time_usec
        self.attitude: tuple[float, float, float, float] | None = None  # its wire quaternion (w, x, y, z)
        self.last_wall = float("-inf")  # wall time of the last state (link health)
        self._psi = 0.0  # the branch hint: the last good psi (0: the principal branch)
        self._held: object | None = None  # the newest state not answered while the plant is held
        self.step_usec: float | None = None  # the plant's step (µs), measured from time_usec (_measure)
        self._step_run = 0  # consecutive good states whose time_usec steps agree
        self._step_seen: int | None = None  # the last step seen
        self._step_prev: int | None = None  # time_usec of the last good state
        self._step_start = 0  # time_usec at the start of the current run
        self.plant_released: bool | None = None  # the plant's HEARTBEAT says it is off its launcher
        self._relocks = 0  # the HIL link's relock count last seen (a new plant address)
        self._alive = False  # the link was alive at the last tick (for the lost/restored texts)
        self._jump: tuple[int, int] | None = None  # (run, last usec) of consecutive jumped states
        self._bad_run = 0  # consecutive states not taken (a warning at the first of each run)

    def tick(self, now: float) -> None:
        """Answer the state held during a check once the check is done (lockstep); say when the
        plant link is lost and when it is back."""
        if self._held is not None and not self.ap.mission.holds_plant():
            msg, self._held = self._held, None
            self.stats.states -= 1  # counted when it arrived
            self.handle(msg, now)
        alive = self.link_alive(now)
        if alive != self._alive:
            self._alive = alive
            if alive:
                self.ap.statustext(mavlink.MAV_SEVERITY_INFO, "HIL link: plant states arriving")
            elif self.stats.states:
                self.ap.statustext(mavlink.MAV_SEVERITY_CRITICAL,
                                   f"HIL link lost: no plant state for {HIL_TIMEOUT:g} s")

    def newest(self, msgs: list) -> list:
        """Real time: of the states read at once (the loop fell behind the plant's clock), only the
        last one; the others are counted (``superseded``), never answered: answering each in turn
        would keep the answers late for as long as the queue lasts. Other messages are kept."""
        states = [m for m in msgs if m.get_type() == "HIL_STATE_QUATERNION" and is_plant(m)]
        if len(states) < 2:
            return msgs
        last = states[-1]
        self.stats.superseded += len(states) - 1
        return [m for m in msgs if m is last or not (m.get_type() == "HIL_STATE_QUATERNION" and is_plant(m))]

    def heartbeat(self, msg: object) -> None:
        """The plant's HEARTBEAT: whether it is released (MAV_MODE_FLAG_SAFETY_ARMED)."""
        if not is_plant(msg):
            self.stats.foreign_ids += 1
            return
        self.plant_released = bool(msg.base_mode & MODE_ARMED)  # type: ignore[attr-defined]

    def handle(self, msg: object, now: float) -> None:
        ap, nav = self.ap, self.ap.navigator
        if not is_plant(msg):
            self.stats.foreign_ids += 1
            return
        usec = msg.time_usec  # type: ignore[attr-defined]
        self.stats.states += 1
        self.last_wall = now
        if ap.mission.holds_plant():  # lockstep, an upload in flight being checked: answered after it
            self._held = msg
            self.stats.held += 1
            return
        relocks = ap.hil_link.relocks
        if relocks != self._relocks:  # a new plant address after the old one went silent
            self._relocks = relocks
            self._restart()
        elif usec == 0 and self.last_usec and wire.hil_state_problem(msg) is None:  # its clock back at 0
            self._restart()
        if self.last_usec is not None and usec <= self.last_usec:
            if usec == self.last_usec and self.last_answer is not None:
                self.stats.duplicates += 1
                ap.hil_link.send_bytes(self.last_answer)
            else:
                self.stats.stale += 1
            return
        problem = self._problem(msg, usec)
        if problem is None:
            try:
                xi = wire.hil_to_state(msg, ap.home, self._psi)
                problem = wire.state_problem(xi)
            except ValueError as exc:  # e.g. a zero or NaN quaternion
                problem = f"is not valid ({exc})"
        if problem is not None:  # a bad state: answer with the held input; the clock does not move
            u = self._bad_state(problem)
        else:
            self._psi, self._bad_run = float(xi[3]), 0
            self._measure(usec)
            self.xi, self.usec, self.last_usec = xi, usec, usec
            q = msg.attitude_quaternion  # type: ignore[attr-defined]
            self.attitude = (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
            u = nav.compute(usec, xi)
        mode = MODE_CUSTOM | (MODE_AUTO if nav.in_mission else 0) | (MODE_ARMED if u is not None else 0)
        controls = wire.input_to_controls(u if u is not None else np.zeros(4), ap.controller_airframe)
        flags = 0 if ap.realtime else HIL_FLAG_LOCKSTEP
        answer = HIL_CONTROLS.pack(ap.hil_link.mav, usec, controls, mode, flags)  # pymavlink's bytes
        if problem is None:
            self.last_answer = answer
        ap.hil_link.send_bytes(answer)
        self.stats.answered += 1
        if problem is None:
            nav.finish_step()  # the answer left first: logging and progress are off the critical path

    def _restart(self) -> None:
        self.stats.plant_restarts += 1
        self.last_usec, self.last_answer, self._psi, self._jump = None, None, 0.0, None
        self.step_usec, self._step_run, self._step_prev = None, 0, None
        self.plant_released = None
        self.ap.navigator.plant_restarted()

    def _problem(self, msg: object, usec: int) -> str | None:
        """Why the state's fields or its time stamp are not taken (None: they are)."""
        problem = wire.hil_state_problem(msg)
        if problem is not None or self.last_usec is None or usec - self.last_usec <= TIME_WINDOW_USEC:
            self._jump = None
            return problem
        run, last = self._jump or (0, -1)
        run = run + 1 if usec > last else 1
        self._jump = (run, usec)
        if run < RESYNC_RUN:
            self.stats.out_of_window += 1
            return (f"time_usec {usec} is {(usec - self.last_usec) * 1e-6:.1f} s ahead of the last state "
                    f"(window {TIME_WINDOW_USEC * 1e-6:g} s)")
        self.stats.resyncs += 1
        self.ap.statustext(mavlink.MAV_SEVERITY_WARNING, f"HIL clock re-synchronised after a jump of "
                           f"{(usec - self.last_usec) * 1e-6:.1f} s ({RESYNC_RUN} consistent states)")
        self._jump, self._step_prev = None, None
        return None

    def _bad_state(self, problem: str) -> np.ndarray | None:
        """Count a state not taken (say so once per run of bad states); the held input."""
        self.stats.bad_states += 1
        if self._bad_run == 0:
            self.ap.statustext(mavlink.MAV_SEVERITY_WARNING, f"HIL state {problem}: input held")
        self._bad_run += 1
        nav = self.ap.navigator
        return nav.flight.u if nav.live and nav.flight is not None else None

    def _measure(self, usec: int) -> None:
        """The plant's step (µs, a float): the mean time_usec difference over a run of at least
        STEP_RUNS consecutive states whose differences agree to 1 µs (a rounded clock such as
        3333/3334 µs counts as one step; a resend, a dropped state or a restart starts a new run)."""
        prev = self._step_prev
        self._step_prev = usec
        if prev is None:
            return
        step = usec - prev
        if self._step_seen is not None and abs(step - self._step_seen) <= 1:
            self._step_run += 1
        else:
            self._step_run, self._step_start = 1, prev
        self._step_seen = step
        if self._step_run >= STEP_RUNS:
            self.step_usec = (usec - self._step_start) / self._step_run

    def rebranch(self, target_psi: float) -> float:
        """Shift the heading branch by whole turns so that psi is within half a turn of
        ``target_psi`` (the state ``xi`` and the following decodes with it); the new psi."""
        if self.xi is None:
            return target_psi
        psi = unwrap_angle(float(self.xi[3]), target_psi)
        if psi != self.xi[3]:
            self.xi = self.xi.copy()
            self.xi[3] = psi
            self._psi = psi
        return psi

    def link_alive(self, now: float, timeout: float = HIL_TIMEOUT) -> bool:
        """Whether a state arrived within ``timeout`` s of wall time (else the plant link is down)."""
        return now - self.last_wall < timeout
