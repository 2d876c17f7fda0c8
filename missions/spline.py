"""Piecewise polynomials and the two spline solvers the mission reference is made of (docs/missions.md).

``solve_spline``: the minimum-∫(d^r p/dt^r)^2 interpolant (degree 2r - 1 legs, continuous to the
(2r - 2)-th derivative) as one sparse square system; the loiter join uses it. ``solve_qp_spline``:
polynomial legs minimising a weighted sum of ∫|d^k p/dt^k|^2 under equality constraints
(interpolation, continuity, end derivatives, knot velocities), solved as its KKT system; the mission
compiler uses it for the position (crackle + a weak acceleration term) and the yaw.
"""

from __future__ import annotations

from bisect import bisect_right
from math import factorial

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

POS_ORDER = 5  # minimum-crackle: 9th-order legs, continuous to the 8th derivative
PSI_ORDER = 3  # minimum-jerk: 5th-order legs, continuous to the 4th derivative
TAU_C = 3.0  # s: legs longer than this are shaped by the acceleration term (solve_qp_spline)
ACCEL_WEIGHT = TAU_C**-6


class PiecewisePoly:
    """Polynomial legs p_i(s), s = (t - t_i) / h_i in [0, 1]; ``coef[i, n]`` multiplies s^n."""

    def __init__(self, knots: np.ndarray, coef: np.ndarray) -> None:
        self.knots = np.asarray(knots, dtype=float)
        self.h = np.diff(self.knots)
        self.coef = coef  # (legs, order, dim)
        order = coef.shape[1]
        self._n = np.arange(order)
        # ddt[k][n] = n! / (n - k)!: the factor of s^(n-k) in the k-th s-derivative.
        fall = np.array([[factorial(n) / factorial(n - k) if n >= k else 0.0 for n in range(order)]
                         for k in range(order)])
        # D[i, k, m]: coefficient of s^m in the k-th time derivative on leg i.
        legs, _, dim = coef.shape
        D = np.zeros((legs, order, order, dim))
        for k in range(order):
            m = order - k
            D[:, k, :m, :] = coef[:, k:, :] * fall[k, k:][None, :, None] / self.h[:, None, None] ** k
        self._D = np.ascontiguousarray(D.transpose(0, 1, 3, 2))  # [i, k, d, m]: one matmul per leg
        self._pow = np.arange(order)
        self._knot_list = self.knots.tolist()  # bisect on floats: a tenth of searchsorted's cost
        self._h_list = self.h.tolist()

    @property
    def t_start(self) -> float:
        return float(self.knots[0])

    @property
    def t_end(self) -> float:
        return float(self.knots[-1])

    def leg(self, t: float) -> int:
        i = bisect_right(self._knot_list, t) - 1
        return min(max(i, 0), len(self._h_list) - 1)

    def derivs_many(self, ts: np.ndarray, nder: int) -> np.ndarray:
        """``derivs`` at every time of ``ts`` at once, shape (len(ts), nder + 1, dim) (the same
        values to the last bits: another order of the sums)."""
        ts = np.asarray(ts, dtype=float)
        legs = np.clip(np.searchsorted(self.knots, ts, side="right") - 1, 0, len(self._h_list) - 1)
        s = (ts - self.knots[legs]) / self.h[legs]
        order = len(self._pow)
        k = min(nder, order - 1) + 1
        out = np.einsum("nkdm,nm->nkd", self._D[legs, :k], s[:, None] ** self._pow)
        if k < nder + 1:
            out = np.concatenate([out, np.zeros((len(ts), nder + 1 - k, out.shape[2]))], axis=1)
        return out

    def derivs(self, t: float, nder: int) -> np.ndarray:
        """Values and time derivatives 0..nder at t, shape (nder + 1, dim) (legs extrapolate)."""
        i = self.leg(t)
        s = (t - self._knot_list[i]) / self._h_list[i]
        pw = s**self._pow
        order = len(self._pow)
        k = min(nder, order - 1) + 1
        out = self._D[i, :k] @ pw
        if k < nder + 1:
            out = np.vstack([out, np.zeros((nder + 1 - k, out.shape[1]))])
        return out


