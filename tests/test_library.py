"""Tests of schemas.library: the term grammar, the library model, Ψ and the printer."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pydantic
import pytest

from schemas import CandidateLibrary, LibraryError, default_names, polynomial_terms
from schemas.library import _Factor, _parse_term

STATES = ("x1", "x2", "x3")
INPUTS = ("u",)


def lib_of(*equations: tuple[str, ...], inputs: tuple[str, ...] = INPUTS) -> CandidateLibrary:
    """A library over x1..xn (n = len(equations)) and the given inputs."""
    return CandidateLibrary.from_spec(
        {
            "states": default_names("x", len(equations)),
            "inputs": inputs,
            "equations": equations,
        }
    )


def single_term(term: str) -> str:
    """The canonical name of ``term`` in a 3-state, 1-input library."""
    lib = lib_of((term,), ("x2",), ("x3",))
    return lib.equations[0][0]


# --------------------------------------------------------------------------------------------
# Parsing and canonicalisation
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("spelling", "canonical"),
    [
        ("1", "1"),
        (" 1 ", "1"),
        ("x1", "x1"),
        ("u", "u"),
        ("x1^3", "x1^3"),
        (" x1 ^ 3 ", "x1^3"),
        ("x1^1", "x1"),
        ("x1^8", "x1^8"),
        ("x1*x2", "x1*x2"),
        ("x2*x1", "x1*x2"),
        ("x1^2*u", "x1^2*u"),
        ("u*x1^2", "x1^2*u"),
        ("x1*x1", "x1^2"),
        ("x1^2*x1^3", "x1^5"),
        ("x2 * x1 * x1", "x1^2*x2"),
        ("sin(x1)", "sin(x1)"),
        ("cos( x2 )", "cos(x2)"),
        ("abs(u)", "abs(u)"),
        ("sin(x1)^2", "sin(x1)^2"),
        ("sin(x1)*sin(x1)", "sin(x1)^2"),
        ("x3/x1", "x3/x1"),
        ("(x3/x1)", "x3/x1"),
        ("(x3/x1)^1", "x3/x1"),
        ("(x3/x1)^2", "(x3/x1)^2"),
        ("( x3 / x1 ) ^ 2", "(x3/x1)^2"),
        ("x3/x1*x3/x1", "(x3/x1)^2"),
        ("x1/x3", "x1/x3"),
        ("sin(x2)*x1", "x1*sin(x2)"),
        ("abs(x1)*cos(x1)*sin(x1)*x3/x2*x1", "x1*x3/x2*sin(x1)*cos(x1)*abs(x1)"),
        ("cos(u)*cos(x1)", "cos(x1)*cos(u)"),
    ],
)
def test_term_canonical_name(spelling: str, canonical: str) -> None:
    assert single_term(spelling) == canonical
    # The canonical name is a fixed point.
    assert single_term(canonical) == canonical


def test_parsed_structure_is_canonical_tuple_of_factors() -> None:
    parsed = _parse_term("sin(x2)*x2*u^2*x1^2*(x3/x1)^3", STATES, INPUTS, "t")
    assert parsed == (
        _Factor("var", (0,), 2),
        _Factor("var", (1,), 1),
        _Factor("var", (3,), 2),
        _Factor("ratio", (2, 0), 3),
        _Factor("sin", (1,), 1),
    )
    assert _parse_term("1", STATES, INPUTS, "t") == ()
    assert _parse_term("x1*x2", STATES, INPUTS, "t") == _parse_term("x2*x1", STATES, INPUTS, "t")


def test_library_stores_canonical_names_and_spellings_compare_equal() -> None:
    a = lib_of(("x2*x1", "sin(x2)*x1"), ("1",))
    b = lib_of(("x1*x2", "x1*sin(x2)"), ("1",))
    assert a.equations == (("x1*x2", "x1*sin(x2)"), ("1",))
    assert a == b
    assert hash(a) == hash(b)
    assert a != lib_of(("x1*x2", "x1*cos(x2)"), ("1",))


@pytest.mark.parametrize(
    ("first", "second"),
    [
        ("x1*x2", "x2*x1"),
        ("x1^2", "x1*x1"),
        ("x1", "x1^1"),
        ("x3/x1", "(x3/x1)"),
        ("sin(x1)^2", "sin(x1)*sin(x1)"),
        ("1", " 1"),
        ("x1*sin(x2)", "sin(x2) * x1"),
    ],
)
def test_duplicate_terms_within_an_equation_are_rejected(first: str, second: str) -> None:
    with pytest.raises(LibraryError) as info:
        lib_of(("x1",), ("x2", first, second), ("x3",))
    assert info.value.argument == "equations[1][2]"
    assert info.value.received == repr(second)


def test_same_term_in_different_equations_is_allowed() -> None:
    lib = lib_of(("x1*x2",), ("x2*x1",))
    assert lib.term_names == ("x1*x2", "x1*x2")
    assert lib.qualified_names == ("x1':x1*x2", "x2':x1*x2")


# --------------------------------------------------------------------------------------------
# Errors in the spec
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [
        "",
        "   ",
        "x9",  # unknown variable
        "X1",  # names are case-sensitive
        "tan(x1)",  # unknown function
        "sin",  # a function without argument
        "sin()",
        "sin(x1",
        "sin(x1*x2)",  # a function takes one variable
        "sin(sin(x1))",
        "x1^0",  # power out of range
        "x1^9",
        "x1^-1",
        "x1^1.5",
        "x1^x2",
        "x1^",
        "x1^4*x1^5",  # merged power out of range
        "x1**2",
        "x1*",
        "*x1",
        "x1 x2",
        "2*x1",  # coefficients are not written
        "2",
        "0",
        "1*x1",
        "1.0",
        "x1/x2^2",  # ambiguous: needs parentheses
        "x1/x1",  # ratio of a variable by itself
        "(x1)",
        "(x1/x2",
        "(x1*x2)/x3",
        "x1/(x2)",
        "x1/2",
        "x1+x2",
        "x1-x2",
        "-x1",
        "__import__('os')",
        "x1; x2",
        "x1)",
    ],
)
def test_bad_terms_raise_library_error_naming_the_term(bad: str) -> None:
    with pytest.raises(LibraryError) as info:
        lib_of(("x1",), ("x2", "x1", bad), ("x3",))
    err = info.value
    assert err.argument == "equations[1][2]"
    assert err.received == repr(bad)
    assert "over states ('x1', 'x2', 'x3') and inputs ('u',)" in err.expected


def test_direct_construction_wraps_library_error_in_validation_error() -> None:
    with pytest.raises(pydantic.ValidationError) as info:
        CandidateLibrary(states=("x1",), equations=(("x9",),))
    cause = info.value.errors()[0]["ctx"]["error"]
    assert isinstance(cause, LibraryError)
    assert cause.argument == "equations[0][0]"


def good_spec(**changes: Any) -> dict[str, Any]:
    spec: dict[str, Any] = {
        "states": ["x1", "x2"],
        "inputs": ["u"],
        "equations": [["x1"], ["x2"]],
    }
    spec.update(changes)
    return spec


@pytest.mark.parametrize(
    ("spec", "argument"),
    [
        (good_spec(states=["x1", "1x"]), "states[1]"),
        (good_spec(states=["x1", "x-2"]), "states[1]"),
        (good_spec(states=["x1", ""]), "states[1]"),
        (good_spec(states=["x1", "a" * 33]), "states[1]"),
        (good_spec(states=["x1", "sin"]), "states[1]"),
        (good_spec(states=["x1", "x1"]), "states[1]"),
        (good_spec(states=[], equations=[]), "states"),
        (good_spec(states=["x1", 2]), "states[1]"),
        (good_spec(states="x1"), "states"),
        (good_spec(inputs=["x2"]), "inputs[0]"),
        (good_spec(inputs=["u", "u"]), "inputs[1]"),
        (good_spec(inputs=["abs"]), "inputs[0]"),
        (good_spec(equations=[["x1"]]), "equations"),
        (good_spec(equations=[["x1"], ["x2"], ["u"]]), "equations"),
        (good_spec(equations=[["x1"], []]), "equations[1]"),
        (good_spec(equations=[["x1"], "x2"]), "equations[1]"),
        (good_spec(equations=[["x1"], ["x2", 3]]), "equations[1][1]"),
        (good_spec(equations=[["x1"], ["x2", b"x1"]]), "equations[1][1]"),
        (good_spec(terms=[]), "terms"),
        ({"states": ["x1"]}, "equations"),
    ],
)
def test_bad_specs_raise_library_error(spec: dict[str, Any], argument: str) -> None:
    with pytest.raises(LibraryError) as info:
        CandidateLibrary.from_spec(spec)
    assert info.value.argument == argument


def test_from_spec_needs_a_mapping() -> None:
    with pytest.raises(LibraryError) as info:
        CandidateLibrary.from_spec([("states", ["x1"])])  # type: ignore[arg-type]
    assert info.value.argument == "spec"


def test_states_default_to_x1_to_xn() -> None:
    lib = CandidateLibrary(equations=(("x1", "x2"), ("x1",)))
    assert lib.states == ("x1", "x2")
    assert lib.inputs == ()
    assert CandidateLibrary.from_spec({"equations": [["x1"]]}).states == ("x1",)


def test_library_is_frozen_and_forbids_extra_fields() -> None:
    lib = lib_of(("x1",))
    with pytest.raises(pydantic.ValidationError):
        lib.states = ("y",)  # type: ignore[misc]
    with pytest.raises(pydantic.ValidationError):
        CandidateLibrary(equations=(("x1",),), dt=0.1)  # type: ignore[call-arg]


def test_model_copy_with_update_revalidates_and_recompiles() -> None:
    lib = lib_of(("x1",), inputs=())
    changed = lib.model_copy(update={"equations": (("x1^2",),)})
    assert changed.term_names == ("x1^2",)
    assert changed.features(np.array([[3.0]]))[0, 0] == 9.0
    assert lib.features(np.array([[3.0]]))[0, 0] == 3.0
    with pytest.raises(pydantic.ValidationError):
        lib.model_copy(update={"equations": (("x9",),)})


# --------------------------------------------------------------------------------------------
# Polynomial libraries and names
# --------------------------------------------------------------------------------------------


def test_default_names() -> None:
    assert default_names("x", 3) == ("x1", "x2", "x3")
    assert default_names("u", 0) == ()
    with pytest.raises(LibraryError) as info:
        default_names("x", -1)
    assert info.value.argument == "count"
    with pytest.raises(LibraryError) as info:
        default_names("1x", 2)
    assert info.value.argument == "prefix"


def test_polynomial_terms_graded_order() -> None:
    assert polynomial_terms(("x1", "x2"), 2) == ("1", "x1", "x2", "x1^2", "x1*x2", "x2^2")
    assert polynomial_terms(("x1", "x2"), 2, include_constant=False) == (
        "x1",
        "x2",
        "x1^2",
        "x1*x2",
        "x2^2",
    )
    assert polynomial_terms(("a", "b"), 3, include_constant=False)[-4:] == (
        "a^3",
        "a^2*b",
        "a*b^2",
        "b^3",
    )
    assert polynomial_terms(("x1",), 0) == ("1",)
    with pytest.raises(LibraryError) as info:
        polynomial_terms(("x1",), 9)
    assert info.value.argument == "degree"
    with pytest.raises(LibraryError) as info:
        polynomial_terms(("x1", "x1"), 2)
    assert info.value.argument == "names[1]"


def test_polynomial_two_states_degree_two() -> None:
    lib = CandidateLibrary.polynomial(2, degree=2)
    expected = ("1", "x1", "x2", "x1^2", "x1*x2", "x2^2")
    assert lib.equations == (expected, expected)
    assert lib.states == ("x1", "x2")
    assert lib.inputs == ()
    assert lib.n_params == 12


def test_polynomial_with_inputs_and_names() -> None:
    lib = CandidateLibrary.polynomial(2, 1, degree=1, include_constant=False)
    assert lib.inputs == ("u1",)
    assert lib.equations[0] == ("x1", "x2", "u1")
    named = CandidateLibrary.polynomial(1, 1, degree=2, state_names=("theta",), input_names=("u",))
    assert named.equations == (("1", "theta", "u", "theta^2", "theta*u", "u^2"),)


@pytest.mark.parametrize(
    ("kwargs", "argument"),
    [
        ({"n_states": 0}, "n_states"),
        ({"n_states": True}, "n_states"),
        ({"n_states": 2, "n_inputs": -1}, "n_inputs"),
        ({"n_states": 2, "degree": -1}, "degree"),
        ({"n_states": 2, "degree": 9}, "degree"),
        ({"n_states": 2, "degree": 0, "include_constant": False}, "degree"),
        ({"n_states": 2, "state_names": ("a",)}, "state_names"),
        ({"n_states": 2, "state_names": ("a", "a")}, "state_names[1]"),
        (
            {"n_states": 1, "n_inputs": 1, "state_names": ("a",), "input_names": ("a",)},
            "input_names[0]",
        ),
    ],
)
def test_polynomial_bad_arguments(kwargs: dict[str, Any], argument: str) -> None:
    with pytest.raises(LibraryError) as info:
        CandidateLibrary.polynomial(**kwargs)
    assert info.value.argument == argument


LORENZ_TERMS = ("1", "x1", "x2", "x3", "x1^2", "x1*x2", "x1*x3", "x2^2", "x2*x3", "x3^2")


def test_lorenz_library_sizes_names_and_slices() -> None:
    lib = CandidateLibrary.polynomial(3, degree=2, include_constant=True)
    assert lib.equations == (LORENZ_TERMS,) * 3
    assert lib.n_states == 3
    assert lib.n_inputs == 0
    assert lib.n_params == 30
    assert lib.terms_per_equation == (10, 10, 10)
    assert lib.term_names == LORENZ_TERMS * 3
    assert lib.slices == (slice(0, 10), slice(10, 20), slice(20, 30))
    assert lib.qualified_names[0] == "x1':1"
    assert lib.qualified_names[11] == "x2':x1"
    assert lib.qualified_names[29] == "x3':x3^2"


def test_slices_of_unequal_equations() -> None:
    lib = lib_of(("x1",), ("1", "x1", "x2"), ("u",))
    assert lib.terms_per_equation == (1, 3, 1)
    assert lib.slices == (slice(0, 1), slice(1, 4), slice(4, 5))
    assert lib.qualified_names == ("x1':x1", "x2':1", "x2':x1", "x2':x2", "x3':u")


# --------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------


def test_psi_block_diagonal_with_dt_folded_in() -> None:
    lib = CandidateLibrary.from_spec(
        {
            "states": ["x1", "x2"],
            "inputs": ["u"],
            "equations": [["x1", "x2"], ["1", "x1*u", "x2^2"]],
        }
    )
    psi = lib.psi(np.array([2.0, 3.0]), np.array([5.0]), dt=0.5)
    expected = np.array(
        [
            [0.5 * 2.0, 0.5 * 3.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.5 * 1.0, 0.5 * 10.0, 0.5 * 9.0],
        ]
    )
    assert psi.shape == (2, 5)
    assert psi.dtype == np.float64
    np.testing.assert_array_equal(psi, expected)
    # Lists and integers are accepted.
    np.testing.assert_array_equal(lib.psi([2, 3], [5], dt=0.5), expected)


def test_psi_off_diagonal_blocks_are_exactly_zero() -> None:
    lib = CandidateLibrary.polynomial(3, 1, degree=2)
    rng = np.random.default_rng(7)
    Psi = lib.psi_batch(rng.uniform(0.5, 2.0, (20, 3)), rng.uniform(0.5, 2.0, (20, 1)), dt=0.01)
    for i, sl in enumerate(lib.slices):
        block = np.zeros(lib.n_params, dtype=bool)
        block[sl] = True
        assert np.all(Psi[:, i, ~block] == 0.0)
        assert np.all(Psi[:, i, block] != 0.0)


def test_psi_equals_dt_times_features() -> None:
    lib = lib_of(("x1", "sin(x2)"), ("x3/x1", "u^3"), ("1", "cos(x3)*x1"))
    rng = np.random.default_rng(3)
    Y = rng.uniform(0.5, 2.0, (50, 3))
    U = rng.standard_normal((50, 1))
    F = lib.features(Y, U)
    Psi = lib.psi_batch(Y, U, dt=0.02)
    for i, sl in enumerate(lib.slices):
        np.testing.assert_array_equal(Psi[:, i, sl], 0.02 * F[:, sl])


MIXED_EQUATIONS = (
    ("1", "x1", "sin(x1)", "cos(x2)^2", "x1^3"),
    ("abs(u)^3", "(x3/x1)^2", "x1^2*x2", "x1*sin(x2)"),
    ("x3/x1", "abs(x2)", "u*cos(x3)", "(x2/u)^3*x1"),
)


def test_psi_is_bit_identical_to_a_one_row_psi_batch() -> None:
    lib = lib_of(*MIXED_EQUATIONS)
    y = np.array([0.37, -1.73, 2.91])
    u = np.array([-0.61])
    single = lib.psi(y, u, dt=0.013)
    batch = lib.psi_batch(y[None, :], u[None, :], dt=0.013)
    assert batch.shape == (1, 3, lib.n_params)
    assert single.tobytes() == batch[0].tobytes()


def test_psi_is_bit_identical_to_every_row_of_a_batch() -> None:
    lib = lib_of(*MIXED_EQUATIONS)
    rng = np.random.default_rng(11)
    Y = rng.uniform(0.1, 3.0, (257, 3)) * rng.choice([-1.0, 1.0], (257, 3))
    U = rng.uniform(0.1, 3.0, (257, 1))
    batch = lib.psi_batch(Y, U, dt=0.01)
    for k in range(Y.shape[0]):
        assert lib.psi(Y[k], U[k], dt=0.01).tobytes() == batch[k].tobytes()


def test_features_match_direct_numpy_formulas() -> None:
    lib = lib_of(*MIXED_EQUATIONS)
    Y = np.array([[0.3, -1.7, 2.5], [1.1, 0.2, -0.4], [-2.2, 3.3, 0.9]])
    U = np.array([[-2.0], [0.7], [1.3]])
    x1, x2, x3, u = Y[:, 0], Y[:, 1], Y[:, 2], U[:, 0]
    c2 = np.cos(x2)
    au = np.abs(u)
    r31 = x3 / x1
    r2u = x2 / u
    expected = np.column_stack(
        [
            np.ones(3),
            x1,
            np.sin(x1),
            c2 * c2,
            x1 * x1 * x1,
            au * au * au,
            r31 * r31,
            x1 * x1 * x2,
            x1 * np.sin(x2),
            r31,
            np.abs(x2),
            u * np.cos(x3),
            x1 * (r2u * r2u * r2u),
        ]
    )
    F = lib.features(Y, U)
    assert F.shape == (3, 13)
    assert F.dtype == np.float64
    assert F.flags.c_contiguous
    np.testing.assert_array_equal(F, expected)
    assert lib.term_names[12] == "x1*(x2/u)^3"


def test_features_on_hand_computed_values() -> None:
    lib = lib_of(("1", "x1^2*x2", "(x3/x1)^2", "abs(x2)^3", "x3/x1"), ("x2",), ("x3",), inputs=())
    F = lib.features(np.array([[2.0, -3.0, 5.0]]))
    np.testing.assert_array_equal(F, [[1.0, -12.0, 6.25, 27.0, 2.5, -3.0, 5.0]])
    np.testing.assert_allclose(
        lib_of(("sin(x1)", "cos(x1)^2"), inputs=()).features([[np.pi / 2]]),
        [[1.0, np.cos(np.pi / 2) ** 2]],
        rtol=0,
        atol=1e-15,
    )


def test_powers_and_products_evaluate_left_to_right() -> None:
    lib = lib_of(("x1^7", "sin(x1)^5", "x1*x2*x3", "x1^2*x2^3*u"), ("x2",), ("x3",))
    rng = np.random.default_rng(5)
    Y = rng.uniform(0.5, 1.5, (1000, 3))
    U = rng.uniform(0.5, 1.5, (1000, 1))
    F = lib.features(Y, U)
    x, y, z, u = Y[:, 0], Y[:, 1], Y[:, 2], U[:, 0]
    s = np.sin(x)
    np.testing.assert_array_equal(F[:, 0], x * x * x * x * x * x * x)
    np.testing.assert_array_equal(F[:, 1], s * s * s * s * s)
    np.testing.assert_array_equal(F[:, 2], (x * y) * z)
    np.testing.assert_array_equal(F[:, 3], ((x * x) * (y * y * y)) * u)
    # The order matters in float64, so the checks above can fail: another order differs.
    assert np.any(F[:, 2] != x * (y * z))


def test_features_of_an_empty_batch() -> None:
    lib = CandidateLibrary.polynomial(2)
    assert lib.features(np.zeros((0, 2))).shape == (0, 12)
    assert lib.psi_batch(np.zeros((0, 2)), dt=0.1).shape == (0, 2, 12)


def test_inputs_may_be_empty_arrays_without_inputs() -> None:
    lib = CandidateLibrary.polynomial(2)
    Y = np.array([[1.0, 2.0]])
    np.testing.assert_array_equal(lib.features(Y, np.zeros((1, 0))), lib.features(Y))
    np.testing.assert_array_equal(lib.psi(Y[0], np.zeros(0), dt=0.1), lib.psi(Y[0], dt=0.1))


# --------------------------------------------------------------------------------------------
# Errors in the data
# --------------------------------------------------------------------------------------------


@pytest.fixture
def lib3u() -> CandidateLibrary:
    return CandidateLibrary.polynomial(3, 1, degree=1)


@pytest.mark.parametrize(
    ("y", "u", "argument"),
    [
        (np.zeros((1, 3)), np.zeros(1), "y"),  # no broadcasting of a row
        (np.zeros(2), np.zeros(1), "y"),
        (np.zeros(4), np.zeros(1), "y"),
        (1.0, np.zeros(1), "y"),
        (np.zeros(3), np.zeros((1, 1)), "u"),
        (np.zeros(3), np.zeros(2), "u"),
        (np.zeros(3), 1.0, "u"),
        (np.zeros(3), None, "u"),
        (["a", "b", "c"], np.zeros(1), "y"),
        (np.zeros(3, dtype=complex), np.zeros(1), "y"),
        (np.zeros(3, dtype=bool), np.zeros(1), "y"),
        (np.array([1.0, None, 2.0], dtype=object), np.zeros(1), "y"),
        ([[1.0], [2.0, 3.0]], np.zeros(1), "y"),
    ],
)
def test_psi_rejects_wrong_shapes_and_types(
    lib3u: CandidateLibrary, y: Any, u: Any, argument: str
) -> None:
    with pytest.raises(LibraryError) as info:
        lib3u.psi(y, u, dt=0.1)
    assert info.value.argument == argument


@pytest.mark.parametrize(
    ("Y", "U", "argument"),
    [
        (np.zeros(3), np.zeros((1, 1)), "Y"),
        (np.zeros((5, 2)), np.zeros((5, 1)), "Y"),
        (np.zeros((5, 3, 1)), np.zeros((5, 1)), "Y"),
        (np.zeros((5, 3)), np.zeros((4, 1)), "U"),
        (np.zeros((5, 3)), np.zeros((1, 1)), "U"),  # no broadcasting over K
        (np.zeros((5, 3)), np.zeros(5), "U"),
        (np.zeros((5, 3)), np.zeros((5, 2)), "U"),
        (np.zeros((5, 3)), None, "U"),
    ],
)
def test_batches_reject_wrong_shapes(
    lib3u: CandidateLibrary, Y: Any, U: Any, argument: str
) -> None:
    with pytest.raises(LibraryError) as info:
        lib3u.features(Y, U)
    assert info.value.argument == argument
    with pytest.raises(LibraryError) as info:
        lib3u.psi_batch(Y, U, dt=0.1)
    assert info.value.argument == argument


def test_inputs_given_to_a_library_without_inputs_are_rejected() -> None:
    lib = CandidateLibrary.polynomial(2)
    with pytest.raises(LibraryError) as info:
        lib.features(np.zeros((3, 2)), np.zeros((3, 1)))
    assert info.value.argument == "U"
    assert info.value.expected == "shape (3, 0)"
    with pytest.raises(LibraryError) as info:
        lib.psi(np.zeros(2), np.zeros(1), dt=0.1)
    assert info.value.argument == "u"
    assert info.value.expected == "shape (0,)"


def test_shape_error_messages() -> None:
    lib = CandidateLibrary.polynomial(3, 1, degree=1)
    with pytest.raises(LibraryError) as info:
        lib.psi(np.zeros((1, 3)), np.zeros(1), dt=0.1)
    assert info.value.expected == "shape (3,)"
    assert info.value.received == "shape (1, 3)"
    with pytest.raises(LibraryError) as info:
        lib.features(np.zeros((5, 3)), np.zeros((4, 1)))
    assert info.value.expected == "shape (5, 1)"
    assert info.value.received == "shape (4, 1)"


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_data_is_rejected_with_its_index(lib3u: CandidateLibrary, bad: float) -> None:
    y = np.array([1.0, bad, bad])
    with pytest.raises(LibraryError) as info:
        lib3u.psi(y, np.zeros(1), dt=0.1)
    assert info.value.argument == "y"
    assert info.value.received == f"{bad!r} at y[1]"

    Y = np.ones((4, 3))
    Y[2, 0] = bad
    Y[3, 1] = bad
    with pytest.raises(LibraryError) as info:
        lib3u.features(Y, np.ones((4, 1)))
    assert info.value.argument == "Y"
    assert info.value.received == f"{bad!r} at Y[2, 0]"

    U = np.ones((4, 1))
    U[3, 0] = bad
    with pytest.raises(LibraryError) as info:
        lib3u.psi_batch(np.ones((4, 3)), U, dt=0.1)
    assert info.value.argument == "U"
    assert info.value.received == f"{bad!r} at U[3, 0]"


@pytest.mark.parametrize("dt", [0.0, -0.1, np.nan, np.inf, "0.1", None, True, [0.1]])
def test_bad_dt_is_rejected(lib3u: CandidateLibrary, dt: Any) -> None:
    with pytest.raises(LibraryError) as info:
        lib3u.psi(np.ones(3), np.ones(1), dt=dt)
    assert info.value.argument == "dt"
    with pytest.raises(LibraryError) as info:
        lib3u.psi_batch(np.ones((2, 3)), np.ones((2, 1)), dt=dt)
    assert info.value.argument == "dt"


def test_dt_accepts_ints_and_numpy_scalars(lib3u: CandidateLibrary) -> None:
    a = lib3u.psi(np.ones(3), np.ones(1), dt=np.float32(0.5))
    b = lib3u.psi(np.ones(3), np.ones(1), dt=1)
    assert a[0, 1] == 0.5
    assert b[0, 1] == 1.0


def test_ratio_by_zero_is_rejected_naming_the_term() -> None:
    lib = lib_of(("x1",), ("x2", "(x3/x1)^2"), ("u/x2",))
    Y = np.array([[1.0, 2.0, 3.0], [0.0, 2.0, 3.0]])
    U = np.ones((2, 1))
    with pytest.raises(LibraryError) as info:
        lib.features(Y, U)
    assert info.value.argument == "x2':(x3/x1)^2"
    assert info.value.received == "x1 == 0.0 at Y[1, 0]"
    with pytest.raises(LibraryError) as info:
        lib.psi(np.array([1.0, -0.0, 1.0]), np.ones(1), dt=0.1)
    assert info.value.argument == "x3':u/x2"
    assert info.value.received == "x2 == 0.0 at y[1]"
    # A zero numerator is fine.
    assert lib.features(np.array([[1.0, 2.0, 0.0]]), np.zeros((1, 1)))[0, 2] == 0.0


def test_ratio_by_zero_input_is_rejected() -> None:
    lib = lib_of(("x1/u",))
    with pytest.raises(LibraryError) as info:
        lib.psi_batch(np.ones((3, 1)), np.array([[1.0], [2.0], [0.0]]), dt=0.1)
    assert info.value.argument == "x1':x1/u"
    assert info.value.received == "u == 0.0 at U[2, 0]"


def test_overflow_is_rejected_not_returned_as_inf() -> None:
    lib = lib_of(("x1", "x1^8"), inputs=())
    with pytest.raises(LibraryError) as info:
        lib.features(np.array([[2.0], [1e300]]))
    assert info.value.argument == "x1':x1^8"
    assert info.value.received == "inf at sample 1"


# --------------------------------------------------------------------------------------------
# The printer
# --------------------------------------------------------------------------------------------


def lorenz_theta(sigma: float = 10.0, rho: float = 28.0, beta: float = 8.0 / 3.0) -> np.ndarray:
    lib = CandidateLibrary.polynomial(3)
    theta = np.zeros(lib.n_params)
    index = {name: i for i, name in enumerate(lib.qualified_names)}
    theta[index["x1':x1"]] = -sigma
    theta[index["x1':x2"]] = sigma
    theta[index["x2':x1"]] = rho
    theta[index["x2':x2"]] = -1.0
    theta[index["x2':x1*x3"]] = -1.0
    theta[index["x3':x3"]] = -beta
    theta[index["x3':x1*x2"]] = 1.0
    return theta


def test_printer_lorenz() -> None:
    lib = CandidateLibrary.polynomial(3)
    assert lib.equations_text(lorenz_theta()) == (
        "x1' = -10.000 x1 + 10.000 x2",
        "x2' = 28.000 x1 - 1.000 x2 - 1.000 x1*x3",
        "x3' = -2.667 x3 + 1.000 x1*x2",
    )


def test_printer_prunes_small_coefficients() -> None:
    lib = CandidateLibrary.polynomial(3)
    noisy = lorenz_theta() + 5e-4 * np.random.default_rng(1).choice([-1.0, 1.0], 30)
    text = lib.equations_text(noisy, precision=1)
    assert text == (
        "x1' = -10.0 x1 + 10.0 x2",
        "x2' = 28.0 x1 - 1.0 x2 - 1.0 x1*x3",
        "x3' = -2.7 x3 + 1.0 x1*x2",
    )
    assert lib.equations_text(lorenz_theta(), threshold=20.0) == (
        "x1' = 0",
        "x2' = 28.000 x1",
        "x3' = 0",
    )
    unpruned = lib.equations_text(noisy, threshold=0.0)
    assert unpruned[0].startswith("x1' = ")
    assert unpruned[0].count(" x") == 9  # all 10 terms printed, "1" without a name


def test_printer_constant_signs_and_inputs() -> None:
    lib = CandidateLibrary.from_spec(
        {"states": ["x1", "x2"], "inputs": ["u"], "equations": [["1", "x1"], ["x1", "x2", "u"]]}
    )
    theta = np.array([-2.5, 1.0, -84.0, -0.5, 1.0])
    assert lib.equations_text(theta) == (
        "x1' = -2.500 + 1.000 x1",
        "x2' = -84.000 x1 - 0.500 x2 + 1.000 u",
    )
    theta2 = np.array([0.0, -3.0, 0.0, 0.0, 0.0])
    assert lib.equations_text(theta2, precision=0) == ("x1' = -3 x1", "x2' = 0")
    theta3 = np.array([2.5, 1e-4, 1.0, 0.0, -1.0])
    assert lib.equations_text(theta3) == ("x1' = 2.500", "x2' = 1.000 x1 - 1.000 u")


@pytest.mark.parametrize(
    ("theta", "kwargs", "argument"),
    [
        (np.zeros(4), {}, "theta"),
        (np.zeros((1, 5)), {}, "theta"),
        (np.array([0.0, np.nan, 0.0, 0.0, 0.0]), {}, "theta"),
        (np.zeros(5), {"threshold": -1.0}, "threshold"),
        (np.zeros(5), {"threshold": np.nan}, "threshold"),
        (np.zeros(5), {"precision": -1}, "precision"),
        (np.zeros(5), {"precision": 2.0}, "precision"),
    ],
)
def test_printer_validates_its_arguments(
    theta: np.ndarray, kwargs: dict[str, Any], argument: str
) -> None:
    lib = CandidateLibrary.from_spec(
        {"states": ["x1", "x2"], "inputs": ["u"], "equations": [["1", "x1"], ["x1", "x2", "u"]]}
    )
    with pytest.raises(LibraryError) as info:
        lib.equations_text(theta, **kwargs)
    assert info.value.argument == argument


# --------------------------------------------------------------------------------------------
# Round trip
# --------------------------------------------------------------------------------------------


def test_to_dict_from_spec_round_trip_through_json() -> None:
    lib = lib_of(*MIXED_EQUATIONS)
    data = lib.to_dict()
    assert data == {
        "states": ["x1", "x2", "x3"],
        "inputs": ["u"],
        "equations": [list(eq) for eq in lib.equations],
    }
    assert all(isinstance(term, str) for eq in data["equations"] for term in eq)
    again = CandidateLibrary.from_spec(json.loads(json.dumps(data)))
    assert again == lib
    assert again.term_names == lib.term_names
    Y = np.array([[0.3, -1.7, 2.5]])
    U = np.array([[0.4]])
    assert again.psi_batch(Y, U, dt=0.1).tobytes() == lib.psi_batch(Y, U, dt=0.1).tobytes()


def test_round_trip_of_polynomial_library() -> None:
    lib = CandidateLibrary.polynomial(3)
    assert CandidateLibrary.from_spec(lib.to_dict()) == lib
    assert CandidateLibrary.model_validate_json(lib.model_dump_json()) == lib
