"""The numeric core: pure numpy in, numpy out — no Zenoh, threads, clocks or files.

`WyNDAObserver` is one plant's observer (pywynda-compatible); `ObserverBank` steps many plants
of one shape together; `DriftBank` watches a bank's plants for parameter changes (`_drift.py`).
The recursion itself lives in `_kernel.py`.
"""

from service.engine._bank import BankStepResult, ObserverBank, StreamStepResult
from service.engine._drift import DETECTORS, DriftBank, DriftConfig, DriftEvent
from service.engine._errors import EngineError, NumericalError, SnapshotError
from service.engine._observer import (
    HealthReport,
    ObserverHistory,
    ObserverState,
    Variant,
    WyNDAObserver,
)

__all__ = [
    "DETECTORS",
    "BankStepResult",
    "DriftBank",
    "DriftConfig",
    "DriftEvent",
    "EngineError",
    "HealthReport",
    "NumericalError",
    "ObserverBank",
    "ObserverHistory",
    "ObserverState",
    "SnapshotError",
    "StreamStepResult",
    "Variant",
    "WyNDAObserver",
]
