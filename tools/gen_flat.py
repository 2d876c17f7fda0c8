"""Generate ``controller/_flat_codegen.py``: the attitude part of the flat map, eq (7) and eq (8).

The flat map of the paper gives the attitude (phi, theta) of the tailsitter as a closed-form
function of the flat output's derivatives. Its time derivatives (needed for omega in Xi and for
omega-dot in Upsilon) are obtained here by exact symbolic differentiation along the flat
trajectory, then emitted as straight-line float code with common subexpressions eliminated,
each function compiled by numba (``@njit(cache=True)``, no fastmath: the same IEEE operations
as the plain-Python body, which stays available as ``.py_func``). Nothing here runs at flight
time: the generated module uses ``math`` and ``numba`` only.

Run:  python tools/gen_flat.py   (rewrites controller/_flat_codegen.py; a test checks it is current)
"""

from __future__ import annotations

import pathlib
import sys

import sympy as sp
from sympy.printing.pycode import PythonCodePrinter

OUT = pathlib.Path(__file__).resolve().parents[1] / "controller" / "_flat_codegen.py"

# Flat-output derivatives: velocity v = p', acceleration a = p'', jerk j = p''', snap s = p''''.
vx, vy, vz = sp.symbols("vx vy vz", real=True)
ax, ay, az = sp.symbols("ax ay az", real=True)
jx, jy, jz = sp.symbols("jx jy jz", real=True)
sx, sy, sz = sp.symbols("sx sy sz", real=True)
psi, dpsi, ddpsi = sp.symbols("psi dpsi ddpsi", real=True)
m, g, kL = sp.symbols("m g kL", positive=True)
sgn = sp.Symbol("sgn", real=True)

# Total time derivative along the flat trajectory: (symbol, its derivative).
CHAIN = [(vx, ax), (vy, ay), (vz, az), (ax, jx), (ay, jy), (az, jz),
         (jx, sx), (jy, sy), (jz, sz), (psi, dpsi), (dpsi, ddpsi)]


def ddt(expr: sp.Expr) -> sp.Expr:
    return sum(sp.diff(expr, s) * ds for s, ds in CHAIN)


def attitude() -> tuple[sp.Expr, sp.Expr]:
    """phi (eq (7)) and theta (eq (8), erratum E2) from f = m (p'' + g e_z) and v = p'."""
    c, s = sp.cos(psi), sp.sin(psi)
    fx, fy, fz = m * ax, m * ay, m * (az + g)
    f1x = c * fx + s * fy          # f'  = rot_z^T(psi) f
    f1y = -s * fx + c * fy
    f1z = fz
    phi = -sp.atan(f1y / f1z)      # eq (7), principal branch
    # On that branch cos(phi) = |f'_z| / n and sin(phi) = -sgn(f'_z) f'_y / n, n = |(f'_y, f'_z)|.
    n = sp.sqrt(f1y**2 + f1z**2)
    cphi, sphi = sgn * f1z / n, -sgn * f1y / n
    v1x = c * vx + s * vy          # v'  = rot_z^T(psi) v
    v1y = -s * vx + c * vy
    v1z = vz
    V = sp.sqrt(vx**2 + vy**2 + vz**2)
    f2x, f2z = f1x, sgn * n        # f'' = rot_x^T(phi) f'  (f''_y = 0 by construction)
    v2x, v2z = v1x, -sphi * v1y + cphi * v1z
    Ax = f2x + kL * V * v2x        # a = f'' + k_L |v| v''  (erratum C5)
    Az = f2z + kL * V * v2z
    theta = sp.atan2(-Az, Ax)
    return phi, theta


# Measured attitude and its rates, used by the inverse maps (eq (11), eq (12) and eq (17)).
phi_m, theta_m, dphi_m, dtheta_m = sp.symbols("phi theta dphi dtheta", real=True)


