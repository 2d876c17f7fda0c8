"""The paper's simulation campaign (section IV): every allocated (path, controller) pair of table III,
``runs`` flights each from the eq (28) uncertainties, run in parallel, summarised and plotted.

Seeds. Run i of path P uses ``run_seed(base, P, i)``, derived from (base, crc32(P), i) through
``numpy.random.SeedSequence``: the same for every controller of one path (they face the same
initial bias and the same input-perturbation stream), different across paths and runs, and
independent of the execution order, so a rerun, a different ``--jobs`` and the Dask scheduler give
bit-identical numbers.

Execution. Each run is a pure function of its ``RunSpec`` (``run_one``): local runs go to a
``concurrent.futures.ProcessPoolExecutor`` (``jobs`` processes; 1 runs in this process), or, with a
scheduler address, to a Dask distributed cluster whose workers have this package installed. The
client writes each run's files as its result arrives.

Output folder::

    runs/<path>/<controller>/run-<i>.csv    time series every ``save_every`` control steps
    runs/<path>/<controller>/run-<i>.json   seed, MSE of p, v, q, omega, final position error, status
    summary.csv, summary.md                 mean / median / std per pair (over runs that did not diverge)
    campaign.json                           the campaign's parameters, timings and the summary rows
    fig2_paths.png                          the reference paths in 3D (paper fig 2), flown run 0 overlaid
    fig3_mse.png                            MSE per path and subspace, box plots on a log scale (fig 3)
    fig4_takeoff.png                        take-off tracking, CSFL against Theta-DFL+RIM (fig 4)

MSE as in docs/conventions.md (``tailsitter.simulate.tracking_mse``): over the N control steps of the
flight, t = 0 included. The final position error is taken at the last control step,
t = duration - 1 / control_rate.
"""

from __future__ import annotations

import csv
import json
import math
import os
import statistics
import time
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from controller.base import Controller
from controller.registry import ALLOCATION, CLOSED_LOOP, controller_gains, make_controller
from missions.paths import PATH_NAMES, get_path
from tailsitter.claims import evaluate, write_claims
from tailsitter.experiment_cli import DEFAULT_RUNS, DEFAULT_SAVE_EVERY, DEFAULT_SEED
from tailsitter.simulate import simulate
from vehicle.airframe import Airframe
from vehicle.conventions import DEFAULT_CONTROL_RATE, DEFAULT_PHYSICS_RATE, INPUT_NAMES, STATE_NAMES
from vehicle.dynamics import NonFiniteError

SUBSPACES = ("p", "v", "q", "omega")
RUN_CSV_COLUMNS = (
    ("t",) + STATE_NAMES + tuple(f"{c}_d" for c in STATE_NAMES) + INPUT_NAMES
)
# Fig 4 of the paper compares these two on the take-off.
FIG4_PATH = "take-off"
FIG4_CONTROLLERS = ("csfl", "theta-dfl-rim")


class CampaignError(ValueError):
    """The campaign cannot run as asked (unknown names, nothing allocated, a controller not built)."""


def run_seed(base: int, path: str, index: int) -> int:
    """The seed of run ``index`` on ``path``: the same for every controller of that path."""
    ss = np.random.SeedSequence([int(base), zlib.crc32(path.encode()), int(index)])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


@dataclass(frozen=True)
class RunSpec:
    """One flight of the campaign; everything a worker needs (picklable, no file access)."""

    path: str
    controller: str
    index: int
    seed: int
    duration: float
    control_rate: float
    physics_rate: float
    plant_airframe: Airframe
    controller_airframe: Airframe
    save_every: int = DEFAULT_SAVE_EVERY
    hold_compensation: bool = True
    handover: bool = True
    project_gamma: bool = True


@dataclass
class RunOutcome:
    """A finished run: its summary and the (decimated) time series for the CSV."""

    summary: dict
    series: np.ndarray  # rows of RUN_CSV_COLUMNS


