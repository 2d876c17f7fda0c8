"""Mission items -> a smooth flat reference sigma_d(t) the flat inverse can fly (docs/missions.md).

The position is a minimum-crackle spline: one 9th-order polynomial per leg, continuous up to the
8th derivative at the knots, through every waypoint at the time the mission's speeds allocate; the
yaw is a minimum-jerk spline (5th order, continuous up to the 4th derivative). Both are solved as one
sparse square linear system (the optimality conditions of the minimum-derivative problem). Free ends
take the natural boundary conditions, so a mission drawn from a smooth path (the paper's) starts at
that path's speed; a given ``start`` state is matched up to p'''' and psi''. Where legs are long
(>= VEL_FREE_LEG, a hand-drawn sparse mission) the waypoint velocities are constrained: along the
bisector of the legs at intermediate waypoints, onto the end loiter at the last one.

Every reference is checked at build time against the flat maps: a leg where Upsilon[sigma] is
undefined (``SingularFlatMapError``) or leaves the airframe's input limits raises ``MissionError``
naming the item whose leg it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import factorial

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from controller.flat import FlatOutput, SingularFlatMapError, flat_input
from missions.items import (
    GLOBAL_FRAMES,
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_LOITER_TURNS,
    MAV_CMD_NAV_LOITER_UNLIM,
    MAV_CMD_NAV_WAYPOINT,
    MAV_FRAME_LOCAL_ENU,
    MAV_FRAME_LOCAL_NED,
    RELATIVE_FRAMES,
    MissionError,
    MissionItem,
    check_sequence,
    command_name,
)
from vehicle.airframe import Airframe
from vehicle.geodesy import Home, geodetic_to_ned, ned_to_geodetic

DEFAULT_CRUISE_SPEED = 16.0  # m/s, the speed before any DO_CHANGE_SPEED (paper's turns: 15.7 m/s)
DEFAULT_LOITER_RADIUS = 50.0  # m, the paper's R; a loiter item with param3 = 0 uses it
LOITER_KNOTS_PER_TURN = 12  # spline knots per loiter turn (the circle is met to < 1 cm)
CHECK_DT = 0.1  # s, feasibility sampling step (and at least CHECK_PER_LEG samples per leg)
CHECK_PER_LEG = 12
CHECK_JUMP = 0.1  # a larger input change (fraction of its range) between samples is sampled finer
CHECK_REFINE = 8
CHECK_MIN_DT = 1e-3  # s
POS_ORDER = 5  # minimum-crackle: 9th-order legs, continuous to the 8th derivative
TAU_C = 3.0  # s: legs longer than this are shaped by the acceleration term (solve_qp_spline)
ACCEL_WEIGHT = TAU_C**-6
STRETCH_FACTORS = (1.25, 1.5)  # leg-time factors tried when the mission at its speeds is infeasible
VEL_FREE_LEG = TAU_C  # s: a waypoint next to a leg this short keeps the spline's free velocity
PSI_SAMPLE_DT = 1.0  # s: yaw knots inside a leg flown with heading along the path (NaN yaw)
PSI_ORDER = 3  # minimum-jerk: 5th-order legs, continuous to the 4th derivative
INPUT_NAMES = ("T1", "T2", "delta1", "delta2")

SUPPORTED_COMMANDS = (MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_LOITER_TURNS,
                      MAV_CMD_DO_CHANGE_SPEED)


# ---- piecewise polynomials ----------------------------------------------------------------------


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
        self._D = np.zeros((legs, order, order, dim))
        for k in range(order):
            m = order - k
            self._D[:, k, :m, :] = coef[:, k:, :] * fall[k, k:][None, :, None] / self.h[:, None, None] ** k
        self._pow = np.arange(order)

    @property
    def t_start(self) -> float:
        return float(self.knots[0])

    @property
    def t_end(self) -> float:
        return float(self.knots[-1])

    def leg(self, t: float) -> int:
        i = int(np.searchsorted(self.knots, t, side="right")) - 1
        return min(max(i, 0), len(self.h) - 1)

    def derivs(self, t: float, nder: int) -> np.ndarray:
        """Values and time derivatives 0..nder at t, shape (nder + 1, dim) (legs extrapolate)."""
        i = self.leg(t)
        s = (t - self.knots[i]) / self.h[i]
        pw = s**self._pow
        order = len(self._pow)
        k = min(nder, order - 1) + 1
        out = np.einsum("m,kmd->kd", pw, self._D[i, :k])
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
    fall = np.array([[factorial(n) / factorial(n - j) if n >= j else 0.0 for n in range(order)]
                     for j in range(order)])
    nvar = legs * order
    # Cost blocks (in s = (t - t_i) / h_i): ∫_0^h (d^k p/dt^k)^2 dt = h^(1-2k) ∫_0^1 (d^k p/ds^k)^2 ds.
    hs = []
    for i in range(legs):
        Hi = np.zeros((order, order))
        for k, wk in w.items():
            a = np.arange(order)
            pw = a[:, None] + a[None, :] - 2 * k + 1
            with np.errstate(divide="ignore", invalid="ignore"):
                blk = np.where((a[:, None] >= k) & (a[None, :] >= k),
                               np.outer(fall[k], fall[k]) / np.where(pw > 0, pw, 1), 0.0)
            Hi += wk * h[i] ** (1 - 2 * k) * blk
        hs.append(Hi)
    H = sp.block_diag(hs, format="csr")
    rows, cols, vals = [], [], []
    rhs: list[np.ndarray] = []

    def row(entries: list[tuple[int, float]], b: np.ndarray) -> None:
        r_ = len(rhs)
        for c_, v_ in entries:
            rows.append(r_)
            cols.append(c_)
            vals.append(v_)
        rhs.append(np.asarray(b, dtype=float).reshape(dim))

    zero = np.zeros(dim)
    for i in range(legs):
        row([(i * order, 1.0)], values[i])
        row([(i * order + n, 1.0) for n in range(order)], values[i + 1])
    for i in range(1, legs):
        ratio = h[i] / h[i - 1]
        for j in range(1, continuity + 1):
            row([((i - 1) * order + n, fall[j][n] * ratio**j) for n in range(j, order)]
                + [(i * order + j, -fall[j][j])], zero)
    if start is not None:
        st = np.asarray(start, dtype=float).reshape(-1, dim)
        for j in range(1, len(st) + 1):
            row([(j, fall[j][j])], st[j - 1] * h[0] ** j)
    if end is not None:
        en = np.asarray(end, dtype=float).reshape(-1, dim)
        base = (legs - 1) * order
        for j in range(1, len(en) + 1):
            row([(base + n, fall[j][n]) for n in range(j, order)], en[j - 1] * h[-1] ** j)
    for i, vel in (velocities or {}).items():
        if not 0 < i <= legs:
            raise ValueError(f"a velocity constraint needs an interior or the last knot, got {i}")
        if i == legs and end is not None:
            raise ValueError("the last knot's velocity is already fixed by end")
        if i < legs:  # p_i'(0) = v (p_{i-1}' is tied to it by continuity)
            row([(i * order + 1, 1.0)], np.asarray(vel, dtype=float) * h[i])
        else:
            row([((legs - 1) * order + n, fall[1][n]) for n in range(1, order)],
                np.asarray(vel, dtype=float) * h[-1])
    m = len(rhs)
    A = sp.csr_matrix((vals, (rows, cols)), shape=(m, nvar))
    K = sp.bmat([[H, A.T], [A, None]], format="csc")
    b = np.vstack([np.zeros((nvar, dim)), np.array(rhs)])
    sol = spla.splu(K).solve(b)
    return PiecewisePoly(knots, sol[:nvar].reshape(legs, order, dim))


# ---- geometry helpers ---------------------------------------------------------------------------


def item_position(item: MissionItem, home: Home) -> np.ndarray:
    """The item's x, y, z as a point of the paper's world frame (ENU metres from home, z up)."""
    item.require_position_frame()
    if item.frame in GLOBAL_FRAMES + RELATIVE_FRAMES:
        alt = item.z if item.frame in GLOBAL_FRAMES else home.alt + item.z
        n, e, d = geodetic_to_ned(item.lat, item.lon, alt, home)
        return np.array([e, n, -d])
    if item.frame == MAV_FRAME_LOCAL_ENU:
        return np.array([item.x / 1e4, item.y / 1e4, item.z])
    assert item.frame == MAV_FRAME_LOCAL_NED
    return np.array([item.y / 1e4, item.x / 1e4, -item.z])


def enu_to_latlon_e7(p: np.ndarray | tuple[float, float, float], home: Home) -> tuple[int, int, float]:
    """(lat degE7, lon degE7, altitude above home) of a world-frame point, for a mission item."""
    lat, lon, _ = ned_to_geodetic(float(p[1]), float(p[0]), -float(p[2]), home)
    return round(lat * 1e7), round(lon * 1e7), float(p[2])


def yaw_deg_to_psi(yaw_deg: float) -> float:
    """MAVLink yaw (deg, from north, clockwise) -> the paper's psi (rad, from east, counter-clockwise)."""
    return math.radians(90.0 - yaw_deg)


