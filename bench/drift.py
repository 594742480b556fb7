"""Drift-detection harness: alarm latency, re-adaptation and false alarms (issue 6).

    python bench/drift.py            # full: 10 seeds x 60 s per system, noise 0.05 and 0.1
    python bench/drift.py --quick    # 3 seeds x 10 s, for smoke runs
    python bench/drift.py --tiny     # 1 seed, cusum only: checks that it runs

Every run goes through the service's path: an `ObserverBank` (one plant per seed) stepped in
micro-batches of `--chunk` samples by `step_rounds`, then `DriftBank.update` on the results, so
an action decided in one micro-batch takes effect from the next. Observer settings are the
author's (benchmarks.md §2): λx 0.995, λθ 0.999, Rx = Rθ = I, Px0 = 0.1 I, Pθ0 = 0.1/dt² I
(Ψ = dt·φ), θ0 = 0, x̂0 = x(0). The drifting-MSD baselines are exponentially weighted RLS
(forgetting 0.998) on finite differences (y[k+1] − y[k])/dt, regressed on the same φ(y, u) as
the observer (``rls_rmse``) and on the true structure x1, x2, u of the spring's equation
(``rls_phys``, the baseline of benchmarks.md §2), on the same data in the same run.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
# _results from here, after the root: bench/service.py must not shadow the service package.
sys.path.append(str(Path(__file__).resolve().parent))

from _results import Results, add_output_args, command_line

from client.systems import SYSTEMS, BenchmarkSystem, Trajectory, drifting_msd
from service.engine import DriftBank, DriftConfig, DriftEvent, ObserverBank, WyNDAObserver


def author_observer(traj: Trajectory, lambda_theta: float = 0.999) -> WyNDAObserver:
    lib = traj.library
    n, p, dt = lib.n_states, lib.n_params, traj.dt
    return WyNDAObserver(n, p, 0.995, lambda_theta, 0.1 * np.eye(n), 0.1 / dt**2 * np.eye(p),
                         np.eye(n), np.eye(n), traj.x[0], np.zeros(p))


def psi_of(traj: Trajectory) -> np.ndarray:
    u = traj.u if traj.u.shape[1] else None
    return traj.library.psi_batch(traj.y, u, dt=traj.dt)


@dataclass
class FleetRun:
    theta: np.ndarray  # (plants, N, p)
    events: list[list[DriftEvent]]  # per plant


def run_fleet(trajs: list[Trajectory], config: DriftConfig, chunk: int = 10,
              record_theta: bool = True) -> FleetRun:
    """Identify every trajectory as one plant of one bank, in micro-batches of `chunk`."""
    lib = trajs[0].library
    n, p = lib.n_states, lib.n_params
    for traj in trajs:
        if np.any(traj.feedforward != 0.0):
            raise ValueError("a trajectory with feed-forward needs inject_feedforward per "
                             "step; the benchmark settings have none")
    B = len(trajs)
    bank = ObserverBank(n, p, capacity=B)
    drift = DriftBank(n, p, capacity=B)
    slots = np.array([bank.add(author_observer(tr)) for tr in trajs], dtype=np.int64)
    for s in slots.tolist():
        drift.configure(s, config)
    N = trajs[0].n_steps
    Y = np.stack([tr.y for tr in trajs], axis=1)  # (N, B, n)
    Psi = np.stack([psi_of(tr) for tr in trajs], axis=1)  # (N, B, n, p)
    t = trajs[0].t
    theta = np.empty((B, N, p)) if record_theta else np.empty((B, 0, p))
    events: list[list[DriftEvent]] = [[] for _ in range(B)]
    index = {int(s): i for i, s in enumerate(slots.tolist())}
    for a in range(0, N, chunk):
        b = min(N, a + chunk)
        k = b - a
        rows_slots = np.tile(slots, k)
        rows_Y = Y[a:b].reshape(k * B, n)
        rows_Psi = Psi[a:b].reshape(k * B, n, p)
        bounds = np.arange(0, k * B + 1, B)
        step = bank.step_rounds(rows_slots, rows_Y, rows_Psi, bounds)
        seq = np.repeat(np.arange(a, b), B)
        for ev in drift.update(bank, rows_slots, step, seq, t[seq], rows_Y):
            events[index[ev.slot]].append(ev)
        if record_theta:
            theta[:, a:b] = step.theta_hat.reshape(k, B, p).transpose(1, 0, 2)
    return FleetRun(theta, events)


def _ew_rls(F: np.ndarray, d: np.ndarray, forgetting: float) -> np.ndarray:
    """θ̂ after each sample of an exponentially weighted RLS of d[k] on F[k] (P0 = 10⁴ I)."""
    N, q = F.shape
    th = np.zeros(q)
    P = 1e4 * np.eye(q)
    out = np.zeros((N + 1, q))
    for k in range(N):
        f = F[k]
        Pf = P @ f
        g = Pf / (forgetting + f @ Pf)
        th = th + g * (d[k] - f @ th)
        P = (P - np.outer(g, Pf)) / forgetting
        P = 0.5 * (P + P.T)
        out[k + 1] = th
    return out


def ew_rls(traj: Trajectory, forgetting: float = 0.998) -> np.ndarray:
    """θ̂ (N, p) of an exponentially weighted RLS per equation on finite differences
    (y[k+1] − y[k])/dt, regressed on the same library as the observer's."""
    lib = traj.library
    u = traj.u if traj.u.shape[1] else None
    Phi = lib.features(traj.y, u)
    dY = np.diff(traj.y, axis=0) / traj.dt
    out = np.zeros(Phi.shape)
    for i, sl in enumerate(lib.slices):
        out[:, sl] = _ew_rls(Phi[:-1, sl], dY[:, i], forgetting)
    return out


