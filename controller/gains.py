"""Gains of the DFL's linear (Brunovsky) loops, section IV-A(b), designed for the discrete controller.

The DFL makes each flat coordinate a chain of integrators: x, y, z are 4-integrator chains driven
by nu = p'''' and psi a 2-integrator chain driven by psi''. The paper designs these loops in
continuous time (LQR with Q = 1e3 I for x, y and 1e6 I for z, R = 1; psi critically damped with
T_psi = 0.01 s). The controller, however, holds nu for one control period, and the continuous z
design has a pole near -1000 rad/s that explicit integration at 250-500 Hz turns unstable (see
ERRATA, "A numerical hazard"). So each loop is designed on its exact zero-order-hold model at the
control period dt:

* x, y, z: ``control.dlqr`` with the paper's weights scaled by dt (Q dt, R dt), the discrete
  counterpart of the continuous cost integral;
* psi: discrete pole placement (``control.acker``) at z = exp(-dt / T_psi), the image of the
  continuous critically damped double pole -1/T_psi.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import exp

import control
import numpy as np

Q_XY = 1e3
Q_Z = 1e6
R_NU = 1.0
T_PSI = 0.01


def chain(order: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold model (Ad, Bd) of an integrator chain of ``order`` states at period dt."""
    A = np.diag(np.ones(order - 1), 1)
    B = np.zeros((order, 1))
    B[-1, 0] = 1.0
    sysd = control.c2d(control.ss(A, B, np.eye(order), np.zeros((order, 1))), dt, "zoh")
    return np.asarray(sysd.A), np.asarray(sysd.B)


def chain_lqr(q: float, r: float, dt: float, order: int = 4) -> np.ndarray:
    """Discrete LQR gain (1 x order) of an integrator chain with scalar weights q I and r."""
    Ad, Bd = chain(order, dt)
    K, _, _ = control.dlqr(Ad, Bd, q * dt * np.eye(order), r * dt * np.eye(1))
    return np.asarray(K).ravel()


def critically_damped(T: float, dt: float) -> np.ndarray:
    """Gain (1 x 2) placing both discrete poles of a double integrator at exp(-dt / T)."""
    Ad, Bd = chain(2, dt)
    z = exp(-dt / T)
    return np.asarray(control.acker(Ad, Bd, [z, z])).ravel()


@dataclass(frozen=True)
class DFLGains:
    """K_i of the virtual inputs nu (eq (13), errata E9): one row per flat coordinate."""

    xy: np.ndarray  # (4,) on (d, d', d'', d''') for x and for y
    z: np.ndarray  # (4,)
    psi: np.ndarray  # (2,) on (d, d')
    dt: float

    @classmethod
    def paper(cls, control_rate: float, q_xy: float = Q_XY, q_z: float = Q_Z, r: float = R_NU,
              t_psi: float = T_PSI) -> DFLGains:
        dt = 1.0 / control_rate
        return cls(chain_lqr(q_xy, r, dt), chain_lqr(q_z, r, dt), critically_damped(t_psi, dt), dt)

    def closed_loop_poles(self) -> dict[str, np.ndarray]:
        """Discrete closed-loop eigenvalues of each chain (all inside the unit circle)."""
        out = {}
        for name, K in (("xy", self.xy), ("z", self.z), ("psi", self.psi)):
            Ad, Bd = chain(len(K), self.dt)
            out[name] = np.linalg.eigvals(Ad - Bd @ K[None, :])
        return out

    def as_dict(self) -> dict[str, list[float]]:
        return {"xy": self.xy.tolist(), "z": self.z.tolist(), "psi": self.psi.tolist(), "dt": self.dt}