class _Guarded:
    """Turns a controller's floating-point failure (overflow, division by zero, math domain) into
    ``NonFiniteError``, which ``simulate`` records as a divergence of that flight (with the flown
    part kept) instead of aborting the campaign. Other exceptions (bugs) propagate."""

    def __init__(self, inner: Controller) -> None:
        self.inner = inner
        self.name = inner.name

    def step(self, t: float, xi: np.ndarray) -> np.ndarray:
        try:
            return self.inner.step(t, xi)
        except ArithmeticError as exc:
            raise NonFiniteError(f"controller {self.name} failed: {type(exc).__name__}: {exc}") from None
        except ValueError as exc:
            if "math domain" not in str(exc):
                raise
            raise NonFiniteError(f"controller {self.name} failed: {exc}") from None


def run_one(spec: RunSpec) -> RunOutcome:
    """Fly one run. A pure function of ``spec`` (deterministic to the bit)."""
    try:
        return _run_one(spec)
    except Exception as exc:  # name the run in the traceback of a bug
        exc.add_note(f"while flying {spec.path} / {spec.controller} run {spec.index} (seed {spec.seed})")
        raise


def _run_one(spec: RunSpec) -> RunOutcome:
    ref = get_path(spec.path)
    ctrl = make_controller(spec.controller, ref, spec.controller_airframe, spec.control_rate,
                           hold_compensation=spec.hold_compensation, handover=spec.handover,
                           project_gamma=spec.project_gamma)
    res = simulate(ref, _Guarded(ctrl), spec.plant_airframe, spec.duration, spec.seed, spec.control_rate,
                   spec.physics_rate, spec.controller_airframe)
    if res.steps:
        mse = res.mse()
        err = np.linalg.norm(res.xi[:, 0:3] - res.xi_d[:, 0:3], axis=1)
        final_err, max_err, t_final = float(err[-1]), float(err.max()), float(res.t[-1])
    else:
        mse = {k: math.nan for k in SUBSPACES}
        final_err = max_err = t_final = math.nan
    summary = {
        "path": spec.path,
        "controller": spec.controller,
        "run": spec.index,
        "seed": spec.seed,
        "status": "diverged" if res.diverged else "ok",
        "diverged": res.diverged,
        "mse": mse,
        "final_position_error": final_err,
        "t_final": t_final,
        "max_position_error": max_err,
        "initial_position_error": float(np.linalg.norm(res.xi[0, 0:3] - res.xi_d[0, 0:3]))
        if res.steps else math.nan,
        "steps": res.steps,
        "duration": spec.duration,
        "control_rate": spec.control_rate,
        "physics_rate": spec.physics_rate,
        "hold_compensation": spec.hold_compensation,
        "handover": spec.handover,
        "project_gamma": spec.project_gamma,
        "saturated_steps": dict(zip(INPUT_NAMES, res.saturated.tolist())),
        "controller_internals": dict(getattr(ctrl, "internals", {})),  # e.g. CSFL's limit counters
        "wall_s": res.wall_s,
    }
    keep = slice(None, None, max(1, spec.save_every))
    series = np.column_stack([res.t[keep], res.xi[keep], res.xi_d[keep], res.u[keep]])
    if res.steps and (res.steps - 1) % max(1, spec.save_every):  # always keep the last step
        last = np.concatenate([[res.t[-1]], res.xi[-1], res.xi_d[-1], res.u[-1]])
        series = np.vstack([series, last])
    return RunOutcome(summary, series)


