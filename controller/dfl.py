"""Psi- and Theta-DFL (sections III-B to III-D, eqs 11-22) with a numerical (NIM) or real-time
Newton-Raphson (RIM) inverse of the flat map.

Per control step, from the measured state xi:

1. invert the flat map: zeta = Xi^-1(xi, gamma) (eq 11 for Psi, eq 12 for Theta), giving the
   extended state chi = (p, p', p'', p''', psi, psi') (eq 16);
2. virtual input nu = nu_d - sum K_i Delta sigma^(i) (eqs 13-14, errata E9);
3. input u = Upsilon(p', p'', p''', nu, psi, psi', nu_psi) (eq 15);
4. integrate the controller's own states over the hold interval: gamma' = Gamma nu (eq 22) and,
   for RIM, the proxy lambda of eq (21).

Which variables are dependent (zeta) and which independent (gamma), errata E8:

* Psi:   zeta = (p, p', psi, psi', p'', z'''),        gamma = (x''', y''')
* Theta: zeta = (p, p', psi, psi', x'', y'', x''', y'''), gamma = (z'', z''')

NIM solves the non-trivial part of zeta (4 unknowns) every step with ``scipy.optimize.root``
on Xi(zeta, gamma) - xi = 0 in (phi, theta, phi', theta'), with the analytic Jacobian generated
by ``tools/gen_flat.py``, warm-started from the previous step, to ``NIM_XTOL``.

RIM follows eqs (18)-(21). zeta' (explicit part) comes from the first equations of eq (17) and
its time derivative, which are affine in p'' given the state: Psi: zeta' = p'' from (A, B, C),
proxy lambda = z'''; Theta: zeta' = (x'', y'') from (A, B), proxy lambda = (x''', y''').
k'' is the residual of the remaining equations (D for Psi; C, D for Theta) and lambda follows
lambda' = -(d_lambda k'')^-1 (alpha k'' + d_xi k'' xi' + d_gamma k'' gamma'), integrated over the
hold interval so that the Newton part decays exactly as exp(-alpha dt) per step; a proxy that
eq (21) loses (|k''| > RIM_RESEED) is re-seeded from a numerical solve.

Near the singular set of its inverse (conditioning below HANDOVER's OFF) a DFL hands the solve
over to the other inverse and takes it back once clear (docs/controllers.md, "Hand-over").
"""

from __future__ import annotations

from math import exp, pi

import numpy as np
from scipy.optimize import root

from controller import _flat_codegen as gen
from controller.base import Reference
from controller.flat import FlatOutput, SingularFlatMapError, flat_input
from controller.gains import DFLGains
from sitl.airframe import Airframe
from sitl.dynamics import euler_accels, euler_rates, xi_dot

NIM_XTOL = 1e-12  # relative step tolerance of scipy's hybrd on the 4 unknowns
RIM_DAMPING = 0.1  # units of d k''/d lambda; see _advance_lambda
RIM_ALPHA = 100.0  # 1/s, convergence rate of k'' (eq 20): time constant 10 ms = 2.5 control periods
RIM_RESEED = 20.0  # |k''| beyond which the proxy is re-seeded by a numerical solve (docs/controllers.md)

# Hand-over between the inverses near a singular set (docs/controllers.md, "Hand-over"): when the
# conditioning of the active inverse falls below its OFF and the other's is above that one's ON,
# the other takes over; the primary inverse takes back over once its own is above its ON again.
# Theta: |det| of J_h = d(A, B)/d(x'', y'') normalised (det J_Theta = (det J_h)^2, section III-F):
# nominally >= 0.54 on the ascending turn, 1 on landing and take-off. Psi: |det| of its normalised
# 4 x 4 block: nominally >= 0.046 on the turns, 0 on landing and take-off.
HANDOVER = {"theta": (0.25, 0.45), "psi": (0.02, 0.03)}  # (OFF, ON)

