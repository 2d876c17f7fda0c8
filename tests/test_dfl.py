"""Psi- and Theta-DFL with NIM and RIM: the inverse, the gains, tracking, and eq (27)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from tailsitter_sitl.controller.dfl import DFL
from tailsitter_sitl.controller.flat import flat_state
from tailsitter_sitl.controller.gains import DFLGains, chain, chain_lqr
from tailsitter_sitl.controller.registry import ALLOCATION, make_controller
from tailsitter_sitl.missions.paths import get_path
from tailsitter_sitl.simulate import simulate
from tailsitter_sitl.sitl.plant import Plant
from tailsitter_sitl.vehicle.airframe import load_airframe

AF = load_airframe()


def test_discrete_gains_are_stable_where_the_continuous_ones_are_not():
    """ERRATA's hazard: the continuous z design held at 250 Hz is unstable; ours is not."""
    import control

    dt = 1 / 250
    A = np.diag(np.ones(3), 1)
    B = np.zeros((4, 1))
    B[3] = 1
    Kc, _, _ = control.lqr(A, B, 1e6 * np.eye(4), np.eye(1))
    Ad, Bd = chain(4, dt)
    assert np.abs(np.linalg.eigvals(Ad - Bd @ np.asarray(Kc))).max() > 1.0
    gains = DFLGains.paper(250)
    for name, poles in gains.closed_loop_poles().items():
        assert np.abs(poles).max() < 1.0, name
    # The psi loop is the critically damped T_psi = 0.01 s one: a double pole at exp(-dt/T).
    np.testing.assert_allclose(gains.closed_loop_poles()["psi"], np.exp(-0.4), atol=1e-6)
    # At a high rate the discrete LQR tends to the continuous one.
    np.testing.assert_allclose(chain_lqr(1e3, 1.0, 1e-5), np.asarray(
        control.lqr(A, B, 1e3 * np.eye(4), np.eye(1))[0]).ravel(), rtol=2e-3)


@pytest.mark.parametrize(("inverse", "path"), [("psi", "ascending-turn"), ("psi", "acrobatic-turn"),
                                               ("theta", "ascending-turn"), ("theta", "take-off"),
                                               ("theta", "landing")])
def test_nim_and_rim_recover_the_flat_jet(inverse, path):
    """On the reference, both inverses return the true (p'', p''') of sigma_d(t): NIM with both
    solvers from a wrong warm start; RIM given the true proxy (from a wrong one:
    test_rim_constraint_decays_like_exp_minus_alpha_t)."""
    ref = get_path(path)
    nims = [DFL(ref, AF, 250, inverse, "nim", nim_solver=solver) for solver in ("newton", "scipy")]
    rim = DFL(ref, AF, 250, inverse, "rim")
    for t in np.linspace(0.5, 9.5, 7):
        s = ref.sigma(t)
        xi = flat_state(s, AF)
        truth = np.concatenate([s.p[2], s.p[3]])
        for ctrl in (*nims, rim):
            ctrl.gamma = truth[np.array(ctrl.inv.gamma_idx) - 9]
            ctrl.lam = truth[np.array(ctrl.inv.lam_idx) - 9]
            ctrl._guess = truth[np.array(ctrl.inv.unknown_idx) - 9] + 0.05  # a wrong warm start
            w = ctrl._measured(xi)
            w[ctrl.inv.gamma_idx] = ctrl.gamma
            if ctrl.method == "nim":
                ctrl._solve_nim(w)
            else:
                k2, _, _, _ = ctrl._solve_rim(w)
                assert np.abs(k2).max() < 1e-9
            np.testing.assert_allclose(w[9:15], truth, atol=1e-8)


def test_inverse_singular_where_table_iii_says():
    """The Psi-inverse's explicit block is singular on the take-off (phi = dphi = dpsi = 0)."""
    from tailsitter_sitl.controller.flat import SingularFlatMapError

    ref = get_path("take-off")
    rim = DFL(ref, AF, 250, "psi", "rim")
    w = rim._measured(flat_state(ref.sigma(3.0), AF))
    w[rim.inv.gamma_idx] = rim.gamma
    with pytest.raises(SingularFlatMapError, match="singular"):
        rim._solve_rim(w)


