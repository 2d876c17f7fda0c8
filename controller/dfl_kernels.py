"""Compiled (numba) numerics of one DFL step (``controller.dfl``): the measured part of the jet w,
the affine inverse equations, RIM's explicit solve and eq (21), the virtual and flat input, and
NIM's residual and its compiled Newton-Raphson (``nim_newton``; scipy's ``root`` on the same
residual is the reference variant).

w = (vx, vy, vz, psi, phi, theta, dpsi, dphi, dtheta, x'', y'', z'', x''', y''', z''') as in
``controller.dfl``. An inverse is described by one index array ``spec`` (``inverse_spec``): into w
and into the rows (A, B, C, D) of the equations, its explicit unknowns ``expl`` and their rows
``expl_rows``, the proxy ``lam`` and its rows ``k_rows``, every other entry ``rest`` of w and
gamma's entries. The kernels called from Python write their
arrays into arguments the caller allocates (a returned array costs more to hand back than to
allocate) and return status codes, leaving the messages to ``controller.dfl``; a division by
zero in the generated equations raises ZeroDivisionError as in Python. The same IEEE operations
as the numpy code they replace (no fastmath); sums of products may be ordered differently
(last-digit differences).
"""

from __future__ import annotations

from math import cos, isinf, isnan, pi, sin, sqrt

import numpy as np
from numba import njit, types

from tailsitter_sitl.controller import _flat_codegen as gen
from tailsitter_sitl.controller import flat_kernels
from tailsitter_sitl.vehicle.jit import A1, A2, F8, I1, I8, precompile
from tailsitter_sitl.vehicle.kernels import DRAG, GIMBAL_EPS, KL, WASH, G, M, euler_accels, xi_dot_into

OK = 0
GIMBAL_LOCK = 1  # cos(phi) = 0 in the measured state
DOMAIN = 4  # an infinite angle in the measured state (math.cos raises there)
SINGULAR = 2  # a small_inverse block is singular (det returned)
NOT_FINITE = 3  # the flat input is not finite (or a NIM iterate)
UNCONVERGED = 5  # NIM's Newton-Raphson did not reach its tolerance within its step limit
# Statuses >= FLAT are flat_kernels statuses + FLAT: Upsilon is undefined at the jet.
FLAT = 10
# RIM on Upsilon's thrusts (eq (P12)): a proxy whose residual max |F| exceeds this (N) is re-seeded
# from NIM's root (counted in ``DFL.ups_restarts``); nominally |F| stays below 1e-3 N.
UPSILON_RESEED = 1.0
# RIM's proxy: re-seeded by a numerical solve where |k''| exceeds this (controller.dfl, docs/controllers.md).
RIM_RESEED = 20.0

PSI, THETA = 0, 1


def inverse_spec(which: int, expl: list[int], expl_rows: list[int], lam: list[int], k_rows: list[int],
                 rest: list[int], gamma: list[int]) -> np.ndarray:
    """The index array of an inverse: [which, n, m, expl (n), expl_rows (n), lam (m), k_rows (m),
    rest (15 - n - m), gamma (2)]."""
    return np.array([which, len(expl), len(lam), *expl, *expl_rows, *lam, *k_rows, *rest, *gamma],
                    dtype=np.int64)


@njit(cache=True)
def _parts(spec: np.ndarray):
    """(which, expl, expl_rows, lam, k_rows, rest, gamma) views of an ``inverse_spec`` array."""
    n, m = spec[1], spec[2]
    a = 3
    expl, expl_rows = spec[a:a + n], spec[a + n:a + 2 * n]
    lam, k_rows = spec[a + 2 * n:a + 2 * n + m], spec[a + 2 * n + m:a + 2 * n + 2 * m]
    b = a + 2 * n + 2 * m
    return spec[0], expl, expl_rows, lam, k_rows, spec[b:b + 15 - n - m], spec[b + 15 - n - m:]


@njit(cache=True)
def measured(xi: np.ndarray, gamma: np.ndarray, gamma_idx: np.ndarray, w: np.ndarray) -> int:
    """w (15, zeros on entry) = v, angles and angle rates from the state, gamma at ``gamma_idx``."""
    if isinf(xi[3]) or isinf(xi[4]) or isinf(xi[5]):
        return DOMAIN
    if abs(cos(xi[4])) < GIMBAL_EPS:
        return GIMBAL_LOCK
    w[0], w[1], w[2] = xi[6], xi[7], xi[8]
    w[3], w[4], w[5] = xi[3], xi[4], xi[5]
    cph = cos(xi[4])
    cth, sth = cos(xi[5]), sin(xi[5])
    dpsi = (-sth * xi[9] + cth * xi[11]) / cph
    w[6], w[7], w[8] = dpsi, cth * xi[9] + sth * xi[11], xi[10] - sin(xi[4]) * dpsi
    for i in range(gamma_idx.shape[0]):
        w[gamma_idx[i]] = gamma[i]
    return OK


@njit(cache=True)
def air(vx: float, vy: float, vz: float, prm: np.ndarray) -> tuple[float, float, float, float]:
    """(v, k_L) on which the generated equations are evaluated: as given, except a still vehicle
    (|v| below flat_kernels.SPEED_EPS) on the propwash model, where k_L |v| v and its first
    derivative vanish: k_L = 0 on a stand-in unit velocity (eq (P7), as ``flat_kernels._air``)."""
    if prm[WASH] != 0.0 and vx * vx + vy * vy + vz * vz < flat_kernels.SPEED_EPS**2:
        return 1.0, 0.0, 0.0, 0.0
    return vx, vy, vz, prm[KL]


