"""The methods `bench/compare.py` puts side by side, each run online on one `Trajectory`.

Every runner takes the same trajectory (same noise realisation) and returns a `MethodRun`: θ̂
after each sample, in the library's order and in θ's physical units (Ψ = dt·φ), plus the wall
time of the whole online run. Row k of θ̂ uses only the samples y[0..k] (u likewise): nobody
looks ahead.

* wynda — `service.engine.WyNDAObserver` with the author's settings (`bench/drift.py`'s
  `author_observer`), stepped one sample at a time as a device would.
* pywynda — `pywynda.WyNDAObserver` 0.1.2 with the identical constructor arguments and the
  identical y and Ψ arrays.
* PySINDy — batch SINDy (STLSQ) on the same candidate library (a `ps.CustomLibrary` with one
  function per term, checked to reproduce `CandidateLibrary.features` column for column) and the
  same forward difference (y[k+1] − y[k])/dt as the RLS, refitted every `every` samples on all
  history or on the last `window` samples; the estimate is held between refits.
* EW-RLS — `bench/drift.py`'s `ew_rls` (forgetting 0.998, P0 = 10⁴ I) on the same difference
  and the same φ.
"""

from __future__ import annotations

import re
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pysindy as ps  # type: ignore[import-untyped]
import pywynda

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from drift import author_observer, ew_rls  # bench/ is not a package: on sys.path above

from client.systems import Trajectory
from schemas.library import CandidateLibrary
from service.engine import NumericalError

__all__ = [
    "MethodRun",
    "custom_library",
    "relative_error",
    "run_pywynda",
    "run_rls",
    "run_sindy",
    "run_wynda",
]

Column = np.ndarray
TermFn = Callable[[Sequence[Column]], Column]


@dataclass
class MethodRun:
    """One method's online run on one trajectory.

    Attributes:
        theta: (N, p) θ̂ after each sample; NaN from the step a method diverged on.
        seconds: wall time of the whole online run (refits included).
        diverged_at: the first sample whose θ̂ is not finite (or that raised), else None.
        refused: steps a method refused and skipped (wynda's NumericalError), else 0.
        failed_fits: SINDy refits that raised (the estimate was held), else 0.
        diagnosis: what was wrong with the method's covariance at the end ("" if nothing).
    """

    theta: np.ndarray
    seconds: float
    diverged_at: int | None = None
    refused: int = 0
    failed_fits: int = 0
    diagnosis: str = ""


def relative_error(theta_hat: np.ndarray, theta_true: np.ndarray) -> np.ndarray:
    """(N,) ‖θ̂ₖ − θₖ‖ / ‖θₖ‖ per sample; NaN where θ̂ is not finite."""
    with np.errstate(over="ignore", invalid="ignore"):
        err: np.ndarray = np.linalg.norm(theta_hat - theta_true, axis=1) / np.linalg.norm(
            theta_true, axis=1)
    return err


def _first_nonfinite(theta: np.ndarray) -> int | None:
    bad = np.flatnonzero(~np.isfinite(theta).all(axis=1))
    return int(bad[0]) if bad.size else None


# --- wynda and pywynda ------------------------------------------------------------------------


def run_wynda(traj: Trajectory, Psi: np.ndarray) -> MethodRun:
    """wynda's observer, author's settings, default safeguards, one `step` per sample."""
    obs = author_observer(traj)
    Y = traj.y
    N, _, p = Psi.shape
    # The first step loads the compiled kernel; do it on a throwaway copy, outside the timing.
    obs.copy().step(Y[0], Psi[0])
    theta = np.empty((N, p))
    refused = 0
    start = time.perf_counter()
    for k in range(N):
        try:
            theta[k] = obs.step(Y[k], Psi[k]).theta_hat
        except NumericalError:
            # wynda leaves the observer untouched on a refused step; a device carries on
            # with the next sample, so does the benchmark (and counts it).
            refused += 1
            theta[k] = obs.theta_hat
    seconds = time.perf_counter() - start
    return MethodRun(theta, seconds, _first_nonfinite(theta), refused=refused)


def pywynda_observer(traj: Trajectory) -> pywynda.WyNDAObserver:
    """pywynda 0.1.2 with exactly the arguments of `author_observer` (benchmarks.md §2)."""
    lib = traj.library
    n, p, dt = lib.n_states, lib.n_params, traj.dt
    return pywynda.WyNDAObserver(n, p, 0.995, 0.999, 0.1 * np.eye(n), 0.1 / dt**2 * np.eye(p),
                                 np.eye(n), np.eye(n), np.array(traj.x[0]), np.zeros(p))