# Noise-free from the exact initial state, 250 Hz, hold compensation on: the largest position error
# [m] and attitude error [deg] over the flight, measured (``.venv/bin/python tests/test_dfl.py``
# prints them), and the bounds asserted: 3x the measured value, so that a wrong law (a dropped
# feed-forward, the hold compensation off, a sign error in the model) fails where a loose bound
# would pass (tools/mutation_check.py).
MEASURED = {
    ("acrobatic-turn", "csfl"): (9.40e-6, 1.22e-5),
    ("acrobatic-turn", "psi-dfl-nim"): (1.84e-5, 3.15e-5),
    ("acrobatic-turn", "psi-dfl-rim"): (2.27e-4, 6.99e-4),
    ("ascending-turn", "csfl"): (1.60e-6, 1.58e-6),
    ("ascending-turn", "psi-dfl-nim"): (1.17e-5, 8.75e-6),
    ("ascending-turn", "psi-dfl-rim"): (3.50e-5, 4.91e-5),
    ("ascending-turn", "theta-dfl-nim"): (1.16e-5, 8.83e-6),
    ("ascending-turn", "theta-dfl-rim"): (6.80e-5, 7.43e-5),
    ("landing", "csfl"): (9.18e-6, 1.57e-5),
    ("landing", "theta-dfl-nim"): (1.66e-5, 2.90e-5),
    ("landing", "theta-dfl-rim"): (1.62e-5, 2.78e-5),
    ("take-off", "csfl"): (2.36e-6, 1.98e-6),
    ("take-off", "theta-dfl-nim"): (6.16e-6, 6.18e-6),
    ("take-off", "theta-dfl-rim"): (6.03e-6, 5.93e-6),
}
BOUND_FACTOR = 3.0
ALL_PAIRS = [(p, c) for p, cs in ALLOCATION.items() for c in cs if c != "open-loop"]
NIM_PAIRS = [(p, c) for p, c in ALL_PAIRS if c.endswith("-nim")]
RIM_PAIRS = [(p, c) for p, c in ALL_PAIRS if c.endswith("-rim")]
ALPHA = 100.0  # 1/s, RIM's documented rate (docs/controllers.md), not read from the code under test


def noise_free_flight(path: str, name: str, nim_solver: str = "newton"):
    """The flight of ``name`` on ``path`` from Xi[sigma_d(0)], no noise, and its largest position
    [m] and attitude [deg] errors."""
    ref = get_path(path)
    ctrl = make_controller(name, ref, AF, 250, nim_solver=nim_solver)
    res = simulate(ref, ctrl, AF, ref.duration, seed=None)
    att = np.abs((res.xi[:, 3:6] - res.xi_d[:, 3:6] + np.pi) % (2 * np.pi) - np.pi).max()
    return res, ctrl, res.max_position_error(), float(np.degrees(att))


def test_every_allocated_pair_has_a_measured_bound():
    assert sorted(MEASURED) == sorted(ALL_PAIRS)


@pytest.mark.parametrize(("path", "name"), ALL_PAIRS)
def test_noise_free_tracking(path, name):
    """From the exact initial state, no noise: within 3x the measured errors throughout."""
    res, _, pos, att = noise_free_flight(path, name)
    assert res.diverged is None
    pos_bound, att_bound = (BOUND_FACTOR * v for v in MEASURED[(path, name)])
    assert pos < pos_bound, (pos, pos_bound)
    assert att < att_bound, (att, att_bound)


