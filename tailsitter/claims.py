"""The paper's claims (section IV-B) and issue 3's convergence requirement, evaluated on the runs
of one campaign: ratios of median MSEs over the seeds both controllers flew.

(a) the DFLs tuned to roughly the CSFL's position MSE: DFL / CSFL on p;
(b) every DFL below CSFL on v, q and omega, most on omega: DFL / CSFL < 1;
(c) RIM only slightly above NIM: RIM / NIM of the same inverse;
and converged: final position error below ``FINAL_ERROR_BOUND`` at t = T on every seed.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Sequence
from pathlib import Path

SUBSPACES = ("p", "v", "q", "omega")
FINAL_ERROR_BOUND = 0.5  # m, issue 3


def _flown(summaries: Sequence[dict], path: str, controller: str) -> dict[int, dict]:
    """Run index -> summary, for the runs of (path, controller) that did not diverge."""
    return {s["run"]: s for s in summaries
            if s["path"] == path and s["controller"] == controller and s["status"] == "ok"}


def median_ratio(summaries: Sequence[dict], path: str, num: str, den: str) -> dict | None:
    """Median MSE of ``num`` over that of ``den`` per subspace, on the runs (same seeds) that both
    flew; None when they share no run."""
    a, b = _flown(summaries, path, num), _flown(summaries, path, den)
    common = sorted(set(a) & set(b))
    if not common:
        return None
    out: dict = {"path": path, "num": num, "den": den, "runs": len(common)}
    for k in SUBSPACES:
        out[k] = (statistics.median(a[i]["mse"][k] for i in common)
                  / statistics.median(b[i]["mse"][k] for i in common))
    return out


def convergence(summaries: Sequence[dict], path: str, controller: str) -> dict:
    """How many runs of the pair flew, and ended within the bound at t = T; the largest final
    error over the runs that flew."""
    runs = [s for s in summaries if s["path"] == path and s["controller"] == controller]
    flown = [s for s in runs if s["status"] == "ok"]
    finals = [s["final_position_error"] for s in flown]
    return {"path": path, "controller": controller, "runs": len(runs), "flew": len(flown),
            "converged": sum(f < FINAL_ERROR_BOUND for f in finals),
            "final_max": max(finals, default=math.nan)}


def evaluate(summaries: Sequence[dict], pairs: Sequence[tuple[str, str]]) -> dict:
    """All claims on the campaign's pairs (a pair missing its comparison partner is skipped)."""
    paths = list(dict.fromkeys(p for p, _ in pairs))
    by_path = {p: [c for q, c in pairs if q == p] for p in paths}
    vs_csfl, rim_nim = [], []
    for path in paths:
        ctrls = by_path[path]
        for c in ctrls:
            if "dfl" in c and "csfl" in ctrls:
                r = median_ratio(summaries, path, c, "csfl")
                if r is not None:
                    vs_csfl.append(r)
            if c.endswith("-rim") and c.replace("-rim", "-nim") in ctrls:
                r = median_ratio(summaries, path, c, c.replace("-rim", "-nim"))
                if r is not None:
                    rim_nim.append(r)
    conv = [convergence(summaries, p, c) for p, c in pairs]
    below = [r for r in vs_csfl if all(r[k] < 1.0 for k in ("v", "q", "omega"))]
    most_on_omega = [r for r in vs_csfl if r["omega"] <= min(r["v"], r["q"])]
    return {
        "dfl_vs_csfl": vs_csfl,
        "rim_vs_nim": rim_nim,
        "convergence": conv,
        "verdict": {
            "a_p_ratio_range": _range([r["p"] for r in vs_csfl]),
            "b_below_csfl_on_v_q_omega": f"{len(below)}/{len(vs_csfl)}",
            "b_most_on_omega": f"{len(most_on_omega)}/{len(vs_csfl)}",
            "c_rim_over_nim_max": max((max(r[k] for k in SUBSPACES) for r in rim_nim), default=math.nan),
            "converged_pairs": f"{sum(c['converged'] == c['runs'] for c in conv)}/{len(conv)}",
        },
    }


def _range(values: list[float]) -> list[float]:
    return [min(values), max(values)] if values else [math.nan, math.nan]


def _table(rows: list[dict], first: str) -> list[str]:
    lines = [f"| path | {first} | runs | " + " | ".join(SUBSPACES) + " |",
             "|---|---|---|" + "---|" * len(SUBSPACES)]
    for r in rows:
        lines.append(f"| {r['path']} | {r['num']} / {r['den']} | {r['runs']} | "
                     + " | ".join(f"{r[k]:.3f}" for k in SUBSPACES) + " |")
    return lines


def write_claims(out: Path, claims: dict) -> None:
    """claims.json and claims.md in the campaign folder."""
    (out / "claims.json").write_text(json.dumps(claims, indent=1) + "\n")
    v = claims["verdict"]
    lines = [
        "# The paper's claims on this campaign",
        "",
        "Ratios of median MSE over the runs (same seeds) that both controllers flew (tailsitter/claims.py).",
        "",
        f"## (a), (b): DFL / CSFL (p ratio {v['a_p_ratio_range'][0]:.3f} .. "
        f"{v['a_p_ratio_range'][1]:.3f}; below CSFL on v, q and omega: "
        f"{v['b_below_csfl_on_v_q_omega']}; most on omega: {v['b_most_on_omega']})",
        "",
        *_table(claims["dfl_vs_csfl"], "DFL / CSFL"),
        "",
        f"## (c): RIM / NIM (largest ratio {v['c_rim_over_nim_max']:.3f})",
        "",
        *_table(claims["rim_vs_nim"], "RIM / NIM"),
        "",
        f"## Convergence: final position error < {FINAL_ERROR_BOUND:g} m at t = T "
        f"({v['converged_pairs']} pairs on every run)",
        "",
        "| path | controller | flew | converged | max final error [m] |",
        "|---|---|---|---|---|",
    ]
    for c in claims["convergence"]:
        lines.append(f"| {c['path']} | {c['controller']} | {c['flew']}/{c['runs']} | "
                     f"{c['converged']}/{c['runs']} | {c['final_max']:.3f} |")
    (out / "claims.md").write_text("\n".join(lines) + "\n")