@dataclass
class Campaign:
    """What to fly. ``paths`` / ``controllers`` None: all of them, as allocated by table III."""

    plant_airframe: Airframe
    controller_airframe: Airframe
    paths: Sequence[str] | None = None
    controllers: Sequence[str] | None = None
    runs: int = DEFAULT_RUNS
    seed: int = DEFAULT_SEED
    duration: float | None = None  # None: each path's T
    control_rate: float = DEFAULT_CONTROL_RATE
    physics_rate: float = DEFAULT_PHYSICS_RATE
    save_every: int = DEFAULT_SAVE_EVERY
    hold_compensation: bool = True  # the registry's feed-forward hold correction
    handover: bool = True  # the DFLs' hand-over between inverses near a singular set
    project_gamma: bool = True  # the Psi-inverse's thrust-axis acceleration kept on the chain
    pairs: list[tuple[str, str]] = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        self.pairs = allocated_pairs(self.paths, self.controllers)
        if not (isinstance(self.runs, int) and self.runs >= 1):
            raise CampaignError(f"runs must be a positive integer, got {self.runs!r}")
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise CampaignError(f"seed must be a non-negative integer, got {self.seed!r}")
        for what, val in (("duration", self.duration), ("control rate", self.control_rate),
                          ("physics rate", self.physics_rate)):
            if val is not None and not (math.isfinite(val) and val > 0):
                raise CampaignError(f"{what} must be a positive number, got {val!r}")
        if not (isinstance(self.save_every, int) and self.save_every >= 1):
            raise CampaignError(f"save_every must be a positive integer, got {self.save_every!r}")

    def specs(self) -> list[RunSpec]:
        out = []
        for path, ctrl in self.pairs:
            duration = self.duration if self.duration is not None else get_path(path).duration
            for i in range(self.runs):
                out.append(RunSpec(path, ctrl, i, run_seed(self.seed, path, i), duration,
                                   self.control_rate, self.physics_rate, self.plant_airframe,
                                   self.controller_airframe, self.save_every, self.hold_compensation,
                                   self.handover, self.project_gamma))
        return out

    def check_controllers(self) -> None:
        """Check the rates and build every pair's controller once, so that a bad rate or a missing
        controller fails before any flight."""
        period, step = 1.0 / self.control_rate, 1.0 / self.physics_rate
        n = round(period / step)
        if n < 1 or abs(n * step - period) > 1e-9 * max(1.0, period):
            raise CampaignError(f"control period {period} s is not a multiple of the physics step "
                                f"{step} s (--rate {self.control_rate:g}, --physics-rate "
                                f"{self.physics_rate:g})")
        for path, ctrl in self.pairs:
            try:
                make_controller(ctrl, get_path(path), self.controller_airframe, self.control_rate)
            except NotImplementedError as exc:
                raise CampaignError(
                    f"controller {ctrl!r} (allocated to {path}) cannot be built: {exc}; restrict the "
                    f"campaign with --controllers"
                ) from None


def allocated_pairs(paths: Sequence[str] | None, controllers: Sequence[str] | None) -> list[tuple[str, str]]:
    """The (path, controller) pairs of table III restricted to ``paths`` and ``controllers``."""
    for p in paths or ():
        if p not in PATH_NAMES:
            raise CampaignError(f"unknown path {p!r}; choose from: {', '.join(PATH_NAMES)}")
    for c in controllers or ():
        if c not in CLOSED_LOOP:
            raise CampaignError(f"unknown controller {c!r}; choose from: {', '.join(CLOSED_LOOP)}")
    want_p = list(dict.fromkeys(paths)) if paths else list(PATH_NAMES)
    want_c = list(dict.fromkeys(controllers)) if controllers else list(CLOSED_LOOP)
    pairs = [(p, c) for p in want_p for c in want_c if c in ALLOCATION[p]]
    if not pairs:
        raise CampaignError(
            f"table III allocates none of {', '.join(want_c)} to {', '.join(want_p)}; nothing to fly"
        )
    for c in want_c:
        if not any(c == pc for _, pc in pairs):
            raise CampaignError(f"controller {c!r} is not allocated to any of {', '.join(want_p)} "
                                "(table III)")
    return pairs


# --------------------------------------------------------------------------- execution


def _run_local(specs: list[RunSpec], jobs: int) -> Iterator[RunOutcome]:
    if jobs <= 1:
        for s in specs:
            yield run_one(s)
        return
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(run_one, s) for s in specs]
        try:
            for fut in as_completed(futures):
                yield fut.result()
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