def psi_to_yaw_deg(psi: float) -> float:
    """The paper's psi -> MAVLink yaw in degrees, wrapped to [-180, 180)."""
    return (90.0 - math.degrees(psi) + 180.0) % 360.0 - 180.0


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _circle_jet(center: np.ndarray, radius: float, direction: int, speed: float, z: float,
                phase: float, psi_branch: float) -> tuple[np.ndarray, np.ndarray]:
    """(p[0..4], psi[0..2]) on a level circle at ``phase``; psi on the branch nearest psi_branch."""
    w = direction * speed / radius
    p = np.zeros((5, 3))
    for k in range(5):
        p[k, 0] = radius * w**k * math.cos(phase + k * math.pi / 2)
        p[k, 1] = radius * w**k * math.sin(phase + k * math.pi / 2)
    p[0, :2] += center
    p[0, 2] = z
    heading = phase + direction * math.pi / 2
    heading = psi_branch + _wrap(heading - psi_branch)
    return p, np.array([heading, w, 0.0])


# ---- loiter -------------------------------------------------------------------------------------


@dataclass
class LoiterReference:
    """A level circle at constant speed, entered from ``start`` through a smooth join (C4 in p, C2
    in psi) that ends at ``t_entry``. ``direction`` is +1 counter-clockwise seen from above (left
    turns, as the paper's), -1 clockwise."""

    center: np.ndarray
    radius: float
    speed: float
    altitude: float
    direction: int
    t0: float
    t_entry: float
    phase_entry: float
    psi_entry: float
    join_p: PiecewisePoly | None = None
    join_psi: PiecewisePoly | None = None

    def sigma(self, t: float) -> FlatOutput:
        if self.join_p is not None and t < self.t_entry:
            return FlatOutput(self.join_p.derivs(t, 4), self.join_psi.derivs(t, 2)[:, 0])
        w = self.direction * self.speed / self.radius
        phase = self.phase_entry + w * (t - self.t_entry)
        p, psi = _circle_jet(self.center, self.radius, self.direction, self.speed, self.altitude,
                             phase, 0.0)
        psi = np.array([self.psi_entry + w * (t - self.t_entry), w, 0.0])
        return FlatOutput(p, psi)


