"""wynda's wire contract: what devices, the service and tools agree on.

Importable without Zenoh. The candidate-function library lives here because Ψ must be computed
identically by a device that sends it and by the service that builds it from y and u.
"""

from schemas.codec import (
    BatchBlock,
    CanonicalBatches,
    CanonicalSamples,
    FastBatch,
    FastSample,
    SampleLayout,
    decode,
    decode_batch_fast,
    decode_canonical_batches,
    decode_canonical_samples,
    decode_sample_fast,
    decode_samples_fast,
    encode,
    encode_param_update,
    encode_param_updates,
    encoding_for,
    format_of,
)
from schemas.errors import InvalidArgumentError, LibraryError, SchemaError, WyndaError
from schemas.library import CandidateLibrary, default_names, polynomial_terms

__all__ = [
    "BatchBlock",
    "CandidateLibrary",
    "CanonicalBatches",
    "CanonicalSamples",
    "FastBatch",
    "FastSample",
    "InvalidArgumentError",
    "LibraryError",
    "SampleLayout",
    "SchemaError",
    "WyndaError",
    "decode",
    "decode_batch_fast",
    "decode_canonical_batches",
    "decode_canonical_samples",
    "decode_sample_fast",
    "decode_samples_fast",
    "default_names",
    "encode",
    "encode_param_update",
    "encode_param_updates",
    "encoding_for",
    "format_of",
    "polynomial_terms",
]