def ew_rls_physical_k(traj: Trajectory, forgetting: float = 0.998) -> np.ndarray:
    """k̂ (N,) of the same RLS given the true structure of the spring's equation,
    x2' = −k x1 − c x2 + u (regressors x1, x2, u only: what benchmarks.md §2's 12.0 N/m
    figure uses). A fairer baseline than the full library, which it cannot know online."""
    F = np.column_stack([traj.y[:-1, 0], traj.y[:-1, 1], traj.u[:-1, 0]])
    return -_ew_rls(F, np.diff(traj.y[:, 1]) / traj.dt, forgetting)[:, 0]


@dataclass
class SeedResult:
    """One drifting-MSD seed: latencies in ms, RMSEs in N/m."""

    seed: int
    alarm_ms: float
    change_ms: float
    within5_ms: float
    k_rmse: float
    rls_rmse: float
    rls_phys_rmse: float
    top_alarm: str
    top_clear: str
    early: int

    def line(self) -> str:
        return (f"{self.seed:>4} {self.alarm_ms:8.0f} {self.change_ms:9.0f} "
                f"{self.within5_ms:9.0f} {self.k_rmse:8.2f} {self.rls_rmse:8.2f} "
                f"{self.rls_phys_rmse:9.2f} {self.top_alarm:>9} {self.top_clear:>9} "
                f"{self.early:>6}")


def drift_case(seeds: list[int], noise: float, chunk: int, config: DriftConfig
               ) -> list[SeedResult]:
    system = drifting_msd()
    trajs = [system.simulate(seed=s, noise_std=noise) for s in seeds]
    run = run_fleet(trajs, config, chunk)
    names = system.library.qualified_names
    j = names.index("x2':x1")
    k_change = system.switch_step(trajs[0].t)
    dt = system.dt
    out = []
    for i, (traj, events) in enumerate(zip(trajs, run.events, strict=True)):
        k_hat = -run.theta[i, :, j]
        alarms = [e for e in events if e.kind == "alarm" and e.seq >= k_change]
        early = [e for e in events if e.kind == "alarm" and e.seq < k_change]
        cleared = [e for e in events if e.kind == "cleared" and e.seq >= k_change]
        latency = (alarms[0].seq - k_change) * dt * 1e3 if alarms else float("nan")
        bad = np.flatnonzero(np.abs(k_hat[k_change:] - 40.0) > 5.0)
        within = (bad[-1] + 1) * dt * 1e3 if bad.size else 0.0
        rls = -ew_rls(traj)[:, j]
        truth = -traj.theta[:, j]
        out.append(SeedResult(
            seed=seeds[i], alarm_ms=latency,
            change_ms=(alarms[0].change_seq - k_change) * dt * 1e3 if alarms else float("nan"),
            within5_ms=float(within),
            k_rmse=float(np.sqrt(np.mean((k_hat - truth) ** 2))),
            rls_rmse=float(np.sqrt(np.mean((rls - truth) ** 2))),
            rls_phys_rmse=float(np.sqrt(np.mean((ew_rls_physical_k(traj) - truth) ** 2))),
            top_alarm=names[alarms[0].order[0]] if alarms else "-",
            top_clear=names[cleared[0].order[0]] if cleared else "-",
            early=len(early)))
    return out


def _span(values: list[float], fmt: str = ".0f") -> str:
    """min-max of the seeds (NaN shown as 'none' when every seed lacks it)."""
    finite = [v for v in values if v == v]
    if not finite:
        return "none"
    missing = len(values) - len(finite)
    lo, hi = min(finite), max(finite)
    text = f"{lo:{fmt}}" if lo == hi else f"{lo:{fmt}}–{hi:{fmt}}"
    return text + (f" ({missing} missed)" if missing else "")


