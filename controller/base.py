"""The interface every controller implements, and the feed-forward (open-loop) controller."""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from tailsitter_sitl.controller.flat import FlatOutput, flat_input
from tailsitter_sitl.controller.kernels import hold_compensated
from tailsitter_sitl.vehicle.airframe import Airframe


class Reference(Protocol):
    """A flat reference sigma_d(t): p up to its 4th derivative, psi up to its 2nd."""

    def sigma(self, t: float) -> FlatOutput: ...


class Controller(Protocol):
    """One discrete controller: called once per control period with the measured state."""

    name: str

    def step(self, t: float, xi: np.ndarray) -> np.ndarray:
        """Input u = (T1, T2, delta1, delta2) to hold from time t until the next call."""
        ...


class OpenLoop:
    """Feed-forward only: u(t) = Upsilon[sigma_d(t)] (eq (10)), the measured state is ignored."""

    name = "open-loop"

    def __init__(self, reference: Reference, airframe: Airframe) -> None:
        self.reference = reference
        self.airframe = airframe

    def step(self, t: float, xi: np.ndarray) -> np.ndarray:
        return flat_input(self.reference.sigma(t), self.airframe)


class HoldCompensation:
    """Sample-and-hold compensation of the feed-forward, around any controller.

    The plant holds each input for one control period dt, so the reference input the law
    applies at t_k is, on average over the hold, half a period stale: an error of order dt in
    the held input (a 2 cm position error on the acrobatic turn at 250 Hz, like a 1 mN thrust
    bias). This wrapper adds the drift of the reference input over the hold interval,
        u_k = law(t_k, xi_k) + (Upsilon[sigma_d(t_k + dt)] - Upsilon[sigma_d(t_k)]) / 2,
    so that the held input matches the trapezoidal average of the feed-forward: order dt^2.
    The correction depends only on the reference, so it adds no loop around the law; one
    flat-map evaluation per step (Upsilon[sigma_d(t_k)] is kept from the step before), which
    ``prepare`` lets a caller make after it has answered the plant.
    See docs/controllers.md for the measured effect.
    """

    def __init__(self, inner: Controller, reference: Reference, airframe: Airframe,
                 control_rate: float) -> None:
        self.inner = inner
        self.name = inner.name
        self.reference = reference
        self.airframe = airframe
        self.dt = 1.0 / control_rate
        self._cached: tuple[float, np.ndarray] | None = None  # (t, Upsilon[sigma_d(t)])
        self._next: tuple[float, np.ndarray] | None = None  # (t, Upsilon[sigma_d(t)]) from prepare

    @property
    def internals(self) -> dict[str, float]:
        return getattr(self.inner, "internals", {})

    def _feedforward(self, t: float) -> np.ndarray:
        if self._cached is not None and abs(self._cached[0] - t) < 1e-9:
            return self._cached[1]
        return flat_input(self.reference.sigma(t), self.airframe)

    def _next_time(self, t: float) -> float:
        """The next sample's time: (k + 1) dt for a step at t = k dt (the navigator's flight times,
        so the reference's memo has it: k dt + dt differs from it in the last bit in a third of
        the steps, one more sigma_d to evaluate), else t + dt."""
        if not math.isfinite(t):
            return t + self.dt
        k = round(t / self.dt)
        return (k + 1) * self.dt if k * self.dt == t else t + self.dt

    def prepare(self, t: float) -> None:
        """Upsilon[sigma_d(t + dt)] now, for a step at ``t`` to come: it depends on the reference
        only, so a caller that has answered the plant computes it off the critical path (the same
        floats as ``step`` computes on its own: the result does not change)."""
        t_next = self._next_time(t)
        if self._next is None or self._next[0] != t_next:
            self._next = (t_next, flat_input(self.reference.sigma(t_next), self.airframe))

    def step(self, t: float, xi: np.ndarray) -> np.ndarray:
        u = self.inner.step(t, xi)
        u_now = self._feedforward(t)
        t_next = self._next_time(t)
        if self._next is not None and self._next[0] == t_next:  # prepared after the last answer
            u_next = self._next[1]
        else:
            u_next = flat_input(self.reference.sigma(t_next), self.airframe)
        self._cached = (t_next, u_next)
        out = np.empty(4)
        hold_compensated(np.ascontiguousarray(u, dtype=np.float64), u_now, u_next, out)
        return out
