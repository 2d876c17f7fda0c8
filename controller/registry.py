"""Controller names, their construction, and which path each may fly (table III)."""

from __future__ import annotations

from controller.base import Controller, HoldCompensation, OpenLoop, Reference
from sitl.airframe import Airframe

# Table III as reconstructed in the errata: the Theta-inverse is singular on the acrobatic turn
# (theta crosses 0), the Psi-inverse on landing and take-off (phi = dphi = dpsi = 0).
CLOSED_LOOP = ("csfl", "psi-dfl-nim", "psi-dfl-rim", "theta-dfl-nim", "theta-dfl-rim")
CONTROLLER_NAMES = ("open-loop",) + CLOSED_LOOP
ALLOCATION: dict[str, tuple[str, ...]] = {
    "acrobatic-turn": ("csfl", "psi-dfl-nim", "psi-dfl-rim"),
    "ascending-turn": CLOSED_LOOP,
    "landing": ("csfl", "theta-dfl-nim", "theta-dfl-rim"),
    "take-off": ("csfl", "theta-dfl-nim", "theta-dfl-rim"),
}
SINGULAR_REASON = {
    "psi": "the Psi-inverse is singular on this path (phi = 0, dphi = 0, dpsi = 0 throughout: "
    "section III-F)",
    "theta": "the Theta-inverse is singular on this path (theta crosses 0: section III-F)",
}


def allocation_error(controller: str, path: str) -> str | None:
    """Why table III does not allocate ``controller`` to ``path`` (None when it does)."""
    if controller == "open-loop" or path not in ALLOCATION or controller in ALLOCATION[path]:
        return None
    family = "psi" if controller.startswith("psi") else "theta"
    return f"{controller} may not fly {path}: {SINGULAR_REASON[family]}; use --force to fly it anyway"


def make_controller(
    name: str,
    reference: Reference,
    airframe: Airframe,
    control_rate: float,
    hold_compensation: bool = True,
) -> Controller:
    """Build the named controller for ``reference`` with the controller-side ``airframe``.

    With ``hold_compensation`` (the default) the feed-forward's drift over each hold interval
    is compensated (``controller.base.HoldCompensation``).
    """
    law = build_law(name, reference, airframe, control_rate)
    if not hold_compensation:
        return law
    return HoldCompensation(law, reference, airframe, control_rate)


def build_law(name: str, reference: Reference, airframe: Airframe, control_rate: float) -> Controller:
    """The named control law itself, evaluated at the sampling instants."""
    if name == "open-loop":
        return OpenLoop(reference, airframe)
    if name == "csfl":
        from controller.csfl import CSFL

        return CSFL(reference, airframe, control_rate)
    if name in ("psi-dfl-nim", "psi-dfl-rim", "theta-dfl-nim", "theta-dfl-rim"):
        from controller.dfl import DFL

        inverse, _, method = name.split("-")
        return DFL(reference, airframe, control_rate, inverse, method)
    raise KeyError(f"unknown controller {name!r}; choose one of: {', '.join(CONTROLLER_NAMES)}")
