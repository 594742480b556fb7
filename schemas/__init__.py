"""wynda's wire contract: what devices, the service and tools agree on.

Importable without Zenoh. The candidate-function library lives here because Ψ must be computed
identically by a device that sends it and by the service that builds it from y and u.
"""

from schemas.errors import InvalidArgumentError, LibraryError, WyndaError
from schemas.library import CandidateLibrary, default_names, polynomial_terms

__all__ = [
    "CandidateLibrary",
    "InvalidArgumentError",
    "LibraryError",
    "WyndaError",
    "default_names",
    "polynomial_terms",
]
