"""The client's exception tree.

::

    WyndaError                          (schemas.errors: anything wynda refused)
    ├── InvalidArgumentError            bad input caught before anything is sent (shapes,
    │                                   NaN, a bad plant id); nothing was published
    └── ClientError                     anything the client could not do
        ├── ClientClosedError           the client was closed; make a new one
        ├── ServiceUnavailableError     no service answered within the timeout
        └── RemoteError                 the service refused: carries its ErrorReport
            ├── UnknownPlantError       code ``unknown_plant``
            ├── SpecConflictError       code ``spec_conflict`` (register with another spec)
            └── RateLimitedError        code ``rate_limited``

A `RemoteError` carries the service's `ErrorReport` whole (``report``) and its fields one by one
(``code``, ``field``, ``expected``, ``received``, ``seq``), so a caller can branch on the code
and show a user which field was wrong, what was expected and what arrived.
"""

from __future__ import annotations

from typing import Final

from schemas.errors import WyndaError
from schemas.messages import ErrorReport

__all__ = [
    "ClientClosedError",
    "ClientError",
    "RateLimitedError",
    "RemoteError",
    "ServiceUnavailableError",
    "SpecConflictError",
    "UnknownPlantError",
    "remote_error",
]


class ClientError(WyndaError):
    """Base class of what `WyndaClient` raises about the client or the service."""


class ClientClosedError(ClientError):
    """The client was closed; a closed client cannot be reused."""


class ServiceUnavailableError(ClientError):
    """No wynda service answered (none running, not reachable, or the timeout passed)."""


class RemoteError(ClientError):
    """The service refused a request; the reason is its `ErrorReport`.

    Attributes:
        report: the ErrorReport as received.
        code, field, expected, received, seq: the report's fields.
    """

    def __init__(self, report: ErrorReport) -> None:
        self.report = report
        self.code = report.code
        self.field = report.field
        self.expected = report.expected
        self.received = report.received
        self.seq = report.seq
        where = f" [{report.plant_id}]" if report.plant_id else ""
        super().__init__(f"{report.code}{where}: {report.message}")


class UnknownPlantError(RemoteError):
    """No plant of that id is registered with the service."""


class SpecConflictError(RemoteError):
    """The plant is registered with a different spec (register with ``replace=True``)."""


class RateLimitedError(RemoteError):
    """The service is limiting this kind of request; retry later."""


_BY_CODE: Final[dict[str, type[RemoteError]]] = {
    "unknown_plant": UnknownPlantError,
    "spec_conflict": SpecConflictError,
    "rate_limited": RateLimitedError,
}


def remote_error(report: ErrorReport) -> RemoteError:
    """The typed exception for a service's ErrorReport."""
    return _BY_CODE.get(report.code, RemoteError)(report)
