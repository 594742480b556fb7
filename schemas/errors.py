"""The root of wynda's exception tree.

Every error wynda raises on purpose derives from :class:`WyndaError`, so a caller can catch
"anything wynda refused" in one clause and still tell the kinds apart::

    WyndaError
    ├── InvalidArgumentError     (also a ValueError) which argument, what was expected, what came
    │   ├── LibraryError         a candidate-function library or its inputs are ill-formed
    │   └── SchemaError          a message breaks the wire contract (schemas.codec, messages)
    └── service.engine errors    NumericalError, SnapshotError (see service/engine/_errors.py)

:class:`InvalidArgumentError` carries ``argument``, ``expected`` and ``received`` as separate
fields so that the service can forward them one by one in an ErrorReport, and a device author
reads *which* field was wrong, *what* was expected and *what* arrived.
"""

from __future__ import annotations

__all__ = ["InvalidArgumentError", "LibraryError", "SchemaError", "WyndaError"]


class WyndaError(Exception):
    """Base class of every error wynda raises deliberately."""


class InvalidArgumentError(WyndaError, ValueError):
    """An argument has the wrong shape, type, range or value; nothing was changed.

    Attributes:
        argument: the name of the offending argument or field (``"Psi"``, ``"P_theta0"``,
            ``"equations[1][2]"``).
        expected: what would have been accepted, in words (``"shape (2, 6)"``).
        received: what arrived, in words (``"shape (1, 6)"``).
    """

    def __init__(self, argument: str, expected: str, received: str) -> None:
        self.argument = argument
        self.expected = expected
        self.received = received
        super().__init__(f"{argument}: expected {expected}, got {received}")


class LibraryError(InvalidArgumentError):
    """A candidate-function library spec, or the data given to evaluate it, is ill-formed."""


class SchemaError(InvalidArgumentError):
    """A message does not follow the wire contract: undecodable bytes, a wrong type, a shape
    that disagrees with the plant's spec, a value out of range or over a limit.

    ``argument`` is the dotted path of the offending field (``"y"``, ``"psi"``,
    ``"spec.P_theta0"``, ``"<payload>"`` for the bytes themselves). This is the one error the
    codec raises for anything that came over the network.
    """