def _check_feasible(ref, t_a: float, t_b: float, airframe: Airframe, knots: np.ndarray | None,
                    name_of, extra_times: tuple[float, ...] = ()) -> None:
    """Raise ``MissionError`` (seq from ``name_of(t)``) where Upsilon[sigma] is undefined or out of
    the airframe's input limits on [t_a, t_b]."""
    n = max(CHECK_PER_LEG, int(math.ceil((t_b - t_a) / CHECK_DT)))
    ts = list(np.linspace(t_a, t_b, n + 1))
    if knots is not None:
        for a, b in zip(knots[:-1], knots[1:]):
            ts.extend(np.linspace(a, b, CHECK_PER_LEG + 1)[1:-1])
    ts.extend(extra_times)
    lo, hi = np.array(airframe.input_min), np.array(airframe.input_max)
    span = np.where(np.isfinite(hi - lo) & (hi > lo), hi - lo, 1.0)
    ts = sorted(ts)
    us = [_checked_input(ref, t, airframe, lo, hi, name_of) for t in ts]
    # A narrow spike (near a singularity of the flat map) can fall between two samples: where the
    # input moves by more than CHECK_JUMP of its range between neighbours, sample that interval
    # CHECK_REFINE times finer, down to CHECK_MIN_DT.
    stack = [(ts[j], ts[j + 1], us[j], us[j + 1]) for j in range(len(ts) - 1)]
    while stack:
        a, b, ua, ub = stack.pop()
        if b - a <= CHECK_MIN_DT or np.max(np.abs(ub - ua) / span) <= CHECK_JUMP:
            continue
        sub = np.linspace(a, b, CHECK_REFINE + 1)
        usub = [ua] + [_checked_input(ref, t, airframe, lo, hi, name_of) for t in sub[1:-1]] + [ub]
        stack.extend((sub[j], sub[j + 1], usub[j], usub[j + 1]) for j in range(CHECK_REFINE))


def _checked_input(ref, t: float, airframe: Airframe, lo: np.ndarray, hi: np.ndarray,
                   name_of) -> np.ndarray:
    """flat_input(ref.sigma(t)), or ``MissionError`` if undefined, not finite or out of limits."""
    seq, what = name_of(t)
    try:
        u = flat_input(ref.sigma(t), airframe)
    except SingularFlatMapError as exc:
        raise MissionError(seq, f"{what}: at t = {t:.2f} s the reference has no flat inverse: {exc}; "
                           "fly it faster or space the waypoints further apart") from None
    if not np.all(np.isfinite(u)):
        raise MissionError(seq, f"{what}: at t = {t:.2f} s the flat input is not finite")
    bad = np.nonzero((u < lo) | (u > hi))[0]
    if len(bad):
        k = int(bad[0])
        raise MissionError(
            seq, f"{what}: at t = {t:.2f} s the reference needs {INPUT_NAMES[k]} = {u[k]:.4g}, outside "
            f"the airframe {airframe.name!r} limits [{lo[k]:.4g}, {hi[k]:.4g}]; lower the speed, smooth "
            "the turn or align the yaw (param4) with the path")
    return u


