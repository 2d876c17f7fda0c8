"""The DFL's discrete gains (controller/gains.py, scipy only) against python-control, the reference:
the same operations, so the same bits at the paper's tuning; close elsewhere; stable loops."""

import control
import numpy as np
import pytest

from tailsitter_sitl.controller import gains


def _reference(q: float, r: float, dt: float, order: int = 4) -> np.ndarray:
    A = np.diag(np.ones(order - 1), 1)
    B = np.zeros((order, 1))
    B[-1, 0] = 1.0
    sysd = control.c2d(control.ss(A, B, np.eye(order), np.zeros((order, 1))), dt, "zoh")
    K, _, _ = control.dlqr(sysd.A, sysd.B, q * dt * np.eye(order), r * dt * np.eye(1))
    return np.asarray(K).ravel()


@pytest.mark.parametrize("rate", [100.0, 250.0, 500.0, 1000.0])
def test_paper_gains_equal_python_control_to_the_bit(rate: float) -> None:
    dt = 1.0 / rate
    g = gains.DFLGains.paper(rate)
    assert np.array_equal(g.xy, _reference(gains.Q_XY, gains.R_NU, dt))
    assert np.array_equal(g.z, _reference(gains.Q_Z, gains.R_NU, dt))
    Ad, Bd = gains.chain(2, dt)
    z = np.exp(-dt / gains.T_PSI)
    assert np.array_equal(g.psi, np.asarray(control.acker(Ad, Bd, [z, z])).ravel())


@pytest.mark.parametrize("q,r,rate", [(1.0, 1.0, 50.0), (1e4, 0.1, 250.0), (3e6, 2.0, 400.0)])
def test_other_weights_match_python_control(q: float, r: float, rate: float) -> None:
    np.testing.assert_allclose(gains.chain_lqr(q, r, 1.0 / rate), _reference(q, r, 1.0 / rate), rtol=1e-9)


def test_closed_loops_are_stable_and_psi_poles_are_placed() -> None:
    g = gains.DFLGains.paper(250.0)
    poles = g.closed_loop_poles()
    assert all(np.all(np.abs(p) < 1.0) for p in poles.values())
    np.testing.assert_allclose(poles["psi"], np.exp(-g.dt / gains.T_PSI), rtol=1e-6)


def test_unreachable_pair_is_refused() -> None:
    with pytest.raises(ValueError, match="not reachable"):
        gains.acker(np.eye(2), np.zeros((2, 1)), [0.5, 0.5])


def test_gains_module_does_not_import_python_control() -> None:
    import subprocess
    import sys

    code = ("import sys, tailsitter_sitl.controller.gains; "
            "print('control' in sys.modules, 'matplotlib' in sys.modules, 'scipy.signal' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False", "False"]


@pytest.mark.parametrize("order", [1, 2, 3, 4])
@pytest.mark.parametrize("dt", [1 / 250.0, 1 / 400.0, 0.01, 0.1])
def test_zero_order_hold_is_cont2discrete_to_the_bit(order: int, dt: float) -> None:
    from scipy.signal import cont2discrete

    from tailsitter_sitl.controller.gains import chain

    A = np.diag(np.ones(order - 1), 1)
    B = np.zeros((order, 1))
    B[-1, 0] = 1.0
    want = cont2discrete((A, B, np.eye(order), np.zeros((order, 1))), dt, "zoh")[:2]
    got = chain(order, dt)
    for g, w in zip(got, want):
        assert g.shape == w.shape and g.tobytes() == np.asarray(w).tobytes()


def test_the_paper_design_is_made_once_and_shared_read_only():
    """``DFLGains.paper`` keeps its designs (the controller designs its law's gains before the
    release, which then finds them): the same object for the same rate and weights, whatever their
    number type, its arrays read-only so that no law can change another's gains; other weights, or
    another rate, another design."""
    from tailsitter_sitl.controller.gains import DFLGains, chain_lqr

    g = DFLGains.paper(250.0)
    assert DFLGains.paper(250) is g and DFLGains.paper(250.0, q_xy=1e3) is g
    assert not (g.xy.flags.writeable or g.z.flags.writeable or g.psi.flags.writeable)
    with pytest.raises(ValueError):
        g.xy[0] = 0.0
    assert np.array_equal(g.xy, chain_lqr(1e3, 1.0, 1.0 / 250.0))
    assert DFLGains.paper(250.0, q_xy=2e3) is not g and DFLGains.paper(500.0) is not g