def solve_spline(
    knots: np.ndarray,
    values: np.ndarray,
    r: int,
    start: np.ndarray | None = None,
    end: np.ndarray | None = None,
) -> PiecewisePoly:
    """The minimum-∫(d^r p/dt^r)^2 interpolant through ``values`` (rows) at ``knots``.

    Legs are of degree 2r - 1 and continuous to the (2r - 2)-th derivative. ``start``/``end``
    (shape (r - 1, dim)) fix derivatives 1..r-1 at that end; None leaves it free (natural
    conditions: derivatives r..2r-2 vanish). Solved as one sparse square system.
    """
    knots = np.asarray(knots, dtype=float)
    values = np.atleast_2d(np.asarray(values, dtype=float))
    if values.shape[0] != len(knots):
        values = values.T
    if start is None and end is None and len(knots) < r:
        # Both ends free and fewer knots than r: polynomials of degree < r would interpolate with
        # zero cost (not unique). Take the lowest order that is unique (a line for two knots); with
        # three or more knots it is still continuous to the 4th derivative (2r - 2 >= 4).
        r = len(knots)
    legs, dim, order = len(knots) - 1, values.shape[1], 2 * r
    h = np.diff(knots)
    if legs < 1 or np.any(h <= 0):
        raise ValueError("spline knots must be strictly increasing, at least two")
    fall = [[factorial(n) / factorial(n - j) if n >= j else 0.0 for n in range(order)]
            for j in range(order)]
    rows, cols, vals = [], [], []
    rhs = np.zeros((legs * order, dim))
    row = 0

    def put(rw: int, col: int, v: float) -> None:
        rows.append(rw)
        cols.append(col)
        vals.append(v)

    for i in range(legs):
        base = i * order
        put(row, base, 1.0)  # p_i(0) = w_i
        rhs[row] = values[i]
        row += 1
        for n in range(order):  # p_i(1) = w_{i+1}
            put(row, base + n, 1.0)
        rhs[row] = values[i + 1]
        row += 1
    for i in range(1, legs):  # continuity of derivatives 1..2r-2, scaled by h_i^j
        ratio = h[i] / h[i - 1]
        for j in range(1, order - 1):
            for n in range(j, order):
                put(row, (i - 1) * order + n, fall[j][n] * ratio**j)
            put(row, i * order + j, -fall[j][j])
            row += 1
    for side, fixed in (("start", start), ("end", end)):
        i = 0 if side == "start" else legs - 1
        hh = h[i]
        js = range(1, r) if fixed is not None else range(r, order - 1)
        for j in js:
            if side == "start":
                put(row, i * order + j, fall[j][j])
            else:
                for n in range(j, order):
                    put(row, i * order + n, fall[j][n])
            if fixed is not None:
                rhs[row] = np.asarray(fixed, dtype=float)[j - 1] * hh**j
            row += 1
    assert row == legs * order
    A = sp.csc_matrix((vals, (rows, cols)), shape=(row, row))
    sol = spla.splu(A).solve(rhs)
    return PiecewisePoly(knots, sol.reshape(legs, order, dim))


def _falling(order: int) -> np.ndarray:
    """``fall[j, n] = n! / (n - j)!``: the factor of s^(n-j) in the j-th derivative of s^n."""
    return np.array([[factorial(n) / factorial(n - j) if n >= j else 0.0 for n in range(order)]
                     for j in range(order)])


def _qp_cost(h: np.ndarray, order: int, fall: np.ndarray, weights: dict[int, float]) -> sp.csr_matrix:
    """The block-diagonal Hessian of Σ_k w_k ∫|d^k p/dt^k|^2 in the legs' coefficients.

    In s = (t - t_i) / h_i: ∫_0^h (d^k p/dt^k)^2 dt = h^(1-2k) ∫_0^1 (d^k p/ds^k)^2 ds.
    """
    hs = []
    for i in range(len(h)):
        Hi = np.zeros((order, order))
        for k, wk in weights.items():
            a = np.arange(order)
            pw = a[:, None] + a[None, :] - 2 * k + 1
            with np.errstate(divide="ignore", invalid="ignore"):
                blk = np.where((a[:, None] >= k) & (a[None, :] >= k),
                               np.outer(fall[k], fall[k]) / np.where(pw > 0, pw, 1), 0.0)
            Hi += wk * h[i] ** (1 - 2 * k) * blk
        hs.append(Hi)
    return sp.block_diag(hs, format="csr")


class _Constraints:
    """Equality rows ``A c = b`` of the QP, added one at a time (sparse entries, one rhs row each)."""

    def __init__(self, dim: int) -> None:
        self.dim = dim
        self.rows: list[int] = []
        self.cols: list[int] = []
        self.vals: list[float] = []
        self.rhs: list[np.ndarray] = []

    def add(self, entries: list[tuple[int, float]], b: np.ndarray) -> None:
        r_ = len(self.rhs)
        for c_, v_ in entries:
            self.rows.append(r_)
            self.cols.append(c_)
            self.vals.append(v_)
        self.rhs.append(np.asarray(b, dtype=float).reshape(self.dim))

    def matrix(self, nvar: int) -> sp.csr_matrix:
        return sp.csr_matrix((self.vals, (self.rows, self.cols)), shape=(len(self.rhs), nvar))