def run_pywynda(traj: Trajectory, Psi: np.ndarray) -> MethodRun:
    """pywynda, identical settings and inputs; a divergence is recorded, never raised."""
    Y = traj.y
    N, _, p = Psi.shape
    pywynda_observer(traj).step(Y[0], Psi[0])  # same warm-up courtesy as wynda's
    obs = pywynda_observer(traj)
    theta = np.full((N, p), np.nan)
    diverged: int | None = None
    state: pywynda.ObserverState | None = None
    start = time.perf_counter()
    # pywynda has no guards: once Pθ blows up, numpy warns (overflow, invalid) and solve may
    # raise. Both are its failure mode, to be reported, so silence the warnings and stop there.
    with np.errstate(all="ignore"):
        for k in range(N):
            try:
                state = obs.step(Y[k], Psi[k])
                theta[k] = state.theta_hat
            except (np.linalg.LinAlgError, ValueError):
                diverged = k
                break
    seconds = time.perf_counter() - start
    first = _first_nonfinite(theta)
    if first is not None:
        theta[first:] = np.nan
        diverged = first if diverged is None else min(diverged, first)
    return MethodRun(theta, seconds, diverged, diagnosis=_covariance_problem(state))


def _covariance_problem(state: pywynda.ObserverState | None) -> str:
    """Why a pywynda run went wrong, read off its last Pθ (checked once, after the timing):
    without symmetrisation Pθ drifts asymmetric and then indefinite (benchmarks.md §1)."""
    if state is None:
        return "failed on its first step"
    P = np.asarray(state.P_theta)
    if not np.isfinite(P).all():
        return "Pθ not finite at the end"
    scale = float(np.max(np.abs(P))) or 1.0
    asym = float(np.max(np.abs(P - P.T))) / scale
    low = float(np.linalg.eigvalsh(0.5 * (P + P.T))[0])
    if low < 0.0:
        return f"Pθ indefinite at the end (min eigenvalue {low:.3g}, asymmetry {asym:.2g})"
    return ""


# --- EW-RLS ----------------------------------------------------------------------------------


def run_rls(traj: Trajectory, forgetting: float = 0.998) -> MethodRun:
    """bench/drift.py's EW-RLS on (y[k+1] − y[k])/dt and the observer's φ (P0 = 10⁴ I).

    Its row k uses the differences up to y[k] only (row 0 is the prior θ̂ = 0). The timing
    includes its one vectorised φ evaluation (negligible next to the per-sample loop)."""
    start = time.perf_counter()
    with np.errstate(all="ignore"):
        theta = ew_rls(traj, forgetting)
    seconds = time.perf_counter() - start
    first = _first_nonfinite(theta)
    if first is not None:
        theta = theta.copy()
        theta[first:] = np.nan
    return MethodRun(theta, seconds, first)


# --- PySINDy ---------------------------------------------------------------------------------

_FACTOR = re.compile(
    r"(?:\((?P<num>\w+)/(?P<den>\w+)\)|(?P<a>\w+)/(?P<b>\w+)"
    r"|(?P<fn>sin|cos|abs)\((?P<arg>\w+)\)|(?P<var>\w+))(?:\^(?P<pow>\d+))?")
_UNARY: dict[str, Callable[[Column], Column]] = {"sin": np.sin, "cos": np.cos, "abs": np.abs}


def _power(i: int, q: int) -> TermFn:
    return lambda z: z[i] ** q


def _ratio(i: int, j: int, q: int) -> TermFn:
    return lambda z: (z[i] / z[j]) ** q


def _unary(f: Callable[[Column], Column], i: int, q: int) -> TermFn:
    return lambda z: f(z[i]) ** q


def term_function(term: str, variables: Sequence[str]) -> TermFn:
    """A numpy function of the columns (states, then inputs) computing one canonical term of
    a `CandidateLibrary` ("1", "x1^2*x2", "(x3/x1)^2", "sin(x1)", ...): what a PySINDy user
    writes by hand for a library that is not a plain polynomial."""
    if term == "1":
        return lambda z: np.ones_like(z[0])
    index = {name: i for i, name in enumerate(variables)}
    factors: list[TermFn] = []
    for text in term.split("*"):
        m = _FACTOR.fullmatch(text)
        if m is None:
            raise ValueError(f"cannot read the term {term!r} (factor {text!r})")
        power = int(m["pow"] or 1)
        if m["num"] or m["a"]:
            factors.append(_ratio(index[m["num"] or m["a"]], index[m["den"] or m["b"]], power))
        elif m["fn"]:
            factors.append(_unary(_UNARY[m["fn"]], index[m["arg"]], power))
        else:
            factors.append(_power(index[m["var"]], power))

    def product(z: Sequence[Column]) -> Column:
        out = factors[0](z)
        for f in factors[1:]:
            out = out * f(z)
        return out

    return product


