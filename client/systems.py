"""Pure, seeded simulators of the eight WyNDA benchmark systems.

Source: the benchmark set of Hasan (2024), "WyNDA: a method for online identification of
nonlinear systems", MethodsX 12:102625, with the author's settings (sampling time, horizon,
initial state, measurement noise), plus the drifting mass-spring-damper showcase. The facts are
collected in ``/work/shared/reference/benchmarks.md`` section 2; no code of other projects is
used.

The truth is propagated by **forward Euler at the sampling time**,
``x(k+1) = x(k) + dt·f(x(k), u(k))``, with ``f`` written out as each system's physics formula.
Because the observer's model is exactly ``x(k+1) = x(k) + Ψ(y(k), u(k)) θ`` with
``Ψ = dt·blockdiag(φ_i)``, the true θ (:attr:`BenchmarkSystem.theta_true`) is then *exact* for
that model: an observer fed ``y = x`` can in principle recover it to rounding error. (A
higher-order integrator would leave a discretisation bias of order dt in θ.)

Measurements are ``y(k) = x(k) + v(k)`` with ``v`` i.i.d. ``N(0, noise_std²)`` per component,
drawn from ``numpy.random.default_rng(seed)``; ``noise_std = 0`` gives ``y == x`` exactly.

Everything here is numpy in, numpy out: no Zenoh, threads, clocks or files. States are named
``x1 … xn`` (1-based) and the single input, where there is one, ``u``.

Example::

    from client.systems import get_system

    lorenz = get_system("lorenz")
    traj = lorenz.simulate(seed=1)            # 5000 samples at dt = 1 ms
    traj.y.shape, traj.theta.shape            # (5000, 3), (5000, 30)
    lorenz.physical_from_theta(traj.theta[-1])  # {'sigma': 10.0, 'rho': 28.0, 'beta': 3.0}
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from schemas.errors import InvalidArgumentError, LibraryError
from schemas.library import CandidateLibrary, polynomial_terms

__all__ = [
    "SYSTEMS",
    "BenchmarkSystem",
    "Trajectory",
    "drifting_msd",
    "get_system",
    "msd",
]

FloatArray = npt.NDArray[np.float64]

#: Continuous-time right-hand side ``f(X, U, physical) -> dX/dt``, vectorised over rows:
#: ``X`` is (K, n), ``U`` is (K, m), the result (K, n).
RHS = Callable[[FloatArray, FloatArray, Mapping[str, float]], FloatArray]
#: Input sequence as a function of the time grid: ``t`` (N,) -> ``u`` (N, m).
InputFn = Callable[[FloatArray], FloatArray]
#: ``physical -> {(equation, term): coefficient}``; every other θ entry is zero.
CoefficientFn = Callable[[Mapping[str, float]], dict[tuple[int, str], float]]
#: ``lookup -> physical``, where ``lookup(equation, term)`` reads one θ entry.
PhysicalFn = Callable[[Callable[[int, str], float]], dict[str, float]]


def _readonly(a: npt.ArrayLike) -> FloatArray:
    out = np.array(a, dtype=np.float64, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One simulated run of a benchmark system (all arrays read-only, N samples).

    Attributes:
        system: the name of the system (a key of :data:`SYSTEMS`).
        dt: sampling time in seconds.
        t: (N,) sample times, ``t[k] = k·dt``.
        x: (N, n) true states.
        y: (N, n) measurements, ``x`` plus i.i.d. Gaussian noise of std ``noise_std``.
        u: (N, m) inputs (shape (N, 0) for an autonomous system).
        theta: (N, p) the true θ at every step, in the library's order; constant except for a
            drifting system. ``x[k+1] = x[k] + Ψ(x[k], u[k]) θ[k] + feedforward[k]``.
        feedforward: (N, n) known per-step state increments that are *not* in the library
            (an observer adds them to its prediction); zeros unless e.g. the MSD has a force.
        library: the candidate library Ψ is built from.
        noise_std: the measurement-noise standard deviation used.
        seed: the seed of the noise generator (``None``: drawn from OS entropy).
    """

    system: str
    dt: float
    t: FloatArray
    x: FloatArray
    y: FloatArray
    u: FloatArray
    theta: FloatArray
    feedforward: FloatArray
    library: CandidateLibrary
    noise_std: float
    seed: int | None

    @property
    def n_steps(self) -> int:
        """The number of samples N."""
        return int(self.t.shape[0])


