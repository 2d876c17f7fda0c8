"""Psi- and Theta-DFL (sections III-B to III-D, eq (11) to eq (22)) with a numerical (NIM) or real-time
Newton-Raphson (RIM) inverse of the flat map.

Per control step, from the measured state xi:

1. invert the flat map: zeta = Xi^-1(xi, gamma) (eq (11) for Psi, eq (12) for Theta), giving the
   extended state chi = (p, p', p'', p''', psi, psi') (eq (16));
2. virtual input nu = nu_d - sum K_i Delta sigma^(i) (eq (13) and eq (14), errata E9);
3. input u = Upsilon(p', p'', p''', nu, psi, psi', nu_psi) (eq (15));
4. integrate the controller's own states over the hold interval: gamma' = Gamma nu (eq (22)) and,
   for RIM, the proxy lambda of eq (21).

Which variables are dependent (zeta) and which independent (gamma), errata E8:

* Psi:   zeta = (p, p', psi, psi', p'', z'''),        gamma = (x''', y''')
* Theta: zeta = (p, p', psi, psi', x'', y'', x''', y'''), gamma = (z'', z''')

NIM solves the non-trivial part of zeta (4 unknowns) every step with ``scipy.optimize.root``
on Xi(zeta, gamma) - xi = 0 in (phi, theta, phi', theta'), with the analytic Jacobian generated
by ``tools/gen_flat.py``, warm-started from the previous step, to ``NIM_XTOL``.

RIM follows eq (18) to eq (21). zeta' (explicit part) comes from the first equations of eq (17) and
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

from math import exp

import numpy as np
from scipy.optimize import root

from controller import dfl_kernels as kn
from controller.base import Reference
from controller.flat import FlatOutput, SingularFlatMapError, flat_input
from controller.gains import DFLGains
from vehicle.airframe import Airframe
from vehicle.dynamics import gimbal_lock_error
from vehicle.kernels import airframe_params

NIM_XTOL = 1e-12  # relative step tolerance of scipy's hybrd on the 4 unknowns
RIM_DAMPING = 0.1  # units of d k''/d lambda; see _advance_lambda
RIM_ALPHA = 100.0  # 1/s, convergence rate of k'' (eq (20)): time constant 10 ms = 2.5 control periods
RIM_RESEED = 20.0  # |k''| beyond which the proxy is re-seeded by a numerical solve (docs/controllers.md)

# Hand-over between the inverses near a singular set (docs/controllers.md, "Hand-over"): when the
# conditioning of the active inverse falls below its OFF and the other's is above that one's ON,
# the other takes over; the primary inverse takes back over once its own is above its ON again.
# Theta: |det| of J_h = d(A, B)/d(x'', y'') normalised (det J_Theta = (det J_h)^2, section III-F):
# nominally >= 0.54 on the ascending turn, 1 on landing and take-off. Psi: |det| of its normalised
# 4 x 4 block: nominally >= 0.046 on the turns, 0 on landing and take-off.
HANDOVER = {"theta": (0.25, 0.45), "psi": (0.02, 0.03)}  # (OFF, ON)

# w = (vx, vy, vz, psi, phi, theta, dpsi, dphi, dtheta, ax, ay, az, jx, jy, jz) holds the
# arguments of the generated inverse_equations (residual rows A, B, C, D); see dfl_kernels.


def _singular(what: str, size: int, det: float) -> SingularFlatMapError:
    """The error of a singular block of ``size`` x ``size`` (dfl_kernels.small_inverse)."""
    if size == 1:
        return SingularFlatMapError(f"{what} is singular here")
    return SingularFlatMapError(f"{what} is singular here (det = {det:.3g})")


def _index(values: list[int]) -> np.ndarray:
    return np.array(values, dtype=np.int64)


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
        self.which = kn.PSI if name == "psi" else kn.THETA
        self.unknown_idx = self.expl_idx + self.lam_idx  # the non-trivial part of zeta
        known = set(self.unknown_idx)
        self.rest_idx = [i for i in range(15) if i not in known]  # state-driven and gamma entries
        self.off, self.on = HANDOVER[name]
        # The same index sets as arrays, for the kernels.
        self.spec = kn.inverse_spec(self.which, self.expl_idx, self.expl_rows, self.lam_idx, self.k_rows,
                                    self.rest_idx, self.gamma_idx)
        self.a_gamma, self.a_unknown = _index(self.gamma_idx), _index(self.unknown_idx)
        # The block whose conditioning decides the hand-over: Theta J_h = d(A, B)/d(x'', y'').
        self.a_cond_rows = _index([0, 1] if name == "theta" else [0, 1, 2, 3])
        self.a_cond_cols = _index([9, 10] if name == "theta" else self.unknown_idx)
        self.lam_keys = tuple(f"lambda{i}" for i in range(len(self.lam_idx)))
        self.k2_keys = tuple(f"k2_{i}" for i in range(len(self.k_rows)))

    def conditioning(self, J: np.ndarray) -> float:
        """|normalised determinant| of this inverse's block of the Jacobian J of the affine
        equations (columns scaled to unit norm; 0 on the singular set). The block depends on the
        measured state only, not on the jet (docs/controllers.md)."""
        return kn.conditioning(np.ascontiguousarray(J, dtype=np.float64), self.a_cond_rows, self.a_cond_cols)

    def advance_gamma(self, gamma: np.ndarray, nu: np.ndarray, dt: float) -> np.ndarray:
        """Exact integration of gamma over a hold interval with nu held."""
        out = np.empty(2)
        kn.advance_gamma(self.which, np.ascontiguousarray(gamma, dtype=np.float64), nu, dt, out)
        return out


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
        project_gamma: bool = True,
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
        self._coef = np.array([self.newton_factor, self.dt, RIM_DAMPING])  # for dfl_kernels.advance_lambda
        self.gains = gains or DFLGains.paper(control_rate)
        self._K = np.vstack([self.gains.xy, self.gains.xy, self.gains.z]).astype(np.float64)  # (3, 4)
        self._k_psi = (float(self.gains.psi[0]), float(self.gains.psi[1]))
        self._prm = airframe_params(airframe)
        self._u_min, self._u_max = np.array(airframe.input_min), np.array(airframe.input_max)
        # Controller states: gamma (and lambda for RIM) start on the reference at t = 0.
        s0 = reference.sigma(0.0)
        jet0 = np.concatenate([s0.p[2], s0.p[3]])  # (p'', p''') at t = 0, w[9:15]
        self.gamma = jet0[np.array(self.inv.gamma_idx) - 9].copy()
        self.lam = jet0[np.array(self.inv.lam_idx) - 9].copy()
        self._guess = jet0[np.array(self.inv.unknown_idx) - 9].copy()  # NIM warm start
        self.internals: dict[str, float] = {}
        # While the Psi-inverse is active: keep the thrust-axis acceleration a state of the
        # controller's chain (_project_gamma). _p2_pred is the chain's p'' predicted for the next
        # step (None: take it from the exact inverse).
        self.project_gamma = project_gamma
        self._p2_pred: np.ndarray | None = None
        self._projection = 0.0  # |change of gamma| of the last projection, in m/s^3

    # -- the inverse -----------------------------------------------------------------------
    def _measured(self, xi: np.ndarray, gamma: np.ndarray | None = None) -> np.ndarray:
        """w with the state entries filled (v, angles, angle rates), the active inverse's gamma
        when given, and the rest of p'', p''' zero."""
        xi = np.ascontiguousarray(xi, dtype=np.float64)
        w = np.zeros(15)
        if gamma is None:
            status = kn.measured(xi, w[:0], self.inv.a_gamma[:0], w)
        else:
            status = kn.measured(xi, np.ascontiguousarray(gamma, dtype=np.float64), self.inv.a_gamma, w)
        if status == kn.GIMBAL_LOCK:
            raise gimbal_lock_error(float(xi[4]))
        if status == kn.DOMAIN:
            raise ValueError("math domain error")
        return w

    def _equations(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residuals (A, B, C, D) at w and their Jacobian (4 x 15) w.r.t. w."""
        G, J = np.empty(4), np.empty((4, 15))
        kn.equations(np.ascontiguousarray(w, dtype=np.float64), self._prm, G, J)
        return G, J

    def _solve_nim(self, w: np.ndarray) -> None:
        """Fill the unknown entries of w by solving Xi(zeta, gamma) = xi numerically."""
        idx = self.inv.a_unknown
        target = np.array([w[4], w[5], w[7], w[8]])  # phi, theta, dphi, dtheta
        prm = self._prm

        def residual(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            r, J = np.empty(4), np.empty((4, 4))
            kn.nim_residual(x, w, idx, target, prm, r, J)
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
        """Fill zeta' = k'(xi, gamma, lambda) (eq (18)).

        Returns k'' (eq (19)), d_lambda k'', the Jacobian J of the equations at the solution and
        the inverse of their zeta' block. The explicit equations are affine in zeta' with a block
        that does not depend on zeta': one linear solve is exact (dfl_kernels.rim_solve)."""
        inv = self.inv
        n, m = len(inv.expl_idx), len(inv.lam_idx)
        k2, dk_dlam, J, Fa_inv = np.empty(m), np.empty((m, m)), np.empty((4, 15)), np.empty((n, n))
        status, det = kn.rim_solve(w, np.ascontiguousarray(self.lam, dtype=np.float64), inv.spec, self._prm,
                                   k2, dk_dlam, J, Fa_inv)
        if status != kn.OK:
            raise _singular(f"{self.name}: explicit inverse k'", len(inv.expl_idx), det)
        return k2, dk_dlam, J, Fa_inv

    def _advance_lambda(self, xi: np.ndarray, u: np.ndarray, w: np.ndarray, nu: np.ndarray,
                        k2: np.ndarray, dk_dlam: np.ndarray, J: np.ndarray,
                        Fa_inv: np.ndarray) -> None:
        """eq (21) over one hold interval. The Newton step uses the damped (Levenberg-Marquardt)
        inverse of d k''/d lambda: the plain step of eq (21) where it is well conditioned, bounded
        where d k''/d lambda passes through zero (off the nominal path the Psi-inverse has singular
        points besides those of section III-F)."""
        inv = self.inv
        lam = np.empty(len(inv.lam_idx))
        gamma = np.ascontiguousarray(self.gamma, dtype=np.float64)
        if self._projecting():  # eq (21) on k'' predicted through the projection (_project_gamma)
            status, det = kn.advance_lambda_projected(
                xi, u, w, nu, gamma, k2, np.ascontiguousarray(self.lam, dtype=np.float64), inv.spec,
                self._coef, self._prm, lam)
        else:
            status, det = kn.advance_lambda(
                xi, u, w, nu, gamma, k2, dk_dlam, J, Fa_inv,
                np.ascontiguousarray(self.lam, dtype=np.float64), inv.spec, self._coef, self._prm, lam)
        if status != kn.OK:
            raise _singular(f"{self.name}: d k''/d lambda", len(inv.lam_idx), det)
        self.lam = lam
        self.internals = dict(zip(inv.lam_keys, lam.tolist()))
        self.internals.update(zip(inv.k2_keys, k2.tolist()))

    def _solve_rim_seeded(self, w: np.ndarray) -> tuple[np.ndarray, ...]:
        """RIM's solve; the proxy is first re-seeded by a numerical solve after a hand-over, or
        when its residual |k''| exceeds ``RIM_RESEED`` (far from the reference, where eq (21)'s
        Newton step leaves the region where eq (27) holds)."""
        if not self._reseed:
            out = self._solve_rim(w)
            if all(abs(v) < RIM_RESEED for v in out[0].tolist()):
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

    def _projecting(self) -> bool:
        return self.project_gamma and self.inv.name == "psi"

    def _project_gamma(self, w: np.ndarray) -> None:
        """Psi: the smallest change of gamma = (x''', y''') that makes the inverse's p'' the point
        closest to the chain's own prediction p''_k = p'' + dt p''' + dt^2/2 nu (of step k-1) on
        the line of accelerations compatible with the measured attitude (eqs A, B).

        With gamma held, the Psi-inverse reconstructs the thrust-axis component of p'' from the
        measured attitude rates through eq C, whose coefficient of x'', y'' is psi' (pi/10 1/s on
        the turns): the input noise's kick to omega (mostly the yaw moment l (T2 - T1)) enters the
        chain at p'' with that gain and is fed back with K2. Keeping that component on the
        chain's integrator (as Theta's gamma = (z'', z''') does) moves the kick to p''' (x''',
        y''' through this change; z''' from the inverse). Noise-free the inverse already returns
        the prediction. For RIM the projection goes through RIM's own map (A, B, C at the proxy):
        through the exact 4 x 4 solve it fights the proxy (docs/controllers.md)."""
        if self.method == "rim":
            w[self.inv.lam_idx] = self.lam
        gamma = np.array(self.gamma, dtype=np.float64)
        status, change = kn.project_gamma(w, self.inv.spec, self._prm, self._p2_pred,
                                          self.method == "nim", gamma)
        if status != kn.OK:
            raise SingularFlatMapError(f"{self.name}: the Psi-inverse is singular here")
        self.gamma = gamma
        w[self.inv.gamma_idx] = gamma
        self._projection = change

    def _exact_p2(self, w: np.ndarray) -> np.ndarray:
        """p'' of the Psi-inverse at w (state and gamma) by one linear solve (eqs A-D are affine)."""
        G, J = self._equations(w)
        try:
            return -np.linalg.solve(J[:, self.inv.unknown_idx], G)[0:3]
        except np.linalg.LinAlgError as exc:
            raise SingularFlatMapError(f"{self.name}: the Psi-inverse is singular here") from exc

    def _input(self, t: float, xi: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Virtual input nu (eq (13) and eq (14), errata E9) and the input u = Upsilon(chi, nu) (eq (15)),
        clipped to the actuators' limits (the DFL commands, and RIM predicts with, what can be
        applied)."""
        ref = self.reference.sigma(t)
        ref_p = np.ascontiguousarray(ref.p, dtype=np.float64)
        ref_psi = np.ascontiguousarray(ref.psi, dtype=np.float64)
        u, nu = np.empty(4), np.empty(3)
        try:
            status = kn.feedback(xi, w, ref_p, ref_psi, self._K, *self._k_psi, self._prm, self._u_min,
                                 self._u_max, u, nu)
        except ZeroDivisionError:
            status = kn.FLAT
        if status >= kn.FLAT:  # Upsilon is undefined on this jet: raise the flat map's error
            flat_input(FlatOutput(*kn.input_jet(xi, w, ref_p, ref_psi, self._K, *self._k_psi)), self.af)
        if status != kn.OK:
            raise SingularFlatMapError(f"{self.name}: the flat input is not finite at t = {t:.3f} s")
        return u, nu

    # -- the control law -------------------------------------------------------------------
    def step(self, t: float, xi: np.ndarray) -> np.ndarray:
        xi = np.ascontiguousarray(xi, dtype=np.float64)
        w = self._measured(xi, self.gamma)
        if self._projecting():  # gamma projected, in w too, before the inverse
            if self._p2_pred is None:  # first step: the chain's p'' starts as the exact inverse's
                self._p2_pred = self._exact_p2(w)
            self._project_gamma(w)
        if self.method == "nim":
            self._solve_nim(w)
            J = self._equations(w)[1] if self.secondary is not None else None
        else:
            k2, dk_dlam, J, Fa_inv = self._solve_rim_seeded(w)
        new_inv = self._select_inverse(J) if self.secondary is not None else None
        u, nu = self._input(t, xi, w)
        if new_inv is not None:
            self._hand_over(new_inv, w)
        elif self.method == "rim":
            self._advance_lambda(xi, u, w, nu, k2, dk_dlam, J, Fa_inv)
        self.gamma = self.inv.advance_gamma(self.gamma, nu, self.dt)
        if self._projecting():  # the chain's p'' at the next step (also right after a hand-over)
            self._p2_pred = w[9:12] + self.dt * w[12:15] + (0.5 * self.dt * self.dt) * nu
            self.internals["gamma_projection"] = self._projection
        self.internals["inverse"] = 0.0 if self.inv.name == "psi" else 1.0
        self.internals["handovers"] = float(self.handovers)
        self.internals["reseeds"] = float(self.reseeds)
        return u