@pytest.mark.parametrize(("path", "name"), NIM_PAIRS)
def test_compiled_newton_nim_flies_as_scipy_root(path, name):
    """The compiled Newton-Raphson NIM and scipy's root (the reference) fly the same noise-free
    flight to their tolerance (1e-12 relative): states and inputs within 1e-9; Newton converges
    on every step, in at most 3 steps from the previous step's solution."""
    newton, ctrl, _, _ = noise_free_flight(path, name)
    ref_run, _, _, _ = noise_free_flight(path, name, nim_solver="scipy")
    assert newton.diverged is None and ref_run.diverged is None
    assert np.abs(newton.xi - ref_run.xi).max() < 1e-9
    assert np.abs(newton.u - ref_run.u).max() < 1e-9
    law = ctrl.inner
    assert law.nim_unconverged == 0 and law.nim_restarts == 0 and law.nim_solves == newton.steps
    assert 1 <= law.internals["nim_iterations"] <= 3


def test_unconverged_nim_is_counted_or_fails():
    """A solve that misses its tolerance is counted in the internals, never silently accepted.
    The compiled Newton that fails from the previous solution (here: no step allowed from a guess
    0.05 off) restarts once from the affine equations' exact solution (counted); with tolerances
    it cannot meet, the solve is counted unconverged and accepted only with a residual below
    NIM_FAIL, else it fails. scipy's root reporting failure is counted too."""
    import scipy.optimize

    import tailsitter_sitl.controller.dfl as dfl
    from tailsitter_sitl.controller.flat import SingularFlatMapError

    def solve(law, path, tol, offset):
        s = get_path(path).sigma(2.0)
        truth = np.concatenate([s.p[2], s.p[3]])
        law._nim_tol = np.array(tol, dtype=np.float64)
        law.gamma = truth[np.array(law.inv.gamma_idx) - 9]
        law._guess = truth[np.array(law.inv.unknown_idx) - 9] + offset
        w = law._measured(flat_state(s, AF), law.gamma)
        law._solve_nim(w)
        return np.abs(w[9:15] - truth).max()

    ref = get_path("ascending-turn")
    law = DFL(ref, AF, 250, "theta", "nim")
    assert solve(law, "ascending-turn", [dfl.NIM_FTOL, dfl.NIM_XTOL, 20], 1e-3) < 1e-9
    assert (law.nim_restarts, law.nim_unconverged) == (0, 0)
    assert solve(law, "ascending-turn", [dfl.NIM_FTOL, dfl.NIM_XTOL, 0], 0.05) < 1e-9
    assert (law.nim_restarts, law.nim_unconverged) == (1, 0)
    assert solve(law, "ascending-turn", [-1.0, -1.0, 2], 1e-3) < 1e-9  # tolerances out of reach
    assert (law.nim_restarts, law.nim_unconverged) == (2, 1)
    assert law.internals["nim_residual"] < dfl.NIM_FAIL

    def stuck(guess, w, idx, target, prm, tol, x, r):  # a Newton that ends far from the root
        x[:] = guess
        return dfl.kn.UNCONVERGED, 20, 0.1

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(dfl.kn, "nim_newton", stuck)
        with pytest.raises(SingularFlatMapError, match="numerical inverse failed"):
            solve(law, "ascending-turn", [dfl.NIM_FTOL, dfl.NIM_XTOL, 20], 0.05)
    assert (law.nim_restarts, law.nim_unconverged) == (3, 2)

    class Failed:  # what scipy returns when hybrd stops without meeting xtol
        def __init__(self, x):
            self.x, self.success, self.nfev = x, False, 7
            self.message = "The iteration is not making good progress"

    scipy_law = DFL(ref, AF, 250, "theta", "nim", nim_solver="scipy")
    s = ref.sigma(2.0)
    truth = np.concatenate([s.p[2], s.p[3]])
    solution = truth[np.array(scipy_law.inv.unknown_idx) - 9]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(scipy.optimize, "root", lambda fun, x0, **kw: Failed(solution))  # (imported at the call)
        scipy_law.gamma = truth[np.array(scipy_law.inv.gamma_idx) - 9]
        scipy_law._solve_nim(scipy_law._measured(flat_state(s, AF), scipy_law.gamma))
    assert scipy_law.nim_unconverged == 1


