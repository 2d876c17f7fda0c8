"""Controller names, their construction, and which path each may fly (table III)."""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from tailsitter_sitl.controller.base import Controller, HoldCompensation, OpenLoop, Reference
from tailsitter_sitl.controller.catalog import (  # noqa: F401 - re-exported: the registry's public names
    ALLOCATION,
    CLOSED_LOOP,
    CONTROLLER_NAMES,
    SINGULAR_REASON,
    TUNABLES,
    allocation_error,
    resolve_tunables,
)
from tailsitter_sitl.vehicle.airframe import Airframe


def make_controller(
    name: str,
    reference: Reference,
    airframe: Airframe,
    control_rate: float,
    hold_compensation: bool = True,
    params: Mapping[str, float] | None = None,
    handover: bool = True,
    project_gamma: bool = True,
    nim_solver: str = "newton",
) -> Controller:
    """Build the named controller for ``reference`` with the controller-side ``airframe``.

    ``params`` overrides entries of ``TUNABLES[name]`` (an unknown or non-positive one is a
    ValueError naming the valid ones). With ``hold_compensation`` (the default) the
    feed-forward's drift over each hold interval is compensated
    (``controller.base.HoldCompensation``). With ``handover`` (the default) a DFL hands over
    between its Psi- and Theta-inverse near the singular set of the one it flies
    (``controller.dfl.HANDOVER``, docs/controllers.md); without, it flies its own inverse only,
    as the paper's. With ``project_gamma`` (the default) the Psi-inverse keeps the thrust-axis
    acceleration on the controller's chain (``controller.dfl.DFL._project_gamma``); without, its
    gamma is the paper's plain integrator of nu. ``nim_solver`` is the DFLs' numerical inverse
    (NIM, and RIM's re-seed): ``"newton"`` (the default, the compiled Newton-Raphson) or
    ``"scipy"`` (``scipy.optimize.root``, the reference variant); ignored by the other laws.
    """
    law = build_law(name, reference, airframe, control_rate, params, handover, project_gamma,
                    nim_solver)
    if not hold_compensation:
        return law
    return HoldCompensation(law, reference, airframe, control_rate)


def _resolve(name: str, params: Mapping[str, float] | None) -> dict[str, float]:
    return resolve_tunables(name, params)


def build_law(name: str, reference: Reference, airframe: Airframe, control_rate: float,
              params: Mapping[str, float] | None = None, handover: bool = True,
              project_gamma: bool = True, nim_solver: str = "newton") -> Controller:
    """The named control law itself, evaluated at the sampling instants."""
    p = _resolve(name, params)
    if name == "open-loop":
        return OpenLoop(reference, airframe)
    if name == "csfl":
        from tailsitter_sitl.controller.csfl import CSFL

        return CSFL(reference, airframe, control_rate, t_p=p["t_p"], t_q=p["t_q"])
    from tailsitter_sitl.controller.dfl import DFL
    from tailsitter_sitl.controller.gains import DFLGains

    inverse, _, method = name.split("-")
    gains = DFLGains.paper(control_rate, q_xy=p["q_xy"], q_z=p["q_z"], r=p["r"], t_psi=p["t_psi"])
    return DFL(reference, airframe, control_rate, inverse, method,
               alpha=p.get("alpha", 100.0), gains=gains, handover=handover,
               project_gamma=project_gamma, nim_solver=nim_solver)


def design_gains(name: str, control_rate: float, params: Mapping[str, float] | None = None) -> None:
    """Design ``name``'s loop gains now (memoised: ``DFLGains.paper``), so that building the law
    later, at a release, finds them; nothing to design for open-loop and csfl. An unknown name or
    tunable is ``make_controller``'s to report: ignored here."""
    if name in ("open-loop", "csfl") or name not in CLOSED_LOOP:
        return
    try:
        p = _resolve(name, params)
    except (KeyError, ValueError):
        return
    from tailsitter_sitl.controller.gains import DFLGains

    DFLGains.paper(control_rate, q_xy=p["q_xy"], q_z=p["q_z"], r=p["r"], t_psi=p["t_psi"])


def controller_gains(name: str, control_rate: float,
                     params: Mapping[str, float] | None = None) -> dict[str, object]:
    """The tunables of ``name`` and the loop gains they give at ``control_rate`` (for records)."""
    p = _resolve(name, params)
    out: dict[str, object] = {"params": p}
    if name == "csfl":
        out["K_p"] = [1.0 / p["t_p"] ** 2, 2.0 / p["t_p"]]
        out["K_q"] = [1.0 / p["t_q"] ** 2, 2.0 / p["t_q"]]
    elif name != "open-loop":
        from tailsitter_sitl.controller.gains import DFLGains

        g = DFLGains.paper(control_rate, q_xy=p["q_xy"], q_z=p["q_z"], r=p["r"], t_psi=p["t_psi"])
        out["K"] = g.as_dict()
    return out


# A DFL inverse is treated as singular where the normalised determinant of its linear block
# (columns scaled to unit norm) falls below this, or where it changes sign between samples.
SINGULAR_DET = 1e-3


def singular_point(name: str, reference: Reference, airframe: Airframe, t_start: float,
                   t_end: float, step: float = 0.05) -> tuple[float, str] | None:
    """The first time in [t_start, t_end] where ``name``'s inverse is singular on ``reference``.

    Evaluates the controller's inverse (eq (11) and eq (12): the 4 x 4 block of the affine equations in
    its unknowns, on the reference's own flat state) every ``step`` s. Returns (t, reason), or
    None when the inverse is regular throughout (always None for open-loop and csfl).
    """
    if name not in CLOSED_LOOP or name == "csfl":
        return None
    from tailsitter_sitl.controller.dfl import DFL
    from tailsitter_sitl.controller.flat import SingularFlatMapError, flat_state

    law = DFL(reference, airframe, 100.0, name.split("-")[0], "nim")
    cols = law.inv.unknown_idx
    prev = None
    n = max(1, int(math.ceil((t_end - t_start) / step)))
    for k in range(n + 1):
        t = min(t_end, t_start + k * step)
        s = reference.sigma(t)
        try:
            xi = flat_state(s, airframe)
        except SingularFlatMapError as exc:
            return t, str(exc)
        w = law._measured(xi)
        w[9:12], w[12:15] = s.p[2], s.p[3]
        _, J = law._equations(w)
        block = J[:, cols]
        norms = np.linalg.norm(block, axis=0)
        det = float(np.linalg.det(block / np.where(norms > 0, norms, 1.0)))
        if name.startswith("theta"):  # det = (det J_h)^2 >= 0: watch J_h's sign instead
            jh = J[np.ix_([0, 1], [9, 10])]
            det = float(np.linalg.det(jh / np.linalg.norm(jh, axis=0)))
        if abs(det) < SINGULAR_DET or (prev is not None and det * prev < 0):
            return t, SINGULAR_REASON["theta" if name.startswith("theta") else "psi"].replace(
                "throughout: ", "")
        prev = det
    return None
