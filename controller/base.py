"""The interface every controller implements, and the feed-forward (open-loop) controller."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from controller.flat import FlatOutput, flat_input
from sitl.airframe import Airframe


class Reference(Protocol):
    """A flat reference sigma_d(t): p up to its 4th derivative, psi up to its 2nd."""

    def sigma(self, t: float) -> FlatOutput: ...


class Controller(Protocol):
    """One discrete controller: called once per control period with the measured state."""

    name: str

    def step(self, t: float, xi: np.ndarray) -> np.ndarray:
        """Input u = (T1, T2, delta1, delta2) to hold from time t until the next call."""
        ...


class OpenLoop:
    """Feed-forward only: u(t) = Upsilon[sigma_d(t)] (eq 10), the measured state is ignored."""

    name = "open-loop"

    def __init__(self, reference: Reference, airframe: Airframe) -> None:
        self.reference = reference
        self.airframe = airframe

    def step(self, t: float, xi: np.ndarray) -> np.ndarray:
        return flat_input(self.reference.sigma(t), self.airframe)
