"""Argument checks for numbers and arrays, shared by the wire contract and the engine.

Each raises InvalidArgumentError with the argument's name, what was expected and what came;
none of them changes anything.

Shapes are exact: a (1, p) Ψ, a (p,) Ψ or a scalar y is refused, never broadcast (pywynda 0.1.2
silently broadcasts a (1, p) Ψ to every equation).
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np

from schemas.errors import InvalidArgumentError

__all__ = [
    "as_array",
    "check_count",
    "check_covariance",
    "check_finite",
    "check_forgetting",
    "check_positive",
]

_NUMERIC_KINDS = frozenset("fiu")


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"array of shape {value.shape} and dtype {value.dtype}"
    return f"{type(value).__name__} {value!r}"[:120]


def as_array(value: Any, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """`value` as a C-contiguous float64 array of exactly `shape` (a fresh copy when converted).

    Integers and floats are accepted; booleans, complex numbers, strings and objects are not.
    """
    if (
        type(value) is np.ndarray
        and value.dtype == np.float64
        and value.shape == shape
        and value.flags.c_contiguous
    ):
        return value
    if isinstance(value, np.ndarray):
        array = value
    else:
        try:
            array = np.asarray(value)
        except (ValueError, TypeError) as exc:
            raise InvalidArgumentError(
                name, f"a numeric array of shape {shape}", _describe(value)
            ) from exc
    if array.dtype.kind not in _NUMERIC_KINDS:
        raise InvalidArgumentError(
            name, f"a real numeric array of shape {shape}", _describe(array)
        )
    if array.shape != shape:
        raise InvalidArgumentError(
            name, f"shape {shape} (no broadcasting)", f"shape {array.shape}"
        )
    return np.ascontiguousarray(array, dtype=np.float64)


def check_finite(array: np.ndarray, name: str) -> None:
    """Refuse NaN and ±inf, naming the first offending index."""
    finite = np.isfinite(array)
    if not finite.all():
        bad = tuple(int(i) for i in np.argwhere(~finite)[0])
        index = bad[0] if len(bad) == 1 else bad
        raise InvalidArgumentError(
            name, "finite values", f"{array[bad]!r} at index {index}"
        )


def check_count(value: Any, name: str) -> int:
    """A positive integer (bool is not an integer here)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or int(value) < 1:
        raise InvalidArgumentError(name, "a positive integer", _describe(value))
    return int(value)


def _as_real(value: Any, name: str, expected: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidArgumentError(name, expected, _describe(value))
    number = float(value)
    if not math.isfinite(number):
        raise InvalidArgumentError(name, expected, repr(number))
    return number


def check_forgetting(value: Any, name: str) -> float:
    """A forgetting factor λ in (0, 1]."""
    expected = "a forgetting factor in (0, 1]"
    number = _as_real(value, name, expected)
    if not 0.0 < number <= 1.0:
        raise InvalidArgumentError(name, expected, repr(number))
    return number


def check_positive(value: Any, name: str) -> float:
    """A finite real number > 0."""
    expected = "a finite number > 0"
    number = _as_real(value, name, expected)
    if not number > 0.0:
        raise InvalidArgumentError(name, expected, repr(number))
    return number


def check_covariance(value: Any, name: str, size: int, *, definite: bool) -> np.ndarray:
    """A (size, size) symmetric positive definite (or semidefinite) matrix, as float64.

    Symmetry is checked to 1e-10 relative to the largest entry; the returned copy is exactly
    symmetric (A/2 + Aᵀ/2), which changes nothing within that tolerance.
    """
    matrix = as_array(value, name, (size, size))
    check_finite(matrix, name)
    scale = float(np.max(np.abs(matrix))) if matrix.size else 0.0
    asymmetry = float(np.max(np.abs(matrix - matrix.T))) if matrix.size else 0.0
    if asymmetry > 1e-10 * max(scale, 1e-300):
        raise InvalidArgumentError(
            name, "a symmetric matrix", f"max |A - Aᵀ| = {asymmetry:.3g} (max |A| = {scale:.3g})"
        )
    # (A + Aᵀ)/2 would overflow near the float max
    symmetric: np.ndarray = 0.5 * matrix + 0.5 * matrix.T
    eigenvalues = np.linalg.eigvalsh(symmetric)
    smallest = float(eigenvalues[0])
    if definite and not smallest > 0.0:
        raise InvalidArgumentError(
            name, "a positive definite matrix", f"smallest eigenvalue {smallest:.3g}"
        )
    if not definite and smallest < -1e-12 * max(float(eigenvalues[-1]), 1e-300):
        raise InvalidArgumentError(
            name, "a positive semidefinite matrix", f"smallest eigenvalue {smallest:.3g}"
        )
    return symmetric