# Indices into w = (vx, vy, vz, psi, phi, theta, dpsi, dphi, dtheta, ax, ay, az, jx, jy, jz),
# the arguments of the generated inverse_equations (residual rows A, B, C, D).
_A = slice(9, 12)  # p''
_J = slice(12, 15)  # p'''


def small_inverse(M: np.ndarray, what: str) -> np.ndarray:
    """Inverse of a 1x1, 2x2 or 3x3 matrix in closed form; SingularFlatMapError if singular."""
    n = M.shape[0]
    scale = float(np.abs(M).max())
    if n == 1:
        d = float(M[0, 0])
        if not abs(d) > 1e-12 * max(scale, 1e-300) or d == 0.0:
            raise SingularFlatMapError(f"{what} is singular here")
        return np.array([[1.0 / d]])
    if n == 2:
        a, b, c, d = M.ravel().tolist()
        det = a * d - b * c
        if not abs(det) > 1e-12 * scale * scale:
            raise SingularFlatMapError(f"{what} is singular here (det = {det:.3g})")
        return np.array([[d, -b], [-c, a]]) / det
    a, b, c, d, e, f, g, h, i = M.ravel().tolist()
    A, B, C = e * i - f * h, -(d * i - f * g), d * h - e * g
    det = a * A + b * B + c * C
    if not abs(det) > 1e-12 * scale**3:
        raise SingularFlatMapError(f"{what} is singular here (det = {det:.3g})")
    return np.array([[A, -(b * i - c * h), b * f - c * e],
                     [B, a * i - c * g, -(a * f - c * d)],
                     [C, -(a * h - b * g), a * e - b * d]]) / det


class _Inverse:
    """Which unknowns are explicit, which are the proxy, and how gamma moves (one per DFL)."""

    def __init__(self, name: str) -> None:
        self.name = name
        if name == "psi":
            self.expl_idx, self.expl_rows = [9, 10, 11], [0, 1, 2]
            self.lam_idx, self.k_rows = [14], [3]
            self.gamma_idx = [12, 13]  # x''', y'''
        elif name == "theta":
            self.expl_idx, self.expl_rows = [9, 10], [0, 1]
            self.lam_idx, self.k_rows = [12, 13], [2, 3]
            self.gamma_idx = [11, 14]  # z'', z'''
        else:
            raise ValueError(f"unknown inverse {name!r}; choose psi or theta")
        self.unknown_idx = self.expl_idx + self.lam_idx  # the non-trivial part of zeta
        known = set(self.unknown_idx)
        self.rest_idx = [i for i in range(15) if i not in known]  # state-driven and gamma entries
        self.off, self.on = HANDOVER[name]
        # Index blocks of the 4 x 15 Jacobian, built once (np.ix_ is slow on the hot path).
        self.ix_expl = np.ix_(self.expl_rows, self.expl_idx)
        self.ix_expl_lam = np.ix_(self.expl_rows, self.lam_idx)
        self.ix_expl_rest = np.ix_(self.expl_rows, self.rest_idx)
        self.ix_k_expl = np.ix_(self.k_rows, self.expl_idx)
        self.ix_k_lam = np.ix_(self.k_rows, self.lam_idx)
        self.ix_k_rest = np.ix_(self.k_rows, self.rest_idx)

    def conditioning(self, J: np.ndarray) -> float:
        """|normalised determinant| of this inverse's block of the Jacobian J of the affine
        equations (columns scaled to unit norm; 0 on the singular set). The block depends on the
        measured state only, not on the jet (docs/controllers.md)."""
        B = J[:2, 9:11] if self.name == "theta" else J[:, self.unknown_idx]
        norms = np.sqrt((B * B).sum(axis=0))
        if not np.all(norms > 0):
            return 0.0
        return abs(float(np.linalg.det(B / norms)))

    def gamma_rate(self, gamma: np.ndarray, nu: np.ndarray) -> np.ndarray:
        if self.name == "psi":
            return nu[0:2].copy()  # (x''', y''')' = (nu_x, nu_y): Gamma selects nu_x, nu_y
        return np.array([gamma[1], nu[2]])  # (z'', z''')' = (z''', nu_z)

    def advance_gamma(self, gamma: np.ndarray, nu: np.ndarray, dt: float) -> np.ndarray:
        """Exact integration of gamma over a hold interval with nu held."""
        if self.name == "psi":
            return gamma + dt * nu[0:2]
        return np.array([gamma[0] + dt * gamma[1] + 0.5 * dt * dt * nu[2], gamma[1] + dt * nu[2]])


