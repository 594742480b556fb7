"""Hard limits of the wire contract, enforced on decode *before* anything is allocated.

They bound what one message can make the service hold: a hostile or broken device cannot
declare a (10⁹, 10⁹) matrix, nest lists a million deep or send a gigabyte. Values are
generous for real plants (the largest benchmark is (3, 30)) and small enough that the worst
accepted sample costs well under a megabyte.
"""

from __future__ import annotations

from typing import Final

__all__ = [
    "MAX_BATCH",
    "MAX_INPUTS",
    "MAX_PARAMS",
    "MAX_PAYLOAD_BYTES",
    "MAX_PLANT_ID_LENGTH",
    "MAX_STATES",
    "MAX_STRING",
    "MAX_TERMS_PER_EQUATION",
]

MAX_STATES: Final = 32
"""n: states (= measured outputs) per plant."""

MAX_PARAMS: Final = 1024
"""p: parameters per plant (columns of Ψ)."""

MAX_TERMS_PER_EQUATION: Final = 256
"""Terms in one equation of a candidate library."""

MAX_INPUTS: Final = 32
"""m: inputs per plant."""

MAX_BATCH: Final = 4096
"""Samples in one SampleBatch."""

MAX_PAYLOAD_BYTES: Final = 8 * 1024 * 1024
"""Bytes of one encoded message (a 4096-sample (2, 12) batch with Ψ is ≈ 0.9 MB)."""

MAX_PLANT_ID_LENGTH: Final = 128
"""Characters of a plant id (one key chunk)."""

MAX_STRING: Final = 4096
"""Characters of any free-text field (names, messages, equations)."""
