"""Fixed-step RK4 plant: inputs held between control updates, actuator limits, eq (28) input noise."""

from __future__ import annotations

import math

import numpy as np

from tailsitter_sitl.sitl import ground as contact
from tailsitter_sitl.sitl.kernels import rk4_hold
from tailsitter_sitl.sitl.kernels import specific_force as specific_force_jit
from tailsitter_sitl.vehicle import kernels
from tailsitter_sitl.vehicle.airframe import Airframe
from tailsitter_sitl.vehicle.conventions import DEFAULT_PHYSICS_RATE, INPUT_NAMES, STATE_NAMES
from tailsitter_sitl.vehicle.dynamics import NonFiniteError, check_finite, gimbal_lock_error, xi_dot_checked
from tailsitter_sitl.vehicle.noise import NO_NOISE, Uncertainty


class Plant:
    """The simulated tailsitter. ``step(u, dt)`` holds ``u`` for ``dt`` seconds of RK4 physics.

    The applied input is ``clip(u + d_upsilon)`` with d_upsilon drawn once per call from the
    uncertainty model (eq (28)) and the clip from the airframe's limits; clipped calls are counted
    per channel in ``saturated``. Bad input (NaN, infinity, wrong shape) raises before anything
    changes; a step whose result is not finite raises and leaves the last good state in place.

    With a ``ground`` (``sitl.ground.Ground``; the propwash model, docs/vtol.md) the plant has a
    ground plane: it starts ``landed`` when the spawn's tail is on it, touch-downs and lift-offs
    are found per physics step and recorded in ``ground_events``. Without one (the paper's model)
    nothing of this runs.
    """

    def __init__(
        self,
        airframe: Airframe,
        xi0: np.ndarray,
        physics_rate: float = DEFAULT_PHYSICS_RATE,
        uncertainty: Uncertainty = NO_NOISE,
        rng: np.random.Generator | None = None,
        t0: float = 0.0,
        ground: contact.Ground | None = None,
    ) -> None:
        if not (physics_rate > 0 and np.isfinite(physics_rate)):
            raise ValueError(f"physics rate must be a positive number of Hz, got {physics_rate}")
        xi0 = np.array(xi0, dtype=float)
        check_finite(xi0, STATE_NAMES, "initial state")
        self.airframe = airframe
        self.dt = 1.0 / physics_rate
        self.xi = xi0
        self.t0 = float(t0)
        self.t = self.t0
        self.uncertainty = uncertainty
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self._lo = np.array(airframe.input_min)
        self._hi = np.array(airframe.input_max)
        self._params = kernels.airframe_params(airframe)
        self._rate = np.empty(12)  # specific_force's state derivative
        self._substeps = (math.nan, 0)  # (dt, physics steps) of the last control period checked
        self.saturated = np.zeros(4, dtype=np.int64)  # control intervals clipped, per channel
        self.steps = 0  # physics steps taken
        self.u_applied = np.zeros(4)
        self.ground = ground
        self.landed = False
        self.ground_events: list[contact.GroundEvent] = []
        self.min_tail_height = math.inf  # m, lowest tail height above the plane after a physics step
        if ground is not None:
            h = contact.tail_height(self.xi, ground)
            if h < -contact.SPAWN_TOLERANCE:
                raise ValueError(f"the initial state's tail is {-h:.3f} m below the ground")
            if h <= contact.SPAWN_TOLERANCE:
                self.xi = contact.settle(self.xi, ground)
                self.landed = True
            self.min_tail_height = contact.tail_height(self.xi, ground)

    def substeps(self, dt: float) -> int:
        if dt == self._substeps[0]:  # (the control period: every step)
            return self._substeps[1]
        n = round(dt / self.dt)
        if n < 1 or abs(n * self.dt - dt) > 1e-9 * max(1.0, dt):
            raise ValueError(f"control period {dt} s is not a multiple of the physics step {self.dt} s")
        self._substeps = (dt, n)
        return n

    def step(self, u: np.ndarray, dt: float) -> np.ndarray:
        """Hold ``u`` = (T1, T2, delta1, delta2) for ``dt`` seconds; return the new state."""
        u = np.ascontiguousarray(u, dtype=float)
        check_finite(u, INPUT_NAMES, "input")
        n = self.substeps(dt)
        du = self.uncertainty.sample_input(self.rng)
        xi, clipped = np.empty(12), np.empty(4)
        if self.ground is not None and (self.landed or self._near_ground(n)):
            status, phi = self._contact_hold(u, du, n, xi, clipped)
        else:
            status, phi = rk4_hold(self.xi, u, du, self._lo, self._hi, self.saturated, n, self.dt,
                                   self._params, xi, clipped)
        if status == kernels.GIMBAL_LOCK:
            raise gimbal_lock_error(phi)
        if status != kernels.OK:
            raise NonFiniteError(
                f"plant state became non-finite at t = {self.t + dt:.6f} s; kept the state of "
                f"t = {self.t:.6f} s"
            )
        self.xi = xi
        self.steps += n
        self.t = self.t0 + self.steps * self.dt
        self.u_applied = clipped
        if self.ground is not None:
            self.min_tail_height = min(self.min_tail_height, contact.tail_height(xi, self.ground))
        return xi

    def specific_force(self) -> tuple[float, float, float]:
        """The accelerometer's reading f / m (body FLU, m/s^2) at the state with the applied input:
        the acceleration of eq (4)'s state derivative plus g up, R^T (v' + g e_z) (compiled:
        ``sitl.kernels.specific_force``)."""
        status, fx, fy, fz = specific_force_jit(self.xi, self.u_applied, self._params, self.airframe.g,
                                                self._rate)
        if status in (kernels.GIMBAL_LOCK, kernels.DOMAIN):  # raised as the dynamics raises them
            xi_dot_checked(self.xi, self.u_applied, self._params, self._rate)
        return fx, fy, fz

    # -- ground contact (sitl/ground.py) ------------------------------------------------------------
    def _near_ground(self, n: int) -> bool:
        """Whether the tail may reach the plane within ``n`` physics steps (then they run one by one)."""
        assert self.ground is not None
        reach = (float(np.linalg.norm(self.xi[6:9])) + self.ground.tail * float(np.linalg.norm(self.xi[9:12]))
                 ) * n * self.dt * 2.0 + 0.05
        return contact.tail_height(self.xi, self.ground) < reach

    def _contact_hold(self, u: np.ndarray, du: np.ndarray, n: int, x: np.ndarray,
                      applied: np.ndarray) -> tuple[int, float]:
        """The hold of ``step`` one physics step at a time with the contact: (status, phi)."""
        ground = self.ground
        assert ground is not None
        # the applied input (clipped, counted) as the kernel computes it, then held without noise
        status, phi = rk4_hold(self.xi, u, du, self._lo, self._hi, self.saturated, 0, self.dt,
                               self._params, x, applied)
        zero, scratch, rate = np.zeros(4), np.zeros(4, dtype=np.int64), np.empty(12)
        s = self.xi.copy()
        for i in range(n):
            t = self.t + (i + 1) * self.dt
            if self.landed:
                kernels.xi_dot_into(s, applied, self._params, rate)
                if not rate[8] > 0.0:  # the net vertical force does not lift it: held
                    continue
                self.landed = False
                self.ground_events.append(contact.GroundEvent(t - self.dt, "takeoff"))
            status, phi = rk4_hold(s, applied, zero, self._lo, self._hi, scratch, 1, self.dt,
                                   self._params, x, np.empty(4))
            if status != kernels.OK:
                return status, phi
            if contact.tail_height(x, ground) < 0.0:
                self._touch_down(t, x)
            s[:] = x
        x[:] = s
        return kernels.OK, 0.0

    def _touch_down(self, t: float, x: np.ndarray) -> None:
        ground = self.ground
        assert ground is not None
        sink, tilt = max(0.0, -float(x[8])), contact.tilt(x)
        self.ground_events.append(contact.GroundEvent(t, "touchdown", sink, tilt))
        if sink > ground.max_sink:
            self.ground_events.append(contact.GroundEvent(t, "hard", sink, tilt))
        if tilt > ground.max_tilt:
            self.ground_events.append(contact.GroundEvent(t, "tip-over", sink, tilt))
        x[:] = contact.settle(x, ground)
        self.landed = True
