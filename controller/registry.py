"""Controller names, their construction, and which path each may fly (table III)."""

from __future__ import annotations

from controller.base import Controller, OpenLoop, Reference
from sitl.airframe import Airframe

CONTROLLER_NAMES = ("open-loop",)


def make_controller(
    name: str, reference: Reference, airframe: Airframe, control_rate: float
) -> Controller:
    """Build the named controller for ``reference`` with the controller-side ``airframe``."""
    if name == "open-loop":
        return OpenLoop(reference, airframe)
    raise KeyError(f"unknown controller {name!r}; choose one of: {', '.join(CONTROLLER_NAMES)}")