@njit(cache=True)
def equations(w: np.ndarray, prm: np.ndarray, Gv: np.ndarray, J: np.ndarray) -> None:
    """Residuals (A, B, C, D) into ``Gv`` (4,) and their Jacobian w.r.t. w into ``J`` (4, 15)."""
    vx, vy, vz, kL = air(w[0], w[1], w[2], prm)
    out = gen.inverse_equations(vx, vy, vz, w[3], w[4], w[5], w[6], w[7], w[8], w[9], w[10],
                                w[11], w[12], w[13], w[14], prm[M], prm[G], kL)
    for i in range(4):
        Gv[i] = out[i]
        for j in range(15):
            J[i, j] = out[4 + 15 * i + j]


@njit(cache=True)
def block(A: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """A[np.ix_(rows, cols)]."""
    out = np.empty((rows.shape[0], cols.shape[0]))
    for i in range(rows.shape[0]):
        for j in range(cols.shape[0]):
            out[i, j] = A[rows[i], cols[j]]
    return out


@njit(cache=True)
def matvec(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    out = np.zeros(A.shape[0])
    for i in range(A.shape[0]):
        for j in range(A.shape[1]):
            out[i] += A[i, j] * x[j]
    return out


@njit(cache=True)
def matmul(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    out = np.zeros((A.shape[0], B.shape[1]))
    for i in range(A.shape[0]):
        for j in range(B.shape[1]):
            for k in range(A.shape[1]):
                out[i, j] += A[i, k] * B[k, j]
    return out


@njit(cache=True)
def small_inverse(Mx: np.ndarray) -> tuple[bool, float, np.ndarray]:
    """(regular, det, inverse) of a 1x1, 2x2 or 3x3 matrix in closed form (as
    the closed forms of the DFL before its port; det is M[0, 0] for 1x1)."""
    n = Mx.shape[0]
    inv = np.zeros((n, n))
    scale = 0.0
    for i in range(n):
        for j in range(n):
            v = abs(Mx[i, j])
            if isnan(v) or v > scale:
                scale = v
    if n == 1:
        d = Mx[0, 0]
        if not abs(d) > 1e-12 * max(scale, 1e-300) or d == 0.0:
            return False, d, inv
        inv[0, 0] = 1.0 / d
        return True, d, inv
    if n == 2:
        a, b, c, d = Mx[0, 0], Mx[0, 1], Mx[1, 0], Mx[1, 1]
        det = a * d - b * c
        if not abs(det) > 1e-12 * scale * scale:
            return False, det, inv
        inv[0, 0], inv[0, 1], inv[1, 0], inv[1, 1] = d / det, -b / det, -c / det, a / det
        return True, det, inv
    a, b, c, d, e, f, g, h, i = (Mx[0, 0], Mx[0, 1], Mx[0, 2], Mx[1, 0], Mx[1, 1], Mx[1, 2],
                                 Mx[2, 0], Mx[2, 1], Mx[2, 2])
    A, B, C = e * i - f * h, -(d * i - f * g), d * h - e * g
    det = a * A + b * B + c * C
    if not abs(det) > 1e-12 * scale**3:
        return False, det, inv
    inv[0, 0], inv[0, 1], inv[0, 2] = A / det, -(b * i - c * h) / det, (b * f - c * e) / det
    inv[1, 0], inv[1, 1], inv[1, 2] = B / det, (a * i - c * g) / det, -(a * f - c * d) / det
    inv[2, 0], inv[2, 1], inv[2, 2] = C / det, -(a * h - b * g) / det, (a * e - b * d) / det
    return True, det, inv


@njit(cache=True)
def det(Mx: np.ndarray) -> float:
    """Determinant by LU with partial pivoting (as LAPACK's getrf, to rounding)."""
    n = Mx.shape[0]
    A = Mx.copy()
    out = 1.0
    for k in range(n):
        p = k
        for i in range(k + 1, n):
            if abs(A[i, k]) > abs(A[p, k]):
                p = i
        if A[p, k] == 0.0:
            return 0.0
        if p != k:
            for j in range(n):
                A[k, j], A[p, j] = A[p, j], A[k, j]
            out = -out
        out *= A[k, k]
        for i in range(k + 1, n):
            f = A[i, k] / A[k, k]
            for j in range(k + 1, n):
                A[i, j] -= f * A[k, j]
    return out


@njit(cache=True)
def conditioning(J: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> float:
    """|det| of the block J[rows, cols] with its columns scaled to unit norm (0 if one is 0)."""
    B = block(J, rows, cols)
    for j in range(B.shape[1]):
        s = 0.0
        for i in range(B.shape[0]):
            s += B[i, j] * B[i, j]
        norm = sqrt(s)
        if not norm > 0:
            return 0.0
        for i in range(B.shape[0]):
            B[i, j] /= norm
    return abs(det(B))


@njit(cache=True)
def rim_solve(w: np.ndarray, lam: np.ndarray, spec: np.ndarray, prm: np.ndarray, k2: np.ndarray,
              dk: np.ndarray, J: np.ndarray, Fa_inv: np.ndarray) -> tuple[int, float]:
    """eq (18) into w (the proxy at ``lam_idx``, zeta' solved exactly from the explicit rows),
    filling k'', d k''/d lambda, J at the solution and the inverse of the explicit block:
    (status, det of the explicit block)."""
    _, expl, expl_rows, lam_idx, k_rows, _, _ = _parts(spec)
    for i in range(lam_idx.shape[0]):
        w[lam_idx[i]] = lam[i]
    Gv = np.empty(4)
    equations(w, prm, Gv, J)
    # The explicit equations are affine in zeta' with a block Fa that does not depend on zeta':
    # one linear solve is exact.
    regular, d, inv = small_inverse(block(J, expl_rows, expl))
    if not regular:
        return SINGULAR, d
    Fa_inv[:, :] = inv
    delta = matvec(Fa_inv, Gv[expl_rows])
    for i in range(expl.shape[0]):
        w[expl[i]] += -delta[i]
    # The Jacobian's state columns do depend on zeta': evaluate them at the solution.
    equations(w, prm, Gv, J)
    k2[:] = Gv[k_rows]
    # d zeta'/d lambda from the explicit equations, then the total d k''/d lambda.
    dzeta_dlam = matmul(Fa_inv, block(J, expl_rows, lam_idx))
    dk[:, :] = block(J, k_rows, lam_idx) - matmul(block(J, k_rows, expl), dzeta_dlam)
    return OK, d


@njit(cache=True)
def input_jet(xi: np.ndarray, w: np.ndarray, ref_p: np.ndarray, ref_psi: np.ndarray, K: np.ndarray,
              k_psi0: float, k_psi1: float) -> tuple[np.ndarray, np.ndarray]:
    """eq (13) and eq (14): the jet (p, p', p'', p''', nu) (5 x 3) and (psi, psi', nu_psi) on which
    Upsilon gives the input (eq (15))."""
    p = np.empty((5, 3))
    for j in range(3):
        p[0, j], p[1, j], p[2, j], p[3, j] = xi[j], w[j], w[9 + j], w[12 + j]
    for i in range(3):
        s = 0.0
        for k in range(4):
            s += K[i, k] * (p[k, i] - ref_p[k, i])
        p[4, i] = ref_p[4, i] - s
    dpsi_err = ((xi[3] - ref_psi[0] + pi) % (2 * pi)) - pi
    nu_psi = ref_psi[2] - k_psi0 * dpsi_err - k_psi1 * (w[6] - ref_psi[1])
    return p, np.array([xi[3], w[6], nu_psi])


@njit(cache=True)
def _thrusts_nim(demand: np.ndarray, prm: np.ndarray, Tv: np.ndarray, info: np.ndarray) -> int:
    """NIM for Upsilon's thrusts (eq (P12)): the compiled Newton from the previous step's thrusts
    ``Tv`` (NaN: none), once more from the drag-free thrusts of eq (P8) where that fails; the root
    into Tv, info[0] the Newton steps of both, info[1] max |F|, info[2] 1 where restarted."""
    T0, sol, it = Tv.copy(), np.empty(2), np.empty(2)
    info[0], info[2] = 0.0, 0.0
    status = flat_kernels.UNCONVERGED
    if not (isnan(T0[0]) or isnan(T0[1])):
        status = flat_kernels.drag_newton(T0, demand, prm, sol, it)
        info[0] = it[0]
    if status != flat_kernels.OK:
        flat_kernels.drag_start(demand, prm, T0)
        status = flat_kernels.drag_newton(T0, demand, prm, sol, it)
        info[0] += it[0]
        info[2] = 1.0
    info[1] = it[1]
    if status == flat_kernels.OK:
        Tv[:] = sol
    return status


@njit(cache=True)
def _thrusts_rim(p: np.ndarray, psi: np.ndarray, demand: np.ndarray, prm: np.ndarray, coef: np.ndarray,
                 lam: np.ndarray, applied: np.ndarray, info: np.ndarray) -> int:
    """RIM for Upsilon's thrusts (eq (18) to eq (21) on eq (P12)). The thrusts are the drag-free
    ones of eq (P8), exact on each step's demand (eq (18)'s explicit part), plus the proxy lambda (2,)
    for the part that has no closed form (what the elevon drag adds). ``applied`` = eq (P8) + lambda,
    its residual k'' = F (eq (19)) into info[1] (max |F|) and info[3] (the yaw row); then lambda is
    advanced over the hold interval: F predicted one interval ahead with lambda held (the jet by its
    chain with nu and nu_psi held), one Newton step on dF/dlambda there so that F decays as
    exp(-alpha dt) per step (eq (20), eq (21)). ``coef`` = (1 - exp(-alpha dt), dt, damping)."""
    F, Jm, T0 = np.empty(2), np.empty((2, 2)), np.empty(2)
    flat_kernels.drag_start(demand, prm, T0)
    applied[0], applied[1] = T0[0] + lam[0], T0[1] + lam[1]
    status = flat_kernels.drag_residual(applied, demand, prm, F, Jm)
    if status != flat_kernels.OK:
        return status
    info[0], info[1], info[2], info[3] = 0.0, max(abs(F[0]), abs(F[1])), 0.0, F[1]
    dt = coef[1]
    p1, psi1 = np.empty((5, 3)), np.empty(3)
    for j in range(3):  # the jet one interval ahead, its fourth derivative nu held (eq (13))
        for k in range(5):
            acc, fac = 0.0, 1.0
            for i in range(k, 5):
                acc += p[i, j] * fac
                fac *= dt / (i - k + 1)
            p1[k, j] = acc
    psi1[0] = psi[0] + dt * psi[1] + 0.5 * dt * dt * psi[2]
    psi1[1], psi1[2] = psi[1] + dt * psi[2], psi[2]
    demand1, F1, T1 = np.empty(5), np.empty(2), np.empty(2)
    status = flat_kernels.input_demand(p1, psi1, prm, demand1)
    if status != flat_kernels.OK:
        return status
    flat_kernels.drag_start(demand1, prm, T1)
    T1[0] += lam[0]
    T1[1] += lam[1]
    status = flat_kernels.drag_residual(T1, demand1, prm, F1, Jm)
    if status != flat_kernels.OK:
        return status
    step = np.empty(2)
    for i in range(2):
        step[i] = F1[i] - (1.0 - coef[0]) * F[i]
    lam_out = np.empty(2)
    status, _ = _damped_step(lam.copy(), Jm, step, coef[2], lam_out)
    if status != OK:
        return flat_kernels.UNCONVERGED
    lam[:] = lam_out
    return flat_kernels.OK


@njit(cache=True)
def feedback(xi: np.ndarray, w: np.ndarray, ref_p: np.ndarray, ref_psi: np.ndarray, K: np.ndarray,
             k_psi0: float, k_psi1: float, prm: np.ndarray, u_min: np.ndarray, u_max: np.ndarray,
             u: np.ndarray, nu: np.ndarray, Tv: np.ndarray, rim: bool, coef: np.ndarray,
             info: np.ndarray) -> int:
    """eq (13), eq (14) and eq (15): u (4) = Upsilon on the jet of ``input_jet``, clipped to the limits, and
    nu (3); a status >= FLAT where Upsilon is undefined there. With elevon drag (eq (P12)) the thrusts
    are NIM's root from ``Tv`` (``rim`` False) or eq (P8) plus RIM's proxy ``Tv``, advanced in place
    (``_drag_feedback``; NaN: none yet); ``info`` (9): 0-3 as ``_thrusts_nim`` / ``_thrusts_rim``, 4-8
    the demand of ``flat_kernels.input_demand``."""
    p, psi = input_jet(xi, w, ref_p, ref_psi, K, k_psi0, k_psi1)
    nu[:] = p[4]
    if prm[DRAG] != 0.0:
        status = _drag_feedback(p, psi, prm, Tv, rim, coef, info, u)
    else:
        status = flat_kernels.flat_input(p, psi, prm, u)
    if status != flat_kernels.OK:
        return FLAT + status
    for i in range(4):
        if isnan(u[i]) or isinf(u[i]):
            return NOT_FINITE
    for i in range(4):
        u[i] = min(max(u[i], u_min[i]), u_max[i])
    return OK


@njit(cache=True)
def _drag_feedback(p: np.ndarray, psi: np.ndarray, prm: np.ndarray, Tv: np.ndarray, rim: bool,
                   coef: np.ndarray, info: np.ndarray, u: np.ndarray) -> int:
    """Upsilon with elevon drag on the jet (p, psi): the thrusts by NIM (``Tv`` its last root) or RIM
    (``Tv`` its proxy lambda, ``_thrusts_rim``), then the elevons (eq (P13)) from the thrusts applied.
    RIM's proxy starts, and is re-seeded where its residual exceeds UPSILON_RESEED, on NIM's root."""
    demand = info[4:9]  # (T, tau_x, tau_y, tau_z, v_x |v|) kept for the caller
    status = flat_kernels.input_demand(p, psi, prm, demand)
    if status != flat_kernels.OK:
        return status
    applied = np.empty(2)
    if rim and not (isnan(Tv[0]) or isnan(Tv[1])):
        lam = Tv.copy()
        status = _thrusts_rim(p, psi, demand, prm, coef, lam, applied, info)
        if status == flat_kernels.OK and info[1] <= UPSILON_RESEED:
            Tv[:] = lam
            return flat_kernels.drag_input(applied, demand, prm, u)
    if rim:  # NIM's root, from the proxy's thrusts where there is one
        T0 = np.empty(2)
        flat_kernels.drag_start(demand, prm, T0)
        root = T0 + Tv
        status = _thrusts_nim(demand, prm, root, info)
        if status != flat_kernels.OK:
            return status
        Tv[0], Tv[1] = root[0] - T0[0], root[1] - T0[1]
        info[2] = 1.0
        return flat_kernels.drag_input(root, demand, prm, u)
    status = _thrusts_nim(demand, prm, Tv, info)
    if status != flat_kernels.OK:
        return status
    return flat_kernels.drag_input(Tv, demand, prm, u)


@njit(cache=True)
def gamma_rate(which: int, gamma: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """gamma' = Gamma nu (eq (22)): Psi (x''', y''')' = (nu_x, nu_y); Theta (z'', z''')' = (z''', nu_z)."""
    if which == PSI:
        return nu[0:2].copy()
    return np.array([gamma[1], nu[2]])


@njit(cache=True)
def advance_gamma(which: int, gamma: np.ndarray, nu: np.ndarray, dt: float, out: np.ndarray) -> None:
    """out = gamma integrated exactly over a hold interval with nu held."""
    if which == PSI:
        out[0], out[1] = gamma[0] + dt * nu[0], gamma[1] + dt * nu[1]
    else:
        out[0], out[1] = gamma[0] + dt * gamma[1] + 0.5 * dt * dt * nu[2], gamma[1] + dt * nu[2]


@njit(cache=True)
def advance_lambda(xi: np.ndarray, u: np.ndarray, w: np.ndarray, nu: np.ndarray, gamma: np.ndarray,
                   k2: np.ndarray, dk: np.ndarray, J: np.ndarray, Fa_inv: np.ndarray, lam: np.ndarray,
                   spec: np.ndarray, coef: np.ndarray, prm: np.ndarray,
                   lam_out: np.ndarray) -> tuple[int, float]:
    """eq (21) over one hold interval with the damped inverse of d k''/d lambda, the new lambda
    into ``lam_out``; ``coef`` = (1 - exp(-alpha dt), dt, damping): (status, det of the damped
    normal matrix)."""
    which, expl, expl_rows, _, k_rows, rest, gamma_idx = _parts(spec)
    newton_factor, dt, damping = coef[0], coef[1], coef[2]
    xidot = np.empty(12)
    xi_dot_into(xi, u, prm, xidot)
    wdot = np.zeros(15)
    wdot[0], wdot[1], wdot[2] = xidot[6], xidot[7], xidot[8]
    wdot[3], wdot[4], wdot[5] = w[6], w[7], w[8]
    wdot[6], wdot[7], wdot[8] = euler_accels(xi[4], xi[5], w[6], w[7], w[8], xi[9], xi[11],
                                             xidot[9], xidot[10], xidot[11])
    rate = gamma_rate(which, gamma, nu)
    for i in range(gamma_idx.shape[0]):
        wdot[gamma_idx[i]] = rate[i]
    wrest = wdot[rest]
    # d/dt of zeta' with lambda held (implicit differentiation of the explicit equations), then
    # the total d/dt of k'' with lambda held: d_xi k'' xi' + d_gamma k'' gamma'.
    dzeta = -matvec(Fa_inv, matvec(block(J, expl_rows, rest), wrest))
    k2_dot = matvec(block(J, k_rows, rest), wrest) + matvec(block(J, k_rows, expl), dzeta)
    step = newton_factor * k2 + dt * k2_dot
    return _damped_step(lam, dk, step, damping, lam_out)


@njit(cache=True)
def _damped_step(lam: np.ndarray, dk: np.ndarray, step: np.ndarray, damping: float,
                 lam_out: np.ndarray) -> tuple[int, float]:
    """lam_out = lam - (M^T M + mu^2 I)^-1 M^T step, the damped (Levenberg-Marquardt) Newton step
    with M = d k''/d lambda: (status, det of the damped normal matrix)."""
    n = dk.shape[1]
    reg = matmul(dk.T.copy(), dk)
    for i in range(n):
        reg[i, i] += damping**2
    regular, d, reg_inv = small_inverse(reg)
    if not regular:
        return SINGULAR, d
    lam_out[:] = lam - matvec(reg_inv, matvec(dk.T.copy(), step))
    return OK, d


@njit(cache=True)
def nim_residual(x: np.ndarray, w: np.ndarray, idx: np.ndarray, target: np.ndarray,
                 prm: np.ndarray, r: np.ndarray, Jx: np.ndarray) -> None:
    """NIM's residual r = Xi(zeta, gamma) - xi in (phi, theta, dphi, dtheta) (theta wrapped to
    [-pi, pi)) with the unknowns ``x`` at ``idx`` of w, and its Jacobian Jx w.r.t. x."""
    ww = w.copy()
    for i in range(idx.shape[0]):
        ww[idx[i]] = x[i]
    g = prm[G]
    sgn = 1.0 if ww[11] + g > 0 else -1.0
    vx, vy, vz, kL = air(ww[0], ww[1], ww[2], prm)
    out = gen.attitude_rates_jacobian(vx, vy, vz, ww[9], ww[10], ww[11], ww[3], prm[M], g,
                                      kL, sgn, ww[12], ww[13], ww[14], ww[6])
    for i in range(4):
        r[i] = out[i] - target[i]
    r[1] = (r[1] + pi) % (2 * pi) - pi
    for i in range(4):
        for j in range(idx.shape[0]):
            Jx[i, j] = out[4 + 6 * i + idx[j] - 9]


@njit(cache=True)
def nim_newton(x0: np.ndarray, w: np.ndarray, idx: np.ndarray, target: np.ndarray, prm: np.ndarray,
               tol: np.ndarray, x: np.ndarray, r: np.ndarray) -> tuple[int, int, float]:
    """NIM as the paper's Newton-Raphson on ``nim_residual`` from ``x0`` (the previous step's
    solution): x <- x - Jx^-1 r until max |r| <= tol[0] (rad, rad/s) or the last step
    max |dx| <= tol[1] (1 + max |x|), at most tol[2] steps. The iterate into ``x``, its residual
    into ``r`` (always evaluated at the returned x): (status, Newton steps taken, max |r|); status
    OK when converged, SINGULAR where Jx is singular, NOT_FINITE where the residual is not finite,
    else UNCONVERGED."""
    n = idx.shape[0]
    Jx = np.empty((4, n))
    ftol, xtol, maxit = tol[0], tol[1], int(tol[2])
    x[:] = x0
    step = np.inf
    it = 0
    while True:
        nim_residual(x, w, idx, target, prm, r, Jx)
        res, xmax = 0.0, 0.0
        for i in range(4):
            if isnan(r[i]) or isinf(r[i]):
                return NOT_FINITE, it, np.inf
            res = max(res, abs(r[i]))
        for i in range(n):
            xmax = max(xmax, abs(x[i]))
        if res <= ftol or step <= xtol * (1.0 + xmax):
            return OK, it, res
        if it >= maxit:
            return UNCONVERGED, it, res
        regular, dx = solve_small(Jx, r.reshape((4, 1)).copy())
        if not regular:
            return SINGULAR, it, res
        step = 0.0
        for i in range(n):
            x[i] -= dx[i, 0]
            step = max(step, abs(dx[i, 0]))
        it += 1


@njit(cache=True)
def solve_small(A: np.ndarray, B: np.ndarray) -> tuple[bool, np.ndarray]:
    """(regular, X) with A X = B, Gauss-Jordan with partial pivoting (A square, small)."""
    n = A.shape[0]
    M = A.copy()
    X = B.copy()
    scale = 0.0
    for i in range(n):
        for j in range(n):
            scale = max(scale, abs(M[i, j]))
    for k in range(n):
        p = k
        for i in range(k + 1, n):
            if abs(M[i, k]) > abs(M[p, k]):
                p = i
        if not abs(M[p, k]) > 1e-13 * scale:
            return False, X
        if p != k:
            for j in range(n):
                M[k, j], M[p, j] = M[p, j], M[k, j]
            for j in range(X.shape[1]):
                X[k, j], X[p, j] = X[p, j], X[k, j]
        for i in range(n):
            if i != k:
                f = M[i, k] / M[k, k]
                for j in range(k, n):
                    M[i, j] -= f * M[k, j]
                for j in range(X.shape[1]):
                    X[i, j] -= f * X[k, j]
    for k in range(n):
        for j in range(X.shape[1]):
            X[k, j] /= M[k, k]
    return True, X


@njit(cache=True)
def _rank1_pinv(S: np.ndarray) -> np.ndarray:
    """Pseudo-inverse of a rank-1 matrix: S^T / ||S||_F^2 (0 for S = 0)."""
    s = 0.0
    for i in range(S.shape[0]):
        for j in range(S.shape[1]):
            s += S[i, j] * S[i, j]
    out = S.T.copy()
    if s > 0:
        out /= s
    return out


@njit(cache=True)
def _explicit_p2(w: np.ndarray, spec: np.ndarray, prm: np.ndarray, Gv: np.ndarray, J: np.ndarray,
                 exact: bool) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray]:
    """Psi-inverse at w (p'' entries 0; gamma and, for RIM, the proxy in place): (regular, p'',
    S = d p''/d gamma, Fa_inv). ``exact``: by the 4 x 4 solve of (A, B, C, D); else RIM's map (A,
    B, C at the proxy), whose explicit block's inverse is returned."""
    _, expl, expl_rows, lam_idx, _, _, gamma_idx = _parts(spec)
    equations(w, prm, Gv, J)
    if exact:
        unknown = np.empty(expl.shape[0] + lam_idx.shape[0], dtype=np.int64)
        unknown[:expl.shape[0]] = expl
        unknown[expl.shape[0]:] = lam_idx
        rows = np.arange(4)
        rhs = np.empty((4, 3))
        rhs[:, 0] = Gv
        rhs[:, 1:3] = block(J, rows, gamma_idx)
        regular, X = solve_small(block(J, rows, unknown), rhs)
        return regular, -X[0:3, 0].copy(), -X[0:3, 1:3].copy(), np.empty((0, 0))
    regular, _, Fa_inv = small_inverse(block(J, expl_rows, expl))
    if not regular:
        return False, np.zeros(3), np.zeros((3, 2)), Fa_inv
    p2 = -matvec(Fa_inv, Gv[expl_rows])
    S = -matmul(Fa_inv, block(J, expl_rows, gamma_idx))
    return True, p2, S, Fa_inv


@njit(cache=True)
def project_gamma(w: np.ndarray, spec: np.ndarray, prm: np.ndarray, p2_chain: np.ndarray,
                  exact: bool, gamma: np.ndarray) -> tuple[int, float]:
    """The gamma projection of the Psi-inverse (controller.dfl.DFL._project_gamma) into
    ``gamma``: the smallest change of gamma that puts the inverse's p'' at the point of the
    measured-attitude line nearest to the chain's ``p2_chain``. d p''/d gamma has rank 1 (eqs A,
    B hold no gamma), so the change is its pseudo-inverse step. (status, max |change|)."""
    _, _, _, _, _, _, gamma_idx = _parts(spec)
    Gv, J = np.empty(4), np.empty((4, 15))
    regular, p2, S, _ = _explicit_p2(w, spec, prm, Gv, J, exact)
    if not regular:
        return SINGULAR, 0.0
    d = matvec(_rank1_pinv(S), p2_chain - p2)
    change = 0.0
    for i in range(gamma_idx.shape[0]):
        gamma[i] += d[i]
        change = max(change, abs(d[i]))
    return OK, change


@njit(cache=True)
def _projected_residual(w: np.ndarray, spec: np.ndarray,
                        prm: np.ndarray) -> tuple[bool, np.ndarray, np.ndarray]:
    """RIM with the gamma projection: k'' at w (state, p'' = the chain's, gamma, proxy) after
    projecting gamma through RIM's map, and its total derivative in lambda: (regular, k'', dk)."""
    _, expl, expl_rows, lam_idx, k_rows, _, gamma_idx = _parts(spec)
    p2 = w[9:12].copy()
    w[9:12] = 0.0
    Gv, J = np.empty(4), np.empty((4, 15))
    regular, p2_map, S, Fa_inv = _explicit_p2(w, spec, prm, Gv, J, False)
    if not regular:
        return False, np.zeros(k_rows.shape[0]), np.zeros((k_rows.shape[0], lam_idx.shape[0]))
    S_pinv = _rank1_pinv(S)
    d = matvec(S_pinv, p2 - p2_map)
    for i in range(gamma_idx.shape[0]):
        w[gamma_idx[i]] += d[i]
    w[9:12] = p2
    equations(w, prm, Gv, J)
    dgamma_dlam = matmul(S_pinv, matmul(Fa_inv, block(J, expl_rows, lam_idx)))
    dk = block(J, k_rows, lam_idx) + matmul(block(J, k_rows, gamma_idx), dgamma_dlam)
    return True, Gv[k_rows].copy(), dk


@njit(cache=True)
def advance_lambda_projected(xi: np.ndarray, u: np.ndarray, w: np.ndarray, nu: np.ndarray,
                             gamma: np.ndarray, k2: np.ndarray, lam: np.ndarray, spec: np.ndarray,
                             coef: np.ndarray, prm: np.ndarray, lam_out: np.ndarray) -> tuple[int, float]:
    """eq (21) for the Psi-inverse with the gamma projection: k'' predicted one hold interval
    ahead with the proxy held (state by its model rate, p'' by the chain, gamma by nu, then the
    projection), the damped Newton step on the total d k''/d lambda so that k'' decays by
    exp(-alpha dt) per step; the new proxy into ``lam_out``: (status, det)."""
    which, _, _, lam_idx, _, _, gamma_idx = _parts(spec)
    newton_factor, dt, damping = coef[0], coef[1], coef[2]
    xidot = np.empty(12)
    xi_dot_into(xi, u, prm, xidot)
    w1 = w.copy()
    w1[0] += dt * xidot[6]
    w1[1] += dt * xidot[7]
    w1[2] += dt * xidot[8]
    w1[3] += dt * w[6]
    w1[4] += dt * w[7]
    w1[5] += dt * w[8]
    a = euler_accels(xi[4], xi[5], w[6], w[7], w[8], xi[9], xi[11], xidot[9], xidot[10], xidot[11])
    w1[6] += dt * a[0]
    w1[7] += dt * a[1]
    w1[8] += dt * a[2]
    for i in range(3):
        w1[9 + i] = w[9 + i] + dt * w[12 + i] + 0.5 * dt * dt * nu[i]
    g1 = np.empty(2)
    advance_gamma(which, gamma, nu, dt, g1)
    for i in range(gamma_idx.shape[0]):
        w1[gamma_idx[i]] = g1[i]
    for i in range(lam_idx.shape[0]):
        w1[lam_idx[i]] = lam[i]
    regular, k2_next, dk = _projected_residual(w1, spec, prm)
    if not regular:
        return SINGULAR, 0.0
    step = k2_next - (1.0 - newton_factor) * k2
    return _damped_step(lam, dk, step, damping, lam_out)



SLOW = 20  # rim_step: this step needs what only controller.dfl does (a re-seed, a hand-over, an error)

# rim_step's packed arguments. fcfg: coef (3), Upsilon's coef (3), K (3 x 4), k_psi (2), u_min (4),
# u_max (4). icfg: [len(spec), spec, then the hand-over's blocks: len(a_rows), len(a_cols), a_rows,
# a_cols, len(b_rows), len(b_cols), b_rows, b_cols, mode, project, ups_rim]; lim: the thresholds.
# out: u (4), nu (3), w (15), k2 (2), gamma (2), lam (2), p2_pred (3), the projection's change.
OUT_U, OUT_NU, OUT_W, OUT_K2, OUT_GAMMA, OUT_LAM, OUT_P2, OUT_PROJ, OUT_LEN = 0, 4, 7, 22, 24, 26, 28, 31, 32
SELECT_NONE, SELECT_FROM_PRIMARY, SELECT_BACK = 0, 1, 2


@njit(cache=True)
def rim_step(xi: np.ndarray, ref_p: np.ndarray, ref_psi: np.ndarray, gamma: np.ndarray, lam: np.ndarray,
             p2_pred: np.ndarray, Tv: np.ndarray, ups_info: np.ndarray, prm: np.ndarray, fcfg: np.ndarray,
             icfg: np.ndarray, lim: np.ndarray, out: np.ndarray) -> int:
    """One RIM step of controller.dfl.DFL.step in one call, where it needs no re-seed and no
    hand-over: the measured jet, the gamma projection (Psi), eq (18) and eq (19), the hand-over
    test, the input (eq (13) to eq (15)), eq (21) and gamma's advance (eq (22)), in that order and
    by the same kernels, so that the floats are those of the step made call by call. The results
    into ``out``; ``Tv`` and ``ups_info`` (Upsilon's proxy and report) are written only when the
    step is OK. Any other status (SLOW) leaves every argument but ``out`` as it was: the caller
    makes the step call by call instead, which re-seeds, hands over or raises the right error."""
    ns = icfg[0]
    spec = icfg[1:1 + ns]
    at = 1 + ns
    na_r, na_c = icfg[at], icfg[at + 1]
    a_rows, a_cols = icfg[at + 2:at + 2 + na_r], icfg[at + 2 + na_r:at + 2 + na_r + na_c]
    at += 2 + na_r + na_c
    nb_r, nb_c = icfg[at], icfg[at + 1]
    b_rows, b_cols = icfg[at + 2:at + 2 + nb_r], icfg[at + 2 + nb_r:at + 2 + nb_r + nb_c]
    at += 2 + nb_r + nb_c
    mode, project, ups_rim = icfg[at], icfg[at + 1] != 0, icfg[at + 2] != 0
    coef, ups_coef = fcfg[0:3], fcfg[3:6]
    K = fcfg[6:18].reshape((3, 4))
    k_psi0, k_psi1 = fcfg[18], fcfg[19]
    u_min, u_max = fcfg[20:24], fcfg[24:28]
    which, expl, _, lam_idx, k_rows, _, gamma_idx = _parts(spec)
    n, m = expl.shape[0], lam_idx.shape[0]

    w = np.zeros(15)
    if measured(xi, gamma, gamma_idx, w) != OK:
        return SLOW
    g = gamma.copy()
    change = 0.0
    if project:  # DFL._project_gamma, RIM's map
        for i in range(m):
            w[lam_idx[i]] = lam[i]
        status, change = project_gamma(w, spec, prm, p2_pred, False, g)
        if status != OK:
            return SLOW
        for i in range(gamma_idx.shape[0]):
            w[gamma_idx[i]] = g[i]
    k2, dk, J, Fa_inv = np.empty(m), np.empty((m, m)), np.empty((4, 15)), np.empty((n, n))
    status, _ = rim_solve(w, lam, spec, prm, k2, dk, J, Fa_inv)
    if status != OK:
        return SLOW
    for i in range(m):
        if not abs(k2[i]) < RIM_RESEED:
            return SLOW
    if mode == SELECT_FROM_PRIMARY:  # DFL._select_inverse
        if conditioning(J, a_rows, a_cols) < lim[0] and conditioning(J, b_rows, b_cols) > lim[1]:
            return SLOW
    elif mode == SELECT_BACK:
        if conditioning(J, a_rows, a_cols) > lim[0]:
            return SLOW
    u, nu = np.empty(4), np.empty(3)
    thrusts, info = Tv.copy(), ups_info.copy()
    status = feedback(xi, w, ref_p, ref_psi, K, k_psi0, k_psi1, prm, u_min, u_max, u, nu, thrusts,
                      ups_rim, ups_coef, info)
    if status != OK:
        return SLOW
    lam_new = np.empty(m)
    if project:
        status, _ = advance_lambda_projected(xi, u, w, nu, g, k2, lam, spec, coef, prm, lam_new)
    else:
        status, _ = advance_lambda(xi, u, w, nu, g, k2, dk, J, Fa_inv, lam, spec, coef, prm, lam_new)
    if status != OK:
        return SLOW
    g_new = np.empty(2)
    advance_gamma(which, g, nu, coef[1], g_new)
    out[OUT_U:OUT_U + 4] = u
    out[OUT_NU:OUT_NU + 3] = nu
    out[OUT_W:OUT_W + 15] = w
    for i in range(m):
        out[OUT_K2 + i], out[OUT_LAM + i] = k2[i], lam_new[i]
    out[OUT_GAMMA], out[OUT_GAMMA + 1] = g_new[0], g_new[1]
    if project:  # the chain's p'' at the next step, as DFL.step
        dt = coef[1]
        half_dt2 = 0.5 * dt * dt
        for i in range(3):
            out[OUT_P2 + i] = w[9 + i] + dt * w[12 + i] + half_dt2 * nu[i]
    out[OUT_PROJ] = change
    Tv[:] = thrusts
    ups_info[:] = info
    return OK

precompile([
    (air, (F8, F8, F8, A1)),
    (measured, (A1, A1, I1, A1)),
    (equations, (A1, A1, A1, A2)),
    (conditioning, (A2, I1, I1)),
    (rim_solve, (A1, A1, I1, A1, A1, A2, A2, A2)),
    (input_jet, (A1, A1, A2, A1, A2, F8, F8)),
    (feedback, (A1, A1, A2, A1, A2, F8, F8, A1, A1, A1, A1, A1, A1, types.boolean, A1, A1)),
    (advance_gamma, (I8, A1, A1, F8, A1)),
    (advance_lambda, (A1, A1, A1, A1, A1, A1, A2, A2, A2, A1, I1, A1, A1, A1)),
    (nim_residual, (A1, A1, I1, A1, A1, A1, A2)),
    (nim_newton, (A1, A1, I1, A1, A1, A1, A1, A1)),
    (project_gamma, (A1, I1, A1, A1, types.boolean, A1)),
    (advance_lambda_projected, (A1, A1, A1, A1, A1, A1, A1, I1, A1, A1, A1)),
    (rim_step, (A1, A2, A1, A1, A1, A1, A1, A1, A1, A1, I1, A1, A1)),
])