def loiter_reference(
    center: tuple[float, float] | np.ndarray,
    radius: float,
    speed: float,
    altitude: float,
    airframe: Airframe,
    start: FlatOutput | None = None,
    t0: float = 0.0,
    clockwise: bool = False,
    phase: float | None = None,
    seq: int | None = None,
) -> LoiterReference:
    """A level loiter circle (world-frame ``center`` x, y; ``altitude`` z, m) flown at ``speed``.

    With ``start`` (the flat state at ``t0``, e.g. the end of a mission) the circle is entered
    through one 9th-order join continuous to p'''' and psi'' at both ends; its length grows until
    the flat inverse is defined and within the input limits along it, else ``MissionError``
    (``seq`` names the item in the message). Without ``start`` the circle starts at ``phase``
    (rad, from east; default 0) at ``t0``.
    """
    c = np.asarray(center, dtype=float).reshape(2)
    if not (radius > 0 and math.isfinite(radius)):
        raise MissionError(seq, f"loiter radius must be a positive number of metres, got {radius}")
    if not (speed > 0 and math.isfinite(speed)):
        raise MissionError(seq, f"loiter speed must be a positive number of m/s, got {speed}")
    if not math.isfinite(altitude):
        raise MissionError(seq, f"loiter altitude must be finite, got {altitude}")
    direction = -1 if clockwise else 1
    w = direction * speed / radius
    what = "loiter"
    if start is None:
        ph = 0.0 if phase is None else float(phase)
        ref = LoiterReference(c, radius, speed, altitude, direction, t0, t0, ph,
                              ph + direction * math.pi / 2)
        _check_feasible(ref, t0, t0, airframe, None, lambda t: (seq, what))
        return ref
    p0 = np.asarray(start.p, dtype=float)
    rel = p0[0, :2] - c
    dist = float(np.hypot(*rel))
    # Aim for the point where a straight line from the start meets the circle tangentially (in
    # the loiter's direction); from inside, for the nearest point on the circle.
    if dist > radius * (1 + 1e-9):
        beta = math.atan2(rel[1], rel[0])
        cands = [beta + s * math.acos(radius / dist) for s in (1.0, -1.0)]
        best = None
        for ph in cands:
            tp = c + radius * np.array([math.cos(ph), math.sin(ph)])
            e_phi = direction * np.array([-math.sin(ph), math.cos(ph)])
            if float(np.dot(tp - p0[0, :2], e_phi)) >= 0:
                best = ph
        ph_t = best if best is not None else cands[0]
        approach = math.sqrt(max(dist * dist - radius * radius, 0.0))
    else:
        vel = p0[1, :2]
        if dist > 1e-6:
            ph_t = math.atan2(rel[1], rel[0])
        else:
            ph_t = math.atan2(vel[1], vel[0]) - direction * math.pi / 2
        approach = radius - dist
    tp = c + radius * np.array([math.cos(ph_t), math.sin(ph_t)])
    v0 = p0[1]
    hv = v0[:2]
    e_t = direction * np.array([-math.sin(ph_t), math.cos(ph_t)])
    # Extra time for turning the start velocity onto the approach direction.
    to_tp = tp - p0[0, :2]
    dirn = to_tp / np.linalg.norm(to_tp) if np.linalg.norm(to_tp) > 1e-6 else e_t
    ang = math.acos(max(-1.0, min(1.0, float(np.dot(hv, dirn)) / max(np.linalg.norm(hv), 1e-9)))) \
        if np.linalg.norm(hv) > 1e-6 else math.pi / 2
    vmean = 0.5 * (speed + max(float(np.linalg.norm(v0)), 0.2 * speed))
    base = max((approach + radius * ang + abs(altitude - p0[0, 2])) / vmean, 2.0 * math.pi / abs(w) / 8)
    last: MissionError | None = None
    for factor in (1.0, 1.5, 2.0, 3.0, 4.0, 6.0):
        tj = base * factor
        extra = (tj - approach / vmean - radius * ang / vmean) * speed
        ph_e = ph_t + direction * max(extra, 0.0) / radius
        t_e = t0 + tj
        pe, psie = _circle_jet(c, radius, direction, speed, altitude, ph_e, float(start.psi[0]))
        # psi on the branch that turns the expected way: nearest to start psi + mean turn rate.
        psie[0] = float(start.psi[0]) + _wrap(psie[0] - float(start.psi[0]))
        knots = np.array([t0, t_e])
        jp = solve_spline(knots, np.vstack([p0[0], pe[0]]), POS_ORDER, start=p0[1:5], end=pe[1:5])
        jpsi = solve_spline(knots, np.array([[start.psi[0]], [psie[0]]]), PSI_ORDER,
                            start=np.asarray(start.psi[1:3]).reshape(2, 1), end=psie[1:3].reshape(2, 1))
        ref = LoiterReference(c, radius, speed, altitude, direction, t0, t_e, ph_e, float(psie[0]),
                              jp, jpsi)
        try:
            _check_feasible(ref, t0, t_e, airframe, None, lambda t: (seq, what + " join"))
            _check_feasible(ref, t_e, t_e + 1e-6, airframe, None, lambda t: (seq, what))
            return ref
        except MissionError as exc:
            last = exc
    assert last is not None
    raise MissionError(seq, f"cannot join the loiter circle (center {c.round(1).tolist()}, radius "
                       f"{radius:g} m, {speed:g} m/s) smoothly: {last.message}")


# ---- missions -----------------------------------------------------------------------------------


@dataclass
class _Knot:
    t: float
    p: np.ndarray
    psi: float  # NaN: heading along the path
    seq: int | None  # the item this knot reaches (None: an intermediate loiter knot / the start)
    speed: float = math.nan  # the speed of the leg into this knot (m/s)
    waypoint: bool = False  # a MAV_CMD_NAV_WAYPOINT's position (its velocity may be constrained)
    tangent: np.ndarray | None = None  # a loiter entry: the circle's velocity there


class MissionReference:
    """The flat reference of a mission: ``sigma(t)`` on [t0, t0 + duration] along the items, then
    the terminal loiter (``end_loiter``) for ever after."""

    def __init__(self, items: list[MissionItem], pos: PiecewisePoly, psi: PiecewisePoly,
                 waypoint_times: dict[int, float], end_loiter: LoiterReference, t0: float,
                 knot_seqs: list[int | None]) -> None:
        self.items = items
        self._pos = pos
        self._psi = psi
        self.waypoint_times = waypoint_times
        self.end_loiter = end_loiter
        self.t0 = t0
        self.t_end = pos.t_end
        self.duration = self.t_end - t0
        self.knot_times = pos.knots.copy()
        self.knot_seqs = knot_seqs
        self._order = sorted(waypoint_times.items(), key=lambda kv: (kv[1], kv[0]))

    def sigma(self, t: float) -> FlatOutput:
        """sigma_d(t): p and its first 4 derivatives, psi and its first 2 (the world frame)."""
        if t > self.t_end:
            return self.end_loiter.sigma(t)
        return FlatOutput(self._pos.derivs(t, 4), self._psi.derivs(t, 2)[:, 0])

    def item_at(self, t: float) -> int:
        """The seq of the current item at t: the first not yet reached (the last one at the end)."""
        for seq, tr in self._order:
            if tr > t:
                return seq
        return self._order[-1][0]

    def finished(self, t: float) -> bool:
        """Whether every item has been reached at t (for MISSION_CURRENT's mission_state)."""
        return t >= self._order[-1][1]

    def positions(self, dt: float = 0.1) -> np.ndarray:
        """The reference path sampled every ``dt`` s over [t0, t_end], shape (n, 3)."""
        ts = np.append(np.arange(self.t0, self.t_end, dt), self.t_end)
        return np.array([self._pos.derivs(t, 0)[0] for t in ts])