def test_the_z_loop_is_the_designed_discrete_one():
    """Theta-DFL holds (z'', z''') as its own chain: started with z''' off by 0.05 m/s^3 on the
    take-off, the chain's z''' error follows the designed discrete closed loop (Ad - Bd K_z)^k
    (fast pole 0.056) within 1e-3 of the offset (measured 1e-5); z gains scaled by 1.3 miss it
    by 0.28 of the offset."""
    ref = get_path("take-off")
    ctrl = make_controller("theta-dfl-rim", ref, AF, 250)
    law = ctrl.inner
    law.gamma = law.gamma + np.array([0.0, 0.05])
    plant = Plant(AF, flat_state(ref.sigma(0.0), AF))
    Ad, Bd = chain(4, 0.004)
    Acl = Ad - Bd @ DFLGains.paper(250).z[None, :]
    e_pred = np.array([0.0, 0.0, 0.0, 0.05])
    worst = 0.0
    for k in range(60):
        t = k * 0.004
        worst = max(worst, abs(law.gamma[1] - ref.sigma(t).p[3][2] - e_pred[3]))
        plant.step(ctrl.step(t, plant.xi), 0.004)
        e_pred = Acl @ e_pred
    assert worst < 1e-3 * 0.05, worst


@pytest.mark.parametrize(("path", "name"), [("ascending-turn", "psi-dfl-rim"),
                                            ("acrobatic-turn", "psi-dfl-nim"),
                                            ("landing", "theta-dfl-rim"),
                                            ("take-off", "theta-dfl-nim")])
@pytest.mark.parametrize("seed", [1, 2])
def test_converges_from_the_eq28_bias(path, name, seed):
    """With the eq (28) initial bias (10 m std) and input noise: within 0.5 m at t = T."""
    ref = get_path(path)
    res = simulate(ref, make_controller(name, ref, AF, 250), AF, ref.duration, seed=seed)
    assert res.diverged is None
    start = np.linalg.norm(res.xi[0, 0:3] - res.xi_d[0, 0:3])
    final = np.linalg.norm(res.xi[-1, 0:3] - res.xi_d[-1, 0:3])
    assert start > 2.0 and final < 0.5


def _k2_series(path: str, name: str, offset: float, steps: int):
    """k'' of each step of a noise-free flight from Xi[sigma_d(0)] whose RIM proxy starts
    ``offset`` off the true jet in every component, and the law."""
    ref = get_path(path)
    ctrl = make_controller(name, ref, AF, 250)
    law = ctrl.inner
    law.lam = law.lam + offset
    plant = Plant(AF, flat_state(ref.sigma(0.0), AF))
    k2 = []
    for k in range(steps):
        u = ctrl.step(k * 0.004, plant.xi)
        k2.append([v for key, v in law.internals.items() if key.startswith("k2")])
        plant.step(u, 0.004)
    return np.array(k2), law


@pytest.mark.parametrize("offset", [0.5, -0.3])
@pytest.mark.parametrize(("path", "name"), RIM_PAIRS)
def test_rim_constraint_decays_like_exp_minus_alpha_t(path, name, offset):
    """eq (27): started with a wrong proxy lambda (every component off by ``offset``), k'' decays
    as exp(-alpha t) with alpha = 100 1/s. k'' is taken against the same flight started with the
    true proxy (whose k'' is the hold's floor, up to 4.5e-4, not 0). Over the first 10 steps
    (40 ms, down to 2 %) the fitted rate and each step's rate -ln(d_k+1 / d_k) / dt are within
    5 % of alpha (8 % for Psi with the gamma projection, whose eq (21) acts on the one-step
    prediction: measured 101.6-107.1 1/s per step; Theta 96.4-101.3); the difference is below
    1.5 % of its start after 12 steps (exp(-alpha t) = 0.8 %) and below 1e-3 after 30."""
    steps = 30
    nominal, _ = _k2_series(path, name, 0.0, steps)
    wrong, law = _k2_series(path, name, offset, steps)
    d = np.linalg.norm(wrong - nominal, axis=1)
    t = np.arange(steps) * 0.004
    fit = slice(0, 11)
    tol = 0.08 if law._projecting() else 0.05
    assert np.polyfit(t[fit], np.log(d[fit]), 1)[0] == pytest.approx(-ALPHA, rel=tol)
    rates = -np.log(d[1:11] / d[0:10]) / 0.004
    assert np.all(np.abs(rates - ALPHA) <= tol * ALPHA), rates
    assert d[12] < 0.015 * d[0] and d[-1] < 1e-3 * d[0]


