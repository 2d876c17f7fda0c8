"""The flight's reference (missions/flight.py): sigma_d on the control grid evaluated BLOCK steps at a
time (``FlightReference`` with ``dt``, through the segment reference's ``sigma_many``), the same as
one at a time to the last bits, for the shipped missions' references (a mission's spline, the VTOL
hop's phases); off the grid, past a reference's end and across a VTOL phase boundary one at a time;
a switch drops the block."""

import numpy as np
import pytest

from tailsitter_sitl.missions.flight import BLOCK, LOITER, MISSION, FlightReference, loiter_from
from tailsitter_sitl.regress import load_mission, resolve_mission
from tailsitter_sitl.vehicle.airframe import load_airframe

AF = load_airframe("ux5")
DT = 1.0 / 250


def _counted(ref, mp):
    """Count the times ``ref``'s sigma and sigma_many evaluate."""
    calls = {"one": 0, "many": 0}
    one, many = type(ref).sigma, type(ref).sigma_many

    def sigma(self, t):
        calls["one"] += 1
        return one(self, t)

    def sigma_many(self, ts):
        calls["many"] += 1
        return many(self, ts)

    mp.setattr(type(ref), "sigma", sigma)
    mp.setattr(type(ref), "sigma_many", sigma_many)
    return calls


@pytest.mark.parametrize("name", ["ascending-turn", "take-off", "vtol-hop"])
def test_blocks_on_the_grid_are_the_single_values(name):
    ref = load_mission(resolve_mission(name), AF).reference
    n = int(round(ref.duration / DT)) + 2 * BLOCK  # past the end too (the end loiter, the descent)
    fr = FlightReference(ref, MISSION, dt=DT)
    scale = 1.0 + max(float(np.abs(ref.sigma(k * DT).p).max()) for k in range(0, n, 97))
    with pytest.MonkeyPatch.context() as mp:
        calls = _counted(ref, mp)
        got = [fr.sigma(k * DT) for k in range(n)]
        assert fr.sigma((n - 1) * DT) is got[-1]  # the same object again (the memo)
        one, many = calls["one"], calls["many"]
    for k, s in enumerate(got):
        want = ref.sigma(k * DT)
        np.testing.assert_allclose(s.p, want.p, rtol=0, atol=1e-13 * scale, err_msg=f"t = {k * DT}")
        np.testing.assert_allclose(s.psi, want.psi, rtol=0, atol=1e-13, err_msg=f"t = {k * DT}")
    # most steps from blocks: one sigma_many a block, one at a time only near an end or a phase change
    assert many <= n // BLOCK + 16 and one <= 8 * BLOCK, (one, many)
    assert one + BLOCK * many >= n


def test_off_the_grid_and_after_a_switch_one_at_a_time():
    ref = load_mission(resolve_mission("ascending-turn"), AF).reference
    fr = FlightReference(ref, MISSION, dt=DT)
    with pytest.MonkeyPatch.context() as mp:
        calls = _counted(ref, mp)
        fr.sigma(0.0012345)  # not k dt
        assert calls == {"one": 1, "many": 0}
        fr.sigma(10 * DT)
        assert calls == {"one": 1, "many": 1}
        t0 = 20 * DT
        loiter = loiter_from(fr.sigma(t0), t0, AF)
        fr.switch(t0, loiter, LOITER)  # the block was the mission's: dropped
        s = fr.sigma(21 * DT)
        assert calls == {"one": 1, "many": 1}  # (the loiter has no sigma_many: one at a time)
    want = loiter.sigma(21 * DT)
    assert np.array_equal(s.p, want.p) and np.array_equal(s.psi, want.psi)
    # without a grid (the in-process simulation's references): never blocks
    plain = FlightReference(ref, MISSION)
    with pytest.MonkeyPatch.context() as mp:
        calls = _counted(ref, mp)
        for k in range(40):
            plain.sigma(k * DT)
        assert calls == {"one": 40, "many": 0}


def test_a_time_off_the_numbers_is_what_one_at_a_time_gives():
    """A non-finite t (a loiter flight's duration is inf) is not a grid step: it goes to the segment
    as one at a time does (NaN in, NaN out; inf, the end loiter's own error), never an error of the
    block's index arithmetic."""
    import math

    ref = load_mission(resolve_mission("ascending-turn"), AF).reference
    fr = FlightReference(ref, MISSION, dt=DT)
    assert np.all(np.isnan(fr.sigma(math.nan).p[0]))
    with pytest.raises(ValueError) as blocked:
        fr.sigma(math.inf)
    with pytest.raises(ValueError) as single:
        ref.sigma(math.inf)
    assert str(blocked.value) == str(single.value)
