"""wynda against its peers on identical data: pywynda 0.1.2, PySINDy 2.x (STLSQ) refitted
online, and an exponentially weighted RLS (issue 8, items 2 and 4).

    python bench/compare.py            # full: 8 systems x 2 start states x 3 noise levels
    python bench/compare.py --quick    # every system, both start states, noise 0.05
    python bench/compare.py --tiny     # smoke test: the MSD only, short, one drift cell

Every cell of the grid simulates ONE trajectory (client.systems, seed 0) and feeds that same
y (and u) to every method; wynda and pywynda get the identical Ψ = dt·φ array.

* wynda: `WyNDAObserver` with the author's settings (bench/drift.py `author_observer`: λx
  0.995, λθ 0.999, Rx = Rθ = I, Px0 = 0.1 I, Pθ0 = 0.1/dt² I, θ0 = 0, x̂0 = x(0)), default
  safeguards, one `step` per sample. In the drifting-MSD part: the service's path instead
  (`ObserverBank` + `DriftBank`, default DriftConfig, 10-sample micro-batches, run_fleet).
* pywynda 0.1.2: the same constructor arguments, the same y and Ψ, one `step` per sample.
* PySINDy 2.x, STLSQ (threshold 0.05, alpha 0.05, the other options default) on a
  `ps.CustomLibrary` with one function per term of each equation (so the columns are exactly
  φ), on the forward difference (y[k+1] − y[k])/dt; refitted after every R = 100 samples on all
  history or on the last W = 1000 samples (W = 1/(1 − λθ), wynda's θ memory); held between.
* EW-RLS: bench/drift.py `ew_rls`, forgetting 0.998, P0 = 10⁴ I, on the same difference and φ.

Figures: relative error ‖θ̂ − θ‖/‖θ‖ at the end and at checkpoints, µs per sample (wall time of
the whole online run / samples), and on the drifting MSD the k̂(t) RMSE, the time until k̂ stays
within 5 N/m of the new k, and wynda's alarm latency.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _compare_peers import (  # bench/ is not a package: on sys.path above
    MethodRun,
    check_library,
    relative_error,
    run_pywynda,
    run_rls,
    run_sindy,
    run_wynda,
)
from _results import Results, add_output_args, command_line, mode_name
from drift import ew_rls_physical_k, psi_of, run_fleet

from client.systems import SYSTEMS, BenchmarkSystem, Trajectory, drifting_msd
from service.engine import DriftConfig

PEERS = ["pywynda", "PySINDy (all history)", "PySINDy (window)", "EW-RLS"]
METHODS = ["wynda", *PEERS]
SEED = 0
SINDY_EVERY = 100  # R: refit after every 100th sample (0.1 s at dt = 1 ms)
SINDY_WINDOW = 1000  # W: 1/(1 − λθ) samples, the memory wynda's λθ = 0.999 gives
SINDY_THRESHOLD = 0.05  # half the smallest nonzero true coefficient of the set (0.1); fixed
RLS_FORGETTING = 0.998  # benchmarks.md §2's baseline (memory 500 samples)
CHECKPOINTS = (0.1, 0.25, 0.5)  # fractions of the horizon (the end is the final figure)
K_AFTER = 40.0
WITHIN = 5.0  # N/m
TIMING_NOISE = 0.05  # the cell on which the per-sample cost is timed (with the default x0)
DRIFT_TARGET_CELL = ((1.0, 0.0), 0.05)  # where issue 6 set its targets (the showcase's x0)


def second_x0(system: BenchmarkSystem) -> tuple[float, ...]:
    """The perturbed start state of a system (the point: estimates depend on it).

    (1, 0) for the 2-state systems (the MSD then starts 10x closer to rest: 10x less signal
    against the same noise), except Lotka–Volterra, where x2 = 0 is invariant (the predator
    equation would be unidentifiable and the prey would grow like e^t): x0/2 = (4, 4) there, as
    for the 3-state systems (x0/2). The stationary forced MSD starts at rest (0, 0), as in the
    drifting part."""
    x0 = tuple(float(v) for v in system.x0)
    if system.name == "drifting_msd":
        return (0.0, 0.0)
    if system.n_states == 2 and system.name != "lotka_volterra":
        return (1.0, 0.0)
    return tuple(v / 2.0 for v in x0)


def stationary(system: BenchmarkSystem) -> BenchmarkSystem:
    """The stationary version of a system: the drifting MSD with k fixed at 84 N/m."""
    return drifting_msd(k_after=84.0) if system.name == "drifting_msd" else system


@dataclass
class Plan:
    systems: list[str]
    noises: list[float]
    n_steps: dict[str, int | None]  # None: the author's horizon
    repeats: int
    drift_cells: list[tuple[tuple[float, float], float]]


def plan_for(mode: str) -> Plan:
    everything = list(SYSTEMS)
    both = [((0.0, 0.0), s) for s in (0.01, 0.05, 0.1)] + [((1.0, 0.0), s)
                                                             for s in (0.01, 0.05, 0.1)]
    if mode == "tiny":
        # Only that the script still runs: the MSD at 2 s (both start states), one drift cell.
        return Plan(["msd"], [0.05], {"msd": 2000}, 1, [DRIFT_TARGET_CELL])
    if mode == "quick":
        return Plan(everything, [0.05], dict.fromkeys(everything), 1, both)
    return Plan(everything, [0.01, 0.05, 0.1], dict.fromkeys(everything), 5, both)


# --- formatting ------------------------------------------------------------------------------


def fmt_err(value: float, run: MethodRun, k: int, dt: float) -> str:
    if run.diverged_at is not None and k >= run.diverged_at:
        return f"diverged (t = {run.diverged_at * dt:.3g} s)"
    return "nan" if not np.isfinite(value) else f"{value:.3g}"


def ratio_text(ours: float, peers: Sequence[float]) -> str:
    finite = [v for v in peers if np.isfinite(v)]
    if not np.isfinite(ours) or not finite or min(finite) == 0.0:
        return ""
    return f"{ours / min(finite):.3g}"


def fmt_x0(x0: Sequence[float]) -> str:
    return "(" + ", ".join(f"{v:g}" for v in x0) + ")"


def fmt_us(samples: list[float]) -> str:
    med = statistics.median(samples) * 1e6
    if len(samples) == 1:
        return f"{med:.1f} µs"
    return f"{med:.1f} µs [{min(samples) * 1e6:.1f}-{max(samples) * 1e6:.1f}]"


# --- the stationary systems ------------------------------------------------------------------


@dataclass
class Cell:
    system: str
    x0: tuple[float, ...]
    default_x0: bool
    noise: float
    traj: Trajectory
    runs: dict[str, MethodRun]
    errors: dict[str, np.ndarray]  # (N,) relative error per method
    seconds: dict[str, list[float]] = field(default_factory=dict)  # per repeat


def run_methods(traj: Trajectory) -> dict[str, MethodRun]:
    Psi = psi_of(traj)
    return {
        "wynda": run_wynda(traj, Psi),
        "pywynda": run_pywynda(traj, Psi),
        "PySINDy (all history)": run_sindy(traj, every=SINDY_EVERY, window=None,
                                           threshold=SINDY_THRESHOLD),
        "PySINDy (window)": run_sindy(traj, every=SINDY_EVERY, window=SINDY_WINDOW,
                                      threshold=SINDY_THRESHOLD),
        "EW-RLS": run_rls(traj, RLS_FORGETTING),
    }


def stationary_cells(plan: Plan, log: list[str]) -> list[Cell]:
    cells = []
    for name in plan.systems:
        system = stationary(SYSTEMS[name])
        starts = [tuple(float(v) for v in system.x0), second_x0(system)]
        for i, x0 in enumerate(starts):
            for noise in plan.noises:
                started = time.perf_counter()
                traj = system.simulate(n_steps=plan.n_steps[name], seed=SEED, noise_std=noise,
                                       x0=np.array(x0))
                if i == 0 and noise == plan.noises[0]:
                    worst = check_library(traj)
                    if worst > 1e-12:
                        raise RuntimeError(f"{name}: the SINDy library differs from φ by "
                                           f"{worst:.3g}")
                timed = i == 0 and noise == TIMING_NOISE
                repeats = plan.repeats if timed else 1
                runs = run_methods(traj)
                seconds = {m: [r.seconds] for m, r in runs.items()}
                # The repeats are interleaved (all methods, then again) so that a slow spell
                # of the machine hits every method alike; the estimates come from the first.
                for _ in range(repeats - 1):
                    for m, r in run_methods(traj).items():
                        seconds[m].append(r.seconds)
                errors = {m: relative_error(r.theta, traj.theta) for m, r in runs.items()}
                cells.append(Cell(name, x0, i == 0, noise, traj, runs, errors, seconds))
                log.append(f"{name} x0 {fmt_x0(x0)} noise {noise:g}: "
                           f"{time.perf_counter() - started:.1f} s")
                print(f"  {log[-1]}", file=sys.stderr, flush=True)
    return cells


def stationary_sections(results: Results, cells: list[Cell], plan: Plan) -> None:
    final = results.section(
        "stationary systems — final relative error ‖θ̂−θ‖/‖θ‖ "
        "(ratio = wynda / best peer; below 1: wynda more accurate)", PEERS)
    for c in cells:
        N, dt = c.traj.n_steps, c.traj.dt
        last = {m: float(c.errors[m][-1]) for m in METHODS}
        final.row(
            f"{c.system}, x0 {fmt_x0(c.x0)}, noise {c.noise:g}, {N * dt:g} s",
            fmt_err(last["wynda"], c.runs["wynda"], N - 1, dt),
            peers={m: fmt_err(last[m], c.runs[m], N - 1, dt) for m in PEERS},
            ratio=ratio_text(last["wynda"], [last[m] for m in PEERS]),
            value=last["wynda"])

    noise = TIMING_NOISE if TIMING_NOISE in plan.noises else plan.noises[0]
    checks = results.section(
        f"stationary systems — relative error over time, noise {noise:g} "
        "(ratio = wynda / best peer)", PEERS)
    for c in cells:
        if c.noise != noise:
            continue
        N, dt = c.traj.n_steps, c.traj.dt
        for frac in CHECKPOINTS:
            k = max(0, round(frac * N) - 1)
            at = {m: float(c.errors[m][k]) for m in METHODS}
            checks.row(
                f"{c.system}, x0 {fmt_x0(c.x0)}, t = {(k + 1) * dt:g} s",
                fmt_err(at["wynda"], c.runs["wynda"], k, dt),
                peers={m: fmt_err(at[m], c.runs[m], k, dt) for m in PEERS},
                ratio=ratio_text(at["wynda"], [at[m] for m in PEERS]), value=at["wynda"])

    cost = results.section(
        f"per-sample cost, µs per sample of the whole online run, median of {plan.repeats} "
        f"[min-max] (ratio = wynda / pywynda)", PEERS)
    for c in cells:
        if not c.default_x0 or c.noise != noise:
            continue
        N = c.traj.n_steps
        per = {m: [s / N for s in c.seconds[m]] for m in METHODS}
        ours, theirs = statistics.median(per["wynda"]), statistics.median(per["pywynda"])
        n, p = c.traj.library.n_states, c.traj.library.n_params
        cost.row(f"{c.system} (n, p) = ({n}, {p}), {N} samples",
                 fmt_us(per["wynda"]), peers={m: fmt_us(per[m]) for m in PEERS},
                 ratio=f"{ours / theirs:.3g}", value=ours)


# --- the drifting MSD ------------------------------------------------------------------------


@dataclass
class DriftCell:
    x0: tuple[float, float]
    noise: float
    traj: Trajectory
    k_hat: dict[str, np.ndarray]
    alarms: list[int]  # wynda's alarm samples (all, before and after the change)
    reopened: list[str]  # the terms wynda's first alarm after the change re-opened
    k_change: int
    rls_phys_rmse: float
    plain_rmse: float  # wynda's observer alone, no DriftBank (context for the note)


def k_of(theta: np.ndarray, traj: Trajectory) -> np.ndarray:
    j = traj.library.qualified_names.index("x2':x1")
    k: np.ndarray = -theta[:, j]  # θ(x2':x1) = −k/m and m = 1
    return k


def drift_cells(plan: Plan, log: list[str]) -> list[DriftCell]:
    system = drifting_msd()
    out = []
    for x0, noise in plan.drift_cells:
        started = time.perf_counter()
        traj = system.simulate(seed=SEED, noise_std=noise, x0=np.array(x0))
        runs = run_methods(traj)
        k_hat = {m: k_of(r.theta, traj) for m, r in runs.items() if m != "wynda"}
        fleet = run_fleet([traj], DriftConfig(), chunk=10)
        k_hat = {"wynda": k_of(fleet.theta[0], traj), **k_hat}
        truth = k_of(traj.theta, traj)
        alarms = [e.seq for e in fleet.events[0] if e.kind == "alarm"]
        kc = system.switch_step(traj.t)
        names = traj.library.qualified_names
        first = next((e for e in fleet.events[0] if e.kind == "alarm" and e.seq >= kc), None)
        reopened = [] if first is None else [names[i] for i in first.changed.tolist()]
        phys = float(np.sqrt(np.mean((ew_rls_physical_k(traj, RLS_FORGETTING) - truth) ** 2)))
        plain = float(np.sqrt(np.mean((k_of(runs["wynda"].theta, traj) - truth) ** 2)))
        out.append(DriftCell(x0, noise, traj, k_hat, alarms, reopened, kc, phys, plain))
        log.append(f"drifting MSD x0 {fmt_x0(x0)} noise {noise:g}: "
                   f"{time.perf_counter() - started:.1f} s")
        print(f"  {log[-1]}", file=sys.stderr, flush=True)
    return out


def settle_time(k_hat: np.ndarray, k_change: int, dt: float) -> float:
    """Seconds after the change from which k̂ stays within 5 N/m of the new k (NaN: never)."""
    bad = np.flatnonzero(~(np.abs(k_hat[k_change:] - K_AFTER) <= WITHIN))  # NaN counts as bad
    if bad.size == 0:
        return 0.0
    if bad[-1] == k_hat.size - k_change - 1:
        return float("nan")  # still outside at the end of the run
    return float(bad[-1] + 1) * dt


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    with np.errstate(over="ignore", invalid="ignore"):
        return float(np.sqrt(np.mean((a - b) ** 2)))


def drift_section(results: Results, cells: list[DriftCell]) -> None:
    sec = results.section(
        "drifting MSD — k 84 → 40 N/m at 2.5 s (ratio = wynda / best peer; wynda through "
        "ObserverBank + DriftBank)", PEERS)
    dash = dict.fromkeys(PEERS, "—")
    for c in cells:
        dt = c.traj.dt
        truth = k_of(c.traj.theta, c.traj)
        kc = c.k_change
        tag = f"x0 {fmt_x0(c.x0)}, noise {c.noise:g}"
        is_target = (c.x0, c.noise) == DRIFT_TARGET_CELL
        full = {m: rmse(c.k_hat[m], truth) for m in METHODS}
        post = {m: rmse(c.k_hat[m][kc:], truth[kc:]) for m in METHODS}
        settle = {m: settle_time(c.k_hat[m], kc, dt) for m in METHODS}

        def n_m(v: float) -> str:
            return "diverged" if not np.isfinite(v) else f"{v:.2f} N/m"

        def ms(v: float) -> str:
            return "not within by the end" if not np.isfinite(v) else f"{v * 1e3:.0f} ms"

        sec.row(f"{tag}: k RMSE, full run", n_m(full["wynda"]),
                peers={m: n_m(full[m]) for m in PEERS},
                ratio=ratio_text(full["wynda"], [full[m] for m in PEERS]),
                target="below EW-RLS" if is_target else "",
                ok=(full["wynda"] < full["EW-RLS"]) if is_target else None,
                value=full["wynda"], limit=full["EW-RLS"] if is_target else None)
        # The same RLS told the true structure of the spring's equation (x1, x2, u only): a
        # baseline no online user has, but the one benchmarks.md §2 and issue 6's test use.
        sec.row(f"{tag}: k RMSE, full run, vs EW-RLS told the structure (x1, x2, u)",
                n_m(full["wynda"]), peers={"EW-RLS": n_m(c.rls_phys_rmse)},
                ratio=ratio_text(full["wynda"], [c.rls_phys_rmse]),
                target="below it" if is_target else "",
                ok=(full["wynda"] < c.rls_phys_rmse) if is_target else None,
                value=full["wynda"], limit=c.rls_phys_rmse if is_target else None)
        sec.row(f"{tag}: k RMSE after the change", n_m(post["wynda"]),
                peers={m: n_m(post[m]) for m in PEERS},
                ratio=ratio_text(post["wynda"], [post[m] for m in PEERS]), value=post["wynda"])
        sec.row(f"{tag}: k̂ within 5 N/m of 40 for good, after", ms(settle["wynda"]),
                peers={m: ms(settle[m]) for m in PEERS},
                ratio=ratio_text(settle["wynda"], [settle[m] for m in PEERS]),
                target="≤ 300 ms" if is_target else "",
                ok=(settle["wynda"] <= 0.3) if is_target else None, value=settle["wynda"],
                limit=0.3 if is_target else None)
        after = [a for a in c.alarms if a >= kc]
        latency = (after[0] - kc) * dt if after else float("nan")
        sec.row(f"{tag}: alarm latency", ms(latency) if after else "no alarm", peers=dash,
                target="≤ 100 ms" if is_target else "",
                ok=(latency <= 0.1) if is_target else None, value=latency,
                limit=0.1 if is_target else None)
        early = sum(1 for a in c.alarms if a < kc)
        sec.row(f"{tag}: alarms before the change (false)", str(early), peers=dash,
                value=float(early))


# --- plots -----------------------------------------------------------------------------------

COLORS = {"wynda": "C0", "pywynda": "C1", "PySINDy (all history)": "C2",
          "PySINDy (window)": "C4", "EW-RLS": "C3"}
# wynda last (on top) and pywynda dashed: the two often coincide, neither may hide the other.
DRAW_ORDER = [*PEERS, "wynda"]
LW = {m: 1.6 if m == "wynda" else 1.0 for m in METHODS}
LS = {m: "--" if m == "pywynda" else "-" for m in METHODS}


def plot_errors(cells: list[Cell], default_x0: bool, path: Path) -> None:
    import matplotlib.pyplot as plt

    chosen = [c for c in cells if c.default_x0 == default_x0 and c.noise == TIMING_NOISE]
    if not chosen:
        chosen = [c for c in cells if c.default_x0 == default_x0][:8]
    cols = min(4, len(chosen))
    rows = -(-len(chosen) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for ax, c in zip(axes.flat, chosen, strict=False):
        step = max(1, c.traj.n_steps // 1500)  # ~1500 points a curve is plenty on a panel
        t = c.traj.t[::step]
        for m in DRAW_ORDER:
            ax.semilogy(t, c.errors[m][::step], color=COLORS[m], lw=LW[m], ls=LS[m], label=m)
        ax.set_title(f"{c.system}, x0 {fmt_x0(c.x0)}, noise {c.noise:g}", fontsize=9)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("‖θ̂−θ‖/‖θ‖")
        ax.grid(True, which="both", alpha=0.3)
    for ax in list(axes.flat)[len(chosen):]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=7)
    which = "default start states" if default_x0 else "perturbed start states"
    fig.suptitle(f"relative parameter error vs time, same data for every method ({which}); "
                 f"SINDy R = {SINDY_EVERY}, W = {SINDY_WINDOW}; EW-RLS λ = {RLS_FORGETTING}",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_drift(cells: list[DriftCell], path: Path) -> None:
    import matplotlib.pyplot as plt

    chosen = [c for c in cells if c.noise == 0.05] or cells[:1]
    fig, axes = plt.subplots(1, len(chosen), figsize=(6.5 * len(chosen), 4.0), squeeze=False)
    for ax, c in zip(axes.flat, chosen, strict=True):
        t = c.traj.t
        ax.plot(t, k_of(c.traj.theta, c.traj), color="k", lw=1.5, label="truth")
        for m in DRAW_ORDER:
            ax.plot(t, np.clip(c.k_hat[m], -50, 200), color=COLORS[m], lw=LW[m], ls=LS[m],
                    label=m)
        for a in c.alarms:
            ax.axvline(t[a], color=COLORS["wynda"], ls=":", lw=1.0)
        ax.axhspan(K_AFTER - WITHIN, K_AFTER + WITHIN, xmin=0.5, color="0.85", zorder=0)
        ax.set_ylim(-10, 150)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("k̂ [N/m] (clipped to -50…200)")
        ax.set_title(f"drifting MSD, x0 {fmt_x0(c.x0)}, noise {c.noise:g} "
                     "(dotted: wynda's alarm)", fontsize=9)
        ax.grid(True, alpha=0.3)
    axes.flat[0].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- output ----------------------------------------------------------------------------------


def print_results(results: Results) -> None:
    for sec in results.sections:
        print(f"\n== {sec.title}")
        header = ["figure", "wynda", *sec.peers, "ratio", "target", "verdict"]
        table = [header] + [[r.figure, r.wynda, *(r.peers.get(p, "") for p in sec.peers),
                             r.ratio, r.target, r.verdict] for r in sec.rows]
        widths = [max(len(row[i]) for row in table) for i in range(len(header))]
        for row in table:
            print("  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)).rstrip())
    if results.notes:
        print("\nnotes:")
        for note in results.notes:
            print(f"- {note}")


def notes_for(cells: list[Cell], dcells: list[DriftCell], plan: Plan, log: list[str]
              ) -> list[str]:
    notes = [
        f"Same data: each cell is one trajectory (seed {SEED}) given to every method; wynda "
        "and pywynda get the identical y and Ψ = dt·φ arrays (Ψ precomputed, its cost "
        "excluded for both); x̂0 = x(0) for both observers.",
        "wynda: WyNDAObserver, author's settings (λx 0.995, λθ 0.999, Rx = Rθ = I, Px0 = 0.1 I,"
        " Pθ0 = 0.1/dt² I, θ0 = 0), its default safeguards on; pywynda 0.1.2: the same "
        "arguments (it has no safeguards).",
        f"PySINDy {_sindy_version()}: STLSQ(threshold={SINDY_THRESHOLD}, alpha 0.05, max_iter 20,"
        " unbias) on ps.CustomLibrary (one function per term of the system's library, per "
        "distinct equation library; columns checked equal to CandidateLibrary.features), "
        "x_dot given as the forward difference (y[k+1] − y[k])/dt; refit after every "
        f"R = {SINDY_EVERY} samples, on all history or on the last W = {SINDY_WINDOW} "
        "samples; θ̂ = 0 before the first fit, held between fits. The threshold was fixed "
        "beforehand (half the smallest nonzero true coefficient, 0.1), not tuned on results. "
        f"R = {SINDY_EVERY} keeps the all-history refits, whose cost grows with the data, "
        "within budget (Rössler, 20k samples and two libraries: ~0.3 ms per sample).",
        f"EW-RLS: forgetting {RLS_FORGETTING}, P0 = 10⁴ I, per equation, on the same "
        "difference and φ (bench/drift.py ew_rls). No method was tuned on these data.",
        "Second start state: (1, 0) for the 2-state systems, x0/2 for Lotka–Volterra ((1, 0) "
        "is invariant there) and the 3-state systems, (0, 0) for the forced MSD (k fixed at 84;"
        " the drifting MSD with no change).",
        f"Per-sample cost: wall time of the whole online run / samples (SINDy: all its refits;"
        f" EW-RLS: its φ evaluation too), {plan.repeats} interleaved repeat(s) on the default-x0"
        f", noise-{TIMING_NOISE:g} cell, median [min-max]; 2-core machine, one process.",
        "Drifting MSD: wynda's k̂ from the service's path (ObserverBank + DriftBank, default "
        "DriftConfig: cusum, inflate; 10-sample micro-batches); 'for good' = stays within "
        "5 N/m of 40 from then to the end (5 s). Targets (issue 6) are checked only where "
        "they were set: x0 (1, 0), noise 0.05. pywynda, SINDy and EW-RLS raise no alerts (—).",
    ]
    for d in dcells:
        notes.append(
            f"Drifting MSD x0 {fmt_x0(d.x0)}, noise {d.noise:g}: wynda's observer alone (no "
            f"DriftBank) k RMSE {d.plain_rmse:.2f} N/m; the alarm re-opened "
            + (", ".join(d.reopened) if d.reopened else "nothing (no alarm)") + ".")
    for c in cells:
        for m, r in c.runs.items():
            what = []
            if r.diverged_at is not None:
                what.append(f"non-finite from t = {r.diverged_at * c.traj.dt:.3g} s")
            if r.refused:
                what.append(f"{r.refused} refused steps (skipped)")
            if r.failed_fits:
                what.append(f"{r.failed_fits} refits raised (estimate held)")
            if r.diagnosis:
                what.append(r.diagnosis)
            if what:
                notes.append(f"{m} on {c.system}, x0 {fmt_x0(c.x0)}, noise {c.noise:g}: "
                             + "; ".join(what) + ".")
    notes.append("Cell wall times: " + "; ".join(log) + ".")
    return notes


def _sindy_version() -> str:
    import pysindy  # type: ignore[import-untyped]

    return str(getattr(pysindy, "__version__", "2.x"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_output_args(parser)
    args = parser.parse_args(argv)
    started = time.perf_counter()
    mode = mode_name(args)
    plan = plan_for(mode)
    log: list[str] = []
    try:
        cells = stationary_cells(plan, log)
        dcells = drift_cells(plan, log)
        results = Results(
            bench="compare",
            title="wynda vs pywynda, PySINDy and EW-RLS on identical data",
            command=command_line(),
            how=(f"{mode} mode: one seeded trajectory per cell fed to all five methods in the "
                 f"same run; relative error ‖θ̂−θ‖/‖θ‖; µs per sample = wall time of the whole "
                 f"online run / samples, median of {plan.repeats} [min-max]; SINDy STLSQ "
                 f"threshold {SINDY_THRESHOLD}, refit every R = {SINDY_EVERY} samples, window "
                 f"W = {SINDY_WINDOW}; EW-RLS forgetting {RLS_FORGETTING}"),
        )
        stationary_sections(results, cells, plan)
        drift_section(results, dcells)
        results.notes = notes_for(cells, dcells, plan, log)
        if args.plots is not None:
            import matplotlib

            matplotlib.use("Agg")
            args.plots.mkdir(parents=True, exist_ok=True)
            names = ("bench-compare-error-vs-time.png",
                     "bench-compare-error-vs-time-perturbed-x0.png", "bench-compare-drift-k.png")
            plot_errors(cells, True, args.plots / names[0])
            plot_errors(cells, False, args.plots / names[1])
            plot_drift(dcells, args.plots / names[2])
            results.plots.extend(names)
        results.elapsed_s = round(time.perf_counter() - started, 2)
        print_results(results)
        print(f"\n({results.elapsed_s:.1f} s)")
        if args.json is not None:
            results.save(args.json)
        return 2 if results.failed else 0
    except Exception:
        traceback.print_exc()
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
