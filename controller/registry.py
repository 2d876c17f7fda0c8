"""Controller names, their construction, and which path each may fly (table III)."""

from __future__ import annotations

from controller.base import Controller, OpenLoop, Reference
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
    name: str, reference: Reference, airframe: Airframe, control_rate: float
) -> Controller:
    """Build the named controller for ``reference`` with the controller-side ``airframe``."""
    if name == "open-loop":
        return OpenLoop(reference, airframe)
    if name in CLOSED_LOOP:
        raise NotImplementedError(f"controller {name!r} is not built yet")
    raise KeyError(f"unknown controller {name!r}; choose one of: {', '.join(CONTROLLER_NAMES)}")
