"""Straight-line speed profiles for the VTOL phases (docs/vtol.md, "The references").

A ``LineProfile`` moves along a fixed unit direction d from a point P: p(t) = P + d x(t), with the
speed x'(t) made of phases that each go from one speed to another along the rest-to-rest
polynomial s(u) = 126 u^5 - 420 u^6 + 540 u^7 - 315 u^8 + 70 u^9 (s(0) = 0, s(1) = 1, s' .. s''''
zero at both ends): x'(t) = a + (b - a) s(u), u = (t - t_i) / T_i. So x'' .. x'''''' vanish at
every phase boundary and p, p', .., p'''' (all the flat reference needs) are continuous there, and
at the profile's ends they are those of motion at a constant speed (or rest). After the last phase
the last speed is held for ever (a descent continues below the ground: the contact stops it).
"""

from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass

import numpy as np
from numpy.polynomial import polynomial as P

REST_TO_REST = np.array([0, 0, 0, 0, 0, 126, -420, 540, -315, 70], dtype=float)
_S_INT = P.polyint(REST_TO_REST)  # S(u) = int_0^u s; S(1) = 1/2 (s is symmetric about u = 1/2)
DEGREE = len(_S_INT) - 1  # x is of degree 10 in u on a phase (its derivatives of lower degrees)
_POWERS = np.arange(DEGREE + 1, dtype=float)
_DERIVS = [REST_TO_REST]
for _ in range(4):
    _DERIVS.append(P.polyder(_DERIVS[-1]))
S_PEAK = 315.0 / 128.0  # max of s' (at u = 1/2): the peak acceleration of a phase is dv S_PEAK / T


@dataclass(frozen=True)
class SpeedPhase:
    """One phase: from speed ``v0`` to ``v1`` (m/s) in ``duration`` s (v0 == v1: constant)."""

    duration: float
    v0: float
    v1: float

    @property
    def distance(self) -> float:
        return 0.5 * (self.v0 + self.v1) * self.duration


class LineProfile:
    """p(t) on [t0, t0 + duration], extended at the last speed after it; psi held at ``psi``."""

    def __init__(self, start: np.ndarray, direction: np.ndarray, phases: list[SpeedPhase], t0: float,
                 psi: float) -> None:
        d = np.asarray(direction, dtype=float)
        self.start = np.asarray(start, dtype=float)
        self.direction = d / np.linalg.norm(d)
        self.phases = phases
        self.t0 = t0
        self.psi = psi
        self.starts = t0 + np.concatenate([[0.0], np.cumsum([ph.duration for ph in phases])])
        self.offsets = np.concatenate([[0.0], np.cumsum([ph.distance for ph in phases])])
        self.t_end = float(self.starts[-1])
        self.duration = self.t_end - t0
        self.length = float(self.offsets[-1])
        self._coef = [self._phase_coef(ph, float(off)) for ph, off in zip(phases, self.offsets[:-1])]
        # [phase, k, axis, power]: the direction times x^(k)'s coefficients (+ the start in p)
        self._pcoef = np.zeros((len(phases), 5, 3, DEGREE + 1))
        for i, c in enumerate(self._coef):
            self._pcoef[i] = c[:, None, :] * self.direction[None, :, None]
            self._pcoef[i, 0, :, 0] += self.start
        self._durations = np.array([ph.duration for ph in phases])
        self._start_list = self.starts.tolist()  # (bisect on floats: cheaper than searchsorted)
        self._dur_list = self._durations.tolist()  # (one phase's u in Python floats)

    def end_point(self) -> np.ndarray:
        return self.start + self.length * self.direction

    def x_derivs(self, t: float) -> np.ndarray:
        """x and its first 4 derivatives at t."""
        if t >= self.t_end:
            out = np.zeros(5)
            out[0] = self.length + self.phases[-1].v1 * (t - self.t_end)
            out[1] = self.phases[-1].v1
            return out
        i = self._phase(t)
        return self._coef[i] @ self._powers(t, i)

    def _phase(self, t: float) -> int:
        return max(0, bisect_right(self._start_list, t) - 1)

    def _powers(self, t: float, i: int) -> np.ndarray:
        """u^0 .. u^DEGREE on phase i (u = (t - t_i) / T_i)."""
        return ((t - self._start_list[i]) / self._dur_list[i]) ** _POWERS

    @staticmethod
    def _phase_coef(ph: SpeedPhase, offset: float) -> np.ndarray:
        """Coefficients (lowest power first, shape (5, DEGREE + 1)) of x and its first 4
        derivatives as polynomials in u on one phase: x = offset + v0 T u + (v1 - v0) T S(u),
        x^(k+1) = v0 [k = 0] + (v1 - v0) s^(k)(u) / T^k."""
        T, dv = ph.duration, ph.v1 - ph.v0
        out = np.zeros((5, DEGREE + 1))
        x = dv * T * _S_INT
        x[0] += offset
        x[1] += ph.v0 * T
        out[0, :len(x)] = x
        for k in range(4):
            c = dv * _DERIVS[k] / T**k
            out[k + 1, :len(c)] = c
        out[1, 0] += ph.v0
        return out

    def p_derivs_many(self, ts: np.ndarray) -> np.ndarray | None:
        """``p_derivs`` at every time of ``ts`` (increasing) at once, shape (n, 5, 3), when they
        are all before the profile's end or all after it (else None: one at a time)."""
        if ts[0] >= self.t_end:  # after it: on at the last speed
            x = np.zeros((len(ts), 5))
            x[:, 0] = self.length + self.phases[-1].v1 * (ts - self.t_end)
            x[:, 1] = self.phases[-1].v1
            p = x[:, :, None] * self.direction[None, None, :]
            p[:, 0] += self.start
            return p
        if ts[-1] >= self.t_end:
            return None
        idx = np.maximum(np.searchsorted(self.starts, ts, side="right") - 1, 0)
        u = (ts - self.starts[idx]) / self._durations[idx]
        return np.einsum("nkdm,nm->nkd", self._pcoef[idx], u[:, None] ** _POWERS)

    def p_derivs(self, t: float) -> np.ndarray:
        """p, p', .., p'''' at t, shape (5, 3): phase i's (5, 3, DEGREE + 1) coefficients (the
        direction and the start folded in) times the powers of u, one product."""
        if t >= self.t_end:
            p = np.outer(self.x_derivs(t), self.direction)
            p[0] += self.start
            return p
        i = self._phase(t)
        return self._pcoef[i] @ self._powers(t, i)


def ramp(v0: float, v1: float, accel: float) -> SpeedPhase:
    """The phase from v0 to v1 whose peak acceleration is ``accel`` (m/s^2)."""
    return SpeedPhase(abs(v1 - v0) * S_PEAK / accel, v0, v1)


def rest_to_rest(distance: float, speed: float, accel: float) -> list[SpeedPhase]:
    """Phases from rest to rest over ``distance`` at a cruise ``speed`` (lower if it is short)."""
    up = ramp(0.0, speed, accel)
    if 2 * up.distance >= distance:  # no room to reach the speed: two ramps to a lower peak
        v = float(np.sqrt(distance * accel / S_PEAK))
        return [ramp(0.0, v, accel), ramp(v, 0.0, accel)]
    return [up, SpeedPhase((distance - 2 * up.distance) / speed, speed, speed), ramp(speed, 0.0, accel)]