def _run_dask(specs: list[RunSpec], address: str) -> Iterator[RunOutcome]:
    """Connect now (so that a bad address fails before anything is written), stream later."""
    try:
        from distributed import Client
        from distributed import as_completed as dask_as_completed
    except ImportError:
        raise CampaignError("--scheduler needs Dask: pip install 'tailsitter-sitl[dask]'") from None
    try:
        client = Client(address, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise CampaignError(f"cannot reach the Dask scheduler at {address}: {exc}") from None

    def stream() -> Iterator[RunOutcome]:
        try:
            futures = client.map(run_one, specs, pure=False)
            for fut in dask_as_completed(futures):
                yield fut.result()
        finally:
            client.close()

    return stream()


def write_run(out: Path, outcome: RunOutcome) -> None:
    s = outcome.summary
    folder = out / "runs" / s["path"] / s["controller"]
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"run-{s['run']:03d}"
    with stem.with_suffix(".csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(RUN_CSV_COLUMNS)
        for row in outcome.series.tolist():
            w.writerow([repr(v) for v in row])
    stem.with_suffix(".json").write_text(json.dumps(s, indent=1) + "\n")


def read_run_csv(path: Path) -> dict[str, np.ndarray]:
    """A run's CSV as columns."""
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {name: data[:, i] for i, name in enumerate(RUN_CSV_COLUMNS)}


# --------------------------------------------------------------------------- summary


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"mean": math.nan, "median": math.nan, "std": math.nan}
    return {
        "mean": statistics.fmean(values),
        "median": statistics.median(values),
        "std": statistics.pstdev(values) if len(values) > 1 else 0.0,
    }


def summarise(summaries: Iterable[dict], pairs: Sequence[tuple[str, str]]) -> list[dict]:
    """One row per pair: counts and mean / median / std of each MSE and the final position error,
    over the runs that did not diverge."""
    by_pair: dict[tuple[str, str], list[dict]] = {p: [] for p in pairs}
    for s in summaries:
        by_pair[(s["path"], s["controller"])].append(s)
    rows = []
    for (path, ctrl), runs in by_pair.items():
        ok = [r for r in runs if r["status"] == "ok"]
        row: dict = {"path": path, "controller": ctrl, "runs": len(runs), "diverged": len(runs) - len(ok)}
        for k in SUBSPACES:
            for stat, v in _stats([r["mse"][k] for r in ok]).items():
                row[f"mse_{k}_{stat}"] = v
        for stat, v in _stats([r["final_position_error"] for r in ok]).items():
            row[f"final_err_{stat}"] = v
        row["final_err_max"] = max((r["final_position_error"] for r in ok), default=math.nan)
        rows.append(row)
    return rows


def write_summary(out: Path, rows: list[dict]) -> None:
    cols = list(rows[0])
    with (out / "summary.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: repr(v) if isinstance(v, float) else v for k, v in r.items()})
    lines = [
        "# Campaign summary",
        "",
        "MSE over the whole flight (docs/conventions.md), mean / median / std over the runs that did",
        "not diverge; units m², (m/s)², rad², (rad/s)². Final error: position error at the last",
        "control step, m.",
        "",
        "| path | controller | runs | diverged | " + " | ".join(f"MSE {k}" for k in SUBSPACES)
        + " | final err (mean / median / max) |",
        "|---|---|---|---|" + "---|" * len(SUBSPACES) + "---|",
    ]
    for r in rows:
        cells = [f"{r[f'mse_{k}_mean']:.4g} / {r[f'mse_{k}_median']:.4g} / {r[f'mse_{k}_std']:.3g}"
                 for k in SUBSPACES]
        lines.append(
            f"| {r['path']} | {r['controller']} | {r['runs']} | {r['diverged']} | " + " | ".join(cells)
            + f" | {r['final_err_mean']:.3g} / {r['final_err_median']:.3g} / {r['final_err_max']:.3g} |"
        )
    (out / "summary.md").write_text("\n".join(lines) + "\n")


# --------------------------------------------------------------------------- figures


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def representative_run(summaries: Sequence[dict], path: str, controller: str) -> int | None:
    """The run index whose position MSE is the median one for this pair (lower median)."""
    ok = sorted((s["mse"]["p"], s["run"]) for s in summaries
                if s["path"] == path and s["controller"] == controller and s["status"] == "ok")
    return ok[(len(ok) - 1) // 2][1] if ok else None


def plot_paths(out: Path, pairs: Sequence[tuple[str, str]], summaries: Sequence[dict]) -> Path:
    """Fig 2: each path in 3D, with run 0 of each controller overlaid."""
    plt = _pyplot()
    paths = list(dict.fromkeys(p for p, _ in pairs))
    fig = plt.figure(figsize=(5.0 * len(paths), 5.0))
    for j, name in enumerate(paths):
        ax = fig.add_subplot(1, len(paths), j + 1, projection="3d")
        ref = get_path(name)
        ts = np.linspace(0.0, ref.duration, 400)
        pts = np.array([ref.sigma(float(t)).p[0] for t in ts])
        ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], "k-", lw=2.0, label="reference")
        ax.scatter(*pts[0], color="k", marker="o", s=20)
        for p, c in pairs:
            f = out / "runs" / p / c / "run-000.csv"
            if p == name and f.exists():
                d = read_run_csv(f)
                ax.plot(d["x"], d["y"], d["z"], lw=0.9, label=f"{c}, run 0")
        ax.set_title(name)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    dest = out / "fig2_paths.png"
    fig.savefig(dest, dpi=110)
    plt.close(fig)
    return dest


def plot_mse(out: Path, pairs: Sequence[tuple[str, str]], summaries: Sequence[dict]) -> Path:
    """Fig 3: box plots of the MSE per path (groups) and controller (boxes), one panel per subspace,
    log scale."""
    plt = _pyplot()
    paths = list(dict.fromkeys(p for p, _ in pairs))
    ctrls = list(dict.fromkeys(c for _, c in pairs))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    units = {"p": "m²", "v": "(m/s)²", "q": "rad²", "omega": "(rad/s)²"}
    fig, axes = plt.subplots(1, len(SUBSPACES), figsize=(4.2 * len(SUBSPACES), 4.2))
    width = 0.8 / len(ctrls)
    any_bad = False
    for ax, k in zip(axes, SUBSPACES):
        for ci, c in enumerate(ctrls):
            data, pos = [], []
            for pi, p in enumerate(paths):
                runs = [s for s in summaries if s["path"] == p and s["controller"] == c]
                vals = [s["mse"][k] for s in runs if s["status"] == "ok"]
                vals = [v for v in vals if v > 0 and math.isfinite(v)]
                x = pi - 0.4 + width * (ci + 0.5)
                if vals:
                    data.append(vals)
                    pos.append(x)
                bad = sum(s["status"] != "ok" for s in runs)
                if bad:  # diverged flights are left out of the boxes: say how many
                    ax.annotate(f"{bad} div.", (x, 0.99), xycoords=("data", "axes fraction"),
                                ha="center", va="top", fontsize=6, color="red", rotation=90)
                    any_bad = True
            if data:
                bp = ax.boxplot(data, positions=pos, widths=width * 0.85, patch_artist=True,
                                manage_ticks=False)
                for box in bp["boxes"]:
                    box.set_facecolor(colors[ci % len(colors)])
                    box.set_alpha(0.7)
                ax.plot([], [], "s", color=colors[ci % len(colors)], label=c)
        ax.set_yscale("log")
        ax.set_xticks(range(len(paths)))
        ax.set_xticklabels(paths, rotation=20, fontsize=8)
        ax.set_title(f"MSE {k} [{units[k]}]")
        ax.grid(True, which="both", axis="y", alpha=0.3)
    axes[0].legend(fontsize=7)
    if any_bad:
        fig.suptitle("red: number of diverged flights of that pair, left out of its box", fontsize=8,
                     color="red", x=0.99, ha="right")
    fig.tight_layout()
    dest = out / "fig3_mse.png"
    fig.savefig(dest, dpi=110)
    plt.close(fig)
    return dest


def plot_takeoff(out: Path, pairs: Sequence[tuple[str, str]], summaries: Sequence[dict]) -> Path | None:
    """Fig 4: take-off tracking (position and attitude against the reference), CSFL on top and
    Theta-DFL+RIM below, for the run that is the median-MSE_p one of the first present; both
    rows fly the same seed. None when the campaign has no take-off."""
    present = [c for c in FIG4_CONTROLLERS if (FIG4_PATH, c) in pairs]
    if not present:
        present = [c for p, c in pairs if p == FIG4_PATH][:2]
    if not present:
        return None
    idx = representative_run(summaries, FIG4_PATH, present[0])
    if idx is None:
        idx = 0
    plt = _pyplot()
    fig, axes = plt.subplots(len(present), 2, figsize=(11.0, 3.6 * len(present)), squeeze=False)
    for row, c in enumerate(present):
        f = out / "runs" / FIG4_PATH / c / f"run-{idx:03d}.csv"
        if not f.exists():
            continue
        d = read_run_csv(f)
        seed = run_seed_from_json(f.with_suffix(".json"))
        axp, axq = axes[row]
        for name, color in (("x", "C0"), ("y", "C1"), ("z", "C2")):
            axp.plot(d["t"], d[f"{name}_d"], "--", color=color, lw=1.0)
            axp.plot(d["t"], d[name], "-", color=color, lw=1.2, label=name)
        axp.set_ylabel("position [m]")
        axp.set_title(f"{c}: position (solid) vs reference (dashed), run {idx}, seed {seed}", fontsize=9)
        for name, color in (("psi", "C0"), ("phi", "C1"), ("theta", "C2")):
            axq.plot(d["t"], np.degrees(d[f"{name}_d"]), "--", color=color, lw=1.0)
            axq.plot(d["t"], np.degrees(d[name]), "-", color=color, lw=1.2, label=name)
        axq.set_ylabel("attitude [deg]")
        axq.set_title(f"{c}: attitude (solid) vs reference (dashed)", fontsize=9)
        for ax in (axp, axq):
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7)
            ax.set_xlabel("t [s]")
    fig.tight_layout()
    dest = out / "fig4_takeoff.png"
    fig.savefig(dest, dpi=110)
    plt.close(fig)
    return dest


