"""The paper's uncertainties, eq (28): an initial-state bias and an exogenous input perturbation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Uncertainty:
    """Standard deviations of the initial-state bias (12) and the input perturbation (4)."""

    state_std: tuple[float, ...]
    input_std: tuple[float, ...]

    def __post_init__(self) -> None:  # the input's deviations as an array once (the plant draws every step)
        object.__setattr__(self, "_input_std", np.asarray(self.input_std, dtype=np.float64))

    def sample_initial_state(self, xi_d0: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """xi(0) ~ N(xi_d(0), Sigma_xixi)."""
        return xi_d0 + rng.standard_normal(12) * np.asarray(self.state_std)

    def sample_input(self, rng: np.random.Generator) -> np.ndarray:
        """d upsilon ~ N(0, Sigma_upsilon upsilon), drawn once per control interval."""
        return rng.standard_normal(4) * self._input_std  # type: ignore[attr-defined, no-any-return]


# eq (28): Sigma_xixi = diag(I3 1e2, I3 1e-4, 0, 0, 0, 0, 0, 0); Sigma_uu = diag(I2 1e-2, I2 1e-8).
PAPER_EQ28 = Uncertainty(
    state_std=(10.0,) * 3 + (1e-2,) * 3 + (0.0,) * 6,
    input_std=(1e-1, 1e-1, 1e-4, 1e-4),
)
NO_NOISE = Uncertainty(state_std=(0.0,) * 12, input_std=(0.0,) * 4)


def streams(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Independent generators for the initial bias and the input perturbation of one run."""
    a, b = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(a), np.random.default_rng(b)
