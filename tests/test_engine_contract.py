"""Contract tests of the numeric core, `service.engine`.

What is checked is the *contract* stated in the engine's docstrings, not the identification
quality: refused arguments raise the documented error naming the argument and change nothing;
a step that would not be finite is refused as a whole (and a `run` rolls back as a whole);
returned arrays are copies; snapshots restore bit-identically (also through JSON); a bank step
equals the single-plant step; `health()` reports what it promises.

Every "nothing changed" check compares full snapshots before and after (`assert_same_state`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from client.systems import get_system
from schemas.errors import InvalidArgumentError, WyndaError
from service.engine import (
    BankStepResult,
    EngineError,
    HealthReport,
    NumericalError,
    ObserverBank,
    ObserverHistory,
    ObserverState,
    SnapshotError,
    WyNDAObserver,
)

STATE_FIELDS = tuple(f.name for f in dataclasses.fields(ObserverState))
HISTORY_FIELDS = tuple(f.name for f in dataclasses.fields(ObserverHistory))
ARRAY_SNAPSHOT_KEYS = ("R_x", "R_theta", "x_pred", "theta_hat", "P_x", "P_theta", "Gamma")
SHAPES = [(2, 6), (3, 10)]
CONFIGS = [
    pytest.param(variant, safeguards, id=f"{variant}-{'safe' if safeguards else 'plain'}")
    for variant in ("paper", "matlab")
    for safeguards in (True, False)
]


# --------------------------------------------------------------------------- helpers


def base_kwargs(n: int = 2, p: int = 6) -> dict[str, Any]:
    """Valid constructor arguments for an (n, p) observer."""
    return {
        "n_states": n,
        "n_params": p,
        "lambda_x": 0.99,
        "lambda_theta": 0.995,
        "P_x0": np.eye(n),
        "P_theta0": 2.0 * np.eye(p),
        "R_x": 0.1 * np.eye(n),
        "R_theta": 0.05 * np.eye(n),
        "x0_hat": np.zeros(n),
        "theta0_hat": np.zeros(p),
    }


def make(n: int = 2, p: int = 6, **overrides: Any) -> WyNDAObserver:
    kwargs = base_kwargs(n, p)
    kwargs.update(overrides)
    return WyNDAObserver(**kwargs)


def data(seed: int, N: int, n: int, p: int) -> tuple[np.ndarray, np.ndarray]:
    """Y ~ N(0, 1), Ψ ~ 0.1·N(0, 1), seeded."""
    rng = np.random.default_rng(seed)
    return rng.normal(size=(N, n)), 0.1 * rng.normal(size=(N, n, p))


def warmed(
    n: int = 2, p: int = 6, steps: int = 25, seed: int = 1, **overrides: Any
) -> WyNDAObserver:
    """An observer that has taken a few steps (non-trivial Γ, credit, covariances)."""
    observer = make(n, p, **overrides)
    Y, Psi = data(seed, steps, n, p)
    for k in range(steps):
        observer.step(Y[k], Psi[k])
    return observer


def random_spd(rng: np.random.Generator, k: int, scale: float = 1.0) -> np.ndarray:
    """A random, exactly symmetric, well-conditioned positive definite matrix."""
    A = rng.normal(size=(k, k))
    S = A @ A.T / k + 0.5 * np.eye(k)
    return scale * 0.5 * (S + S.T)


def assert_same_state(a: WyNDAObserver | dict[str, Any], b: WyNDAObserver | dict[str, Any]) -> None:
    """Two observers (or snapshots) are bit-identical: every array and every scalar."""
    sa = a.snapshot() if isinstance(a, WyNDAObserver) else a
    sb = b.snapshot() if isinstance(b, WyNDAObserver) else b
    assert sa.keys() == sb.keys()
    for key in sa:
        va, vb = sa[key], sb[key]
        if isinstance(va, np.ndarray) or isinstance(vb, np.ndarray):
            assert isinstance(va, np.ndarray), key
            assert isinstance(vb, np.ndarray), key
            assert va.shape == vb.shape, key
            assert va.dtype == vb.dtype, key
            assert np.array_equal(va, vb), key
        else:
            assert type(va) is type(vb), key
            assert va == vb, key


def assert_states_equal(s1: ObserverState, s2: ObserverState) -> None:
    """Two step results are bit-identical, field by field."""
    for name in STATE_FIELDS:
        assert np.array_equal(getattr(s1, name), getattr(s2, name)), name


def expect_refusal(
    observer: WyNDAObserver, call: Callable[[], object], argument: str, *, step_after: bool = True
) -> InvalidArgumentError:
    """`call()` raises InvalidArgumentError naming `argument`, and `observer` is unchanged."""
    before = observer.snapshot()
    twin = observer.copy()
    with pytest.raises(InvalidArgumentError) as info:
        call()
    assert info.value.argument == argument
    assert isinstance(info.value, ValueError)
    assert isinstance(info.value, WyndaError)
    assert info.value.expected
    assert info.value.received
    assert_same_state(before, observer)
    if not step_after:
        return info.value
    # And it steps on exactly as an untouched twin does.
    n, p = observer.n_states, observer.n_params
    Y, Psi = data(99, 1, n, p)
    assert_states_equal(observer.step(Y[0], Psi[0]), twin.step(Y[0], Psi[0]))
    return info.value


def fill_garbage(array: np.ndarray) -> None:
    array[...] = 1e9
    array.flat[0] = np.nan


# --------------------------------------------------------------------------- error tree


def test_error_tree() -> None:
    assert issubclass(InvalidArgumentError, WyndaError)
    assert issubclass(InvalidArgumentError, ValueError)
    assert issubclass(EngineError, WyndaError)
    assert issubclass(NumericalError, EngineError)
    assert issubclass(NumericalError, ArithmeticError)
    assert issubclass(SnapshotError, EngineError)
    assert issubclass(SnapshotError, ValueError)
    assert not issubclass(NumericalError, ValueError)


# --------------------------------------------------------------------------- 1. validation: step


def _bad_y(n: int, p: int) -> list[Any]:
    return [
        np.zeros(n + 1),
        np.zeros(n - 1),
        np.zeros((1, n)),
        np.zeros((n, 1)),
        0.5,
        np.float64(0.5),
        [],
        np.array(["a"] * n),
        ["0.1"] * n,
        np.zeros(n, dtype=complex),
        np.array([1.0] * n, dtype=object),
        np.ones(n, dtype=bool),
        None,
        "ab",
    ]


def _bad_psi(n: int, p: int) -> list[Any]:
    return [
        np.full((1, p), 0.1),  # must NOT broadcast to (n, p)
        np.full((p,), 0.1),
        np.full((n, p + 1), 0.1),
        np.full((n, p - 1), 0.1),
        np.full((n + 1, p), 0.1),
        np.full((p, n), 0.1),  # transposed
        np.full((1, n, p), 0.1),
        0.1,
        np.full((n, p), "x"),
        np.full((n, p), 0.1, dtype=complex),
        np.full((n, p), 0.1, dtype=object),
        np.zeros((n, p), dtype=bool),
        None,
    ]


@pytest.mark.parametrize(("n", "p"), SHAPES)
def test_step_refuses_bad_y(n: int, p: int) -> None:
    observer = warmed(n, p)
    Psi = np.full((n, p), 0.1)
    for y in _bad_y(n, p):
        expect_refusal(observer, lambda y=y: observer.step(y, Psi), "y")


@pytest.mark.parametrize(("n", "p"), SHAPES)
def test_step_refuses_bad_psi(n: int, p: int) -> None:
    observer = warmed(n, p)
    y = np.ones(n)
    for Psi in _bad_psi(n, p):
        expect_refusal(observer, lambda Psi=Psi: observer.step(y, Psi), "Psi")


def test_step_refuses_1xp_psi_even_though_it_would_broadcast() -> None:
    # pywynda 0.1.2 broadcasts a (1, p) Ψ to every equation; here it is refused.
    observer = warmed()
    error = expect_refusal(observer, lambda: observer.step(np.ones(2), np.ones((1, 6))), "Psi")
    assert "(1, 6)" in error.received
    assert "(2, 6)" in error.expected


@pytest.mark.parametrize(("n", "p"), SHAPES)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_step_refuses_non_finite_values_naming_the_index(n: int, p: int, bad: float) -> None:
    observer = warmed(n, p)
    y = np.ones(n)
    Psi = np.full((n, p), 0.1)
    y_bad = y.copy()
    y_bad[n - 1] = bad
    error = expect_refusal(observer, lambda: observer.step(y_bad, Psi), "y")
    assert f"index {n - 1}" in error.received
    Psi_bad = Psi.copy()
    Psi_bad[1, p - 2] = bad
    error = expect_refusal(observer, lambda: observer.step(y, Psi_bad), "Psi")
    assert f"(1, {p - 2})" in error.received
    # Both bad at once: y is reported (it is checked first), still nothing changes.
    expect_refusal(observer, lambda: observer.step(y_bad, Psi_bad), "y")


def test_step_accepts_equivalent_inputs_identically() -> None:
    """Lists, integer arrays, Fortran-ordered and strided Ψ give the float64 C-order result."""
    n, p = 3, 10
    reference = warmed(n, p)
    rng = np.random.default_rng(5)
    y_int = rng.integers(-3, 4, size=n)
    Psi = 0.1 * rng.normal(size=(n, p))
    expected = reference.copy().step(y_int.astype(np.float64), Psi)
    variants = [
        (y_int, Psi),
        (y_int.tolist(), Psi.tolist()),
        (y_int.astype(np.int32), np.asfortranarray(Psi)),
        (y_int.astype(np.float32), np.ascontiguousarray(Psi.T).T),
        (np.repeat(y_int.astype(np.float64), 2)[::2], np.repeat(Psi, 2, axis=1)[:, ::2]),
    ]
    for y, Psi_variant in variants:
        assert_states_equal(reference.copy().step(y, Psi_variant), expected)


def test_step_does_not_modify_its_inputs() -> None:
    observer = warmed()
    y, Psi = np.array([0.3, -0.7]), np.full((2, 6), 0.1)
    y0, Psi0 = y.copy(), Psi.copy()
    observer.step(y, Psi)
    assert np.array_equal(y, y0)
    assert np.array_equal(Psi, Psi0)


# --------------------------------------------------------------------------- 1. constructor

N2, P6 = 2, 6
CONSTRUCTOR_CASES: list[tuple[str, dict[str, Any], str]] = [
    *[
        (f"{name}={value!r}", {name: value}, name)
        for name in ("lambda_x", "lambda_theta")
        for value in (
            0,
            0.0,
            1.5,
            1.0000001,
            -0.1,
            math.nan,
            math.inf,
            True,
            "0.9",
            None,
            [0.9],
            0.9 + 0j,
        )
    ],
    ("P_x0 non-symmetric", {"P_x0": np.array([[1.0, 0.5], [0.0, 1.0]])}, "P_x0"),
    ("P_x0 indefinite", {"P_x0": np.diag([1.0, -1.0])}, "P_x0"),
    ("P_x0 singular (PD required)", {"P_x0": np.diag([1.0, 0.0])}, "P_x0"),
    ("P_x0 NaN", {"P_x0": np.array([[1.0, np.nan], [np.nan, 1.0]])}, "P_x0"),
    ("P_x0 wrong shape", {"P_x0": np.eye(3)}, "P_x0"),
    ("P_x0 vector", {"P_x0": np.ones(2)}, "P_x0"),
    ("P_x0 complex", {"P_x0": np.eye(2, dtype=complex)}, "P_x0"),
    ("P_theta0 indefinite", {"P_theta0": np.diag([1.0, 1.0, 1.0, -1e-3, 1.0, 1.0])}, "P_theta0"),
    (
        "P_theta0 non-symmetric",
        {"P_theta0": np.eye(6) + np.triu(np.ones((6, 6)), 1) * 0.1},
        "P_theta0",
    ),
    ("P_theta0 wrong shape", {"P_theta0": np.eye(5)}, "P_theta0"),
    ("P_theta0 (n, n)", {"P_theta0": np.eye(2)}, "P_theta0"),
    ("P_theta0 inf", {"P_theta0": np.diag([1.0, 1.0, 1.0, np.inf, 1.0, 1.0])}, "P_theta0"),
    ("R_x indefinite", {"R_x": np.diag([0.1, -0.1])}, "R_x"),
    ("R_x non-symmetric", {"R_x": np.array([[0.1, 0.05], [0.0, 0.1]])}, "R_x"),
    ("R_x wrong shape", {"R_x": 0.1 * np.eye(3)}, "R_x"),
    ("R_x scalar", {"R_x": 0.1}, "R_x"),
    ("R_theta (p, p)", {"R_theta": 0.1 * np.eye(6)}, "R_theta"),
    ("R_theta indefinite", {"R_theta": np.diag([-0.1, 0.1])}, "R_theta"),
    ("R_theta NaN", {"R_theta": np.full((2, 2), np.nan)}, "R_theta"),
    ("x0_hat NaN", {"x0_hat": np.array([0.0, np.nan])}, "x0_hat"),
    ("x0_hat inf", {"x0_hat": np.array([-np.inf, 0.0])}, "x0_hat"),
    ("x0_hat wrong shape", {"x0_hat": np.zeros(3)}, "x0_hat"),
    ("x0_hat column", {"x0_hat": np.zeros((2, 1))}, "x0_hat"),
    ("x0_hat scalar", {"x0_hat": 0.0}, "x0_hat"),
    ("x0_hat strings", {"x0_hat": ["0", "0"]}, "x0_hat"),
    ("theta0_hat NaN", {"theta0_hat": np.array([0.0] * 5 + [np.nan])}, "theta0_hat"),
    ("theta0_hat wrong shape", {"theta0_hat": np.zeros(5)}, "theta0_hat"),
    ("theta0_hat bool", {"theta0_hat": np.zeros(6, dtype=bool)}, "theta0_hat"),
    ("n_states 0", {"n_states": 0}, "n_states"),
    ("n_states -1", {"n_states": -1}, "n_states"),
    ("n_states 2.5", {"n_states": 2.5}, "n_states"),
    ("n_states 2.0", {"n_states": 2.0}, "n_states"),
    ("n_states True", {"n_states": True}, "n_states"),
    ("n_states '2'", {"n_states": "2"}, "n_states"),
    ("n_params 0", {"n_params": 0}, "n_params"),
    ("n_params False", {"n_params": False}, "n_params"),
    ("n_params 6.0", {"n_params": 6.0}, "n_params"),
    ("variant 'Paper'", {"variant": "Paper"}, "variant"),
    ("variant ''", {"variant": ""}, "variant"),
    ("variant None", {"variant": None}, "variant"),
    ("variant 0", {"variant": 0}, "variant"),
    ("safeguards 1", {"safeguards": 1}, "safeguards"),
    ("safeguards 'yes'", {"safeguards": "yes"}, "safeguards"),
    ("safeguards None", {"safeguards": None}, "safeguards"),
    ("safeguards np.bool_", {"safeguards": np.bool_(True)}, "safeguards"),
    *[
        (f"P_theta_trace_cap={value!r}", {"P_theta_trace_cap": value}, "P_theta_trace_cap")
        for value in (0, 0.0, -1.0, -1e-300, math.nan, math.inf, True, "10")
    ],
]


@pytest.mark.parametrize(
    ("overrides", "argument"),
    [pytest.param(o, a, id=i) for i, o, a in CONSTRUCTOR_CASES],
)
def test_constructor_refuses(overrides: dict[str, Any], argument: str) -> None:
    kwargs = base_kwargs(N2, P6)
    kwargs.update(overrides)
    originals = {k: v.copy() for k, v in kwargs.items() if isinstance(v, np.ndarray)}
    with pytest.raises(InvalidArgumentError) as info:
        WyNDAObserver(**kwargs)
    assert info.value.argument == argument
    assert info.value.expected
    assert info.value.received
    for key, original in originals.items():  # the arguments themselves are not touched
        assert np.array_equal(kwargs[key], original, equal_nan=True), key


def test_constructor_accepts_the_documented_range() -> None:
    # λ = 1 is inside (0, 1]; numpy integers count as integers.
    observer = make(
        n_states=np.int64(2),
        n_params=np.int32(6),
        lambda_x=1,
        lambda_theta=np.float64(1.0),
        R_x=np.diag([1e-6, 2.0]),
        P_theta_trace_cap=np.float64(3.5),
        variant="matlab",
        safeguards=False,
        x0_hat=[1, 2],
        theta0_hat=range(6),
    )
    assert observer.lambda_x == 1.0
    assert observer.lambda_theta == 1.0
    assert observer.variant == "matlab"
    assert observer.safeguards is False
    assert observer.P_theta_trace_cap == 3.5
    assert np.array_equal(observer.x_pred, [1.0, 2.0])
    assert np.array_equal(observer.theta_hat, np.arange(6.0))
    assert np.array_equal(observer.Gamma, np.zeros((2, 6)))
    assert observer.x_pred.dtype == np.float64
    # The default cap is trace(P_theta0).
    assert make(P_theta0=np.diag(np.arange(1.0, 7.0))).P_theta_trace_cap == 21.0


def test_constructor_copies_its_arrays() -> None:
    kwargs = base_kwargs()
    observer = WyNDAObserver(**kwargs)
    before = observer.snapshot()
    for value in kwargs.values():
        if isinstance(value, np.ndarray):
            value[...] = 7.0
    assert_same_state(before, observer)


def test_constructor_refuses_unhashable_variant() -> None:
    with pytest.raises(InvalidArgumentError) as info:
        make(variant=["paper"])
    assert info.value.argument == "variant"


def test_huge_finite_covariance_is_stored_exactly_or_refused() -> None:
    R = 1e308 * np.eye(2)
    refused: InvalidArgumentError | None = None
    try:
        observer = make(R_x=R)
    except InvalidArgumentError as error:  # refusing it would be an acceptable fix too
        refused = error
    if refused is not None:
        assert refused.argument == "R_x"
        return
    assert np.array_equal(observer.R_x, R)


# --------------------------------------------------------------------------- 1. run / feed-forward


@pytest.mark.parametrize(("n", "p"), SHAPES)
def test_run_refuses_bad_shapes(n: int, p: int) -> None:
    observer = warmed(n, p)
    Y, Psi = data(3, 20, n, p)
    cases = [
        (Y, Psi[:-1], "Psi_seq"),
        (Y[:-1], Psi, "Psi_seq"),
        (Y, Psi[:, :, :-1], "Psi_seq"),
        (Y, Psi[0], "Psi_seq"),
        (Y, Psi[:, :1, :], "Psi_seq"),  # (N, 1, p) must not broadcast
        (Y[:, :-1], Psi, "Y"),
        (np.zeros((20, n + 1)), Psi, "Y"),
        (Y[0], Psi, "Y"),
        (Y[None], Psi, "Y"),
        (Y.astype(complex), Psi, "Y"),
        (Y.astype(str), Psi, "Y"),
        (Y, Psi.astype(object), "Psi_seq"),
    ]
    for Y_bad, Psi_bad, argument in cases:
        expect_refusal(
            observer, lambda Y_bad=Y_bad, Psi_bad=Psi_bad: observer.run(Y_bad, Psi_bad), argument
        )


@pytest.mark.parametrize(("n", "p"), SHAPES)
def test_run_refuses_non_finite_anywhere_and_applies_nothing(n: int, p: int) -> None:
    observer = warmed(n, p)
    Y, Psi = data(4, 40, n, p)
    Y_bad = Y.copy()
    Y_bad[23, n - 1] = np.nan
    error = expect_refusal(observer, lambda: observer.run(Y_bad, Psi), "Y")
    assert f"(23, {n - 1})" in error.received
    Psi_bad = Psi.copy()
    Psi_bad[39, 0, p - 1] = -np.inf
    error = expect_refusal(observer, lambda: observer.run(Y, Psi_bad), "Psi_seq")
    assert f"(39, 0, {p - 1})" in error.received


@pytest.mark.parametrize(("variant", "safeguards"), CONFIGS)
def test_run_equals_step_by_step(variant: str, safeguards: bool) -> None:
    n, p = 3, 10
    a = warmed(n, p, variant=variant, safeguards=safeguards)
    b = a.copy()
    Y, Psi = data(6, 60, n, p)
    history = a.run(Y, Psi)
    steps = [b.step(Y[k], Psi[k]) for k in range(60)]
    pairs = {"innovations": "innovation"}
    for name in HISTORY_FIELDS:
        stacked = np.array([getattr(s, pairs.get(name, name)) for s in steps])
        assert getattr(history, name).shape == stacked.shape, name
        assert np.array_equal(getattr(history, name), stacked), name
    assert_same_state(a, b)


def test_run_of_zero_steps_changes_nothing() -> None:
    observer = warmed()
    before = observer.snapshot()
    history = observer.run(np.zeros((0, 2)), np.zeros((0, 2, 6)))
    assert history.x_hat.shape == (0, 2)
    assert history.K_theta.shape == (0, 6, 2)
    assert_same_state(before, observer)


def test_inject_feedforward_refuses_bad_values() -> None:
    observer = warmed()
    for delta in (
        np.zeros(3),
        np.zeros((1, 2)),
        np.zeros((2, 1)),
        0.5,
        [0.1],
        None,
        np.array(["a", "b"]),
        np.zeros(2, dtype=complex),
        np.zeros(2, dtype=bool),
    ):
        expect_refusal(observer, lambda d=delta: observer.inject_feedforward(d), "delta_x")
    for bad in (np.nan, np.inf, -np.inf):
        error = expect_refusal(
            observer, lambda b=bad: observer.inject_feedforward(np.array([0.0, b])), "delta_x"
        )
        assert "index 1" in error.received


def test_inject_feedforward_refuses_an_overflowing_prior() -> None:
    observer = make(x0_hat=np.array([1.5e308, 0.0]))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no numpy warning on the way
        expect_refusal(
            observer,
            lambda: observer.inject_feedforward(np.array([1.5e308, 0.0])),
            "x_pred + delta_x",
            step_after=False,
        )


def test_inject_feedforward_overflow_raises_only_the_documented_error() -> None:
    observer = make(x0_hat=np.array([1.5e308, 0.0]))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        with pytest.raises(InvalidArgumentError) as info:
            observer.inject_feedforward(np.array([1.5e308, 0.0]))
    assert info.value.argument == "x_pred + delta_x"


def test_inject_feedforward_adds_to_the_prior_only() -> None:
    observer = warmed()
    before = observer.snapshot()
    delta = np.array([0.25, -1.5])
    observer.inject_feedforward(delta)
    after = observer.snapshot()
    assert np.array_equal(after["x_pred"], before["x_pred"] + delta)
    after["x_pred"] = before["x_pred"]
    assert_same_state(before, after)


# --------------------------------------------------------------------------- 2. NumericalError


@pytest.mark.parametrize(("variant", "safeguards"), CONFIGS)
def test_overflowing_step_is_refused_and_changes_nothing(variant: str, safeguards: bool) -> None:
    observer = warmed(
        theta0_hat=np.ones(6), P_theta0=1e-6 * np.eye(6), variant=variant, safeguards=safeguards
    )
    twin = observer.copy()
    before = observer.snapshot()
    with pytest.raises(NumericalError) as info:
        observer.step(np.ones(2), np.full((2, 6), 1e308))  # x̂ + Ψ θ̂ overflows
    assert info.value.reason == "not_finite_result"
    assert info.value.index is None
    assert_same_state(before, observer)
    Y, Psi = data(8, 5, 2, 6)
    for k in range(5):
        assert_states_equal(observer.step(Y[k], Psi[k]), twin.step(Y[k], Psi[k]))


def test_huge_psi_without_safeguards_is_refused_not_committed() -> None:
    """Ψ = 1e200 with a large Pθ: either refused up front or refused numerically."""
    observer = make(P_theta0=1e100 * np.eye(6), theta0_hat=np.ones(6), safeguards=False)
    for k in range(10):  # the first step that fails must leave everything as it was
        before = observer.snapshot()
        try:
            observer.step(np.full(2, float(k)), np.full((2, 6), 1e200))
        except (NumericalError, InvalidArgumentError):
            assert_same_state(before, observer)
            break
        assert all(
            np.isfinite(v).all() for v in observer.snapshot().values() if isinstance(v, np.ndarray)
        )
    else:
        pytest.fail("a Ψ of 1e200 with Pθ = 1e100 never overflowed")


def test_singular_gain_is_refused_and_changes_nothing() -> None:
    # from_snapshot checks covariances only for finiteness, so a lost-definiteness P_x
    # can be restored; its step must be refused, not committed.
    snapshot = warmed().snapshot()
    snapshot["P_x"] = -np.eye(2)
    observer = WyNDAObserver.from_snapshot(snapshot)
    with pytest.raises(NumericalError) as info:
        observer.step(np.ones(2), np.full((2, 6), 0.1))
    assert info.value.reason == "singular_gain"
    assert_same_state(snapshot, observer)


@pytest.mark.parametrize(
    "overrides",
    [
        pytest.param({"R_x": np.diag([0.1, 0.0])}, id="R_x-singular"),
        pytest.param({"R_x": np.zeros((2, 2))}, id="R_x-zero"),
        pytest.param({"R_theta": np.diag([0.1, 0.0])}, id="R_theta-singular"),
        pytest.param({"R_theta": np.zeros((2, 2))}, id="R_theta-zero"),
    ],
)
def test_singular_noise_covariances_are_refused_up_front(overrides: dict[str, Any]) -> None:
    # A singular Rθ makes Ω = Rθ singular at the first step (Γ(0) = 0); a singular Rx collapses
    # Px for good. Either would leave an observer that can never step: refuse at construction.
    with pytest.raises(InvalidArgumentError) as info:
        make(**overrides)
    assert info.value.argument in overrides
    assert "positive definite" in info.value.expected


@pytest.mark.parametrize(("variant", "safeguards"), CONFIGS)
@pytest.mark.parametrize("k", [0, 1, 17, 59])
def test_run_rolls_back_completely(variant: str, safeguards: bool, k: int) -> None:
    n, p, N = 2, 6, 60
    observer = warmed(
        n,
        p,
        theta0_hat=np.ones(p),
        P_theta0=1e-6 * np.eye(p),
        variant=variant,
        safeguards=safeguards,
    )
    before = observer.snapshot()
    Y, Psi = data(9, N, n, p)
    Psi[k] = 1e308
    with pytest.raises(NumericalError) as info:
        observer.run(Y, Psi)
    assert info.value.index == k
    assert info.value.reason == "not_finite_result"
    assert f"step {k}" in str(info.value)
    assert_same_state(before, observer)
    # The index is the step at which step-by-step execution fails.
    stepwise = WyNDAObserver.from_snapshot(before)
    for j in range(k):
        stepwise.step(Y[j], Psi[j])
    with pytest.raises(NumericalError):
        stepwise.step(Y[k], Psi[k])
    # After the rolled-back run the observer runs the good prefix exactly like a fresh copy.
    fresh = WyNDAObserver.from_snapshot(before)
    if k:
        h1 = observer.run(Y[:k], Psi[:k])
        h2 = fresh.run(Y[:k], Psi[:k])
        assert np.array_equal(h1.x_hat, h2.x_hat)
    assert_same_state(fresh, observer)
    assert_same_state(fresh, stepwise)


# --------------------------------------------------------------------------- 3. copies


def test_step_results_are_copies() -> None:
    a = warmed(3, 10)
    b = a.copy()
    Y, Psi = data(10, 3, 3, 10)
    state = a.step(Y[0], Psi[0])
    assert_states_equal(state, b.step(Y[0], Psi[0]))
    for name in STATE_FIELDS:
        value = getattr(state, name)
        if isinstance(value, np.ndarray):
            fill_garbage(value)
    assert_same_state(a, b)
    assert_states_equal(a.step(Y[1], Psi[1]), b.step(Y[1], Psi[1]))


def test_history_arrays_are_copies() -> None:
    a = warmed(3, 10)
    b = a.copy()
    Y, Psi = data(11, 30, 3, 10)
    history = a.run(Y[:20], Psi[:20])
    b.run(Y[:20], Psi[:20])
    for name in HISTORY_FIELDS:
        fill_garbage(getattr(history, name))
    assert_same_state(a, b)
    h1, h2 = a.run(Y[20:], Psi[20:]), b.run(Y[20:], Psi[20:])
    for name in HISTORY_FIELDS:
        assert np.array_equal(getattr(h1, name), getattr(h2, name)), name


def test_property_arrays_are_copies() -> None:
    a = warmed(3, 10)
    b = a.copy()
    for name in ("x_pred", "theta_hat", "theta_std", "P_x", "P_theta", "Gamma", "R_x", "R_theta"):
        value = getattr(a, name)
        assert isinstance(value, np.ndarray)
        fill_garbage(value)
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    snapshot = a.snapshot()
    for key in ARRAY_SNAPSHOT_KEYS:
        fill_garbage(snapshot[key])
    assert_same_state(a, b)
    Y, Psi = data(12, 2, 3, 10)
    for k in range(2):
        assert_states_equal(a.step(Y[k], Psi[k]), b.step(Y[k], Psi[k]))


def test_inputs_are_not_retained() -> None:
    """Mutating y, Ψ or a snapshot after the call changes nothing in the observer."""
    a = warmed()
    b = a.copy()
    y, Psi = np.array([0.2, -0.1]), np.full((2, 6), 0.05)
    a.step(y, Psi)
    b.step(y.copy(), Psi.copy())
    y[...] = 1e9
    Psi[...] = 1e9
    assert_same_state(a, b)
    snapshot = a.snapshot()
    restored = WyNDAObserver.from_snapshot(snapshot)
    for key in ARRAY_SNAPSHOT_KEYS:
        fill_garbage(snapshot[key])
    assert_same_state(restored, a)


def test_copy_is_independent_and_identical() -> None:
    a = warmed(3, 10, variant="matlab")
    c = a.copy()
    assert_same_state(a, c)
    before = a.snapshot()
    Y, Psi = data(13, 5, 3, 10)
    c.run(Y, Psi)
    c.inject_feedforward(np.ones(3))
    assert_same_state(before, a)


# --------------------------------------------------------------------------- 4. snapshots


def _trajectory(observer: WyNDAObserver, Y: np.ndarray, Psi: np.ndarray) -> Iterator[ObserverState]:
    for k in range(Y.shape[0]):
        yield observer.step(Y[k], Psi[k])


def _jsonable(snapshot: dict[str, Any]) -> dict[str, Any]:
    return {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in snapshot.items()}


@pytest.mark.parametrize(("variant", "safeguards"), CONFIGS)
@pytest.mark.parametrize("through_json", [False, True], ids=["dict", "json"])
def test_snapshot_restores_bit_identically(
    variant: str, safeguards: bool, through_json: bool
) -> None:
    n, p = 3, 10
    rng = np.random.default_rng(14)
    original = warmed(
        n,
        p,
        steps=40,
        variant=variant,
        safeguards=safeguards,
        lambda_x=0.97,
        lambda_theta=0.98,
        R_x=random_spd(rng, n, 0.1),
        R_theta=random_spd(rng, n, 0.01),
        P_theta0=random_spd(rng, p, 3.0),
    )
    snapshot = original.snapshot()
    if through_json:
        snapshot = json.loads(json.dumps(_jsonable(snapshot)))
        assert all(not isinstance(v, np.ndarray) for v in snapshot.values())
    restored = WyNDAObserver.from_snapshot(snapshot)
    assert_same_state(original, restored)
    assert restored.variant == variant
    assert restored.safeguards is safeguards
    # The plain MATLAB recursion diverges on this random data after ~90 further steps (its Pθ
    # goes indefinite: the failure safeguards exist for), so 60 steps for every configuration.
    Y, Psi = data(15, 60, n, p)
    for s1, s2 in zip(_trajectory(original, Y, Psi), _trajectory(restored, Y, Psi), strict=True):
        assert_states_equal(s1, s2)
    assert_same_state(original, restored)


def test_snapshot_holds_only_plain_values() -> None:
    snapshot = warmed(3, 10, variant="matlab").snapshot()
    allowed = (str, int, float, bool, np.ndarray)
    for key, value in snapshot.items():
        assert type(value) in allowed, (key, type(value))
        if isinstance(value, np.ndarray):
            assert value.dtype == np.float64, key
            assert value.dtype.kind == "f", key
    assert snapshot["format"] == "wynda.observer"
    assert type(snapshot["version"]) is int
    assert type(snapshot["safeguards"]) is bool
    json.dumps(_jsonable(snapshot))  # plain data: serialisable without pickle
    assert set(ARRAY_SNAPSHOT_KEYS) == {k for k, v in snapshot.items() if isinstance(v, np.ndarray)}


def test_snapshot_of_a_restored_observer_equals_the_original() -> None:
    snapshot = warmed(2, 6, safeguards=False).snapshot()
    assert_same_state(snapshot, WyNDAObserver.from_snapshot(snapshot).snapshot())


def _tampered_cases() -> list[Any]:
    base = warmed(2, 6).snapshot()
    cases: list[Any] = []

    def case(label: str, field: str, **changes: Any) -> None:
        cases.append(pytest.param(changes, field, id=label))

    for key in base:
        cases.append(pytest.param({key: KeyError}, key, id=f"missing-{key}"))
    case("extra-key", "payload", payload=b"\x80\x04")
    case("format", "format", format="wynda.other")
    case("format-None", "format", format=None)
    case("version-2", "version", version=2)
    case("version-0", "version", version=0)
    case("version-str", "version", version="1")
    case("n_states-0", "n_states", n_states=0)
    case("n_states-float", "n_states", n_states=2.0)
    case("n_params-str", "n_params", n_params="6")
    wrong_shapes = {
        "R_x": np.eye(3),
        "R_theta": np.eye(6),
        "x_pred": np.zeros(3),
        "theta_hat": np.zeros(5),
        "P_x": np.eye(2)[:1],
        "P_theta": np.ones(6),
        "Gamma": np.zeros((6, 2)),
    }
    for key, value in wrong_shapes.items():
        case(f"shape-{key}", key, **{key: value})
    for key in ARRAY_SNAPSHOT_KEYS:
        bad = base[key].copy()
        bad.flat[-1] = np.nan
        case(f"nan-{key}", key, **{key: bad})
        inf = base[key].copy()
        inf.flat[0] = np.inf
        case(f"inf-{key}", key, **{key: inf})
        case(f"strings-{key}", key, **{key: base[key].astype(str)})
    for key in ("lambda_x", "lambda_theta"):
        for value in (0.0, 1.5, -0.5, math.nan, "0.99", None, True):
            case(f"{key}-{value!r}", key, **{key: value})
    for value in (-0.1, 1.0000001, 2.0, math.nan, math.inf, "0.5", None, True, [0.5]):
        case(f"credit-{value!r}", "forgetting_credit", forgetting_credit=value)
    case("variant", "variant", variant="fancy")
    case("safeguards-int", "safeguards", safeguards=1)
    case("safeguards-str", "safeguards", safeguards="True")
    case("cap-0", "P_theta_trace_cap", P_theta_trace_cap=0.0)
    case("cap-neg", "P_theta_trace_cap", P_theta_trace_cap=-3.0)
    case("cap-nan", "P_theta_trace_cap", P_theta_trace_cap=math.nan)
    case("R_x-asymmetric", "R_x", R_x=np.array([[0.1, 0.05], [0.0, 0.1]]))
    case("R_theta-indefinite", "R_theta", R_theta=np.diag([0.1, -0.1]))
    return cases


@pytest.mark.parametrize(("changes", "field"), _tampered_cases())
def test_tampered_snapshot_is_refused_naming_the_field(changes: dict[str, Any], field: str) -> None:
    original = warmed(2, 6)
    snapshot = original.snapshot()
    for key, value in changes.items():
        if value is KeyError:
            del snapshot[key]
        else:
            snapshot[key] = value
    with pytest.raises(SnapshotError) as info:
        WyNDAObserver.from_snapshot(snapshot)
    assert info.value.field == field
    assert field in str(info.value)
    assert_same_state(warmed(2, 6), original)  # the source is untouched as well


@pytest.mark.parametrize("data_", [None, [], "snapshot", 3, [("format", "wynda.observer")]])
def test_non_mapping_snapshot_is_refused(data_: Any) -> None:
    with pytest.raises(SnapshotError) as info:
        WyNDAObserver.from_snapshot(data_)
    assert info.value.field == "<root>"


def test_tampered_snapshot_with_unhashable_variant() -> None:
    snapshot = warmed().snapshot()
    snapshot["variant"] = ["paper"]
    with pytest.raises(SnapshotError) as info:
        WyNDAObserver.from_snapshot(snapshot)
    assert info.value.field == "variant"


# --------------------------------------------------------------------------- 5. bank vs single


def _mixed_plant(rng: np.random.Generator, n: int, p: int) -> WyNDAObserver:
    # R_x and R_theta must be definite (a singular one would stall the observer).
    R_x = random_spd(rng, n, 10.0 ** rng.uniform(-3, 0))
    return WyNDAObserver(
        n,
        p,
        lambda_x=float(rng.choice([1.0, rng.uniform(0.9, 1.0)])),
        lambda_theta=float(rng.choice([1.0, rng.uniform(0.95, 1.0)])),
        P_x0=random_spd(rng, n, 10.0 ** rng.uniform(-1, 1)),
        P_theta0=random_spd(rng, p, 10.0 ** rng.uniform(-1, 2)),
        R_x=R_x,
        R_theta=random_spd(rng, n, 10.0 ** rng.uniform(-3, 0)),
        x0_hat=rng.normal(size=n),
        theta0_hat=rng.normal(size=p),
        variant=str(rng.choice(["paper", "matlab"])),  # type: ignore[arg-type]
        safeguards=bool(rng.random() < 0.5),
        P_theta_trace_cap=None if rng.random() < 0.5 else float(rng.uniform(1.0, 50.0)),
    )


def _row(result: BankStepResult, r: int) -> dict[str, Any]:
    return {name: getattr(result, name)[r] for name in STATE_FIELDS}


def _max_relative_error(row: dict[str, Any], state: ObserverState) -> float:
    worst = 0.0
    for name in STATE_FIELDS:
        a = np.asarray(row[name], dtype=np.float64)
        b = np.asarray(getattr(state, name), dtype=np.float64)
        assert a.shape == b.shape, name
        scale = max(float(np.max(np.abs(b))), 1e-300)
        worst = max(worst, float(np.max(np.abs(a - b))) / scale)
    return worst


def _bit_identical(row: dict[str, Any], state: ObserverState) -> bool:
    return all(np.array_equal(row[name], getattr(state, name)) for name in STATE_FIELDS)


@pytest.fixture(scope="module")
def bank_versus_single() -> dict[str, Any]:
    """20 mixed plants, 300 bank steps over random subsets in random order, and references."""
    n, p, B, steps = 2, 6, 20, 300
    rng = np.random.default_rng(2024)
    plants = [_mixed_plant(rng, n, p) for _ in range(B)]
    bank = ObserverBank(n, p, capacity=4)  # grows on the way
    slots = [bank.add(plant) for plant in plants]
    references = dict(zip(slots, [plant.copy() for plant in plants], strict=True))
    worst, identical, rows, failures = 0.0, True, 0, 0
    for _ in range(steps):
        m = int(rng.integers(1, B + 1))
        chosen = rng.permutation(slots)[:m]
        Y = rng.normal(size=(m, n))
        Psi = 0.1 * rng.normal(size=(m, n, p))
        result = bank.step(chosen, Y, Psi)
        assert np.array_equal(result.slots, chosen)
        for r, slot in enumerate(chosen):
            rows += 1
            single_error: NumericalError | None = None
            try:
                state = references[int(slot)].step(Y[r], Psi[r])
            except NumericalError as error:
                single_error = error
            if single_error is not None:  # then the bank must refuse the row the same way
                failures += 1
                assert not result.ok[r]
                bank_error = result.errors[int(slot)]
                assert isinstance(bank_error, NumericalError)
                assert bank_error.reason == single_error.reason
                continue
            assert result.ok[r]
            row = _row(result, r)
            worst = max(worst, _max_relative_error(row, state))
            identical = identical and _bit_identical(row, state)
    final_equal = all(
        _snapshots_equal(bank.get(slot).snapshot(), references[slot].snapshot()) for slot in slots
    )
    return {
        "worst": worst,
        "identical": identical,
        "rows": rows,
        "failures": failures,
        "final_equal": final_equal,
        "bank": bank,
        "references": references,
    }


def _snapshots_equal(a: dict[str, Any], b: dict[str, Any]) -> bool:
    try:
        assert_same_state(a, b)
    except AssertionError:
        return False
    return True


def test_bank_matches_single_plant_steps_within_1e_12(bank_versus_single: dict[str, Any]) -> None:
    assert bank_versus_single["rows"] > 2000
    assert bank_versus_single["failures"] == 0  # the problem is benign: no row may fail
    assert bank_versus_single["worst"] <= 1e-12


def test_bank_matches_single_plant_steps_bit_for_bit(bank_versus_single: dict[str, Any]) -> None:
    # The docstrings promise bit-identity (one shared recursion); record it separately.
    assert bank_versus_single["identical"]
    assert bank_versus_single["final_equal"]


def test_bank_gamma_prior_is_the_gamma_each_step_started_from() -> None:
    """`Gamma_prior` (what the drift detector's score uses) is the plant's Γ before the step,
    bit for bit, on the kernel and on the reference path (safeguards off) alike; `Gamma`
    is the next step's."""
    n, p, B = 2, 6, 12
    rng = np.random.default_rng(31)
    bank = ObserverBank(n, p)
    plants = [_mixed_plant(rng, n, p) for _ in range(B)]
    assert {plant.safeguards for plant in plants} == {True, False}
    slots = [bank.add(plant) for plant in plants]
    previous = None
    for _ in range(4):
        before = np.array([bank.get(slot).Gamma for slot in slots])
        result = bank.step(slots, rng.normal(size=(B, n)), 0.1 * rng.normal(size=(B, n, p)))
        assert result.ok.all()
        assert np.array_equal(result.Gamma_prior, before)
        if previous is not None:
            assert np.array_equal(result.Gamma_prior, previous)
        assert not np.array_equal(result.Gamma, result.Gamma_prior)
        previous = result.Gamma.copy()


def test_bank_matches_single_plant_across_blocks() -> None:
    """More plants than one compiled block (64), all configurations mixed, (3, 10)."""
    n, p, B = 3, 10, 150
    rng = np.random.default_rng(77)
    plants = [_mixed_plant(rng, n, p) for _ in range(B)]
    bank = ObserverBank(n, p)
    slots = np.array([bank.add(plant) for plant in plants])
    for _ in range(15):
        order = rng.permutation(slots)
        Y = rng.normal(size=(B, n))
        Psi = 0.1 * rng.normal(size=(B, n, p))
        result = bank.step(order, Y, Psi)
        assert result.ok.all()
        for r, slot in enumerate(order):
            state = plants[int(slot)].step(Y[r], Psi[r])
            assert _max_relative_error(_row(result, r), state) <= 1e-12
            assert _bit_identical(_row(result, r), state), (int(slot), r)
    for slot in slots:
        assert_same_state(bank.get(int(slot)), plants[int(slot)])


def _small_bank(
    B: int = 6, n: int = 2, p: int = 6, seed: int = 31
) -> tuple[ObserverBank, list[int], dict[int, WyNDAObserver]]:
    rng = np.random.default_rng(seed)
    bank = ObserverBank(n, p)
    plants = [_mixed_plant(rng, n, p) for _ in range(B)]
    slots = [bank.add(plant) for plant in plants]
    Y, Psi = data(seed, 10, n, p)
    for k in range(10):  # some history in every plant
        bank.step(slots, np.repeat(Y[k][None], B, 0), np.repeat(Psi[k][None], B, 0))
    return bank, slots, {slot: bank.get(slot) for slot in slots}


def _bank_snapshots(bank: ObserverBank) -> dict[int, dict[str, Any]]:
    return {slot: bank.get(slot).snapshot() for slot in bank}


def test_bank_bad_rows_are_rejected_alone() -> None:
    n, p = 2, 6
    bank, slots, copies = _small_bank()
    order = [slots[4], slots[0], slots[3], slots[5], slots[1]]  # row index != slot
    rng = np.random.default_rng(32)
    Y = rng.normal(size=(5, n))
    Psi = 0.1 * rng.normal(size=(5, n, p))
    Y[2, 1] = np.nan  # row 2 → slots[3]
    Psi[3, 0, 4] = np.inf  # row 3 → slots[5]
    Psi[4] = 1e308  # row 4 → slots[1]: finite inputs whose update overflows...
    copies[slots[1]] = WyNDAObserver.from_snapshot(
        {**copies[slots[1]].snapshot(), "theta_hat": np.ones(p)}
    )
    bank.set(slots[1], copies[slots[1]])  # ...given θ̂ = 1
    before = _bank_snapshots(bank)
    result = bank.step(order, Y, Psi)
    assert result.ok.tolist() == [True, True, False, False, False]
    assert set(result.errors) == {slots[3], slots[5], slots[1]}
    y_error = result.errors[slots[3]]
    assert isinstance(y_error, InvalidArgumentError)
    assert y_error.argument == "Y[2]"
    assert "index 1" in y_error.received
    psi_error = result.errors[slots[5]]
    assert isinstance(psi_error, InvalidArgumentError)
    assert psi_error.argument == "Psi[3]"
    assert "(0, 4)" in psi_error.received
    overflow = result.errors[slots[1]]
    assert isinstance(overflow, NumericalError)
    assert overflow.reason == "not_finite_result"
    for r in (2, 3, 4):
        for name in STATE_FIELDS:
            assert np.isnan(getattr(result, name)[r]).all(), (r, name)
        assert_same_state(bank.get(order[r]), before[order[r]])  # the plant is untouched
        assert_same_state(bank.get(order[r]), copies[order[r]])
    for r in (0, 1):  # the good rows stepped exactly as they would alone
        alone = copies[order[r]].step(Y[r], Psi[r])
        assert _bit_identical(_row(result, r), alone)
        assert_same_state(bank.get(order[r]), copies[order[r]])
    assert_same_state(bank.get(slots[2]), before[slots[2]])  # not in the batch
    with pytest.raises(InvalidArgumentError) as info:
        result.raise_for_errors()
    assert info.value is y_error  # the first rejected row's error
    # The rejected plants step normally afterwards.
    Y2, Psi2 = data(33, 1, n, p)
    again = bank.step([slots[3]], Y2, Psi2)
    assert again.ok.all()
    assert _bit_identical(_row(again, 0), copies[slots[3]].step(Y2[0], Psi2[0]))


def test_bank_clean_step_has_no_errors() -> None:
    bank, slots, _ = _small_bank()
    Y, Psi = data(34, 1, 2, 6)
    result = bank.step(slots[:3], np.repeat(Y, 3, 0), np.repeat(Psi, 3, 0))
    assert result.ok.dtype == bool
    assert result.ok.all()
    assert result.errors == {}
    result.raise_for_errors()  # no-op
    assert result.x_hat.shape == (3, 2)
    assert result.K_theta.shape == (3, 6, 2)
    assert result.nis.shape == (3,)


def test_bank_batch_errors_change_no_plant() -> None:
    n, p = 2, 6
    bank, slots, _ = _small_bank()
    removed = slots[2]
    bank.remove(removed)
    live = [s for s in slots if s != removed]
    m = 3
    Y, Psi = np.zeros((m, n)), np.full((m, n, p), 0.1)
    ok3 = live[:3]
    cases = [
        ([live[0], 999, live[1]], Y, Psi, "slots[1]"),
        ([-1, live[0], live[1]], Y, Psi, "slots[0]"),
        ([live[0], live[1], removed], Y, Psi, "slots[2]"),
        ([live[0], live[1], live[0]], Y, Psi, "slots"),
        (np.array([ok3]), Y, Psi, "slots"),  # 2-D
        (np.array(ok3, dtype=float), Y, Psi, "slots"),
        (np.array([True, False, True]), Y, Psi, "slots"),
        (ok3, np.zeros((m, n + 1)), Psi, "Y"),
        (ok3, np.zeros((m + 1, n)), Psi, "Y"),
        (ok3, np.zeros(n), Psi, "Y"),
        (ok3, Y.astype(complex), Psi, "Y"),
        (ok3, Y, np.zeros((m, n)), "Psi"),
        (ok3, Y, np.zeros((m, n, p + 1)), "Psi"),
        (ok3, Y, np.zeros((m, 1, p)), "Psi"),  # must not broadcast
        (ok3, Y, np.zeros((n, p)), "Psi"),
        (ok3, Y, Psi.astype(object), "Psi"),
    ]
    before = _bank_snapshots(bank)
    for chosen, Y_, Psi_, argument in cases:
        with pytest.raises(InvalidArgumentError) as info:
            bank.step(chosen, Y_, Psi_)
        assert info.value.argument == argument, (chosen, argument)
        after = _bank_snapshots(bank)
        assert after.keys() == before.keys()
        for slot in before:
            assert_same_state(before[slot], after[slot])


def test_bank_empty_step() -> None:
    bank, _, _ = _small_bank()
    before = _bank_snapshots(bank)
    result = bank.step([], np.zeros((0, 2)), np.zeros((0, 2, 6)))
    assert result.slots.shape == (0,)
    assert result.ok.shape == (0,)
    assert result.x_hat.shape == (0, 2)
    for slot, snapshot in before.items():
        assert_same_state(bank.get(slot), snapshot)


def test_bank_add_remove_get_set() -> None:
    n, p = 2, 6
    bank = ObserverBank(n, p, capacity=4)
    assert len(bank) == 0
    assert list(bank) == []
    with pytest.raises(InvalidArgumentError) as info:
        bank.add(make(3, 10))
    assert info.value.argument == "observer"
    with pytest.raises(InvalidArgumentError) as info:
        bank.add(make(2, 5))
    assert info.value.argument == "observer"
    with pytest.raises(InvalidArgumentError) as info:
        bank.add("not an observer")  # type: ignore[arg-type]
    assert info.value.argument == "observer"
    assert len(bank) == 0
    plants = [warmed(n, p, seed=s) for s in range(3)]
    slots = [bank.add(plant) for plant in plants]
    assert len(set(slots)) == 3
    assert len(bank) == 3
    assert sorted(bank) == sorted(slots)
    assert all(s in bank for s in slots)
    for plant, slot in zip(plants, slots, strict=True):
        assert_same_state(bank.get(slot), plant)
    bank.remove(slots[1])
    assert slots[1] not in bank
    assert len(bank) == 2
    for bad in (slots[1], 99, -1, "0", 1.0):
        with pytest.raises(InvalidArgumentError) as info:
            bank.get(bad)  # type: ignore[arg-type]
        assert info.value.argument == "slot"
        with pytest.raises(InvalidArgumentError):
            bank.remove(bad)  # type: ignore[arg-type]
    reused = bank.add(plants[1])
    assert reused == slots[1]  # remove then add reuses the slot
    assert_same_state(bank.get(reused), plants[1])
    # set overwrites with a copy; a wrong shape is refused and changes nothing.
    bank.set(slots[0], plants[2])
    assert_same_state(bank.get(slots[0]), plants[2])
    before = _bank_snapshots(bank)
    with pytest.raises(InvalidArgumentError) as info:
        bank.set(slots[0], make(3, 10))
    assert info.value.argument == "observer"
    with pytest.raises(InvalidArgumentError):
        bank.set(77, plants[0])
    for slot, snapshot in before.items():
        assert_same_state(bank.get(slot), snapshot)
    # The bank holds copies: mutating the added/set observer changes nothing in it.
    plants[2].run(*data(40, 5, n, p))
    for slot, snapshot in before.items():
        assert_same_state(bank.get(slot), snapshot)


def test_bank_grows_without_losing_any_plant() -> None:
    n, p = 3, 10
    bank = ObserverBank(n, p, capacity=2)
    rng = np.random.default_rng(41)
    slots: list[int] = []
    references: dict[int, WyNDAObserver] = {}
    for i in range(11):
        before = _bank_snapshots(bank)
        capacity = bank.capacity
        plant = _mixed_plant(rng, n, p)
        slot = bank.add(plant)
        assert slot not in slots
        slots.append(slot)
        references[slot] = plant
        if i:
            assert bank.capacity >= capacity
        for old, snapshot in before.items():
            assert_same_state(bank.get(old), snapshot)
        # Step everyone once so states are not just the initial ones.
        Y = rng.normal(size=(len(slots), n))
        Psi = 0.1 * rng.normal(size=(len(slots), n, p))
        result = bank.step(slots, Y, Psi)
        assert result.ok.all()
        for r, s in enumerate(slots):
            references[s].step(Y[r], Psi[r])
    assert bank.capacity >= 11
    assert len(bank) == 11
    for slot in slots:
        assert_same_state(bank.get(slot), references[slot])


def test_bank_get_returns_an_independent_copy() -> None:
    bank, slots, _ = _small_bank()
    before = _bank_snapshots(bank)
    copy = bank.get(slots[0])
    copy.run(*data(42, 8, 2, 6))
    copy.inject_feedforward(np.ones(2))
    for name in ("x_pred", "P_theta", "Gamma"):
        fill_garbage(getattr(copy, name))
    for slot, snapshot in before.items():
        assert_same_state(bank.get(slot), snapshot)
    assert bank.get(slots[0]) is not bank.get(slots[0])


def test_bank_results_are_fresh_arrays() -> None:
    bank, slots, copies = _small_bank()
    Y, Psi = data(43, 2, 2, 6)
    m = len(slots)
    result = bank.step(slots, np.repeat(Y[:1], m, 0), np.repeat(Psi[:1], m, 0))
    for name in (*STATE_FIELDS, "ok", "slots"):
        value = getattr(result, name)
        if value.dtype == np.float64:
            fill_garbage(value)
        else:
            value[...] = 0
    for slot in slots:
        copies[slot].step(Y[0], Psi[0])
        assert_same_state(bank.get(slot), copies[slot])


def test_bank_bytes_per_plant_accounts_for_the_state() -> None:
    for n, p in SHAPES:
        bank = ObserverBank(n, p)
        snapshot = make(n, p).snapshot()
        entries = sum(v.size for v in snapshot.values() if isinstance(v, np.ndarray))
        assert bank.bytes_per_plant >= 8 * entries
        assert bank.bytes_per_plant < 8 * (entries + 32)  # no hidden per-plant buffers


def test_bank_constructor_validates() -> None:
    for kwargs, argument in (
        ({"n_states": 0, "n_params": 6}, "n_states"),
        ({"n_states": 2, "n_params": True}, "n_params"),
        ({"n_states": 2, "n_params": 6, "capacity": 0}, "capacity"),
    ):
        with pytest.raises(InvalidArgumentError) as info:
            ObserverBank(**kwargs)
        assert info.value.argument == argument


def test_bank_set_refuses_a_non_observer() -> None:
    bank, slots, _ = _small_bank()
    with pytest.raises(InvalidArgumentError) as info:
        bank.set(slots[0], "not an observer")  # type: ignore[arg-type]
    assert info.value.argument == "observer"


def test_bank_refuses_bool_slots_everywhere() -> None:
    bank, slots, _ = _small_bank()
    assert 1 in slots
    with pytest.raises(InvalidArgumentError):
        bank.get(True)


# --------------------------------------------------------------------------- 6. health


@pytest.fixture(scope="module")
def lorenz() -> tuple[np.ndarray, np.ndarray, float]:
    trajectory = get_system("lorenz").simulate(n_steps=500)
    Psi = trajectory.library.psi_batch(trajectory.y, None, dt=trajectory.dt)
    return np.array(trajectory.y), Psi, trajectory.dt


def test_health_of_a_fresh_observer() -> None:
    for n, p in SHAPES:
        report = make(n, p).health()
        assert isinstance(report, HealthReport)
        assert report.ok
        assert report.problems == ()
        assert report.finite
        assert report.P_theta_trace == pytest.approx(2.0 * p)


def _lorenz_observer(lorenz: tuple[np.ndarray, np.ndarray, float], **options: Any
                     ) -> WyNDAObserver:
    Y, Psi, dt = lorenz
    n, p = Psi.shape[1:]
    return WyNDAObserver(
        n, p, 1.0, 0.999, np.eye(n), 1e-3 / dt**2 * np.eye(p), 1e-2 * np.eye(n),
        1e-1 * np.eye(n), Y[0], np.zeros(p), **options,
    )


@pytest.mark.parametrize("variant", ["paper", "matlab"])
def test_health_after_a_lorenz_run_with_safeguards(
    lorenz: tuple[np.ndarray, np.ndarray, float], variant: str
) -> None:
    Y, Psi, _ = lorenz
    observer = _lorenz_observer(lorenz, variant=variant)
    history = observer.run(Y, Psi)
    report = observer.health()
    assert report.ok, report.problems
    assert report.P_x_asymmetry == 0.0  # symmetrised exactly
    assert report.P_theta_asymmetry == 0.0
    assert report.P_theta_trace <= observer.P_theta_trace_cap * (1 + 1e-12)
    assert np.isfinite(history.theta_hat).all()
    assert ((history.forgetting > 0.0) & (history.forgetting <= 1.0)).all()


def test_plain_recursion_reports_lambda_as_forgetting(
    lorenz: tuple[np.ndarray, np.ndarray, float],
) -> None:
    Y, Psi, _ = lorenz
    observer = _lorenz_observer(lorenz, safeguards=False)
    history = observer.run(Y[:100], Psi[:100])
    assert (history.forgetting == 0.999).all()
    assert observer.health().P_theta_trace_cap == math.inf  # no cap without safeguards


def test_trace_cap_holds_after_every_safeguarded_step() -> None:
    n, p = 3, 10
    observer = make(n, p, lambda_theta=0.9, P_theta0=0.5 * np.eye(p), P_theta_trace_cap=6.0)
    Y, Psi = data(50, 200, n, p)
    for k in range(200):
        prior = observer.x_pred
        state = observer.step(Y[k], Psi[k])
        assert np.array_equal(state.innovation, Y[k] - prior)
        assert np.trace(state.P_theta) <= 6.0 * (1 + 1e-12)
        assert 0.9 * (1 - 1e-15) <= state.forgetting <= 1.0  # λθ up to rounding
        assert np.array_equal(state.theta_pred, state.theta_hat)
        assert np.array_equal(state.theta_std, np.sqrt(np.diag(state.P_theta)))
        assert np.array_equal(state.P_theta, observer.P_theta)  # "for the next step"
        assert np.array_equal(state.P_x, observer.P_x)
        assert np.array_equal(state.Gamma, observer.Gamma)
        assert np.array_equal(state.x_pred, observer.x_pred)
        assert np.array_equal(state.theta_hat, observer.theta_hat)


def test_a_cap_below_the_prior_trace_shrinks_P_theta_at_once() -> None:
    observer = make(2, 6, P_theta0=2.0 * np.eye(6), P_theta_trace_cap=3.0)  # trace 12 > 3
    Y, Psi = data(52, 30, 2, 6)
    for k in range(30):
        observer.step(Y[k], Psi[k])
        assert np.trace(observer.P_theta) <= 3.0 * (1 + 1e-12)
    assert observer.health().ok


def test_forgetting_exceeds_one_exactly_when_the_cap_shrinks_p_theta() -> None:
    n, p = 3, 10
    observer = make(n, p, lambda_theta=0.9, P_theta0=2.0 * np.eye(p), P_theta_trace_cap=5.0)
    Y, Psi = data(50, 1, n, p)
    state = observer.step(Y[0], Psi[0])
    assert state.forgetting > 1.0
    assert np.trace(state.P_theta) == pytest.approx(5.0, rel=1e-12)


def test_health_reports_a_cap_violation() -> None:
    observer = make(2, 6)  # cap = trace(P_theta0) = 12
    snapshot = observer.snapshot()
    snapshot["P_theta"] = 10.0 * np.eye(6)  # trace 60 > 12
    violating = WyNDAObserver.from_snapshot(snapshot)
    report = violating.health()
    assert not report.ok
    assert report.P_theta_trace == 60.0
    assert report.P_theta_trace_cap == 12.0
    assert len(report.problems) == 1
    assert "cap" in report.problems[0]
    # Without safeguards there is no cap to violate.
    unguarded = WyNDAObserver.from_snapshot({**snapshot, "safeguards": False})
    assert unguarded.health().ok
    # One safeguarded step brings the trace back under the cap.
    Y, Psi = data(51, 1, 2, 6)
    violating.step(Y[0], Psi[0])
    assert np.trace(violating.P_theta) <= 12.0 * (1 + 1e-12)
    assert violating.health().ok


def test_health_reports_lost_definiteness_and_asymmetry() -> None:
    snapshot = make(2, 6).snapshot()
    bad_px = WyNDAObserver.from_snapshot({**snapshot, "P_x": np.diag([1.0, -1.0])})
    assert any("P_x not positive definite" in s for s in bad_px.health().problems)
    asymmetric = snapshot["P_theta"].copy()
    asymmetric[0, 1] = 0.5
    bad_pt = WyNDAObserver.from_snapshot({**snapshot, "P_theta": asymmetric})
    assert any("P_theta asymmetric" in s for s in bad_pt.health().problems)
    indefinite = WyNDAObserver.from_snapshot(
        {**snapshot, "P_theta": np.diag([1.0, 1.0, -1.0, 1.0, 1.0, 1.0])}
    )
    assert any("positive semidefinite" in s for s in indefinite.health().problems)