def _leg_error(items_by_seq: dict[int, MissionItem], knots: list[_Knot]):
    times = np.array([k.t for k in knots])

    def name_of(t: float) -> tuple[int | None, str]:
        i = int(np.searchsorted(times, t, side="left"))
        i = min(max(i, 1), len(knots) - 1)
        for k in knots[i:]:
            if k.seq is not None:
                return k.seq, f"the leg to {items_by_seq[k.seq].describe()}"
        return None, "the mission's last leg"

    return name_of


def _straight_jet(a: _Knot, b: _Knot, speed: float) -> np.ndarray:
    """p'..p'''' of straight flight from ``a`` to ``b`` at ``speed``: (v u, 0, 0, 0)."""
    d = b.p - a.p
    jet = np.zeros((4, 3))
    jet[0] = speed * d / np.linalg.norm(d)
    return jet


def _waypoint_velocities(knots: list[_Knot], free_first: bool,
                         min_leg: float = VEL_FREE_LEG) -> dict[int, np.ndarray]:
    """Velocity constraints at the intermediate waypoint knots of a sparse mission.

    An intermediate waypoint whose legs both last at least ``min_leg`` is passed at the mean
    of their speeds along the bisector of the incoming and outgoing leg directions (docs/missions.md);
    a loiter's entry knot after such a leg at the circle's velocity.
    Waypoints next to a shorter leg (a densely sampled path, the shipped missions) keep the spline's
    free velocity, and so does a turn back of more than about 170 degrees (no bisector).
    ``free_first``: leave knot 1 (the first waypoint after a start state) free.
    """
    out: dict[int, np.ndarray] = {}
    for i in range(1, len(knots) - 1):
        k = knots[i]
        if (i == 1 and free_first) or k.t - knots[i - 1].t < min_leg:
            continue
        if k.tangent is not None:  # a loiter entered along its circle after a long leg
            out[i] = k.tangent
            continue
        if not k.waypoint:
            continue
        d_in = k.p - knots[i - 1].p
        u_in = d_in / np.linalg.norm(d_in)
        nxt = knots[i + 1]
        if nxt.t - k.t < min_leg:
            continue
        d_out = nxt.p - k.p
        bis = u_in + d_out / np.linalg.norm(d_out)
        nb = float(np.linalg.norm(bis))
        if nb < 0.1:
            continue
        out[i] = 0.5 * (k.speed + nxt.speed) * bis / nb
    return out


def _reach_time(pos: PiecewisePoly, t_a: float, t_b: float, target: np.ndarray, radius: float) -> float:
    """First t in [t_a, t_b] with |p(t) - target| <= radius (t_b, where p passes the target)."""
    if radius <= 0 or t_b <= t_a:
        return t_b
    ts = np.linspace(t_a, t_b, 65)
    d = np.array([np.linalg.norm(pos.derivs(t, 0)[0] - target) for t in ts])
    inside = np.nonzero(d <= radius)[0]
    j = int(inside[0])
    if j == 0:
        return float(ts[0])
    lo, hi = ts[j - 1], ts[j]
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if np.linalg.norm(pos.derivs(mid, 0)[0] - target) <= radius:
            hi = mid
        else:
            lo = mid
    return float(hi)