def _canonical(term: str) -> str | tuple[tuple[str, int], ...]:
    """A spelling-independent key for a term: monomials become sorted (name, power) tuples."""
    s = term.replace(" ", "")
    factors = s.split("*")
    powers: dict[str, int] = {}
    for fac in factors:
        m = re.fullmatch(r"([A-Za-z_][A-Za-z0-9_]*)(?:\^(\d+))?", fac)
        if m is None:
            return s
        powers[m.group(1)] = powers.get(m.group(1), 0) + int(m.group(2) or 1)
    return tuple(sorted(powers.items()))


def _term_index(library: CandidateLibrary, equation: int, term: str) -> int:
    """The θ index of ``term`` in equation ``equation`` (0-based) of ``library``."""
    terms = tuple(library.equations[equation])
    key = _canonical(term)
    for j, name in enumerate(terms):
        if name == term or _canonical(name) == key:
            start = library.slices[equation].start
            return int(start or 0) + j
    raise InvalidArgumentError(
        "term", f"a term of equation {equation + 1} ({', '.join(terms)})", repr(term)
    )


@dataclass(frozen=True, eq=False)
class BenchmarkSystem:
    """A benchmark system: its physics, its candidate library and the author's settings.

    Attributes:
        name: the registry key.
        description: the equations and settings in words.
        dt: sampling time in seconds.
        horizon: the author's simulation horizon in seconds (``simulate`` default length).
        x0: (n,) the author's initial state.
        library: the candidate library of the observer's model.
        theta_true: (p,) the true θ in the library's order (for a drifting system, before the
            change; see ``theta_after``).
        noise_std: the author's measurement-noise standard deviation.
        physical: the named true physical parameters (``physical_from_theta(theta_true)``).
        dynamics: the physics right-hand side ``f(X, U, physical)``, vectorised over rows.
        inputs: the default input sequence ``t (N,) -> u (N, m)``.
        coefficients: ``physical -> {(equation, term): value}`` (the nonzero θ entries).
        to_physical: reads the physical parameters back from θ through a lookup.
        feedforward_rate: (n,) a known constant term of dx/dt that is not in the library
            (per-step increment ``dt·feedforward_rate``); zeros for the benchmark settings.
        t_change: time of the abrupt parameter change, or ``None`` for a stationary system.
        physical_after: the physical parameters from ``t_change`` on, or ``None``.
    """

    name: str
    description: str
    dt: float
    horizon: float
    x0: FloatArray
    library: CandidateLibrary
    theta_true: FloatArray
    noise_std: float
    physical: dict[str, float]
    dynamics: RHS = field(repr=False)
    inputs: InputFn = field(repr=False)
    coefficients: CoefficientFn = field(repr=False)
    to_physical: PhysicalFn = field(repr=False)
    feedforward_rate: FloatArray = field(repr=False)
    t_change: float | None = None
    physical_after: dict[str, float] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "x0", _readonly(self.x0))
        object.__setattr__(self, "theta_true", _readonly(self.theta_true))
        object.__setattr__(self, "feedforward_rate", _readonly(self.feedforward_rate))

    # ------------------------------------------------------------------ sizes
    @property
    def n_states(self) -> int:
        """n, the number of states."""
        return int(self.library.n_states)

    @property
    def n_inputs(self) -> int:
        """m, the number of inputs."""
        return int(self.library.n_inputs)

    @property
    def n_params(self) -> int:
        """p, the length of θ."""
        return int(self.library.n_params)

    @property
    def default_steps(self) -> int:
        """``round(horizon / dt)``, the default number of samples."""
        return round(self.horizon / self.dt)

    @property
    def theta_after(self) -> FloatArray | None:
        """(p,) the true θ from ``t_change`` on, or ``None`` for a stationary system."""
        if self.physical_after is None:
            return None
        return _readonly(self.theta_from_physical(self.physical_after))

    # ------------------------------------------------------------ θ <-> physics
    def theta_from_physical(self, physical: Mapping[str, float]) -> FloatArray:
        """(p,) the θ (library order) of the given physical parameters."""
        theta = np.zeros(self.n_params)
        for (eq, term), value in self.coefficients(physical).items():
            theta[_term_index(self.library, eq, term)] = value
        return theta

    def physical_from_theta(self, theta: npt.ArrayLike) -> dict[str, float]:
        """Map an (identified) θ of shape (p,) back to the named physical parameters.

        A parameter whose divisor entry is 0 (e.g. maglev L = 1/θ(eq3, u) at θ = 0) comes out
        as inf or nan rather than raising.
        """
        th = np.asarray(theta, dtype=np.float64)
        if th.shape != (self.n_params,):
            raise InvalidArgumentError("theta", f"shape ({self.n_params},)", f"shape {th.shape}")

        def lookup(eq: int, term: str) -> float:
            # a numpy scalar, so that a zero divisor gives inf/nan instead of raising
            return th[_term_index(self.library, eq, term)]  # type: ignore[no-any-return]

        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            return {k: float(v) for k, v in self.to_physical(lookup).items()}

    def rhs(
        self,
        x: npt.ArrayLike,
        u: npt.ArrayLike | None = None,
        physical: Mapping[str, float] | None = None,
    ) -> FloatArray:
        """The physics dx/dt at the rows of ``x`` (K, n) and ``u`` (K, m).

        Includes the constant ``feedforward_rate`` term (it is physics, just not in the
        library). ``physical`` defaults to :attr:`physical`.
        """
        X = np.atleast_2d(np.asarray(x, dtype=np.float64))
        U = (
            np.zeros((X.shape[0], 0))
            if u is None
            else np.asarray(u, dtype=np.float64).reshape(X.shape[0], -1)
        )
        return self.dynamics(X, U, self.physical if physical is None else physical)

    # --------------------------------------------------------------- simulate
    def simulate(
        self,
        *,
        n_steps: int | None = None,
        seed: int | None = 0,
        noise_std: float | None = None,
        x0: npt.ArrayLike | None = None,
        theta: npt.ArrayLike | None = None,
        u: npt.ArrayLike | None = None,
    ) -> Trajectory:
        """Simulate N samples by forward Euler and add seeded measurement noise.

        Args:
            n_steps: the number of samples N (``t[k] = k·dt``, k = 0 … N−1). Default: the
                rows of ``u`` or of a 2-D ``theta`` if given, else ``round(horizon/dt)``.
            seed: seed of ``numpy.random.default_rng`` for the noise (``None``: OS entropy).
            noise_std: measurement-noise std; default :attr:`noise_std`.
            x0: (n,) initial state; default :attr:`x0`.
            theta: override the true θ: (p,) constant over the run (no drift even for a
                drifting system), or (N, p) one θ per step. An arbitrary θ has no physics
                form, so the truth is then propagated through the library,
                ``x(k+1) = x(k) + Ψ(x(k), u(k)) θ(k) + feedforward(k)``, which is the same
                model. Default: the physics formula with the true parameters.
            u: (N, m) override the input sequence; default the system's input signal.

        Raises:
            InvalidArgumentError: a wrong shape, a negative or non-finite value, or a
                trajectory that leaves the finite range.
        """
        n, m, p = self.n_states, self.n_inputs, self.n_params
        theta_arr = None if theta is None else np.asarray(theta, dtype=np.float64)
        u_arr = None if u is None else np.asarray(u, dtype=np.float64)
        if u_arr is not None and m == 0 and u_arr.ndim == 1 and u_arr.size == 0:
            u_arr = u_arr.reshape(0, 0)

        N = self._resolve_steps(n_steps, theta_arr, u_arr)
        t = np.arange(N, dtype=np.float64) * self.dt

        if noise_std is None:
            noise_std = self.noise_std
        noise_std = float(noise_std)
        if not (math.isfinite(noise_std) and noise_std >= 0.0):
            raise InvalidArgumentError("noise_std", "a finite number >= 0", repr(noise_std))

        x_init = self.x0 if x0 is None else np.asarray(x0, dtype=np.float64)
        if x_init.shape != (n,) or not np.all(np.isfinite(x_init)):
            raise InvalidArgumentError(
                "x0", f"{n} finite numbers, shape ({n},)", f"shape {x_init.shape}"
            )

        if u_arr is None:
            U = np.asarray(self.inputs(t), dtype=np.float64).reshape(N, m)
        else:
            if u_arr.shape != (N, m) or not np.all(np.isfinite(u_arr)):
                raise InvalidArgumentError(
                    "u", f"finite values of shape ({N}, {m})", f"shape {u_arr.shape}"
                )
            U = u_arr

        ff_step = self.dt * self.feedforward_rate
        feedforward = np.broadcast_to(ff_step, (N, n)).copy()
        X = np.empty((N, n), dtype=np.float64)
        X[0] = x_init

        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            if theta_arr is None:
                Theta = self._simulate_physics(X, U, t)
            else:
                if theta_arr.shape == (p,):
                    Theta = np.broadcast_to(theta_arr, (N, p)).copy()
                elif theta_arr.shape == (N, p):
                    Theta = theta_arr.copy()
                else:
                    raise InvalidArgumentError(
                        "theta", f"shape ({p},) or ({N}, {p})", f"shape {theta_arr.shape}"
                    )
                if not np.all(np.isfinite(Theta)):
                    raise InvalidArgumentError("theta", "finite values", "a non-finite value")
                self._simulate_library(X, U, Theta, feedforward)

        finite = np.isfinite(X).all(axis=1)
        if not finite.all():
            raise InvalidArgumentError(
                "x0, theta, u",
                f"a trajectory that stays finite for {N} samples",
                f"a non-finite state at step {int(np.argmin(finite))}",
            )

        rng = np.random.default_rng(seed)
        Y = X + noise_std * rng.standard_normal((N, n)) if noise_std > 0.0 else X.copy()

        return Trajectory(
            system=self.name,
            dt=self.dt,
            t=_readonly(t),
            x=_readonly(X),
            y=_readonly(Y),
            u=_readonly(U),
            theta=_readonly(Theta),
            feedforward=_readonly(feedforward),
            library=self.library,
            noise_std=noise_std,
            seed=seed,
        )

    def switch_step(self, t: FloatArray) -> int:
        """The first step k with ``t[k] >= t_change`` (``len(t)`` if none / no change)."""
        if self.t_change is None:
            return int(t.shape[0])
        return int(np.searchsorted(t, self.t_change, side="left"))

    def _resolve_steps(
        self, n_steps: int | None, theta: FloatArray | None, u: FloatArray | None
    ) -> int:
        if n_steps is not None:
            if isinstance(n_steps, bool) or not isinstance(n_steps, int | np.integer):
                raise InvalidArgumentError("n_steps", "an integer >= 1", repr(n_steps))
            N = int(n_steps)
        elif u is not None and u.ndim == 2:
            N = int(u.shape[0])
        elif theta is not None and theta.ndim == 2:
            N = int(theta.shape[0])
        else:
            N = self.default_steps
        if N < 1:
            raise InvalidArgumentError("n_steps", "an integer >= 1", repr(N))
        return N

    def _simulate_physics(self, X: FloatArray, U: FloatArray, t: FloatArray) -> FloatArray:
        """Fill ``X`` by Euler on the physics formula; return the true θ schedule (N, p)."""
        N = X.shape[0]
        k_switch = self.switch_step(t)
        before: Mapping[str, float] = self.physical
        after: Mapping[str, float] = (
            self.physical if self.physical_after is None else self.physical_after
        )
        dt, f = self.dt, self.dynamics
        for k in range(N - 1):
            params = before if k < k_switch else after
            X[k + 1] = X[k] + dt * f(X[k : k + 1], U[k : k + 1], params)[0]
        Theta = np.empty((N, self.n_params), dtype=np.float64)
        Theta[:k_switch] = self.theta_true
        if k_switch < N:
            Theta[k_switch:] = self.theta_from_physical(after)
        return Theta

    def _simulate_library(
        self, X: FloatArray, U: FloatArray, Theta: FloatArray, feedforward: FloatArray
    ) -> None:
        """Fill ``X`` by the observer's model with a given θ schedule."""
        lib, dt, m = self.library, self.dt, self.n_inputs
        for k in range(X.shape[0] - 1):
            uk = U[k] if m > 0 else None
            try:
                Psi = np.asarray(lib.psi(X[k], uk, dt=dt), dtype=np.float64)
            except LibraryError as exc:  # a term overflowed or a denominator hit 0
                raise InvalidArgumentError(
                    "x0, theta, u",
                    f"a trajectory that stays finite for {X.shape[0]} samples",
                    f"a non-finite library term at step {k} ({exc})",
                ) from exc
            X[k + 1] = X[k] + Psi @ Theta[k] + feedforward[k]


