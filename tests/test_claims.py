"""The paper's claims evaluated on campaign runs (tailsitter/claims.py), on runs with known numbers."""

import json
from pathlib import Path

import pytest

from tailsitter.claims import evaluate, write_claims


def run(path, ctrl, i, p, v, q, w, final=0.1, status="ok"):
    return {"path": path, "controller": ctrl, "run": i, "status": status,
            "mse": {"p": p, "v": v, "q": q, "omega": w}, "final_position_error": final}


def test_ratios_are_of_medians_over_the_shared_seeds(tmp_path: Path) -> None:
    P = "ascending-turn"
    s = [run(P, "csfl", i, 10.0 * (i + 1), 4.0, 2.0, 1.0) for i in range(3)]
    s += [run(P, "psi-dfl-nim", i, 12.0 * (i + 1), 3.0, 1.0, 0.2) for i in range(3)]
    # RIM diverged on run 2: only runs 0 and 1 are compared with NIM (and with CSFL).
    s += [run(P, "psi-dfl-rim", i, 12.6 * (i + 1), 3.0, 1.0, 0.25, final=0.7 if i == 1 else 0.1,
              status="diverged" if i == 2 else "ok") for i in range(3)]
    pairs = [(P, "csfl"), (P, "psi-dfl-nim"), (P, "psi-dfl-rim")]
    c = evaluate(s, pairs)
    nim = next(r for r in c["dfl_vs_csfl"] if r["num"] == "psi-dfl-nim")
    assert nim["runs"] == 3 and nim["p"] == pytest.approx(24.0 / 20.0) and nim["omega"] == pytest.approx(0.2)
    rim = next(r for r in c["dfl_vs_csfl"] if r["num"] == "psi-dfl-rim")
    assert rim["runs"] == 2 and rim["p"] == pytest.approx(18.9 / 15.0)
    (rn,) = c["rim_vs_nim"]
    assert rn["runs"] == 2 and rn["p"] == pytest.approx(1.05) and rn["omega"] == pytest.approx(1.25)
    v = c["verdict"]
    assert v["b_below_csfl_on_v_q_omega"] == "2/2" and v["b_most_on_omega"] == "2/2"
    assert v["c_rim_over_nim_max"] == pytest.approx(1.25)
    conv = {x["controller"]: x for x in c["convergence"]}
    assert (conv["psi-dfl-rim"]["flew"], conv["psi-dfl-rim"]["converged"]) == (2, 1)
    assert conv["psi-dfl-rim"]["final_max"] == pytest.approx(0.7)
    assert v["converged_pairs"] == "2/3"
    write_claims(tmp_path, c)
    assert json.loads((tmp_path / "claims.json").read_text())["verdict"] == json.loads(json.dumps(v))
    md = (tmp_path / "claims.md").read_text()
    assert "| ascending-turn | psi-dfl-rim / psi-dfl-nim | 2 | 1.050 |" in md
    assert "| ascending-turn | psi-dfl-rim | 2/3 | 1/3 | 0.700 |" in md


def test_a_claim_not_holding_is_counted() -> None:
    P = "landing"
    s = [run(P, "csfl", 0, 1.0, 1.0, 1.0, 1.0), run(P, "theta-dfl-nim", 0, 1.3, 1.01, 0.5, 0.7)]
    v = evaluate(s, [(P, "csfl"), (P, "theta-dfl-nim")])["verdict"]
    assert v["b_below_csfl_on_v_q_omega"] == "0/1"  # v is above CSFL
    assert v["b_most_on_omega"] == "0/1"  # q improved more than omega
    assert v["a_p_ratio_range"] == pytest.approx([1.3, 1.3])