def false_alarm_case(system: BenchmarkSystem, seeds: list[int], seconds: float, noise: float,
                     chunk: int, config: DriftConfig) -> tuple[int, float, float]:
    """(alarms, alarms per plant-hour, max statistic) over stationary runs."""
    if system.name == "drifting_msd":
        system = drifting_msd(k_after=84.0, horizon=seconds)
    N = round(seconds / system.dt)
    trajs = [system.simulate(n_steps=N, seed=s, noise_std=noise) for s in seeds]
    run = run_fleet(trajs, config, chunk, record_theta=False)
    alarms = sum(1 for ev in run.events for e in ev if e.kind == "alarm")
    hours = len(seeds) * N * system.dt / 3600.0
    return alarms, alarms / hours, float("nan")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_output_args(parser)
    parser.add_argument("--chunk", type=int, default=10, help="micro-batch size (samples)")
    parser.add_argument("--detector", default=None, help="cusum | page_hinkley | glr (default all)")
    parser.add_argument("--seconds", type=float, default=None)
    parser.add_argument("--seeds", type=int, default=None)
    args = parser.parse_args(argv)
    begun = time.perf_counter()
    seeds = list(range(args.seeds or (1 if args.tiny else 3 if args.quick else 10)))
    seconds = args.seconds or (1.0 if args.tiny else 10.0 if args.quick else 60.0)
    detectors = [args.detector] if args.detector else (
        ["cusum"] if args.tiny else ["cusum", "page_hinkley", "glr"])
    systems = dict(list(SYSTEMS.items())[:2]) if args.tiny else SYSTEMS
    results = Results(
        "drift", "Drift alerts on the drifting MSD, false alarms on stationary plants",
        command_line(),
        how=f"the service's path (ObserverBank + DriftBank in micro-batches of {args.chunk} "
            f"samples), author's observer settings, action inflate; {len(seeds)} seeds, "
            f"min–max over the seeds; baselines EW-RLS (forgetting 0.998) on finite "
            f"differences, same data")
    for det in detectors:
        config = replace(DriftConfig(), detector=det)  # type: ignore[arg-type]
        print(f"\n== drifting MSD, noise 0.05, detector {det}, action inflate, chunk {args.chunk}")
        print("seed  alarm_ms change_ms within5_ms  k_rmse  rls_rmse rls_phys  top@alarm "
              "top@clear early")
        started = time.perf_counter()
        seed_results = drift_case(seeds, 0.05, args.chunk, config)
        for r in seed_results:
            print(r.line())
        print(f"({time.perf_counter() - started:.1f} s)")
        alarm = [r.alarm_ms for r in seed_results]
        within = [r.within5_ms for r in seed_results]
        ours = [r.k_rmse for r in seed_results]
        rls = [r.rls_rmse for r in seed_results]
        phys = [r.rls_phys_rmse for r in seed_results]
        sec = results.section(f"drifting MSD (k 84 → 40 N/m at 2.5 s), noise 0.05, "
                              f"detector {det}",
                              ["EW-RLS, same library", "EW-RLS, true structure"])
        sec.row("alarm latency after the change, ms", _span(alarm), target="≤ 100 ms",
                ok=all(a <= 100.0 for a in alarm), value=max(alarm) * 1e-3, limit=0.1)
        sec.row("estimated change time after the true change, ms",
                _span([r.change_ms for r in seed_results]))
        sec.row("k̂ within 5 N/m and staying, ms after the change", _span(within),
                target="≤ 300 ms", ok=all(w <= 300.0 for w in within),
                value=max(within) * 1e-3, limit=0.3)
        sec.row("k RMSE over the run, N/m", _span(ours, ".1f"),
                peers={"EW-RLS, same library": _span(rls, ".1f"),
                       "EW-RLS, true structure": _span(phys, ".1f")},
                ratio=f"{max(o / b for o, b in zip(ours, phys, strict=True)):.2f} "
                      "(worst seed, vs true structure)",
                target="below EW-RLS", ok=all(o < b for o, b in zip(ours, rls, strict=True)),
                value=max(ours))
        tops = {r.top_alarm for r in seed_results} | {r.top_clear for r in seed_results}
        sec.row("top term at the alarm and at the clearance", ", ".join(sorted(tops)),
                target="x2':x1", ok=tops == {"x2':x1"})
        sec.row("alarms before the change", str(sum(r.early for r in seed_results)),
                target="0", ok=all(r.early == 0 for r in seed_results))
        print(f"\n== false alarms, stationary, {len(seeds)} seeds x {seconds:g} s, "
              f"detector {det}")
        print(f"{'system':<16} {'alarms@0.05':>11} {'per h':>7} {'alarms@0.1':>10} {'per h':>7}")
        false = results.section(f"false alarms, stationary plants, {len(seeds)} seeds × "
                                f"{seconds:g} s each, detector {det}")
        for name, system in systems.items():
            started = time.perf_counter()
            a1, r1, _ = false_alarm_case(system, seeds, seconds, 0.05, args.chunk, config)
            a2, r2, _ = false_alarm_case(system, seeds, seconds, 0.1, args.chunk, config)
            print(f"{name:<16} {a1:>11} {r1:>7.2f} {a2:>10} {r2:>7.2f}"
                  f"   ({time.perf_counter() - started:.1f} s)", flush=True)
            false.row(f"{name}: alarms at noise 0.05 / 0.1", f"{a1} / {a2}", target="0",
                      ok=a1 == a2 == 0, value=float(a1 + a2))
    results.elapsed_s = time.perf_counter() - begun
    if args.json:
        results.save(args.json)
    return 2 if results.failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
