"""RIM's step in one compiled call (``dfl_kernels.rim_step``) gives the floats of the step made kernel
by kernel (``DFL._step_by_calls``), bit for bit, and leaves the cases it does not make (the first
step, re-seeds, hand-overs, errors) to it with nothing changed."""

import numpy as np
import pytest

from tailsitter_sitl.controller import dfl_kernels as kn
from tailsitter_sitl.controller.dfl import DFL
from tailsitter_sitl.controller.registry import make_controller
from tailsitter_sitl.missions.paths import get_path
from tailsitter_sitl.simulate import simulate
from tailsitter_sitl.vehicle.airframe import load_airframe
from tailsitter_sitl.vehicle.dynamics import GimbalLockError


def _fly(name: str, path_name: str, airframe: str, compiled: bool, duration: float = 10.0):
    af, path = load_airframe(airframe), get_path(path_name)
    ctl = make_controller(name, path, af, 250.0)
    inner = ctl.inner if hasattr(ctl, "inner") else ctl
    assert isinstance(inner, DFL)
    made = [0, 0]  # steps the compiled call made, steps it left to the calls
    original = inner._step_compiled

    def step_compiled(xi, ref):
        u = original(xi, ref) if compiled else None
        made[u is None] += 1
        return u

    inner._step_compiled = step_compiled  # type: ignore[method-assign]
    internals: list[dict[str, float]] = []
    result = simulate(path, ctl, af, duration, 0,
                      on_step=lambda *_: internals.append(dict(inner.internals)))
    return result, inner, made, internals


@pytest.mark.parametrize("name, path_name, airframe", [
    ("psi-dfl-rim", "ascending-turn", "ux5"),  # the default flight: the gamma projection
    ("theta-dfl-rim", "acrobatic-turn", "ux5"),  # hand-overs and re-seeds on the way
    ("psi-dfl-rim", "acrobatic-turn", "ux5-propwash-drag"),  # Upsilon's own RIM (eq (P12))
])
def test_compiled_step_is_the_step_by_calls_to_the_bit(name, path_name, airframe):
    a, ia, made, log_a = _fly(name, path_name, airframe, compiled=True)
    b, ib, _, log_b = _fly(name, path_name, airframe, compiled=False)
    arrays = [k for k, v in vars(a).items() if isinstance(v, np.ndarray)]
    assert arrays
    for k in arrays:
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    assert log_a == log_b  # every step's internals, keys and floats
    for k in ("gamma", "lam", "_thrusts", "_ups_info"):
        assert np.array_equal(getattr(ia, k), getattr(ib, k), equal_nan=True), k
    assert (ia.handovers, ia.reseeds, ia.ups_restarts) == (ib.handovers, ib.reseeds, ib.ups_restarts)
    assert made[0] >= 0.99 * len(a.t) - 10  # the compiled call made (nearly) every step
    if name == "theta-dfl-rim":  # the cases left to the calls were met and made there
        assert ia.handovers > 0 and ia.reseeds > 0 and made[1] > 0
    if airframe == "ux5-propwash-drag":
        assert ia.af.elevon_drag != 0.0 and "ups_residual" in log_a[-1]
    # one compiled signature: no call fell back to a compile at run time
    assert len(kn.rim_step.signatures) == 1


def test_a_step_the_compiled_call_cannot_make_changes_nothing_and_raises_as_before():
    af, path = load_airframe(), get_path("ascending-turn")
    ctl = make_controller("psi-dfl-rim", path, af, 250.0)
    result = simulate(path, ctl, af, 0.2, 0)
    inner = ctl.inner
    xi = np.array(result.xi[-1], dtype=np.float64)
    ref = path.sigma(0.2)
    before = {k: np.copy(getattr(inner, k)) for k in ("gamma", "lam", "_p2_pred", "_thrusts", "_ups_info")}
    assert inner._step_compiled(xi.copy(), ref) is not None  # it makes this step ...
    for k, v in before.items():
        setattr(inner, k, v.copy())
    locked = xi.copy()
    locked[4] = np.pi / 2  # ... not one at gimbal lock
    assert inner._step_compiled(locked, ref) is None
    for k, v in before.items():
        assert np.array_equal(getattr(inner, k), v, equal_nan=True), k
    with pytest.raises(GimbalLockError):
        inner.step(0.2, locked)
    inner.lam = inner.lam + 1e3  # the proxy far off: |k''| beyond RIM_RESEED, a re-seed by the calls
    before["lam"] = inner.lam.copy()
    assert inner._step_compiled(xi.copy(), ref) is None
    for k, v in before.items():
        assert np.array_equal(getattr(inner, k), v, equal_nan=True), k
    inner.step(0.2, xi.copy())
    assert inner.reseeds == 1 and abs(inner.internals["k2_0"]) < kn.RIM_RESEED