def _with_arity(arity: int, fn: TermFn) -> Callable[..., Column]:
    """`fn` as a function of exactly `arity` positional arguments.

    CustomLibrary applies a k-argument function to every k-combination of the input columns
    (it reads k from ``__code__.co_argcount``). With k = n + m and interaction_only there is
    exactly one combination, all columns in order, so each function yields exactly one column:
    the term itself, and the regressors are the observer's φ and nothing else."""
    wrappers: dict[int, Callable[..., Column]] = {
        1: lambda a: fn((a,)),
        2: lambda a, b: fn((a, b)),
        3: lambda a, b, c: fn((a, b, c)),
        4: lambda a, b, c, d: fn((a, b, c, d)),
        5: lambda a, b, c, d, e: fn((a, b, c, d, e)),
        6: lambda a, b, c, d, e, f: fn((a, b, c, d, e, f)),
    }
    if arity not in wrappers:
        raise ValueError(f"libraries over {arity} variables are not wired up (1-6 are)")
    return wrappers[arity]


def custom_library(terms: Sequence[str], variables: Sequence[str]) -> ps.CustomLibrary:
    """A `ps.CustomLibrary` whose columns are exactly `terms`, in order, over `variables`."""
    arity = len(variables)
    functions = [_with_arity(arity, term_function(t, variables)) for t in terms]
    names = [(lambda *_, t=t: t) for t in terms]
    return ps.CustomLibrary(library_functions=functions, function_names=names,
                            interaction_only=True, include_bias=False)


def _groups(lib: CandidateLibrary) -> list[tuple[tuple[str, ...], list[int]]]:
    """The equations sharing one term list: one SINDy fit serves each group. (PySINDy fits one
    library to every target; Rössler's and maglev's equations have different libraries, so they
    get one fit per distinct library, and each equation keeps only its own row.)"""
    groups: dict[tuple[str, ...], list[int]] = {}
    for i, sl in enumerate(lib.slices):
        groups.setdefault(tuple(lib.term_names[sl]), []).append(i)
    return list(groups.items())


def check_library(traj: Trajectory) -> float:
    """The largest relative difference between the CustomLibraries' columns and the observer's
    φ on the trajectory's first samples (should be ~1e-16)."""
    lib = traj.library
    variables = (*lib.states, *lib.inputs)
    Z = np.concatenate([traj.y[:64], traj.u[:64]], axis=1)
    u = traj.u[:64] if lib.n_inputs else None
    ours = lib.features(traj.y[:64], u)
    worst = 0.0
    for terms, eqs in _groups(lib):
        cols = np.asarray(custom_library(terms, variables).fit_transform(Z))
        for eq in eqs:
            ref = ours[:, lib.slices[eq]]
            scale = np.maximum(np.abs(ref), 1e-300)
            worst = max(worst, float(np.max(np.abs(cols - ref) / scale)))
    return worst


def run_sindy(traj: Trajectory, *, every: int, window: int | None,
              threshold: float) -> MethodRun:
    """PySINDy 2.x, STLSQ(threshold), refitted after every `every`-th sample on all history
    (window None) or on the last `window` difference pairs; θ̂ = 0 before the first fit, then
    held between fits. The timing covers the whole loop: every refit, library transform
    included (a refit has to re-evaluate its library on the data it fits)."""
    lib = traj.library
    variables = (*lib.states, *lib.inputs)
    Y, U, dt = traj.y, traj.u, traj.dt
    N, p = Y.shape[0], lib.n_params
    has_u = lib.n_inputs > 0
    models = [(ps.SINDy(optimizer=ps.STLSQ(threshold=threshold),
                        feature_library=custom_library(terms, variables)), eqs)
              for terms, eqs in _groups(lib)]
    theta = np.zeros((N, p))
    current = np.zeros(p)
    failed = 0
    start = time.perf_counter()
    dY = np.diff(Y, axis=0) / dt  # pair j: (y[j+1] − y[j])/dt against φ(y[j], u[j])
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        # STLSQ warns when a threshold removes every term of an equation; that outcome is
        # already in θ̂ (zeros), the warning text would only flood the table.
        warnings.simplefilter("ignore")
        for k in range(every - 1, N, every):
            # After sample k the pairs 0 … k−1 are known (pair k−1 uses y[k]).
            lo = 0 if window is None else max(0, k - window)
            for model, eqs in models:
                try:
                    model.fit(Y[lo:k], t=dt, x_dot=dY[lo:k][:, eqs],
                              u=U[lo:k] if has_u else None)
                    coef = np.asarray(model.coefficients())
                except (ValueError, np.linalg.LinAlgError, FloatingPointError):
                    failed += 1  # keep the previous estimate, as an online user would
                    continue
                for row, eq in enumerate(eqs):
                    current[lib.slices[eq]] = coef[row]
            theta[k : k + every] = current  # held until the next refit
    seconds = time.perf_counter() - start
    first = _first_nonfinite(theta)
    if first is not None:
        theta[first:] = np.nan
    return MethodRun(theta, seconds, first, failed_fits=failed)