def run_seed_from_json(path: Path) -> int | None:
    try:
        return int(json.loads(path.read_text())["seed"])
    except (OSError, KeyError, ValueError):
        return None


# --------------------------------------------------------------------------- the campaign


@dataclass
class CampaignResult:
    out: Path
    summaries: list[dict]  # per run, sorted by (path, controller, run)
    rows: list[dict]  # per pair
    figures: list[Path]
    wall_s: float


def local_cores() -> int:
    """The cores this process may run on (the default number of local worker processes)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def run_campaign(
    campaign: Campaign,
    out: Path,
    jobs: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    figures: bool = True,
    log: Callable[[str], None] | None = None,
) -> CampaignResult:
    """Fly the campaign into the folder ``out`` (created; must be empty if it exists)."""
    campaign.check_controllers()
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise CampaignError(f"output folder {out} exists and is not empty")
    jobs = jobs if jobs is not None else local_cores()
    if jobs < 1:
        raise CampaignError(f"jobs must be a positive integer, got {jobs}")
    specs = campaign.specs()
    start = time.perf_counter()
    results = _run_dask(specs, scheduler) if scheduler else _run_local(specs, jobs)
    out.mkdir(parents=True, exist_ok=True)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(specs), unit="run", desc="experiment", dynamic_ncols=True)
    summaries = []
    try:
        for outcome in results:
            write_run(out, outcome)
            summaries.append(outcome.summary)
            if bar is not None:
                s = outcome.summary
                bar.set_postfix_str(f"{s['path']}/{s['controller']}", refresh=False)
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    fly_s = time.perf_counter() - start
    summaries.sort(key=lambda s: (PATH_NAMES.index(s["path"]), CLOSED_LOOP.index(s["controller"]), s["run"]))
    rows = summarise(summaries, campaign.pairs)
    write_summary(out, rows)
    write_claims(out, evaluate(summaries, campaign.pairs))
    figs: list[Path] = []
    if figures:
        figs.append(plot_paths(out, campaign.pairs, summaries))
        figs.append(plot_mse(out, campaign.pairs, summaries))
        f4 = plot_takeoff(out, campaign.pairs, summaries)
        if f4 is not None:
            figs.append(f4)
        elif log:
            log("fig 4 skipped: the campaign has no take-off runs")
    wall = time.perf_counter() - start
    meta = {
        "pairs": campaign.pairs,
        "runs": campaign.runs,
        "seed": campaign.seed,
        "duration": campaign.duration,
        "control_rate": campaign.control_rate,
        "physics_rate": campaign.physics_rate,
        "save_every": campaign.save_every,
        "hold_compensation": campaign.hold_compensation,
        "handover": campaign.handover,
        "project_gamma": campaign.project_gamma,
        "plant_airframe": asdict(campaign.plant_airframe),
        "controller_airframe": asdict(campaign.controller_airframe),
        "executor": f"dask {scheduler}" if scheduler else f"local, {jobs} process(es)",
        "flights": len(specs),
        "flight_wall_s": fly_s,
        "wall_s": wall,
        "gains": {c: controller_gains(c, campaign.control_rate)
                  for c in sorted({c for _, c in campaign.pairs})},
        "summary": rows,
        "figures": [f.name for f in figs],
    }
    (out / "campaign.json").write_text(json.dumps(meta, indent=1) + "\n")
    return CampaignResult(out, summaries, rows, figs, wall)
