"""Tests of client.systems: the eight seeded benchmark simulators.

The central check is the cross-check of two independent writings of each system: the physics
formula f used for the truth and the candidate library with θ_true, which must agree,
``Ψ(x, u) θ_true == dt·f(x, u)``, along the whole trajectory.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from client import SYSTEMS, BenchmarkSystem, Trajectory, drifting_msd, get_system
from client.systems import msd
from schemas.errors import InvalidArgumentError

# The benchmark settings (benchmarks.md section 2), written out independently of the module.
EXPECTED = {
    # name: (dt, horizon, x0, noise_std, n_inputs, physical)
    "msd": (1e-3, 5.0, (10.0, 0.0), 0.62, 0, {"k": 84.0, "c": 0.9}),
    "lorenz": (1e-3, 5.0, (-8.0, 7.0, 27.0), 1e-3, 0, {"sigma": 10.0, "rho": 28.0, "beta": 3.0}),
    "rossler": (1e-3, 20.0, (-8.0, 5.0, 10.0), 0.0, 0, {"a": 0.1, "b": 0.1, "c": 14.0}),
    "lotka_volterra": (
        1e-2,
        20.0,
        (8.0, 8.0),
        0.0,
        0,
        {"alpha": 1.0, "beta": 0.2, "delta": 0.1, "gamma": 0.2},
    ),
    "van_der_pol": (1e-3, 5.0, (1.0, 1.0), 0.0, 0, {"mu": 1.2}),
    "dc_motor": (
        1e-4,
        1.0,
        (1.0, 1.0),
        1e-4,
        1,
        {"b/J": 10.0, "K/J": 20.0, "K/L": 0.4, "R/L": 2.0, "1/L": 2.0},
    ),
    "maglev": (
        1e-4,
        1.0,
        (5.0, 1.0, 1.0),
        1e-4,
        1,
        {"g": 9.8, "c": 1.5, "m": 0.1, "R": 6.0, "L": 3.0},
    ),
    "drifting_msd": (1e-3, 5.0, (1.0, 0.0), 0.05, 1, {"k": 84.0, "c": 0.5, "m": 1.0}),
}

# dx/dt at x0 and t = 0 (every input signal is 0 there), computed by hand from the equations.
F_AT_X0 = {
    "msd": (0.0, -840.0),
    "lorenz": (150.0, -15.0, -137.0),
    "rossler": (-15.0, -7.5, 0.1 + 10.0 * (-8.0 - 14.0)),
    "lotka_volterra": (8.0 - 0.2 * 64.0, 0.1 * 64.0 - 0.2 * 8.0),
    "van_der_pol": (1.0, -1.0),
    "dc_motor": (-10.0 + 20.0, -0.4 - 2.0),
    "maglev": (1.0, 9.8 - 15.0 / 25.0, -2.0),
    "drifting_msd": (0.0, -84.0),
}

NAMES = list(EXPECTED)
SHORT = 300  # samples, where the full horizon is not needed


@pytest.fixture(scope="module")
def full_runs() -> dict[str, Trajectory]:
    """Every system over its whole horizon with the default noise."""
    return {name: get_system(name).simulate(seed=0) for name in NAMES}


def _psi_theta(traj: Trajectory) -> np.ndarray:
    """Ψ(x(k), u(k)) θ(k) for every k, through the library."""
    lib = traj.library
    U = traj.u if lib.n_inputs > 0 else None
    Psi = np.asarray(lib.psi_batch(traj.x, U, dt=traj.dt))
    assert Psi.shape == (traj.n_steps, lib.n_states, lib.n_params)
    out: np.ndarray = np.einsum("knp,kp->kn", Psi, traj.theta)
    return out


# ----------------------------------------------------------------------- registry
def test_registry_holds_exactly_the_eight_systems() -> None:
    assert set(SYSTEMS) == set(EXPECTED)
    for name, system in SYSTEMS.items():
        assert isinstance(system, BenchmarkSystem)
        assert system.name == name
        assert get_system(name) is system


@pytest.mark.parametrize("bad", ["nope", "Lorenz", "", 3])
def test_unknown_name_raises_invalid_argument(bad: object) -> None:
    with pytest.raises(InvalidArgumentError) as info:
        get_system(bad)  # type: ignore[arg-type]
    assert info.value.argument == "name"
    assert info.value.received == repr(bad)
    assert "'lorenz'" in info.value.expected
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("name", NAMES)
def test_settings_match_the_benchmark_table(name: str) -> None:
    dt, horizon, x0, noise, m, physical = EXPECTED[name]
    s = get_system(name)
    assert s.dt == dt
    assert s.horizon == horizon
    np.testing.assert_array_equal(s.x0, x0)
    assert s.noise_std == noise
    assert s.physical == physical
    n = len(x0)
    assert s.library.n_states == n
    assert s.library.n_inputs == m
    assert tuple(s.library.states) == tuple(f"x{i + 1}" for i in range(n))
    assert tuple(s.library.inputs) == (("u",) if m else ())
    assert s.theta_true.shape == (s.library.n_params,)
    assert s.default_steps == round(horizon / dt)
    assert s.description


def test_library_sizes() -> None:
    p = {name: get_system(name).library.n_params for name in NAMES}
    assert p == {
        "msd": 10,
        "lorenz": 30,
        "rossler": 3 + 3 + 10,
        "lotka_volterra": 14,
        "van_der_pol": 18,
        "dc_motor": 14,
        "maglev": 5,
        "drifting_msd": 12,
    }


# ------------------------------------------------------------------------- shapes
@pytest.mark.parametrize("name", NAMES)
def test_shapes_and_time_grid(name: str) -> None:
    s = get_system(name)
    traj = s.simulate(n_steps=SHORT, seed=3)
    n, m, p = s.n_states, s.n_inputs, s.n_params
    assert traj.system == name
    assert traj.dt == s.dt
    assert traj.n_steps == SHORT
    assert traj.t.shape == (SHORT,)
    assert traj.x.shape == traj.y.shape == traj.feedforward.shape == (SHORT, n)
    assert traj.u.shape == (SHORT, m)
    assert traj.theta.shape == (SHORT, p)
    np.testing.assert_array_equal(traj.t, np.arange(SHORT) * s.dt)
    np.testing.assert_array_equal(traj.x[0], s.x0)
    np.testing.assert_array_equal(traj.feedforward, 0.0)
    assert traj.library is s.library
    assert traj.seed == 3
    assert traj.noise_std == s.noise_std


def test_default_length_is_horizon_over_dt(full_runs: dict[str, Trajectory]) -> None:
    for name, traj in full_runs.items():
        s = get_system(name)
        assert traj.n_steps == round(s.horizon / s.dt)


def test_trajectory_is_frozen_and_read_only() -> None:
    traj = get_system("lorenz").simulate(n_steps=10)
    with pytest.raises(dataclasses.FrozenInstanceError):
        traj.dt = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        traj.x[0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        get_system("lorenz").theta_true[0] = 1.0


# ------------------------------------------------------------------------- noise
@pytest.mark.parametrize("name", NAMES)
def test_seed_determinism(name: str) -> None:
    s = get_system(name)
    a = s.simulate(n_steps=50, seed=7, noise_std=0.1)
    b = s.simulate(n_steps=50, seed=7, noise_std=0.1)
    c = s.simulate(n_steps=50, seed=8, noise_std=0.1)
    np.testing.assert_array_equal(a.y, b.y)
    np.testing.assert_array_equal(a.x, c.x)  # the truth does not depend on the seed
    assert not np.array_equal(a.y, c.y)


def test_seed_none_draws_fresh_noise() -> None:
    s = get_system("msd")
    a, b = s.simulate(n_steps=20, seed=None), s.simulate(n_steps=20, seed=None)
    assert a.seed is None
    assert not np.array_equal(a.y, b.y)


@pytest.mark.parametrize("name", NAMES)
def test_zero_noise_gives_exact_states(name: str) -> None:
    traj = get_system(name).simulate(n_steps=SHORT, noise_std=0.0)
    np.testing.assert_array_equal(traj.y, traj.x)
    assert traj.noise_std == 0.0


def test_noise_has_the_requested_std_and_default() -> None:
    traj = get_system("msd").simulate(seed=11)  # noise 0.62, 5000 x 2 samples
    v = traj.y - traj.x
    assert abs(v.std() / 0.62 - 1.0) < 0.03
    assert abs(v.mean()) < 0.03
    custom = get_system("lorenz").simulate(n_steps=4000, seed=1, noise_std=0.5)
    assert abs((custom.y - custom.x).std() / 0.5 - 1.0) < 0.03


@pytest.mark.parametrize("bad", [-0.1, math.nan, math.inf])
def test_bad_noise_std_rejected(bad: float) -> None:
    with pytest.raises(InvalidArgumentError) as info:
        get_system("msd").simulate(n_steps=5, noise_std=bad)
    assert info.value.argument == "noise_std"


# ---------------------------------------------------------------- physics vs library
@pytest.mark.parametrize("name", NAMES)
def test_first_step_matches_hand_computed_derivative(name: str) -> None:
    s = get_system(name)
    traj = s.simulate(n_steps=2, noise_std=0.0)
    np.testing.assert_allclose(traj.u[0], 0.0, atol=0.0)
    expected = np.asarray(EXPECTED[name][2]) + s.dt * np.asarray(F_AT_X0[name])
    np.testing.assert_allclose(traj.x[1], expected, rtol=1e-15, atol=1e-15)


@pytest.mark.parametrize("name", NAMES)
def test_library_times_theta_equals_physics(name: str, full_runs: dict[str, Trajectory]) -> None:
    """Ψ(x, u) θ_true == dt·f(x, u) along the whole trajectory (library vs physics)."""
    s = get_system(name)
    traj = full_runs[name]
    k_switch = s.switch_step(traj.t)
    dt_f = np.empty_like(traj.x)
    dt_f[:k_switch] = s.dt * s.rhs(traj.x[:k_switch], traj.u[:k_switch])
    if k_switch < traj.n_steps:
        assert s.physical_after is not None
        dt_f[k_switch:] = s.dt * s.rhs(traj.x[k_switch:], traj.u[k_switch:], s.physical_after)
    lib_increment = _psi_theta(traj) + traj.feedforward
    scale = np.abs(dt_f).max()
    assert scale > 0.0
    np.testing.assert_allclose(lib_increment, dt_f, rtol=1e-12, atol=1e-12 * scale)
    # ... and with the stationary θ_true directly, before any change
    Psi = np.asarray(
        s.library.psi_batch(traj.x[:k_switch], traj.u[:k_switch] if s.n_inputs else None, dt=s.dt)
    )
    np.testing.assert_allclose(Psi @ s.theta_true, dt_f[:k_switch], rtol=1e-12, atol=1e-12 * scale)


@pytest.mark.parametrize("name", NAMES)
def test_truth_is_forward_euler_of_the_model(name: str, full_runs: dict[str, Trajectory]) -> None:
    """x(k+1) − x(k) == Ψ(x(k), u(k)) θ(k) + feedforward(k): θ is exact for the model."""
    traj = full_runs[name]
    inc = _psi_theta(traj)[:-1] + traj.feedforward[:-1]
    scale = np.abs(traj.x).max()
    np.testing.assert_allclose(np.diff(traj.x, axis=0), inc, rtol=0, atol=1e-12 * scale)


@pytest.mark.parametrize("name", NAMES)
def test_no_nan_or_inf_over_the_horizon(name: str, full_runs: dict[str, Trajectory]) -> None:
    traj = full_runs[name]
    for arr in (traj.x, traj.y, traj.u, traj.theta):
        assert np.isfinite(arr).all()
    assert np.abs(traj.x).max() < 1e3  # bounded, no blow-up


def test_trajectories_are_not_trivial(full_runs: dict[str, Trajectory]) -> None:
    for name, traj in full_runs.items():
        # the state moves: at least a tenth of its initial scale (or of 1)
        spread = traj.x.max(axis=0) - traj.x.min(axis=0)
        assert (spread > 0.1).all(), name


# ----------------------------------------------------------------- θ -> physics
@pytest.mark.parametrize("name", NAMES)
def test_physical_from_theta_true(name: str) -> None:
    s = get_system(name)
    got = s.physical_from_theta(s.theta_true)
    assert set(got) == set(s.physical)
    for key, value in s.physical.items():
        assert got[key] == pytest.approx(value, rel=1e-12, abs=1e-15), key


@pytest.mark.parametrize("name", NAMES)
def test_physical_round_trip_of_perturbed_parameters(name: str) -> None:
    s = get_system(name)
    perturbed = {
        key: value if (name == "maglev" and key == "m") else value * (1.1 + 0.07 * i)
        for i, (key, value) in enumerate(s.physical.items())
    }
    theta = s.theta_from_physical(perturbed)
    assert not np.allclose(theta, s.theta_true)
    got = s.physical_from_theta(theta)
    for key, value in perturbed.items():
        assert got[key] == pytest.approx(value, rel=1e-12), key


def test_physical_from_theta_known_entries() -> None:
    lorenz = get_system("lorenz")
    th = np.zeros(lorenz.n_params)
    lib = lorenz.library
    eq = [list(lib.equations[i]) for i in range(3)]
    th[lib.slices[0].start + eq[0].index("x2")] = 11.0
    th[lib.slices[1].start + eq[1].index("x1")] = 29.0
    th[lib.slices[2].start + eq[2].index("x3")] = -2.5
    assert lorenz.physical_from_theta(th) == {"sigma": 11.0, "rho": 29.0, "beta": 2.5}


@pytest.mark.parametrize("name", NAMES)
def test_physical_from_zero_theta_does_not_raise(name: str) -> None:
    s = get_system(name)
    got = s.physical_from_theta(np.zeros(s.n_params))
    assert set(got) == set(s.physical)
    assert all(isinstance(v, float) for v in got.values())


def test_physical_from_theta_rejects_wrong_shape() -> None:
    with pytest.raises(InvalidArgumentError) as info:
        get_system("lorenz").physical_from_theta(np.zeros(29))
    assert info.value.argument == "theta"


# ------------------------------------------------------------------ drifting MSD
def test_drifting_theta_switches_at_t_change() -> None:
    s = get_system("drifting_msd")
    traj = s.simulate(n_steps=3000, noise_std=0.0)
    k = int(np.argmax(traj.t >= 2.5))
    assert traj.t[k] >= 2.5 > traj.t[k - 1]
    assert s.switch_step(traj.t) == k
    np.testing.assert_array_equal(traj.theta[:k], np.broadcast_to(s.theta_true, (k, 12)))
    assert s.theta_after is not None
    np.testing.assert_array_equal(traj.theta[k:], np.broadcast_to(s.theta_after, (3000 - k, 12)))
    assert s.physical_from_theta(traj.theta[k - 1])["k"] == pytest.approx(84.0, rel=1e-12)
    assert s.physical_from_theta(traj.theta[k])["k"] == pytest.approx(40.0, rel=1e-12)
    assert s.physical_after == {"k": 40.0, "c": 0.5, "m": 1.0}


def test_drifting_switch_step_off_grid() -> None:
    s = drifting_msd(t_change=0.0105)
    traj = s.simulate(n_steps=100, noise_std=0.0)
    changed = np.flatnonzero((traj.theta != traj.theta[0]).any(axis=1))
    assert changed[0] == 11  # t[10] = 0.010 < 0.0105 <= t[11] = 0.011
    assert (changed == np.arange(11, 100)).all()


def test_drifting_with_equal_stiffness_is_stationary() -> None:
    s = drifting_msd(k_after=84.0)
    traj = s.simulate(noise_std=0.0)
    np.testing.assert_array_equal(traj.theta, np.broadcast_to(s.theta_true, traj.theta.shape))
    reference = get_system("drifting_msd").simulate(noise_std=0.0)
    k = s.switch_step(traj.t)
    np.testing.assert_array_equal(traj.x[: k + 1], reference.x[: k + 1])
    assert not np.allclose(traj.x[k + 200 :], reference.x[k + 200 :])


def test_drifting_factory_parameters() -> None:
    s = drifting_msd(k_before=50.0, k_after=60.0, t_change=1.0, m=2.0, c=0.3, horizon=2.0)
    assert s.physical == {"k": 50.0, "c": 0.3, "m": 2.0}
    assert s.default_steps == 2000
    assert s.physical_from_theta(s.theta_true) == pytest.approx(s.physical, rel=1e-12)
    assert s.theta_after is not None
    assert s.physical_from_theta(s.theta_after) == pytest.approx(
        {"k": 60.0, "c": 0.3, "m": 2.0}, rel=1e-12
    )
    with pytest.raises(InvalidArgumentError):
        drifting_msd(m=0.0)
    with pytest.raises(InvalidArgumentError):
        drifting_msd(k_after=math.nan)


def test_drifting_input_is_the_two_sine_force() -> None:
    traj = get_system("drifting_msd").simulate(n_steps=500)
    t = traj.t
    expected = 3 * np.sin(2 * np.pi * 1.5 * t) + 2 * np.sin(2 * np.pi * 3.7 * t)
    np.testing.assert_allclose(traj.u[:, 0], expected, rtol=0, atol=1e-14)


def test_sinusoidal_inputs_of_motor_and_maglev() -> None:
    dc = get_system("dc_motor").simulate(n_steps=500)
    np.testing.assert_allclose(dc.u[:, 0], 4 * np.sin(40 * dc.t), rtol=0, atol=1e-14)
    mg = get_system("maglev").simulate(n_steps=500)
    np.testing.assert_allclose(mg.u[:, 0], 10 * np.sin(40 * mg.t), rtol=0, atol=1e-14)
    assert get_system("lorenz").simulate(n_steps=5).u.shape == (5, 0)


# ------------------------------------------------------------------ MSD force
def test_msd_force_is_a_known_feedforward() -> None:
    s = msd(force=3.0)
    assert s.physical == {"k": 84.0, "c": 0.9}
    traj = s.simulate(n_steps=SHORT, noise_std=0.0)
    np.testing.assert_array_equal(traj.feedforward[:, 0], 0.0)
    np.testing.assert_allclose(traj.feedforward[:, 1], 3.0 * s.dt, rtol=1e-15)
    inc = _psi_theta(traj)[:-1] + traj.feedforward[:-1]
    np.testing.assert_allclose(np.diff(traj.x, axis=0), inc, rtol=0, atol=1e-11)
    # the physics right-hand side contains the force: Ψθ alone misses exactly dt·F
    np.testing.assert_allclose(
        s.dt * s.rhs(traj.x, traj.u) - _psi_theta(traj), traj.feedforward, rtol=0, atol=1e-12
    )
    unforced = get_system("msd").simulate(n_steps=SHORT, noise_std=0.0)
    assert not np.allclose(traj.x, unforced.x)
    # with a θ override (truth through the library) the force is still applied
    via_library = s.simulate(n_steps=SHORT, noise_std=0.0, theta=s.theta_true)
    np.testing.assert_allclose(via_library.x, traj.x, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(via_library.feedforward, traj.feedforward)


# -------------------------------------------------------------------- overrides
@pytest.mark.parametrize("name", NAMES)
def test_theta_override_equal_to_truth_reproduces_physics(name: str) -> None:
    s = get_system(name)
    physics = s.simulate(n_steps=SHORT, noise_std=0.0)
    via_library = s.simulate(n_steps=SHORT, noise_std=0.0, theta=s.theta_true)
    np.testing.assert_array_equal(via_library.theta, physics.theta)
    scale = np.abs(physics.x).max()
    np.testing.assert_allclose(via_library.x, physics.x, rtol=0, atol=1e-11 * scale)


@pytest.mark.parametrize("name", NAMES)
def test_theta_override_changes_the_plant(name: str) -> None:
    s = get_system(name)
    theta = s.theta_true * 1.05
    traj = s.simulate(n_steps=SHORT, noise_std=0.0, theta=theta)
    np.testing.assert_array_equal(traj.theta, np.broadcast_to(theta, traj.theta.shape))
    base = s.simulate(n_steps=SHORT, noise_std=0.0)
    assert not np.allclose(traj.x, base.x, rtol=0, atol=1e-9)
    inc = _psi_theta(traj)[:-1] + traj.feedforward[:-1]
    np.testing.assert_allclose(np.diff(traj.x, axis=0), inc, rtol=0, atol=1e-12)


def test_theta_schedule_override() -> None:
    s = get_system("msd")
    schedule = np.tile(s.theta_true, (SHORT, 1))
    schedule[150:] *= 0.5
    traj = s.simulate(theta=schedule, noise_std=0.0)  # N from the schedule
    assert traj.n_steps == SHORT
    np.testing.assert_array_equal(traj.theta, schedule)
    inc = _psi_theta(traj)[:-1]
    np.testing.assert_allclose(np.diff(traj.x, axis=0), inc, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_x0_override(name: str) -> None:
    s = get_system(name)
    x0 = np.asarray(s.x0) * 0.8 + 0.3
    traj = s.simulate(n_steps=SHORT, x0=x0, noise_std=0.0)
    np.testing.assert_array_equal(traj.x[0], x0)
    assert not np.allclose(traj.x[-1], s.simulate(n_steps=SHORT, noise_std=0.0).x[-1])
    np.testing.assert_array_equal(s.x0, EXPECTED[name][2])  # the system is unchanged


@pytest.mark.parametrize("name", ["dc_motor", "maglev", "drifting_msd"])
def test_u_override(name: str) -> None:
    s = get_system(name)
    u = np.linspace(0.0, 2.0, SHORT)[:, None]
    traj = s.simulate(u=u, noise_std=0.0)  # N from u
    assert traj.n_steps == SHORT
    np.testing.assert_array_equal(traj.u, u)
    assert not np.allclose(traj.x, s.simulate(n_steps=SHORT, noise_std=0.0).x)
    lib = traj.library
    inc = np.asarray(lib.psi_batch(traj.x, traj.u, dt=s.dt)) @ s.theta_true
    np.testing.assert_allclose(np.diff(traj.x, axis=0), inc[:-1], rtol=0, atol=1e-12)


def test_u_override_for_autonomous_system() -> None:
    traj = get_system("lorenz").simulate(u=np.zeros((40, 0)))
    assert traj.n_steps == 40
    assert traj.u.shape == (40, 0)


@pytest.mark.parametrize("n_steps", [1, 2, 17])
def test_n_steps_override(n_steps: int) -> None:
    traj = get_system("van_der_pol").simulate(n_steps=n_steps)
    assert traj.x.shape == (n_steps, 2)
    assert traj.t[-1] == pytest.approx((n_steps - 1) * 1e-3)


@pytest.mark.parametrize(
    ("kwargs", "argument"),
    [
        ({"x0": [1.0, 2.0]}, "x0"),
        ({"x0": [1.0, math.nan, 2.0]}, "x0"),
        ({"theta": np.zeros(29)}, "theta"),
        ({"theta": np.zeros((SHORT + 1, 30)), "n_steps": SHORT}, "theta"),
        ({"theta": np.full(30, math.inf)}, "theta"),
        ({"u": np.zeros((10, 1))}, "u"),
        ({"n_steps": 0}, "n_steps"),
        ({"n_steps": 2.5}, "n_steps"),
    ],
)
def test_bad_overrides_rejected(kwargs: dict[str, object], argument: str) -> None:
    with pytest.raises(InvalidArgumentError) as info:
        get_system("lorenz").simulate(**kwargs)  # type: ignore[arg-type]
    assert info.value.argument == argument


def test_u_override_shape_mismatch_rejected() -> None:
    with pytest.raises(InvalidArgumentError) as info:
        get_system("dc_motor").simulate(n_steps=10, u=np.zeros((11, 1)))
    assert info.value.argument == "u"


def test_divergent_theta_override_is_reported() -> None:
    s = get_system("lotka_volterra")
    theta = np.zeros(s.n_params)
    theta[s.library.slices[0].start + list(s.library.equations[0]).index("x1^3")] = 50.0
    with pytest.raises(InvalidArgumentError, match="non-finite"):
        s.simulate(theta=theta, n_steps=400, noise_std=0.0)
