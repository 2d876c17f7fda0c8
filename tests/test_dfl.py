"""Psi- and Theta-DFL with NIM and RIM: the inverse, the gains, tracking, and eq (27)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from controller.dfl import DFL
from controller.flat import flat_state
from controller.gains import DFLGains, chain, chain_lqr
from controller.registry import ALLOCATION, make_controller
from missions.paths import get_path
from sitl.plant import Plant
from tailsitter.simulate import simulate
from vehicle.airframe import load_airframe

AF = load_airframe()
DFLS = ("psi-dfl-nim", "psi-dfl-rim", "theta-dfl-nim", "theta-dfl-rim")
PAIRS = [(p, c) for p, cs in ALLOCATION.items() for c in cs if c in DFLS]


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
    """On the reference, both inverses return the true (p'', p''') of sigma_d(t)."""
    ref = get_path(path)
    nim, rim = (DFL(ref, AF, 250, inverse, m) for m in ("nim", "rim"))
    for t in np.linspace(0.5, 9.5, 7):
        s = ref.sigma(t)
        xi = flat_state(s, AF)
        truth = np.concatenate([s.p[2], s.p[3]])
        for ctrl in (nim, rim):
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
    from controller.flat import SingularFlatMapError

    ref = get_path("take-off")
    rim = DFL(ref, AF, 250, "psi", "rim")
    w = rim._measured(flat_state(ref.sigma(3.0), AF))
    w[rim.inv.gamma_idx] = rim.gamma
    with pytest.raises(SingularFlatMapError, match="singular"):
        rim._solve_rim(w)


@pytest.mark.parametrize(("path", "name"), PAIRS)
def test_noise_free_tracking(path, name):
    """From the exact initial state, no noise: < 1 cm and < 0.1 deg throughout the flight."""
    ref = get_path(path)
    res = simulate(ref, make_controller(name, ref, AF, 250), AF, ref.duration, seed=None)
    assert res.diverged is None
    assert res.max_position_error() < 0.01
    att = np.abs((res.xi[:, 3:6] - res.xi_d[:, 3:6] + np.pi) % (2 * np.pi) - np.pi).max()
    assert np.degrees(att) < 0.1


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


@pytest.mark.parametrize(("path", "name"), [("ascending-turn", "psi-dfl-rim"),
                                            ("take-off", "theta-dfl-rim")])
def test_rim_constraint_decays_like_exp_minus_alpha_t(path, name):
    """eq (27): started with a wrong proxy lambda, k'' decays as exp(-alpha t)."""
    ref = get_path(path)
    ctrl = make_controller(name, ref, AF, 250)
    law = ctrl.inner
    law.lam = law.lam + 0.5
    plant = Plant(AF, flat_state(ref.sigma(0.0), AF))
    k2 = []
    for k in range(16):
        u = ctrl.step(k * 0.004, plant.xi)
        k2.append(np.linalg.norm([v for key, v in law.internals.items() if key.startswith("k2")]))
        plant.step(u, 0.004)
    t = np.arange(16) * 0.004
    slope = np.polyfit(t, np.log(k2), 1)[0]
    # Psi with the gamma projection: eq (21) acts on the one-step prediction of k'' through the
    # projection (first order in dt), measured -105.9 1/s; Theta and the plain Psi: within 3 %.
    assert slope == pytest.approx(-law.alpha, rel=0.07 if law._projecting() else 0.03)
    assert k2[-1] < 0.01 * k2[0]


def test_cli_refuses_singular_pairs_and_force_flies():
    base = [sys.executable, "-m", "tailsitter.cli", "sim", "--path", "landing", "--controller",
            "psi-dfl-rim", "--no-noise", "--duration", "0.2"]
    r = subprocess.run(base, capture_output=True, text=True)
    assert r.returncode == 2 and "Psi-inverse is singular" in r.stderr and "--force" in r.stderr
    r = subprocess.run(base + ["--force", "--json"], capture_output=True, text=True)
    out = json.loads(r.stdout)
    assert r.returncode == 1 and out["status"] == "diverged" and "singular" in out["diverged"]


def test_table_iii_is_what_the_maps_say():
    """``singular_point`` finds each DFL's singular set along each path: exactly table III."""
    from controller.registry import CLOSED_LOOP, singular_point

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

    from mavlink_bridge.gcs import GroundStation
    from missions.plan_io import read_mission
    from tailsitter.rig import Rig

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