# ====================================================================== systems
def _cols(X: FloatArray) -> list[FloatArray]:
    return [X[:, i] for i in range(X.shape[1])]


def _no_input(t: FloatArray) -> FloatArray:
    return np.zeros((t.shape[0], 0))


def _make(
    *,
    name: str,
    description: str,
    dt: float,
    horizon: float,
    x0: Sequence[float],
    library: CandidateLibrary,
    noise_std: float,
    physical: dict[str, float],
    dynamics: RHS,
    coefficients: CoefficientFn,
    to_physical: PhysicalFn,
    inputs: InputFn = _no_input,
    feedforward_rate: Sequence[float] | None = None,
    t_change: float | None = None,
    physical_after: dict[str, float] | None = None,
) -> BenchmarkSystem:
    n = int(library.n_states)
    theta = np.zeros(int(library.n_params))
    for (eq, term), value in coefficients(physical).items():
        theta[_term_index(library, eq, term)] = value
    return BenchmarkSystem(
        name=name,
        description=description,
        dt=dt,
        horizon=horizon,
        x0=np.asarray(x0, dtype=np.float64),
        library=library,
        theta_true=theta,
        noise_std=noise_std,
        physical=dict(physical),
        dynamics=dynamics,
        inputs=inputs,
        coefficients=coefficients,
        to_physical=to_physical,
        feedforward_rate=np.zeros(n) if feedforward_rate is None else np.asarray(feedforward_rate),
        t_change=t_change,
        physical_after=None if physical_after is None else dict(physical_after),
    )