def build_reference(
    items: list[MissionItem] | tuple[MissionItem, ...],
    home: Home,
    airframe: Airframe,
    start: FlatOutput | None = None,
    t0: float = 0.0,
    *,
    cruise_speed: float = DEFAULT_CRUISE_SPEED,
    loiter_radius: float = DEFAULT_LOITER_RADIUS,
    home_item: bool = False,
    check: bool = True,
) -> MissionReference:
    """The flat reference that flies ``items`` (docs/missions.md), starting at ``t0``.

    Without ``start`` the reference starts at the first waypoint with the derivatives the spline
    chooses (natural end conditions); with ``start`` it starts from that flat state, continuous up
    to p'''' and psi''. ``home_item``: ``items[0]`` is the home position (ArduPilot/MAVProxy
    convention) and is not flown. Raises ``MissionError`` naming the item that cannot be flown.
    """
    items = list(items)
    if not items:
        raise MissionError(None, "the mission has no items")
    check_sequence(items)
    if not (cruise_speed > 0 and math.isfinite(cruise_speed)):
        raise MissionError(None, f"cruise speed must be positive, got {cruise_speed}")
    by_seq = {it.seq: it for it in items}
    reached: dict[int, float] = {}
    accept: dict[int, tuple[int, float]] = {}  # waypoint seq -> (knot index, acceptance radius)
    fly = items
    if home_item:
        reached[items[0].seq] = t0
        fly = items[1:]
    speed = cruise_speed
    knots: list[_Knot] = []
    pending: list[int] = []  # DO items executed when the next position is reached... or now
    end_circle: tuple | None = None  # (center, radius, direction, seq) of a LOITER_UNLIM
    if start is not None:
        sp0 = np.asarray(start.p, dtype=float)
        if sp0.shape != (5, 3) or np.asarray(start.psi).shape != (3,) or not (
                np.all(np.isfinite(sp0)) and np.all(np.isfinite(start.psi))):
            raise MissionError(None, "start must be a finite FlatOutput with p of shape (5, 3), psi (3,)")
        knots.append(_Knot(t0, sp0[0].copy(), float(start.psi[0]), None))
    first_leg = True

    def leg_time(p_to: np.ndarray, item: MissionItem) -> float:
        nonlocal first_leg
        prev = knots[-1].p
        dist = float(np.linalg.norm(p_to - prev))
        if dist < 1e-3:
            raise MissionError(item.seq, f"{item.describe()} is at the previous position "
                               f"({dist:.3g} m away): a leg needs length")
        extra = 0.0
        if first_leg and start is not None:
            v = np.asarray(start.p[1], dtype=float)
            if np.linalg.norm(v) > 1e-6:
                c = float(np.dot(v, p_to - prev)) / (np.linalg.norm(v) * dist)
                ang = math.acos(max(-1.0, min(1.0, c)))
                extra = loiter_radius * (ang - math.sin(ang))  # an arc then a line, vs the chord
        first_leg = False
        return (dist + extra) / speed

    open_loiter: tuple | None = None  # a LOITER_TURNS whose exit depends on the next position

    def leave_loiter(lo: tuple, target: np.ndarray) -> None:
        """Continue the finished loiter to the tangent point that faces ``target`` (the exit)."""
        center, radius, direction, z, ph_end, heading_end, seq, sp_lo = lo
        rel = target[:2] - center
        dist = float(np.hypot(*rel))
        if dist <= radius * 1.001:
            return  # the next position is on or inside the circle: leave where the turns end
        beta = math.atan2(rel[1], rel[0])
        ph_x = None
        for s_ in (1.0, -1.0):
            ph = beta + s_ * math.acos(radius / dist)
            tp = center + radius * np.array([math.cos(ph), math.sin(ph)])
            if float(np.dot(target[:2] - tp, direction * np.array([-math.sin(ph), math.cos(ph)]))) > 0:
                ph_x = ph
        assert ph_x is not None
        extra = (direction * (ph_x - ph_end)) % (2.0 * math.pi)
        n_x = int(math.ceil(extra / (2.0 * math.pi / LOITER_KNOTS_PER_TURN) - 1e-9))
        if n_x == 0:
            return
        knots[-1].seq = None
        dphi = extra / n_x
        for k in range(1, n_x + 1):
            ph = ph_end + direction * k * dphi
            p = np.array([center[0] + radius * math.cos(ph), center[1] + radius * math.sin(ph), z])
            knots.append(_Knot(knots[-1].t + radius * dphi / sp_lo, p, heading_end + direction * k * dphi,
                               seq if k == n_x else None, sp_lo))
        reached[seq] = knots[-1].t

    for it in fly:
        if end_circle is not None:
            raise MissionError(it.seq, f"{it.describe()} follows the MAV_CMD_NAV_LOITER_UNLIM of seq "
                               f"{end_circle[3]} and would never be reached")
        if it.command not in SUPPORTED_COMMANDS:
            names = ", ".join(f"{command_name(c)} ({c})" for c in SUPPORTED_COMMANDS)
            raise MissionError(it.seq, f"{it.describe()} is not supported; supported commands: {names}")
        if it.command == MAV_CMD_DO_CHANGE_SPEED:
            kind = it.param1
            if kind not in (0.0, 1.0):
                raise MissionError(it.seq, f"{it.describe()}: speed type param1 = {kind:g} is not "
                                   "supported (0 airspeed or 1 ground speed; no wind: the same)")
            if math.isnan(it.param2) or it.param2 == -1.0:
                pass  # "no change"
            elif it.param2 > 0 and math.isfinite(it.param2):
                speed = float(it.param2)
            else:
                raise MissionError(it.seq, f"{it.describe()}: speed param2 = {it.param2:g} m/s must be "
                                   "positive (or -1 for no change)")
            if knots:
                reached[it.seq] = knots[-1].t
            else:
                pending.append(it.seq)
            continue
        # A navigation item: a position.
        if it.autocontinue == 0:
            raise MissionError(it.seq, f"{it.describe()}: autocontinue = 0 (stop and wait) is not "
                               "supported: the reference flies through at speed")
        pos = item_position(it, home)
        if open_loiter is not None:
            leave_loiter(open_loiter, pos)
            open_loiter = None
        if it.command == MAV_CMD_NAV_WAYPOINT:
            if not (math.isnan(it.param1) or it.param1 == 0.0):
                raise MissionError(it.seq, f"{it.describe()}: hold time param1 = {it.param1:g} s is not "
                                   "supported (a flying wing cannot hold a point; use a loiter)")
            acc = 0.0 if math.isnan(it.param2) else it.param2
            if acc < 0:
                raise MissionError(it.seq, f"{it.describe()}: acceptance radius param2 = {acc:g} m "
                                   "must not be negative")
            yaw = it.param4
            psi = math.nan if math.isnan(yaw) else yaw_deg_to_psi(yaw)
            if not knots:
                knots.append(_Knot(t0, pos, psi, it.seq))
                reached[it.seq] = t0
            else:
                t = knots[-1].t + leg_time(pos, it)
                knots.append(_Knot(t, pos, psi, it.seq, speed, True))
                reached[it.seq] = t
                accept[it.seq] = (len(knots) - 1, acc)
            for s in pending:
                reached[s] = t0
            pending.clear()
            continue
        # Loiters: param3 radius (> 0 clockwise, < 0 counter-clockwise, 0 default), around pos.
        if not knots:
            raise MissionError(it.seq, f"{it.describe()}: a mission flown without a start state must "
                               "begin with a MAV_CMD_NAV_WAYPOINT")
        rad = it.param3
        if math.isnan(rad):
            rad = 0.0
        direction = -1 if rad > 0 else 1
        radius = abs(rad) if rad != 0 else loiter_radius
        center = pos[:2]
        prev = knots[-1].p
        rel = prev[:2] - center
        dist = float(np.hypot(*rel))
        if dist > radius:
            beta = math.atan2(rel[1], rel[0])
            ph_in = None
            for s_ in (1.0, -1.0):
                ph = beta + s_ * math.acos(radius / dist)
                tp = center + radius * np.array([math.cos(ph), math.sin(ph)])
                e_phi = direction * np.array([-math.sin(ph), math.cos(ph)])
                if float(np.dot(tp - prev[:2], e_phi)) >= 0:
                    ph_in = ph
            assert ph_in is not None
        elif dist > 1e-6:
            ph_in = math.atan2(rel[1], rel[0])
        else:
            raise MissionError(it.seq, f"{it.describe()}: the previous position is the loiter center")
        entry = np.array([center[0] + radius * math.cos(ph_in), center[1] + radius * math.sin(ph_in),
                          pos[2]])
        heading = ph_in + direction * math.pi / 2
        t_in = knots[-1].t + leg_time(entry, it)
        knots.append(_Knot(t_in, entry, heading, None, speed, False,
                           speed * np.array([math.cos(heading), math.sin(heading), 0.0])))
        if it.command == MAV_CMD_NAV_LOITER_UNLIM:
            knots[-1].seq = it.seq
            reached[it.seq] = t_in
            end_circle = (center, radius, direction, it.seq, ph_in, speed)
            continue
        turns = it.param1
        if not (turns > 0 and math.isfinite(turns)):
            raise MissionError(it.seq, f"{it.describe()}: turns param1 = {turns:g} must be positive")
        n = max(2, int(math.ceil(turns * LOITER_KNOTS_PER_TURN)))
        dphi = 2.0 * math.pi * turns / n
        for k in range(1, n + 1):
            ph = ph_in + direction * k * dphi
            p = np.array([center[0] + radius * math.cos(ph), center[1] + radius * math.sin(ph), pos[2]])
            knots.append(_Knot(knots[-1].t + radius * dphi / speed, p,
                               heading + direction * k * dphi, it.seq if k == n else None, speed))
        reached[it.seq] = knots[-1].t
        open_loiter = (center, radius, direction, pos[2], ph_in + direction * n * dphi,
                       heading + direction * n * dphi, it.seq, speed)
    if not knots:
        raise MissionError(None, "the mission has no navigation item (no position to fly to)")
    for s in pending:
        reached[s] = t0
    if len(knots) < 2:
        raise MissionError(knots[0].seq, "the mission has a single position and no start state: "
                           "nothing to fly (give a start state or a second waypoint)")

    def _assemble(knots: list[_Knot], reached: dict[int, float], free_first: bool,
                  min_leg: float) -> MissionReference:
        times = np.array([k.t for k in knots])
        P = np.array([k.p for k in knots])
        end_p = end_psi_d = None
        zero_psi = np.zeros((2, 1))
        circle = end_circle
        if circle is None and knots[-1].waypoint and times[-1] - times[-2] >= min_leg:
            d_last = knots[-1].p[:2] - knots[-2].p[:2]
            if math.isnan(knots[-1].psi) and np.linalg.norm(d_last) > 1e-3:
                # A sparse mission ends on the end loiter (counter-clockwise, tangent to the last leg's
                # horizontal direction, at its speed): the last waypoint is that circle's entry, with
                # the circle's jet (the loiter's turn starts at the waypoint, no join after it).
                hd = math.atan2(d_last[1], d_last[0])
                c_end = knots[-1].p[:2] + loiter_radius * np.array([-math.sin(hd), math.cos(hd)])
                circle = (c_end, loiter_radius, 1, knots[-1].seq, hd - math.pi / 2, knots[-1].speed)
            else:  # an explicit yaw: end in straight flight along the last leg, then the join
                end_p, end_psi_d = _straight_jet(knots[-2], knots[-1], knots[-1].speed), zero_psi
        if circle is not None:
            center, radius, direction, seq_u, ph_in, sp_u = circle
            pe, psie = _circle_jet(center, radius, direction, sp_u, P[-1, 2], ph_in, 0.0)
            end_p, end_psi_d = pe[1:5], psie[1:3].reshape(2, 1)
        start_p = start_psi_d = None
        if start is not None:
            start_p, start_psi_d = np.asarray(start.p)[1:5], np.asarray(start.psi)[1:3].reshape(2, 1)
        elif times[1] - times[0] >= min_leg and knots[1].waypoint:
            # A sparse mission without a start state starts at its first leg's speed along that leg.
            start_p = _straight_jet(knots[0], knots[1], knots[1].speed)[:1]
        pos_poly = solve_qp_spline(times, P, start=start_p, end=end_p,
                                   velocities=_waypoint_velocities(knots, free_first, min_leg))
        # Yaw knots: explicit yaws as given; NaN ones along the path's horizontal velocity, sampled at
        # the knot and every PSI_SAMPLE_DT inside the leg into it (so the yaw follows the heading
        # between waypoints too). Each knot is unwrapped onto the shortest turn from the previous one.
        psi_t: list[float] = []
        psi_v: list[float] = []
        prev_psi: float | None = None

        def heading_at(t: float, fallback: float | None) -> float:
            v = pos_poly.derivs(t, 1)[1]
            if math.hypot(v[0], v[1]) > 0.5:
                return math.atan2(v[1], v[0])
            return fallback if fallback is not None else 0.0

        for i, k in enumerate(knots):
            if math.isnan(k.psi) and i > 0:
                n_in = int(math.floor((k.t - knots[i - 1].t) / PSI_SAMPLE_DT - 1e-9))
                for m in range(1, n_in + 1):
                    t_m = knots[i - 1].t + m * (k.t - knots[i - 1].t) / (n_in + 1)
                    val = heading_at(t_m, prev_psi)
                    val = val if prev_psi is None else prev_psi + _wrap(val - prev_psi)
                    psi_t.append(t_m)
                    psi_v.append(val)
                    prev_psi = val
            val = heading_at(k.t, prev_psi) if math.isnan(k.psi) else k.psi
            if prev_psi is not None and not (i == 0 and start is not None):
                val = prev_psi + _wrap(val - prev_psi)
            psi_t.append(k.t)
            psi_v.append(val)
            prev_psi = val
        psis = np.array(psi_v)
        psi_poly = solve_qp_spline(np.array(psi_t), psis.reshape(-1, 1), degree=5, continuity=4,
                                   weights={2: TAU_C**-2, 3: 1.0},
                                   start=start_psi_d, end=end_psi_d)
        # Reach times: acceptance radius on the leg into a waypoint.
        for seq, (i, acc) in accept.items():
            reached[seq] = _reach_time(pos_poly, float(times[i - 1]), float(times[i]), P[i], acc)
        reached = dict(sorted(reached.items()))
        last_seq = items[-1].seq
        # The end: the LOITER_UNLIM circle, or a loiter tangent to the last leg (counter-clockwise).
        t_end = float(times[-1])
        if circle is not None:
            center, radius, direction, seq_u, ph_in, sp_u = circle
            end_loiter = LoiterReference(np.asarray(center, dtype=float), radius, sp_u, float(P[-1, 2]),
                                         direction, t_end, t_end, ph_in, float(psis[-1]))
        else:
            jet_p = pos_poly.derivs(t_end, 4)
            jet_psi = psi_poly.derivs(t_end, 2)[:, 0]
            vh = jet_p[1, :2]
            heading = math.atan2(vh[1], vh[0]) if np.linalg.norm(vh) > 0.5 else float(jet_psi[0])
            center = jet_p[0, :2] + loiter_radius * np.array([-math.sin(heading), math.cos(heading)])
            end_loiter = None
        if end_loiter is None:
            # Flown at the speed the mission ends with (no speed change in the join; at least a
            # quarter of the cruise speed), else a little faster: speeding up needs thrust, slowing
            # down in level flight needs reverse thrust.
            v_end = max(float(np.linalg.norm(jet_p[1])), 0.25 * cruise_speed)
            first_exc: MissionError | None = None
            for v_loiter in (v_end, 1.1 * v_end, 1.25 * v_end):
                try:
                    end_loiter = loiter_reference(center, loiter_radius, v_loiter, float(jet_p[0, 2]),
                                                  airframe,
                                                  start=FlatOutput(jet_p, jet_psi), t0=t_end, seq=last_seq)
                    break
                except MissionError as exc:
                    first_exc = first_exc or exc
            else:
                assert first_exc is not None
                raise MissionError(last_seq, f"after the mission's end: {first_exc.message}")
        ref = MissionReference(items, pos_poly, psi_poly, reached, end_loiter, t0, [k.seq for k in knots])
        if check:
            _check_feasible(ref, t0, t_end, airframe, times, _leg_error(by_seq, knots))
        return ref
    # The spline is tried as documented first; if it is not feasible, with the first waypoint after
    # a start state left free, then with the velocity constraints at every waypoint however short
    # its legs, then (a mission of waypoints only) with every leg flown slower (docs/missions.md,
    # "Sparse missions"). The first feasible one is the reference; else the first error is raised.
    firsts = [False, True] if start is not None else [False]
    variants = [(1.0, ff, VEL_FREE_LEG) for ff in firsts] + [(1.0, ff, 0.0) for ff in firsts]
    if end_circle is None and all(k.waypoint for k in knots[1 if start is not None else 0:]):
        variants += [(f, ff, VEL_FREE_LEG) for f in STRETCH_FACTORS for ff in firsts]
    orig_knots, orig_reached = knots, dict(reached)
    failure: MissionError | None = None
    for stretch, free_first, min_leg in variants:
        knots = [_Knot(t0 + stretch * (k.t - t0), k.p, k.psi, k.seq, k.speed / stretch, k.waypoint,
                       None if k.tangent is None else k.tangent / stretch) for k in orig_knots]
        reached = {s: t0 + stretch * (t - t0) for s, t in orig_reached.items()}
        try:
            return _assemble(knots, reached, free_first, min_leg)
        except MissionError as exc:
            failure = failure or exc
    assert failure is not None
    raise failure
