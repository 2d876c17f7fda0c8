"""Gains of the DFL's linear (Brunovsky) loops, section IV-A(b), designed for the discrete controller.

The DFL makes each flat coordinate a chain of integrators: x, y, z are 4-integrator chains driven
by nu = p'''' and psi a 2-integrator chain driven by psi''. The paper designs these loops in
continuous time (LQR with Q = 1e3 I for x, y and 1e6 I for z, R = 1; psi critically damped with
T_psi = 0.01 s). The controller, however, holds nu for one control period, and the continuous z
design has a pole near -1000 rad/s that explicit integration at 250-500 Hz turns unstable (see
ERRATA, "A numerical hazard"). So each loop is designed on its exact zero-order-hold model at the
control period dt:

* x, y, z: discrete LQR with the paper's weights scaled by dt (Q dt, R dt), the discrete
  counterpart of the continuous cost integral;
* psi: discrete pole placement (Ackermann's formula) at z = exp(-dt / T_psi), the image of the
  continuous critically damped double pole -1/T_psi.

The designs use scipy.linalg only (``expm`` as ``scipy.signal.cont2discrete``'s zero-order hold
uses it, ``solve_discrete_are``), written as python-control's ``c2d``, ``dlqr`` and ``acker``
compute them, so the gains are the same to the bit (tests/test_gains.py checks them against
python-control, the reference, and the hold against ``cont2discrete``). That keeps python-control,
the matplotlib it imports, and scipy.signal (1 s of import) off the start path of the SITL
processes.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from math import exp

import numpy as np
from scipy.linalg import expm, solve, solve_discrete_are

Q_XY = 1e3
Q_Z = 1e6
R_NU = 1.0
T_PSI = 0.01


def chain(order: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold model (Ad, Bd) of an integrator chain of ``order`` states at period dt."""
    A = np.diag(np.ones(order - 1), 1)
    B = np.zeros((order, 1))
    B[-1, 0] = 1.0
    return zoh(A, B, dt)


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation (Ad, Bd) of x' = A x + B u over dt: the upper rows of
    expm(dt [[A, B], [0, 0]]), the operations of ``scipy.signal.cont2discrete(..., "zoh")``."""
    em = np.vstack((np.hstack((A, B)), np.hstack((np.zeros((B.shape[1], A.shape[0])),
                                                  np.zeros((B.shape[1], B.shape[1]))))))
    ms = expm(dt * em)[:A.shape[0], :]
    return np.asarray(ms[:, 0:A.shape[1]]), np.asarray(ms[:, A.shape[1]:])


def chain_lqr(q: float, r: float, dt: float, order: int = 4) -> np.ndarray:
    """Discrete LQR gain (1 x order) of an integrator chain with scalar weights q I and r."""
    Ad, Bd = (np.array(m, ndmin=2, dtype=float) for m in chain(order, dt))  # fresh C-ordered copies,
    Q, R, N = q * dt * np.eye(order), r * dt * np.eye(1), np.zeros((order, 1))  # as python-control
    X = solve_discrete_are(Ad, Bd, Q, R, e=None, s=N)
    return solve(Bd.T @ X @ Bd + R, Bd.T @ X @ Ad + N.T).ravel()


def critically_damped(T: float, dt: float) -> np.ndarray:
    """Gain (1 x 2) placing both discrete poles of a double integrator at exp(-dt / T)."""
    Ad, Bd = chain(2, dt)
    z = exp(-dt / T)
    return acker(Ad, Bd, [z, z])


def acker(A: np.ndarray, B: np.ndarray, poles) -> np.ndarray:
    """Ackermann's formula: K with eig(A - B K) = ``poles`` (single input)."""
    n = A.shape[0]
    ctrb = np.zeros((n, n))
    ctrb[:, :1] = B
    for k in range(1, n):
        ctrb[:, k:k + 1] = np.dot(A, ctrb[:, k - 1:k])
    if np.linalg.matrix_rank(ctrb) != n:
        raise ValueError("system not reachable: pole placement undefined")
    p = np.real(np.poly(poles))
    pmat = p[n] * np.linalg.matrix_power(A, 0)
    for i in np.arange(1, n + 1):
        pmat = pmat + p[n - i] * np.linalg.matrix_power(A, i)
    return np.linalg.solve(ctrb, pmat)[-1, :]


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
        """The paper's design at ``control_rate``; designed once per set of arguments (``_paper``)."""
        return _paper(float(control_rate), float(q_xy), float(q_z), float(r), float(t_psi))

    def closed_loop_poles(self) -> dict[str, np.ndarray]:
        """Discrete closed-loop eigenvalues of each chain (all inside the unit circle)."""
        out = {}
        for name, K in (("xy", self.xy), ("z", self.z), ("psi", self.psi)):
            Ad, Bd = chain(len(K), self.dt)
            out[name] = np.linalg.eigvals(Ad - Bd @ K[None, :])
        return out

    def as_dict(self) -> dict[str, list[float]]:
        return {"xy": self.xy.tolist(), "z": self.z.tolist(), "psi": self.psi.tolist(), "dt": self.dt}


@lru_cache(maxsize=64)
def _paper(control_rate: float, q_xy: float, q_z: float, r: float, t_psi: float) -> DFLGains:
    """``DFLGains.paper``, memoised: the two DAREs took 2.5 ms warm and 10.8 ms in a controller's
    first flight, inside the step that releases the vehicle (3 held inputs at 250 Hz in real time;
    the navigator now designs them when its parameters are set, ``Navigator.params_changed``, and
    the release finds them). The arrays are read-only, so the one instance can be shared."""
    dt = 1.0 / control_rate
    xy, z, psi = chain_lqr(q_xy, r, dt), chain_lqr(q_z, r, dt), critically_damped(t_psi, dt)
    for a in (xy, z, psi):
        a.flags.writeable = False
    return DFLGains(xy, z, psi, dt)
