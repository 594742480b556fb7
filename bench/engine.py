"""Engine benchmark: wynda's observer and bank against pywynda 0.1.2, side by side in one run.

    python bench/engine.py            # full: the figures quoted in issue notes
    python bench/engine.py --quick    # a few seconds, for smoke runs
    python bench/engine.py --tiny     # only checks that it runs; add --json PATH for the report

Prints, for each case, wynda's and pywynda's time per step (median of `--repeats` timed runs,
with the min-max spread) and their ratio, plus memory per plant in the bank. The targets
(issue "identification core"): (2, 6) step ≤ 0.35x pywynda, (10, 100) ≤ 0.4x; 10,000 plants of
(2, 6) through the bank ≤ 1/50 of a loop over 10,000 pywynda observers; ≤ 3 kB per plant.
Both sides run the same data with safeguards at their defaults (wynda: on).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
# _results from here, after the root: bench/service.py must not shadow the service package.
sys.path.append(str(Path(__file__).resolve().parent))

import pywynda
from _memory import resident_bytes
from _results import Results, add_output_args, command_line

from service.engine import ObserverBank, WyNDAObserver


def observer_args(n: int, p: int) -> tuple[object, ...]:
    return (n, p, 0.995, 0.999, 0.1 * np.eye(n), 0.1 * np.eye(p), np.eye(n), np.eye(n),
            np.zeros(n), np.zeros(p))


def timed(fn: Callable[[], None], repeats: int) -> tuple[float, float, float]:
    """(median, min, max) seconds of `repeats` calls of fn."""
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples), min(samples), max(samples)


def single_step_case(n: int, p: int, steps: int, repeats: int) -> dict[str, float]:
    rng = np.random.default_rng(0)
    Y = rng.normal(size=(steps, n))
    Psi = 0.1 * rng.normal(size=(steps, n, p))
    ours = WyNDAObserver(*observer_args(n, p))  # type: ignore[arg-type]
    theirs = pywynda.WyNDAObserver(*observer_args(n, p))
    ours.step(Y[0], Psi[0])  # compile / warm caches outside the timing

    def run_ours() -> None:
        for k in range(steps):
            ours.step(Y[k], Psi[k])

    def run_theirs() -> None:
        for k in range(steps):
            theirs.step(Y[k], Psi[k])

    # Interleave the two so that machine noise hits both alike.
    a, b = [], []
    for _ in range(repeats):
        a.append(timed(run_ours, 1)[0] / steps)
        b.append(timed(run_theirs, 1)[0] / steps)
    return {"wynda": statistics.median(a), "wynda_min": min(a), "wynda_max": max(a),
            "pywynda": statistics.median(b), "pywynda_min": min(b), "pywynda_max": max(b)}


def bank_case(plants: int, repeats: int) -> dict[str, float]:
    n, p = 2, 6
    rng = np.random.default_rng(1)
    Y = rng.normal(size=(plants, n))
    Psi = 0.1 * rng.normal(size=(plants, n, p))
    template = WyNDAObserver(*observer_args(n, p))  # type: ignore[arg-type]
    bank = ObserverBank(n, p, capacity=plants)
    slots = np.array([bank.add(template) for _ in range(plants)])
    bank.step(slots[:2], Y[:2], Psi[:2])  # compile outside the timing
    loop = [pywynda.WyNDAObserver(*observer_args(n, p)) for _ in range(plants)]

    def run_bank() -> None:
        bank.step(slots, Y, Psi)

    def run_loop() -> None:
        for i, observer in enumerate(loop):
            observer.step(Y[i], Psi[i])

    a, b = [], []
    for _ in range(repeats):
        a.append(timed(run_bank, 1)[0])
        b.append(timed(run_loop, 1)[0])

    # What the OS holds for a bank that has doubled: 2,049 plants in 4,096 rows. The rows not
    # yet used must cost nothing (`service/engine/_capacity.py`; their pages are not mapped).
    probe = ObserverBank(n, p, capacity=1024)
    for _ in range(2049):
        probe.add(template)
    arrays = (probe._states, probe._configs, probe._occupied)
    resident = sum(resident_bytes(array) for array in arrays) / 2049
    return {"wynda": statistics.median(a), "wynda_min": min(a), "wynda_max": max(a),
            "pywynda": statistics.median(b), "pywynda_min": min(b), "pywynda_max": max(b),
            "bytes_per_plant": float(bank.bytes_per_plant), "resident_bytes_per_plant": resident}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_output_args(parser)
    parser.add_argument("--repeats", type=int, default=None)
    args = parser.parse_args(argv)
    started = time.perf_counter()
    repeats = args.repeats or (1 if args.tiny else 3 if args.quick else 7)
    steps = 30 if args.tiny else 300 if args.quick else 3000
    # The target is stated at 10,000 plants (a fixed per-call cost weighs more in smaller
    # fleets), so the quick run measures there too; the pywynda loop costs ~0.4 s a repeat.
    plants = 100 if args.tiny else 10_000

    results = Results(
        "engine", "Engine: one observer and the bank against pywynda", command_line(),
        how=f"same data and settings on both sides (safeguards at their defaults), the two "
            f"interleaved; median of {repeats} timed runs [min-max]; single steps: {steps} "
            f"steps per run (the (10, 100) case a third of that)")
    print(f"# wynda engine benchmark — python {platform.python_version()}, numpy "
          f"{np.__version__}, {platform.machine()}, repeats {repeats} (median [min-max])")
    section = results.section("time per step, µs", ["pywynda"])
    targets = {(2, 6): 0.35, (3, 30): None, (10, 100): 0.4}
    print(f"{'case':<24}{'wynda':>22}{'pywynda':>22}{'ratio':>9}{'target':>9}")
    for (n, p), target in targets.items():
        r = single_step_case(n, p, steps if p < 100 else steps // 3, repeats)
        ratio = r["wynda"] / r["pywynda"]
        ours = f"{r['wynda'] * 1e6:.2f} [{r['wynda_min'] * 1e6:.1f}-{r['wynda_max'] * 1e6:.1f}]"
        theirs = (f"{r['pywynda'] * 1e6:.2f} [{r['pywynda_min'] * 1e6:.1f}-"
                  f"{r['pywynda_max'] * 1e6:.1f}]")
        section.row(f"step ({n}, {p})", ours, peers={"pywynda": theirs}, ratio=f"{ratio:.3f}",
                    target=f"≤ {target}" if target else "",
                    ok=None if target is None else ratio <= target, value=r["wynda"],
                    limit=None if target is None else target * r["pywynda"])
        print(f"{f'step ({n}, {p})':<24}{ours:>22}{theirs:>22}{ratio:>9.3f}"
              f"{'≤ ' + str(target) if target else '':>9}"
              f"{'' if target is None else ('  ok' if ratio <= target else '  MISSED')}")
    r = bank_case(plants, repeats)
    ratio = r["wynda"] / r["pywynda"]
    ours = f"{r['wynda'] * 1e3:.2f} ms [{r['wynda_min'] * 1e3:.1f}-{r['wynda_max'] * 1e3:.1f}]"
    theirs = (f"{r['pywynda'] * 1e3:.1f} ms [{r['pywynda_min'] * 1e3:.0f}-"
              f"{r['pywynda_max'] * 1e3:.0f}]")
    bank = results.section(f"{plants:,} plants of (2, 6), one step each: the bank against a loop "
                           f"over pywynda observers", ["pywynda"])
    bank.row("time per fleet step", ours, peers={"pywynda": theirs},
             ratio=f"{ratio:.4f} (1/{1 / ratio:.0f})", target="≤ 0.02", ok=ratio <= 0.02,
             value=r["wynda"], limit=0.02 * r["pywynda"])
    bank.row("bank memory per plant, stored", f"{r['bytes_per_plant']:.0f} B", target="≤ 3000 B",
             ok=r["bytes_per_plant"] <= 3000, value=r["bytes_per_plant"], limit=3000.0)
    bank.row("bank memory per plant, resident (2,049 plants in 4,096 rows)",
             f"{r['resident_bytes_per_plant']:.0f} B", target="≤ 3000 B",
             ok=r["resident_bytes_per_plant"] <= 3000, value=r["resident_bytes_per_plant"],
             limit=3000.0)
    print(f"{f'{plants} plants (2, 6)':<24}{ours:>22}{theirs:>22}{ratio:>9.4f}{'≤ 0.02':>9}"
          f"{'  ok' if ratio <= 0.02 else '  MISSED'}  (1/{1 / ratio:.0f})")
    print(f"bank memory per plant: {r['bytes_per_plant']:.0f} B stored, "
          f"{r['resident_bytes_per_plant']:.0f} B resident (goal ≤ 3000 B)")
    results.elapsed_s = time.perf_counter() - started
    if args.json:
        results.save(args.json)
    return 2 if results.failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
