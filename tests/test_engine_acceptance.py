"""Acceptance of the identification core against the paper, pywynda and the long-run failures.

Settings are the author's (benchmarks.md §2): λx 0.995, λθ 0.999, Rx = Rθ = I, Px0 = 0.1 I,
Pθ0 = 0.1 I in dt-free units — i.e. 0.1/dt² I here, since our Ψ carries dt (θ in physical
units) — Γ0 = 0, θ0 = 0, x̂0 = x(0).
"""

from __future__ import annotations

import numpy as np
import pytest
import pywynda  # the public anchor, a declared test dependency (the oracle for parity)

from client.systems import Trajectory, drifting_msd, get_system
from service.engine import WyNDAObserver


def author_observer(traj: Trajectory, **overrides: object) -> WyNDAObserver:
    lib = traj.library
    n, p, dt = lib.n_states, lib.n_params, traj.dt
    kwargs: dict[str, object] = {
        "lambda_x": 0.995,
        "lambda_theta": 0.999,
        "P_x0": 0.1 * np.eye(n),
        "P_theta0": 0.1 / dt**2 * np.eye(p),
        "R_x": np.eye(n),
        "R_theta": np.eye(n),
        "x0_hat": traj.x[0],
        "theta0_hat": np.zeros(p),
    }
    extras = {k: overrides.pop(k) for k in ("variant", "safeguards") if k in overrides}
    kwargs.update(overrides)
    return WyNDAObserver(n, p, **kwargs, **extras)  # type: ignore[arg-type]


def psi_of(traj: Trajectory) -> np.ndarray:
    u = traj.u if traj.u.shape[1] else None
    return traj.library.psi_batch(traj.y, u, dt=traj.dt)


def identified(name: str, **overrides: object) -> dict[str, float]:
    system = get_system(name)
    seed, noise = overrides.pop("seed", 0), overrides.pop("noise", None)
    traj = system.simulate(seed=seed, noise_std=noise)  # type: ignore[arg-type]
    history = author_observer(traj, **overrides).run(traj.y, psi_of(traj))
    return system.physical_from_theta(history.theta_hat[-1])


def assert_within(estimate: dict[str, float], truth: dict[str, float], rel: float) -> None:
    for key, value in truth.items():
        assert estimate[key] == pytest.approx(value, rel=rel), (key, estimate[key], value)


# --- parity with the published recursion -------------------------------------------------------


def test_plain_paper_form_matches_pywynda_on_lorenz() -> None:
    traj = get_system("lorenz").simulate(n_steps=2000, seed=0)
    Psi = psi_of(traj)
    ours = author_observer(traj, safeguards=False)
    lib = traj.library
    n, p, dt = lib.n_states, lib.n_params, traj.dt
    theirs = pywynda.WyNDAObserver(
        n, p, 0.995, 0.999, 0.1 * np.eye(n), 0.1 / dt**2 * np.eye(p), np.eye(n), np.eye(n),
        traj.x[0].copy(), np.zeros(p),
    )
    worst = 0.0
    for k in range(traj.n_steps):
        a = ours.step(traj.y[k], Psi[k]).theta_hat
        b = theirs.step(traj.y[k].copy(), Psi[k].copy()).theta_hat
        worst = max(worst, float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300)))
    assert worst <= 1e-9


def test_matlab_form_reproduces_the_published_lorenz_figures() -> None:
    estimate = identified("lorenz", variant="matlab", safeguards=False)
    published = {"sigma": 10.06, "rho": 28.01, "beta": 3.02}
    for key, value in published.items():
        assert abs(estimate[key] - value) <= 0.03, (key, estimate[key])


# --- accuracy with safeguards on (they must not cost accuracy on a healthy run) -----------------


def test_lorenz_within_a_tenth_of_a_percent() -> None:
    assert_within(identified("lorenz"), get_system("lorenz").physical, rel=1e-3)


@pytest.mark.parametrize("name", ["lotka_volterra", "van_der_pol", "maglev"])
def test_lotka_volterra_van_der_pol_and_maglev_within_half_a_percent(name: str) -> None:
    assert_within(identified(name), get_system(name).physical, rel=5e-3)