def _finite_positive(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise InvalidArgumentError(name, "a finite number > 0", repr(value))
    return v


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise InvalidArgumentError(name, "a finite number", repr(value))
    return v


_XY = ("x1", "x2")
_MSD_TERMS = ("x1", "x2", "x1^2", "x2^2", "x1*x2")


def msd(*, force: float = 0.0) -> BenchmarkSystem:
    """Mass-spring-damper (unit mass): x1' = x2, x2' = −k x1 − c x2 + F, k = 84, c = 0.9.

    The library (x1, x2, x1², x2², x1·x2 per equation) has no constant term, so a constant
    force ``F`` (N, per kg) is modelled as the *known* feed-forward increment ``dt·F`` in
    ``Trajectory.feedforward[:, 1]``; an observer must add it to its prediction. θ does not
    contain F and ``physical`` holds only k and c.
    """
    F = _finite("force", force)

    def f(X: FloatArray, U: FloatArray, P: Mapping[str, float]) -> FloatArray:
        x1, x2 = _cols(X)
        return np.stack([x2, -P["k"] * x1 - P["c"] * x2 + F], axis=1)

    def coef(P: Mapping[str, float]) -> dict[tuple[int, str], float]:
        return {(0, "x2"): 1.0, (1, "x1"): -P["k"], (1, "x2"): -P["c"]}

    def phys(th: Callable[[int, str], float]) -> dict[str, float]:
        return {"k": -th(1, "x1"), "c": -th(1, "x2")}

    return _make(
        name="msd",
        description=(
            "mass-spring-damper (m = 1): x1' = x2, x2' = -84 x1 - 0.9 x2"
            + (f" + {F:g} (known feed-forward force)" if F else "")
            + "; dt 1 ms, 5 s, x0 (10, 0), noise 0.62"
        ),
        dt=1e-3,
        horizon=5.0,
        x0=(10.0, 0.0),
        library=CandidateLibrary(states=_XY, inputs=(), equations=(_MSD_TERMS, _MSD_TERMS)),
        noise_std=0.62,
        physical={"k": 84.0, "c": 0.9},
        dynamics=f,
        coefficients=coef,
        to_physical=phys,
        feedforward_rate=(0.0, F),
    )


def _lorenz() -> BenchmarkSystem:
    def f(X: FloatArray, U: FloatArray, P: Mapping[str, float]) -> FloatArray:
        x, y, z = _cols(X)
        return np.stack(
            [P["sigma"] * (y - x), x * (P["rho"] - z) - y, x * y - P["beta"] * z], axis=1
        )

    def coef(P: Mapping[str, float]) -> dict[tuple[int, str], float]:
        return {
            (0, "x1"): -P["sigma"],
            (0, "x2"): P["sigma"],
            (1, "x1"): P["rho"],
            (1, "x2"): -1.0,
            (1, "x1*x3"): -1.0,
            (2, "x1*x2"): 1.0,
            (2, "x3"): -P["beta"],
        }

    def phys(th: Callable[[int, str], float]) -> dict[str, float]:
        return {"sigma": th(0, "x2"), "rho": th(1, "x1"), "beta": -th(2, "x3")}

    return _make(
        name="lorenz",
        description=(
            "Lorenz: x1' = σ(x2 - x1), x2' = x1(ρ - x3) - x2, x3' = x1 x2 - β x3, "
            "σ 10, ρ 28, β 3; full quadratic library with constant; dt 1 ms, 5 s, "
            "x0 (-8, 7, 27), noise 1e-3"
        ),
        dt=1e-3,
        horizon=5.0,
        x0=(-8.0, 7.0, 27.0),
        library=CandidateLibrary.polynomial(3, 0, degree=2, include_constant=True),
        noise_std=1e-3,
        physical={"sigma": 10.0, "rho": 28.0, "beta": 3.0},
        dynamics=f,
        coefficients=coef,
        to_physical=phys,
    )


def _rossler() -> BenchmarkSystem:
    names = ("x1", "x2", "x3")
    linear = ("x1", "x2", "x3")

    def f(X: FloatArray, U: FloatArray, P: Mapping[str, float]) -> FloatArray:
        x, y, z = _cols(X)
        return np.stack([-y - z, x + P["a"] * y, P["b"] + z * (x - P["c"])], axis=1)

    def coef(P: Mapping[str, float]) -> dict[tuple[int, str], float]:
        return {
            (0, "x2"): -1.0,
            (0, "x3"): -1.0,
            (1, "x1"): 1.0,
            (1, "x2"): P["a"],
            (2, "1"): P["b"],
            (2, "x3"): -P["c"],
            (2, "x1*x3"): 1.0,
        }

    def phys(th: Callable[[int, str], float]) -> dict[str, float]:
        return {"a": th(1, "x2"), "b": th(2, "1"), "c": -th(2, "x3")}

    return _make(
        name="rossler",
        description=(
            "Rössler: x1' = -x2 - x3, x2' = x1 + a x2, x3' = b + x3(x1 - c), a = b = 0.1, "
            "c 14; eqs 1-2 linear, eq 3 full quadratic with constant; dt 1 ms, 20 s, "
            "x0 (-8, 5, 10), noise 0"
        ),
        dt=1e-3,
        horizon=20.0,
        x0=(-8.0, 5.0, 10.0),
        library=CandidateLibrary(
            states=names,
            inputs=(),
            equations=(linear, linear, tuple(polynomial_terms(names, 2, include_constant=True))),
        ),
        noise_std=0.0,
        physical={"a": 0.1, "b": 0.1, "c": 14.0},
        dynamics=f,
        coefficients=coef,
        to_physical=phys,
    )


def _lotka_volterra() -> BenchmarkSystem:
    terms = ("x1", "x2", "x1^2", "x2^2", "x1*x2", "x1^3", "x2^3")

    def f(X: FloatArray, U: FloatArray, P: Mapping[str, float]) -> FloatArray:
        x, y = _cols(X)
        return np.stack(
            [P["alpha"] * x - P["beta"] * x * y, P["delta"] * x * y - P["gamma"] * y], axis=1
        )

    def coef(P: Mapping[str, float]) -> dict[tuple[int, str], float]:
        return {
            (0, "x1"): P["alpha"],
            (0, "x1*x2"): -P["beta"],
            (1, "x1*x2"): P["delta"],
            (1, "x2"): -P["gamma"],
        }

    def phys(th: Callable[[int, str], float]) -> dict[str, float]:
        return {
            "alpha": th(0, "x1"),
            "beta": -th(0, "x1*x2"),
            "delta": th(1, "x1*x2"),
            "gamma": -th(1, "x2"),
        }

    return _make(
        name="lotka_volterra",
        description=(
            "Lotka-Volterra: x1' = α x1 - β x1 x2, x2' = δ x1 x2 - γ x2, α 1, β 0.2, δ 0.1, "
            "γ 0.2; library up to cubes; dt 10 ms, 20 s, x0 (8, 8), noise 0"
        ),
        dt=1e-2,
        horizon=20.0,
        x0=(8.0, 8.0),
        library=CandidateLibrary(states=_XY, inputs=(), equations=(terms, terms)),
        noise_std=0.0,
        physical={"alpha": 1.0, "beta": 0.2, "delta": 0.1, "gamma": 0.2},
        dynamics=f,
        coefficients=coef,
        to_physical=phys,
    )


def _van_der_pol() -> BenchmarkSystem:
    terms = tuple(polynomial_terms(_XY, 3, include_constant=False))

    def f(X: FloatArray, U: FloatArray, P: Mapping[str, float]) -> FloatArray:
        x, y = _cols(X)
        return np.stack([y, P["mu"] * (1.0 - x * x) * y - x], axis=1)

    def coef(P: Mapping[str, float]) -> dict[tuple[int, str], float]:
        return {
            (0, "x2"): 1.0,
            (1, "x1"): -1.0,
            (1, "x2"): P["mu"],
            (1, "x1^2*x2"): -P["mu"],
        }

    def phys(th: Callable[[int, str], float]) -> dict[str, float]:
        return {"mu": th(1, "x2")}

    return _make(
        name="van_der_pol",
        description=(
            "Van der Pol: x1' = x2, x2' = μ(1 - x1²) x2 - x1, μ 1.2; monomials of degree 1-3, "
            "no constant; dt 1 ms, 5 s, x0 (1, 1), noise 0"
        ),
        dt=1e-3,
        horizon=5.0,
        x0=(1.0, 1.0),
        library=CandidateLibrary(states=_XY, inputs=(), equations=(terms, terms)),
        noise_std=0.0,
        physical={"mu": 1.2},
        dynamics=f,
        coefficients=coef,
        to_physical=phys,
    )


def _dc_motor() -> BenchmarkSystem:
    terms = ("x1", "x2", "x1^2", "x2^2", "x1*x2", "u", "u^2")

    def f(X: FloatArray, U: FloatArray, P: Mapping[str, float]) -> FloatArray:
        w, i = _cols(X)
        v = U[:, 0]
        return np.stack(
            [-P["b/J"] * w + P["K/J"] * i, -P["K/L"] * w - P["R/L"] * i + P["1/L"] * v], axis=1
        )

    def coef(P: Mapping[str, float]) -> dict[tuple[int, str], float]:
        return {
            (0, "x1"): -P["b/J"],
            (0, "x2"): P["K/J"],
            (1, "x1"): -P["K/L"],
            (1, "x2"): -P["R/L"],
            (1, "u"): P["1/L"],
        }

    def phys(th: Callable[[int, str], float]) -> dict[str, float]:
        return {
            "b/J": -th(0, "x1"),
            "K/J": th(0, "x2"),
            "K/L": -th(1, "x1"),
            "R/L": -th(1, "x2"),
            "1/L": th(1, "u"),
        }

    def inputs(t: FloatArray) -> FloatArray:
        return (4.0 * np.sin(40.0 * t))[:, None]

    return _make(
        name="dc_motor",
        description=(
            "DC motor (x1 speed, x2 current): x1' = -(b/J) x1 + (K/J) x2, "
            "x2' = -(K/L) x1 - (R/L) x2 + (1/L) u, b/J 10, K/J 20, K/L 0.4, R/L 2, 1/L 2, "
            "u = 4 sin(40 t); dt 0.1 ms, 1 s, x0 (1, 1), noise 1e-4"
        ),
        dt=1e-4,
        horizon=1.0,
        x0=(1.0, 1.0),
        library=CandidateLibrary(states=_XY, inputs=("u",), equations=(terms, terms)),
        noise_std=1e-4,
        physical={"b/J": 10.0, "K/J": 20.0, "K/L": 0.4, "R/L": 2.0, "1/L": 2.0},
        dynamics=f,
        coefficients=coef,
        to_physical=phys,
        inputs=inputs,
    )


def _maglev() -> BenchmarkSystem:
    mass = 0.1  # kg, known: only c/m is identifiable

    def f(X: FloatArray, U: FloatArray, P: Mapping[str, float]) -> FloatArray:
        gap, vel, cur = _cols(X)
        v = U[:, 0]
        return np.stack(
            [
                vel,
                P["g"] - (P["c"] / P["m"]) * (cur / gap) ** 2,
                -(P["R"] / P["L"]) * cur + v / P["L"],
            ],
            axis=1,
        )

    def coef(P: Mapping[str, float]) -> dict[tuple[int, str], float]:
        return {
            (0, "x2"): 1.0,
            (1, "1"): P["g"],
            (1, "(x3/x1)^2"): -P["c"] / P["m"],
            (2, "x3"): -P["R"] / P["L"],
            (2, "u"): 1.0 / P["L"],
        }

    def phys(th: Callable[[int, str], float]) -> dict[str, float]:
        L = 1.0 / th(2, "u")
        return {
            "g": th(1, "1"),
            "c": -th(1, "(x3/x1)^2") * mass,
            "m": mass,
            "R": -th(2, "x3") * L,
            "L": L,
        }

    def inputs(t: FloatArray) -> FloatArray:
        return (10.0 * np.sin(40.0 * t))[:, None]

    return _make(
        name="maglev",
        description=(
            "magnetic levitation (x1 gap, x2 velocity, x3 current): x1' = x2, "
            "x2' = g - (c/m)(x3/x1)², x3' = -(R/L) x3 + u/L, g 9.8, c 1.5, m 0.1 (known), R 6, "
            "L 3, u = 10 sin(40 t); dt 0.1 ms, 1 s, x0 (5, 1, 1), noise 1e-4"
        ),
        dt=1e-4,
        horizon=1.0,
        x0=(5.0, 1.0, 1.0),
        library=CandidateLibrary(
            states=("x1", "x2", "x3"),
            inputs=("u",),
            equations=(("x2",), ("1", "(x3/x1)^2"), ("x3", "u")),
        ),
        noise_std=1e-4,
        physical={"g": 9.8, "c": 1.5, "m": mass, "R": 6.0, "L": 3.0},
        dynamics=f,
        coefficients=coef,
        to_physical=phys,
        inputs=inputs,
    )


def drifting_msd(
    *,
    k_before: float = 84.0,
    k_after: float = 40.0,
    t_change: float = 2.5,
    m: float = 1.0,
    c: float = 0.5,
    horizon: float = 5.0,
) -> BenchmarkSystem:
    """Forced mass-spring-damper whose stiffness jumps from ``k_before`` to ``k_after``.

    x1' = x2, x2' = −(k/m) x1 − (c/m) x2 + u/m, u = 3 sin(2π·1.5 t) + 2 sin(2π·3.7 t) N;
    library x1, x2, x1², x2², x1·x2, u per equation; dt 1 ms, x0 (1, 0), noise 0.05.
    The true θ switches at the first step k with ``t[k] = k·dt >= t_change``; with
    ``k_after == k_before`` the system is stationary (θ constant).
    """
    kb = _finite_positive("k_before", k_before)
    ka = _finite_positive("k_after", k_after)
    mass = _finite_positive("m", m)
    damp = _finite("c", c)
    hor = _finite_positive("horizon", horizon)
    tc = _finite("t_change", t_change)
    terms = (*_MSD_TERMS, "u")

    def f(X: FloatArray, U: FloatArray, P: Mapping[str, float]) -> FloatArray:
        x1, x2 = _cols(X)
        return np.stack(
            [x2, -(P["k"] / P["m"]) * x1 - (P["c"] / P["m"]) * x2 + U[:, 0] / P["m"]], axis=1
        )

    def coef(P: Mapping[str, float]) -> dict[tuple[int, str], float]:
        return {
            (0, "x2"): 1.0,
            (1, "x1"): -P["k"] / P["m"],
            (1, "x2"): -P["c"] / P["m"],
            (1, "u"): 1.0 / P["m"],
        }

    def phys(th: Callable[[int, str], float]) -> dict[str, float]:
        mm = 1.0 / th(1, "u")
        return {"k": -th(1, "x1") * mm, "c": -th(1, "x2") * mm, "m": mm}

    def inputs(t: FloatArray) -> FloatArray:
        return (3.0 * np.sin(2 * np.pi * 1.5 * t) + 2.0 * np.sin(2 * np.pi * 3.7 * t))[:, None]

    return _make(
        name="drifting_msd",
        description=(
            f"drifting mass-spring-damper: x1' = x2, x2' = -(k/m) x1 - (c/m) x2 + u/m, "
            f"m {mass:g}, c {damp:g}, k {kb:g} -> {ka:g} N/m at t = {tc:g} s, "
            "u = 3 sin(2π 1.5 t) + 2 sin(2π 3.7 t); dt 1 ms, "
            f"{hor:g} s, x0 (1, 0), noise 0.05"
        ),
        dt=1e-3,
        horizon=hor,
        x0=(1.0, 0.0),
        library=CandidateLibrary(states=_XY, inputs=("u",), equations=(terms, terms)),
        noise_std=0.05,
        physical={"k": kb, "c": damp, "m": mass},
        dynamics=f,
        coefficients=coef,
        to_physical=phys,
        inputs=inputs,
        t_change=tc,
        physical_after={"k": ka, "c": damp, "m": mass},
    )


#: The eight benchmark systems with the author's settings, by name.
SYSTEMS: dict[str, BenchmarkSystem] = {
    s.name: s
    for s in (
        msd(),
        _lorenz(),
        _rossler(),
        _lotka_volterra(),
        _van_der_pol(),
        _dc_motor(),
        _maglev(),
        drifting_msd(),
    )
}


def get_system(name: str) -> BenchmarkSystem:
    """The benchmark system called ``name`` (a key of :data:`SYSTEMS`)."""
    try:
        return SYSTEMS[name]
    except (KeyError, TypeError):
        raise InvalidArgumentError(
            "name", "one of " + ", ".join(repr(k) for k in SYSTEMS), repr(name)
        ) from None