def test_cli_refuses_singular_pairs_and_force_flies():
    base = [sys.executable, "-m", "tailsitter_sitl.cli", "sim", "--path", "landing", "--controller",
            "psi-dfl-rim", "--no-noise", "--duration", "0.2"]
    r = subprocess.run(base, capture_output=True, text=True)
    assert r.returncode == 2 and "Psi-inverse is singular" in r.stderr and "--force" in r.stderr
    r = subprocess.run(base + ["--force", "--json"], capture_output=True, text=True)
    out = json.loads(r.stdout)
    assert r.returncode == 1 and out["status"] == "diverged" and "singular" in out["diverged"]


def test_table_iii_is_what_the_maps_say():
    """``singular_point`` finds each DFL's singular set along each path: exactly table III."""
    from tailsitter_sitl.controller.registry import CLOSED_LOOP, singular_point

    for path, allocated in ALLOCATION.items():
        for name in CLOSED_LOOP:
            hit = singular_point(name, get_path(path), AF, 0.0, 10.0)
            assert (hit is None) == (name in allocated), (path, name, hit)
    t, why = singular_point("theta-dfl-rim", get_path("acrobatic-turn"), AF, 0.0, 10.0)
    assert abs(t - 5.52) < 0.06 and "theta crosses 0" in why  # the first theta = 0 crossing


def test_mission_upload_refused_where_the_inverse_is_singular():
    """Over MAVLink: the landing mission uploaded to a psi-dfl-rim autopilot is refused with the
    reason; the same mission is accepted by a theta-dfl-rim one."""
    from pathlib import Path

    from pymavlink.dialects.v20 import common as ml

    from tailsitter_sitl.mavlink_bridge.gcs import GroundStation
    from tailsitter_sitl.missions.plan_io import read_mission
    from tailsitter_sitl.rig import Rig

    mission = read_mission(Path(__file__).resolve().parents[1] / "missions" / "files" / "landing.plan")
    home = f"{mission.home.lat},{mission.home.lon},{mission.home.alt}"
    for name, accepted in (("psi-dfl-rim", False), ("theta-dfl-rim", True)):
        rig = Rig(("--controller", name, "--home", home), plant=False)
        g = GroundStation(rig.gcs_url)
        try:
            g.wait_heartbeat(15.0)
            code = g.upload(mission.items)
            if accepted:
                assert code == ml.MAV_MISSION_ACCEPTED
            else:
                assert code != ml.MAV_MISSION_ACCEPTED
                # The whole reason, reassembled from STATUSTEXT chunks: the item, the controller,
                # why, where, and what to do instead.
                assert any(t.startswith("Mission rejected: mission item") and "psi-dfl-rim cannot "
                           "fly it: the Psi-inverse is singular" in t
                           and t.endswith("choose csfl or the other DFL") for t in g.statustexts), \
                    g.statustexts
        finally:
            g.close()
            rig.stop()


if __name__ == "__main__":  # the measured noise-free errors behind MEASURED
    for pair in ALL_PAIRS:
        for solver in ("newton", "scipy") if pair[1].endswith("-nim") else ("newton",):
            _, _, pos, att = noise_free_flight(*pair, nim_solver=solver)
            print(f"{pair[0]:<15} {pair[1]:<14} {solver:<7} {pos:.3e} m  {att:.3e} deg  (bounds "
                  f"{BOUND_FACTOR * MEASURED[pair][0]:.2e} m, {BOUND_FACTOR * MEASURED[pair][1]:.2e} deg)")