def inverse_equations() -> list[sp.Expr]:
    """eq (17) and its time derivative as four residuals, affine in (p'', p''') given the state.

    A: tan(phi) (z'' + g) = s_psi x'' - c_psi y''                (eq (7))
    B: s_theta a_x + c_theta a_z = 0 with a = f'' + k_L |v| v''  (eq (8a), the lift constraint)
    C, D: their time derivatives along the trajectory, with the measured rates.
    With phi and theta taken from the state, all four are affine in p'' and p''' (errata E12).
    """
    c, s = sp.cos(psi), sp.sin(psi)
    cph, sph, cth, sth = sp.cos(phi_m), sp.sin(phi_m), sp.cos(theta_m), sp.sin(theta_m)
    V = sp.sqrt(vx**2 + vy**2 + vz**2)
    v1x, v1y, v1z = c * vx + s * vy, -s * vx + c * vy, vz
    A = s * ax - c * ay - sp.tan(phi_m) * (az + g)
    Ax = m * (c * ax + s * ay) + kL * V * v1x
    Az = m * (az + g) / cph + kL * V * (-sph * v1y + cph * v1z)
    B = (sth * Ax + cth * Az) / m
    chain = [(vx, ax), (vy, ay), (vz, az), (ax, jx), (ay, jy), (az, jz), (psi, dpsi),
             (phi_m, dphi_m), (theta_m, dtheta_m)]

    def d(e: sp.Expr) -> sp.Expr:
        return sum(sp.diff(e, a) * b for a, b in chain)

    return [A, B, d(A), d(B)]


W_ARGS = [vx, vy, vz, psi, phi_m, theta_m, dpsi, dphi_m, dtheta_m, ax, ay, az, jx, jy, jz]


def emit(name: str, args: list[sp.Symbol], outs: list[sp.Expr], doc: str) -> str:
    repl, reduced = sp.cse(outs, symbols=sp.numbered_symbols("x"), optimizations="basic")
    printer = PythonCodePrinter({"fully_qualified_modules": False})
    lines = ["@njit(cache=True)", f"def {name}({', '.join(str(a) for a in args)}):", f'    """{doc}"""']
    for sym, expr in repl:
        lines.append(f"    {sym} = {printer.doprint(expr)}")
    # Constant outputs as floats, so that each function returns a tuple of float64 only.
    outs_src = (repr(float(e)) if e.is_Number else printer.doprint(e) for e in reduced)
    lines.append("    return (" + ", ".join(outs_src) + ",)")
    return "\n".join(lines) + "\n"


def main() -> None:
    phi, theta = attitude()
    dphi, dtheta = ddt(phi), ddt(theta)
    ddphi, ddtheta = ddt(dphi), ddt(dtheta)
    common = [vx, vy, vz, ax, ay, az, psi, m, g, kL, sgn]
    rate_args = common + [jx, jy, jz, dpsi]
    acc_args = rate_args + [sx, sy, sz, ddpsi]
    src = [
        '"""Generated by tools/gen_flat.py from eq (7) and eq (8); do not edit by hand."""\n',
        "# ruff: noqa\n",
        "from math import atan, atan2, cos, sin, sqrt, tan\n\n",
        "from numba import njit\n\n\n",
        emit("attitude", common, [phi, theta],
             "(phi, theta) from velocity, acceleration and yaw: eq (7) and eq (8a)."),
        "\n\n",
        emit("attitude_rates", rate_args, [phi, theta, dphi, dtheta],
             "(phi, theta, dphi, dtheta): eq (7) and eq (8a) and their time derivative."),
        "\n\n",
        emit("attitude_accels", acc_args, [phi, theta, dphi, dtheta, ddphi, ddtheta],
             "(phi, theta) and their first and second time derivatives."),
    ]
    rates = [phi, theta, dphi, dtheta]
    jac_vars = [ax, ay, az, jx, jy, jz]
    rate_jac = [sp.diff(e, v) for e in rates for v in jac_vars]
    src += [
        "\n\n",
        emit("attitude_rates_jacobian", rate_args, rates + rate_jac,
             "(phi, theta, dphi, dtheta) and their Jacobian (row-major 4 x 6) w.r.t. (p'', p''')."),
    ]
    G = inverse_equations()
    G_jac = [sp.diff(e, v) for e in G for v in W_ARGS]
    src += [
        "\n\n",
        emit("inverse_equations", W_ARGS + [m, g, kL], G + G_jac,
             "Residuals (A, B, C, D) of eq (17) and its time derivative, and their Jacobian "
             "(row-major 4 x 15) w.r.t. (v, psi, phi, theta, dpsi, dphi, dtheta, p'', p''')."),
    ]
    text = "".join(src)
    if len(sys.argv) > 1 and sys.argv[1] == "--print":
        print(text)
        return
    OUT.write_text(text)
    print(f"wrote {OUT} ({len(text.splitlines())} lines)")


if __name__ == "__main__":
    main()
