"""The engine's part of wynda's exception tree (the root is `schemas.errors`).

    WyndaError
    ├── InvalidArgumentError (ValueError)  bad shape, type, range or non-finite value
    └── EngineError
        ├── NumericalError (ArithmeticError)  the step would leave the state non-finite or
        │                                     its gain equations unsolvable; nothing changed
        └── SnapshotError (ValueError)        a snapshot is malformed or of another version
"""

from __future__ import annotations

from schemas.errors import WyndaError

__all__ = ["EngineError", "NumericalError", "SnapshotError"]


class EngineError(WyndaError):
    """Base class of errors raised by the numeric core."""


class NumericalError(EngineError, ArithmeticError):
    """A step was computed but not committed: its result was not finite or not solvable.

    Attributes:
        reason: a short machine-readable cause (``"singular_gain"``, ``"singular_omega"``,
            ``"singular_innovation"``, ``"not_finite_result"``).
        index: for :meth:`WyNDAObserver.run`, the step at which the run stopped (the whole run
            was rolled back); ``None`` for a single step.
    """

    def __init__(self, reason: str, message: str, index: int | None = None) -> None:
        self.reason = reason
        self.index = index
        super().__init__(message if index is None else f"step {index}: {message}")


class SnapshotError(EngineError, ValueError):
    """A snapshot could not be restored; ``field`` names the first offending entry."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(f"snapshot field {field!r}: {message}")