class DFL:
    """Dynamic feedback linearization controller with a Psi- or Theta-inverse, NIM or RIM."""

    def __init__(
        self,
        reference: Reference,
        airframe: Airframe,
        control_rate: float,
        inverse: str,
        method: str,
        alpha: float = RIM_ALPHA,
        gains: DFLGains | None = None,
        handover: bool = True,
    ) -> None:
        if method not in ("nim", "rim"):
            raise ValueError(f"unknown inverse method {method!r}; choose nim or rim")
        if not alpha > 0:
            raise ValueError(f"RIM rate alpha must be positive, got {alpha}")
        self.inv = _Inverse(inverse)  # the active inverse
        self.primary = self.inv
        # The other inverse, to hand over to near the primary's singular set (None: never).
        self.secondary = _Inverse("theta" if inverse == "psi" else "psi") if handover else None
        self.handovers = 0  # hand-overs between the inverses so far
        self.reseeds = 0  # RIM proxy re-seeds from a numerical solve so far
        self._reseed = False  # re-seed the RIM proxy at the next step
        self.method = method
        self.name = f"{inverse}-dfl-{method}"
        self.reference = reference
        self.af = airframe
        self.dt = 1.0 / control_rate
        self.alpha = alpha
        self.newton_factor = 1.0 - exp(-alpha * self.dt)
        self.gains = gains or DFLGains.paper(control_rate)
        self._K = np.vstack([self.gains.xy, self.gains.xy, self.gains.z])  # (3, 4)
        self._phys = (airframe.m, airframe.g, airframe.kL)
        self._u_min, self._u_max = np.array(airframe.input_min), np.array(airframe.input_max)
        # Controller states: gamma (and lambda for RIM) start on the reference at t = 0.
        s0 = reference.sigma(0.0)
        jet0 = np.concatenate([s0.p[2], s0.p[3]])  # (p'', p''') at t = 0, w[9:15]
        self.gamma = jet0[np.array(self.inv.gamma_idx) - 9].copy()
        self.lam = jet0[np.array(self.inv.lam_idx) - 9].copy()
        self._guess = jet0[np.array(self.inv.unknown_idx) - 9].copy()  # NIM warm start
        self.internals: dict[str, float] = {}

    # -- the inverse -----------------------------------------------------------------------
    def _measured(self, xi: np.ndarray) -> np.ndarray:
        """w with the state entries filled (v, angles, angle rates) and p'', p''' zero."""
        w = np.zeros(15)
        w[0:3] = xi[6:9]
        w[3:6] = xi[3:6]
        w[6:9] = euler_rates(xi[4], xi[5], xi[9:12])
        return w

    def _equations(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = gen.inverse_equations(*w.tolist(), *self._phys)
        return np.array(out[0:4]), np.array(out[4:]).reshape(4, 15)

    def _solve_nim(self, w: np.ndarray) -> None:
        """Fill the unknown entries of w by solving Xi(zeta, gamma) = xi numerically."""
        idx = self.inv.unknown_idx
        cols = [i - 9 for i in idx]
        target = np.array([w[4], w[5], w[7], w[8]])  # phi, theta, dphi, dtheta
        vx, vy, vz, psi = w[0:4].tolist()
        dpsi = float(w[6])
        m, g, kL = self._phys
        sgn_box = [1.0]

        def residual(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            ww = w.copy()
            ww[idx] = x
            ax, ay, az, jx, jy, jz = ww[9:15].tolist()
            sgn = 1.0 if az + g > 0 else -1.0
            sgn_box[0] = sgn
            out = gen.attitude_rates_jacobian(vx, vy, vz, ax, ay, az, psi, m, g, kL, sgn,
                                              jx, jy, jz, dpsi)
            r = np.array(out[0:4]) - target
            r[1] = (r[1] + pi) % (2 * pi) - pi
            J = np.array(out[4:]).reshape(4, 6)[:, cols]
            return r, J

        sol = root(residual, self._guess, jac=True, method="hybr", options={"xtol": NIM_XTOL})
        r, _ = residual(sol.x)
        if not np.all(np.isfinite(sol.x)) or np.abs(r).max() > 1e-6:
            raise SingularFlatMapError(
                f"{self.name}: numerical inverse failed ({sol.message.strip()}), residual "
                f"{np.abs(r).max():.3g}"
            )
        self._guess = sol.x
        w[idx] = sol.x
        self.internals = {"nim_nfev": float(sol.nfev), "nim_residual": float(np.abs(r).max())}

    def _solve_rim(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Fill zeta' = k'(xi, gamma, lambda) (eq 18).

        Returns k'' (eq 19), d_lambda k'', the Jacobian J of the equations at the solution and
        the inverse of their zeta' block."""
        inv = self.inv
        w[inv.lam_idx] = self.lam
        G, J = self._equations(w)
        # The explicit equations are affine in zeta' with a block Fa that does not depend on
        # zeta': one linear solve is exact.
        Fa_inv = small_inverse(J[inv.ix_expl], f"{self.name}: explicit inverse k'")
        delta = -(Fa_inv @ G[inv.expl_rows])
        w[inv.expl_idx] += delta
        # The Jacobian's state columns do depend on zeta': evaluate them at the solution.
        G, J = self._equations(w)
        k2 = G[inv.k_rows]
        Ka = J[inv.ix_k_expl]
        # d zeta'/d lambda from the explicit equations, then the total d k''/d lambda.
        dk_dlam = J[inv.ix_k_lam] - Ka @ (Fa_inv @ J[inv.ix_expl_lam])
        return k2, dk_dlam, J, Fa_inv

    def _advance_lambda(self, xi: np.ndarray, u: np.ndarray, w: np.ndarray, nu: np.ndarray,
                        k2: np.ndarray, dk_dlam: np.ndarray, J: np.ndarray,
                        Fa_inv: np.ndarray) -> None:
        """Eq (21) over one hold interval."""
        inv = self.inv
        xidot = xi_dot(xi, u, self.af)
        wdot = np.zeros(15)
        wdot[0:3] = xidot[6:9]
        wdot[3:6] = w[6:9]
        wdot[6:9] = euler_accels(xi[4], xi[5], tuple(w[6:9].tolist()), xi[9:12], xidot[9:12])
        wdot[inv.gamma_idx] = inv.gamma_rate(self.gamma, nu)
        wrest = wdot[inv.rest_idx]
        # d/dt of zeta' with lambda held (implicit differentiation of the explicit equations),
        # then the total d/dt of k'' with lambda held: d_xi k'' xi' + d_gamma k'' gamma'.
        dzeta = -(Fa_inv @ (J[inv.ix_expl_rest] @ wrest))
        k2_dot = J[inv.ix_k_rest] @ wrest + J[inv.ix_k_expl] @ dzeta
        step = self.newton_factor * k2 + self.dt * k2_dot
        # Damped (Levenberg-Marquardt) inverse of d k''/d lambda: the plain Newton step of eq (21)
        # where it is well conditioned, bounded where d k''/d lambda passes through zero (off the
        # nominal path the Psi-inverse has singular points besides those of section III-F).
        M = dk_dlam
        reg = M.T @ M + (RIM_DAMPING**2) * np.eye(M.shape[0])
        self.lam = self.lam - small_inverse(reg, f"{self.name}: d k''/d lambda") @ (M.T @ step)
        self.internals = {
            **{f"lambda{i}": float(v) for i, v in enumerate(self.lam)},
            **{f"k2_{i}": float(v) for i, v in enumerate(k2)},
        }

    def _solve_rim_seeded(self, w: np.ndarray) -> tuple[np.ndarray, ...]:
        """RIM's solve; the proxy is first re-seeded by a numerical solve after a hand-over, or
        when its residual |k''| exceeds ``RIM_RESEED`` (far from the reference, where eq (21)'s
        Newton step leaves the region where eq (27) holds)."""
        if not self._reseed:
            out = self._solve_rim(w)
            if np.all(np.abs(out[0]) < RIM_RESEED):
                return out
        idx = self.inv.unknown_idx
        G, J = self._equations(w)
        # The equations are affine in the unknowns: one Newton step from anywhere is the exact
        # solution; the numerical inverse (NIM) then solves the flat map from there.
        try:
            self._guess = w[idx] - np.linalg.solve(J[:, idx], G)
        except np.linalg.LinAlgError as exc:
            raise SingularFlatMapError(f"{self.name}: the inverse is singular here") from exc
        self._solve_nim(w)
        self.lam = w[self.inv.lam_idx].copy()
        self.reseeds += 1
        self._reseed = False
        return self._solve_rim(w)

    def _select_inverse(self, J: np.ndarray) -> _Inverse | None:
        """The inverse to hand over to after this step, or None to keep the active one."""
        if self.inv is not self.primary:
            return self.primary if self.primary.conditioning(J) > self.primary.on else None
        other = self.secondary
        if self.inv.conditioning(J) < self.inv.off and other.conditioning(J) > other.on:
            return other
        return None

    def _hand_over(self, new: _Inverse, w: np.ndarray) -> None:
        """Make ``new`` the active inverse from the full jet w of this step: its independent
        variables gamma (and RIM's proxy) start from w, so the virtual input is continuous."""
        self.inv = new
        self.gamma = w[new.gamma_idx].copy()
        self.lam = w[new.lam_idx].copy()
        self._guess = w[new.unknown_idx].copy()
        self._reseed = self.method == "rim"
        self.handovers += 1

    # -- the control law -------------------------------------------------------------------
    def step(self, t: float, xi: np.ndarray) -> np.ndarray:
        w = self._measured(xi)
        w[self.inv.gamma_idx] = self.gamma
        if self.method == "nim":
            self._solve_nim(w)
            J = self._equations(w)[1] if self.secondary is not None else None
        else:
            k2, dk_dlam, J, Fa_inv = self._solve_rim_seeded(w)
        new_inv = self._select_inverse(J) if self.secondary is not None else None
        ref = self.reference.sigma(t)
        chi = np.vstack([xi[0:3], w[0:3], w[_A], w[_J]])  # (4, 3): p, p', p'', p'''
        err = chi - ref.p[0:4]
        nu = ref.p[4] - np.einsum("ik,ki->i", self._K, err)
        dpsi_err = ((xi[3] - ref.psi[0] + pi) % (2 * pi)) - pi
        nu_psi = ref.psi[2] - self.gains.psi[0] * dpsi_err - self.gains.psi[1] * (w[6] - ref.psi[1])
        p = np.vstack([chi, nu[None, :]])
        u = flat_input(FlatOutput(p, np.array([xi[3], w[6], nu_psi])), self.af)
        if not np.all(np.isfinite(u)):
            raise SingularFlatMapError(f"{self.name}: the flat input is not finite at t = {t:.3f} s")
        # The actuators saturate: command (and, for RIM, predict with) what can be applied.
        u = np.minimum(np.maximum(u, self._u_min), self._u_max)
        if new_inv is not None:
            self._hand_over(new_inv, w)
        elif self.method == "rim":
            self._advance_lambda(xi, u, w, nu, k2, dk_dlam, J, Fa_inv)
        self.gamma = self.inv.advance_gamma(self.gamma, nu, self.dt)
        self.internals["inverse"] = 0.0 if self.inv.name == "psi" else 1.0
        self.internals["handovers"] = float(self.handovers)
        self.internals["reseeds"] = float(self.reseeds)
        return u