def test_noisy_lorenz_mean_over_five_seeds_within_one_percent() -> None:
    runs = [identified("lorenz", noise=0.1, seed=seed) for seed in range(5)]
    truth = get_system("lorenz").physical
    for key, value in truth.items():
        values = np.array([run[key] for run in runs])
        # Single runs scatter by a few percent at this noise; the mean must not.
        assert values.mean() == pytest.approx(value, rel=1e-2), (key, values)
        assert values.std() < 0.05 * value, (key, values)


# --- months of running ------------------------------------------------------------------------


def forced_msd(n_steps: int, seed: int) -> Trajectory:
    system = drifting_msd(k_after=84.0, horizon=n_steps * 1e-3)
    return system.simulate(n_steps=n_steps, seed=seed, noise_std=0.05)


def test_long_run_at_fast_forgetting_stays_accurate_and_healthy() -> None:
    """200k steps at λθ = 0.99 (~2,000 time constants); pywynda diverges at ≈ 2.9k."""
    n_steps, chunk = 200_000, 2_000
    traj = forced_msd(n_steps, seed=1)
    Psi = psi_of(traj)
    observer = author_observer(traj, lambda_theta=0.99)
    theta = np.empty((n_steps, traj.library.n_params))
    for start in range(0, n_steps, chunk):
        stop = start + chunk
        theta[start:stop] = observer.run(traj.y[start:stop], Psi[start:stop]).theta_hat
        health = observer.health()
        assert health.ok, (start, health.problems)
        assert health.P_theta_asymmetry == 0.0
    error = np.linalg.norm(theta - traj.theta, axis=1) / np.linalg.norm(traj.theta[0])
    early, late = error[5_000:15_000].mean(), error[-10_000:].mean()
    assert np.isfinite(late)
    assert late <= 2.0 * early, (early, late)


def test_no_excitation_for_a_million_steps_then_recovery() -> None:
    """Ψ = 0 and y = the observer's own prediction: no information at all."""
    traj = forced_msd(24_000, seed=2)
    Psi = psi_of(traj)
    n, p = traj.library.n_states, traj.library.n_params
    observer = author_observer(traj, lambda_theta=0.99)
    observer.run(traj.y[:20_000], Psi[:20_000])
    twin = observer.copy()
    theta_before = observer.theta_hat
    chunk = 20_000
    Y = np.tile(observer.x_pred, (chunk, 1))
    zeros = np.zeros((chunk, n, p))
    for _ in range(1_000_000 // chunk):
        observer.run(Y, zeros)
        health = observer.health()
        assert health.ok, health.problems
        assert health.P_theta_trace <= observer.P_theta_trace_cap
    assert np.array_equal(observer.theta_hat, theta_before)
    resumed = observer.run(traj.y[20_000:22_000], Psi[20_000:22_000]).theta_hat
    reference = twin.run(traj.y[20_000:22_000], Psi[20_000:22_000]).theta_hat
    truth = traj.theta[20_000:22_000]
    err_resumed = np.linalg.norm(resumed - truth, axis=1)[-500:].mean()
    err_twin = np.linalg.norm(reference - truth, axis=1)[-500:].mean()
    assert err_resumed <= 2.0 * err_twin, (err_resumed, err_twin)


def test_plain_recursion_winds_up_where_safeguards_do_not() -> None:
    """The failure the safeguards exist for, shown on our own plain mode (as published)."""
    traj = forced_msd(6_000, seed=3)
    Psi = psi_of(traj)
    n, p = traj.library.n_states, traj.library.n_params
    zeros = np.zeros((5_000, n, p))
    traces = {}
    for safeguards in (True, False):
        observer = author_observer(traj, lambda_theta=0.99, safeguards=safeguards)
        observer.run(traj.y[:1_000], Psi[:1_000])
        observer.run(np.tile(observer.x_pred, (5_000, 1)), zeros)
        traces[safeguards] = float(np.trace(observer.P_theta))
    # 5,000 unexcited steps at λθ = 0.99 inflate the plain Pθ by ~0.99⁻⁵⁰⁰⁰ ≈ 1e21.
    assert traces[False] > 1e15 * traces[True]