def _qp_constraints(values: np.ndarray, h: np.ndarray, order: int, fall: np.ndarray, continuity: int,
                    start: np.ndarray | None, end: np.ndarray | None,
                    velocities: dict[int, np.ndarray] | None) -> _Constraints:
    """Interpolation, continuity 1..``continuity``, end derivatives and knot velocities (the
    ``solve_qp_spline`` constraints, in this order)."""
    legs, dim = len(h), values.shape[1]
    con = _Constraints(dim)
    zero = np.zeros(dim)
    for i in range(legs):
        con.add([(i * order, 1.0)], values[i])
        con.add([(i * order + n, 1.0) for n in range(order)], values[i + 1])
    for i in range(1, legs):
        ratio = h[i] / h[i - 1]
        for j in range(1, continuity + 1):
            con.add([((i - 1) * order + n, fall[j][n] * ratio**j) for n in range(j, order)]
                    + [(i * order + j, -fall[j][j])], zero)
    if start is not None:
        st = np.asarray(start, dtype=float).reshape(-1, dim)
        for j in range(1, len(st) + 1):
            con.add([(j, fall[j][j])], st[j - 1] * h[0] ** j)
    if end is not None:
        en = np.asarray(end, dtype=float).reshape(-1, dim)
        base = (legs - 1) * order
        for j in range(1, len(en) + 1):
            con.add([(base + n, fall[j][n]) for n in range(j, order)], en[j - 1] * h[-1] ** j)
    for i, vel in (velocities or {}).items():
        if not 0 < i <= legs:
            raise ValueError(f"a velocity constraint needs an interior or the last knot, got {i}")
        if i == legs and end is not None:
            raise ValueError("the last knot's velocity is already fixed by end")
        if i < legs:  # p_i'(0) = v (p_{i-1}' is tied to it by continuity)
            con.add([(i * order + 1, 1.0)], np.asarray(vel, dtype=float) * h[i])
        else:
            con.add([((legs - 1) * order + n, fall[1][n]) for n in range(1, order)],
                    np.asarray(vel, dtype=float) * h[-1])
    return con


def solve_qp_spline(
    knots: np.ndarray,
    values: np.ndarray,
    start: np.ndarray | None = None,
    end: np.ndarray | None = None,
    degree: int = 9,
    continuity: int = 4,
    weights: dict[int, float] | None = None,
    velocities: dict[int, np.ndarray] | None = None,
) -> PiecewisePoly:
    """Piecewise polynomials through ``values`` at ``knots`` minimising Σ_k w_k ∫|d^k p/dt^k|^2.

    A quadratic program with equality constraints (interpolation, continuity of derivatives
    1..``continuity`` at interior knots, ``start``/``end`` derivatives 1..len if given, the first
    derivative ``velocities[i]`` at knot i, 0 < i <= legs, if given) solved as
    its linear KKT system. The default cost is crackle plus a weak acceleration term,
    ``ACCEL_WEIGHT`` = 1 / TAU_C^6: crackle dominates on legs shorter than TAU_C (densely
    sampled paths are followed as by the minimum-crackle spline), acceleration on longer ones (a
    long leg after a given start state does not follow that state's Taylor extrapolation).
    """
    knots = np.asarray(knots, dtype=float)
    values = np.atleast_2d(np.asarray(values, dtype=float))
    if values.shape[0] != len(knots):
        values = values.T
    w = weights if weights is not None else {2: ACCEL_WEIGHT, 5: 1.0}
    legs, dim, order = len(knots) - 1, values.shape[1], degree + 1
    h = np.diff(knots)
    if legs < 1 or np.any(h <= 0):
        raise ValueError("spline knots must be strictly increasing, at least two")
    fall = _falling(order)
    nvar = legs * order
    H = _qp_cost(h, order, fall, w)
    con = _qp_constraints(values, h, order, fall, continuity, start, end, velocities)
    A = con.matrix(nvar)
    K = sp.bmat([[H, A.T], [A, None]], format="csc")
    b = np.vstack([np.zeros((nvar, dim)), np.array(con.rhs)])
    sol = spla.splu(K).solve(b)
    return PiecewisePoly(knots, sol[:nvar].reshape(legs, order, dim))
