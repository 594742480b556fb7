"""The wire codec: wynda messages to bytes and back, in msgpack (the default) or JSON.

Public API
----------
``encode(msg, format="msgpack") -> bytes``
    One message (any model of :mod:`schemas.messages`) as one payload.
``decode(data, encoding, type_) -> type_``
    bytes → plain data → ``type_.model_validate``; the Zenoh encoding string selects the format.
``encoding_for(format) -> str`` / ``format_of(encoding) -> "msgpack" | "json"``
    The encoding strings the service publishes with, and the parser of received ones.
``decode_sample_fast`` / ``decode_batch_fast`` / ``decode_samples_fast``
    The service's hot path: a Sample or SampleBatch straight to numpy arrays
    (:class:`FastSample`, :class:`FastBatch`) without building pydantic models, enforcing
    exactly the rules of ``Sample`` / ``SampleBatch`` validation followed by
    ``PlantSpec.check_sample`` / ``check_batch``. Anything the fast checks do not accept outright
    is handed to that model path, so the fast path accepts and refuses the same payloads with the
    same errors; it is only faster on the accepted ones. msgpack bytes exactly as
    :func:`encode` writes them are read by position first, without unpacking: a Sample by
    ``decode_sample_fast``, a SampleBatch by ``decode_batch_fast`` and ``decode_samples_fast``.
``decode_canonical_samples(payloads, layout) -> CanonicalSamples``
    Many single-Sample msgpack payloads of one plant layout at once, vectorised; decodes the
    rows in the exact layout :func:`encode` writes (the rest is left to the per-message path).
``decode_canonical_batches(payloads, layout) -> CanonicalBatches``
    The same for SampleBatch payloads: blocks of equal-sized batches read as byte matrices.
``encode_param_update(plant_id, epoch, seq, t, theta, theta_std, x_hat, innovation, nis)``
    ``encode(ParamUpdate(...))`` without the model: the same bytes, the same refusals.
    ``encode_param_updates`` does N of them at once from (N, ·) columns.

Every problem with a payload (bytes, encoding, types, shapes, limits) raises
:class:`schemas.errors.SchemaError` with ``argument`` = the dotted path of the offending field
(``"y"``, ``"spec.library.equations.1"``; ``"<payload>"`` for the bytes themselves,
``"<encoding>"`` for the encoding), ``expected`` and ``received``. Nothing else escapes.

Encodings (the Zenoh encoding string)
-------------------------------------
==================================  ==========  ==============================================
encoding                            format      notes
==================================  ==========  ==============================================
``application/msgpack``             msgpack     what the service publishes (default)
``application/json``                JSON        ``?format=json`` replies
``zenoh/bytes`` or empty            msgpack     Zenoh's default when none was set
==================================  ==========  ==============================================

A ``;…`` suffix (Zenoh's schema, e.g. ``application/json;v1``) is ignored, as are surrounding
blanks and letter case. Anything else is refused (``argument="<encoding>"``).

Common rules (both formats)
---------------------------
* One payload is one message: a map (JSON object) with **str** keys, each key at most once.
  Keys are the model's field names; unknown keys are refused; ``v`` may be omitted (it is 1).
* At most ``limits.MAX_PAYLOAD_BYTES`` (8 MiB) bytes, checked before anything is parsed.
* Containers (maps and arrays, the outermost map included) nest at most
  :data:`MAX_DEPTH` = 8 deep (the deepest message, a ModelSnapshot, needs 5).
* Numbers follow the models (:mod:`schemas.messages`): ``v``, ``seq`` and the counters are
  integers (a boolean, a float such as ``3.0`` or a string is refused); ``t`` and the other
  float fields are ints or floats (not booleans or strings); arrays hold ints and floats only;
  every number is finite.

msgpack
-------
Maps, arrays, str (UTF-8), ints of any width, float64 (``0xcb``; float32 ``0xca`` is accepted),
nil, true/false. An array field is either a nested msgpack array of numbers (row-major: a matrix
is an array of rows) or, preferably and always in what the service sends, **ext type 1**::

    offset        size        content (all little-endian)
    0             1           ndim: 1, 2 or 3 (uint8)
    1             4·ndim      the dimensions, outermost first (uint32 each)
    1 + 4·ndim    8·∏dims     the values, IEEE-754 float64, row-major (last index fastest)

wrapped in the usual msgpack ext header (``fixext 1/2/4/8/16`` = ``0xd4…0xd8`` for payloads of
exactly 1, 2, 4, 8, 16 bytes, else ``ext 8/16/32`` = ``0xc7/0xc8/0xc9`` with a 1/2/4-byte
*big-endian* length), then the type byte ``0x01``. Example, ``y = [0.12, -0.5]``::

    c7 15 01 | 01 | 02 00 00 00 | b8 1e 85 eb 51 b8 be 3f | 00 00 00 00 00 00 e0 bf

The ext payload length must be exactly ``1 + 4·ndim + 8·∏dims``, each dimension at most
:data:`MAX_DIM` (= max(MAX_BATCH, MAX_PARAMS) = 4096) and the ndim what the field expects. An
ext type 1 stands for one whole array field: it is a map value, never an element of a msgpack
array (send one ext for a matrix, not a list of row exts). Other ext types, msgpack timestamps
and bin are not used and are refused. A C device writes the header ``0xc7, len, 0x01`` (or
``0xc8`` + 2-byte length), one byte ``ndim``, the ``uint32_t`` dims little-endian and then the
``double``\\ s (on a little-endian CPU, a ``memcpy`` of the row-major array).

Decoder limits, each checked before the allocation it bounds: array headers at most
:data:`MAX_ARRAY_LEN` (4096) elements, map headers at most :data:`MAX_MAP_LEN` (64) entries,
str at most :data:`MAX_STR_BYTES` (4 · MAX_STRING) bytes, bin 0 bytes, ext at most the payload,
and an ext's declared shape against its length and :data:`MAX_DIM` before any array exists.
msgpack allocates an array of the *declared* length before reading its elements, so nesting
must be bounded while unpacking, not after: a payload is first unpacked with container limits
so small (8 elements, 8 entries; a single Sample fits) that whatever it nests costs at most
≈ 120 KiB (msgpack itself stops at 1024 levels), and then checked for depth. If that first pass
fails, a linear pre-scan of the bytes checks the depth and every declared length against the
limits and against the bytes that remain, and only then is the payload unpacked with the full
limits. A hostile payload therefore never makes the decoder allocate more than twice its size
plus that constant (honest data costs what it carries: a Python float per msgpack float).
Hooks build nothing but dicts (and ``slice(code, data)`` for ext payloads); no ``eval``, no
pickle.

JSON
----
UTF-8 text (no BOM), one object; arrays are nested lists of numbers. ``NaN``, ``Infinity`` and
``-Infinity`` literals (which Python's json would accept) are refused, as are numbers that
overflow float64, lone UTF-16 surrogates (``"\\ud800"``) and duplicate keys. Nesting is checked
by a linear pre-scan before ``json.loads`` runs.

What :func:`encode` produces
----------------------------
msgpack: the model's fields in declaration order (``v`` first), every field present (``nil``
for None), nested models as maps, numpy arrays as ext type 1, floats as float64, ints in their
shortest form. JSON: pydantic's JSON of the model (compact, same field order, arrays as nested
lists, shortest round-trip float repr). ``decode(encode(m, f), encoding_for(f), type(m))``
equals ``m`` for every message. A message whose encoding exceeds MAX_PAYLOAD_BYTES is refused
(SchemaError) rather than sent.
"""

from __future__ import annotations

import json
import math
import operator
import re
import struct
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Final, Literal, NamedTuple, TypeVar, cast

import msgpack
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ValidationError
from pydantic_core import PydanticSerializationError

from schemas import limits
from schemas.errors import InvalidArgumentError, SchemaError
from schemas.keys import PLANT_ID_PATTERN
from schemas.messages import Message, ParamUpdate, PlantSpec, Sample, SampleBatch

__all__ = [
    "EXT_ARRAY",
    "JSON_ENCODING",
    "MAX_ARRAY_LEN",
    "MAX_DEPTH",
    "MAX_DIM",
    "MAX_MAP_LEN",
    "MAX_NDIM",
    "MAX_STR_BYTES",
    "MSGPACK_ENCODING",
    "BatchBlock",
    "CanonicalBatches",
    "CanonicalPlans",
    "CanonicalSamples",
    "FastBatch",
    "FastSample",
    "Format",
    "SampleLayout",
    "canonical_plans",
    "decode",
    "decode_batch_fast",
    "decode_canonical_batches",
    "decode_canonical_samples",
    "decode_sample_fast",
    "decode_samples_fast",
    "encode",
    "encode_param_update",
    "encode_param_updates",
    "encoding_for",
    "format_of",
    "schema_error",
]

Format = Literal["msgpack", "json"]
M = TypeVar("M", bound=Message)
FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

MSGPACK_ENCODING: Final = "application/msgpack"
JSON_ENCODING: Final = "application/json"
EXT_ARRAY: Final = 1
"""The msgpack ext type code of a float64 array."""
MAX_DEPTH: Final = 8
"""Containers nested at most this deep (the outermost map is level 1)."""
MAX_NDIM: Final = 3
MAX_DIM: Final = max(limits.MAX_BATCH, limits.MAX_PARAMS)
"""Largest dimension of any array: K samples or p parameters."""
MAX_ARRAY_LEN: Final = max(limits.MAX_BATCH, limits.MAX_PARAMS)
"""Elements of one msgpack / JSON array (seq of a batch, a row of Ψ, term names)."""
MAX_MAP_LEN: Final = 64
"""Entries of one map (the largest message, PlantSpec, has 21 fields)."""
MAX_STR_BYTES: Final = 4 * limits.MAX_STRING
"""UTF-8 bytes of one msgpack str (MAX_STRING characters of up to 4 bytes)."""

_SEQ_MAX: Final = 2**63 - 1
_isfinite: Final = math.isfinite
_INF: Final = math.inf
_EXACT_INT_FLOAT: Final = 2**53
_F8: Final = np.dtype("<f8")

# --- encodings ----------------------------------------------------------------------------------

_FORMATS: Final[dict[str, Format]] = {
    MSGPACK_ENCODING: "msgpack",
    JSON_ENCODING: "json",
    "zenoh/bytes": "msgpack",
    "": "msgpack",
}
_ENCODING_OF: Final[dict[str, str]] = {"msgpack": MSGPACK_ENCODING, "json": JSON_ENCODING}


def encoding_for(format: Format) -> str:
    """The Zenoh encoding string the service publishes `format` with."""
    try:
        return _ENCODING_OF[format]
    except (KeyError, TypeError):
        raise SchemaError("format", "'msgpack' or 'json'", _short(format)) from None


def format_of(encoding: str) -> Format:
    """The format a Zenoh encoding string selects (see the module docstring).

    `encoding` is normally ``str(sample.encoding)``; an object whose ``str()`` is such a string
    (a ``zenoh.Encoding``) is accepted too.
    """
    if type(encoding) is str:
        found = _FORMATS.get(encoding)
        if found is not None:
            return found
        text = encoding
    elif isinstance(encoding, bytes | bytearray | memoryview) or encoding is None:
        raise SchemaError("<encoding>", "application/msgpack or application/json",
                          _short(encoding))
    else:
        text = str(encoding)
    found = _FORMATS.get(text.split(";", 1)[0].strip().lower())
    if found is None:
        raise SchemaError(
            "<encoding>",
            "application/msgpack or application/json (optionally with a ';…' suffix)",
            _short(text),
        )
    return found


# --- small helpers ------------------------------------------------------------------------------


def _short(value: object, size: int = 60) -> str:
    """A short description of a received value, for SchemaError.received."""
    if isinstance(value, np.ndarray):
        return f"array of shape {value.shape}"
    if type(value) is slice:
        return "an ext array"
    if isinstance(value, Mapping):
        return f"a map with keys {_short(list(value)[:8], size)}"
    text = repr(value)
    return text if len(text) <= size else text[: size - 3] + "..."


def _join(path: str, key: object) -> str:
    return f"{path}.{key}" if path else str(key)


def _payload_bytes(data: object) -> bytes:
    """`data` as bytes, after the size limit (checked before any copy)."""
    if type(data) is bytes or isinstance(data, bytearray):
        size = len(data)
    elif isinstance(data, memoryview):
        size = data.nbytes
    else:
        raise SchemaError("<payload>", "bytes", type(data).__name__)
    if size > limits.MAX_PAYLOAD_BYTES:
        raise SchemaError("<payload>", f"at most {limits.MAX_PAYLOAD_BYTES} bytes",
                          f"{size} bytes")
    if size == 0:
        raise SchemaError("<payload>", "one message", "an empty payload")
    return data if type(data) is bytes else bytes(cast("bytes", data))


# --- ext type 1 ---------------------------------------------------------------------------------

_HEADER_STRUCTS: Final = {n: struct.Struct(f"<B{n}I") for n in range(1, MAX_NDIM + 1)}
#: Decoded ext headers (ndim byte + dims) → (shape, header length, element count). Bounded.
_HEADERS: dict[bytes, tuple[tuple[int, ...], int, int]] = {}
_HEADER_CACHE_SIZE: Final = 1024


def _ext_layout(code: int, raw: bytes, path: str) -> tuple[tuple[int, ...], int, int]:
    """Check an ext payload's header against its length: (shape, offset of the data, count)."""
    if code == EXT_ARRAY and raw:
        ndim = raw[0]
        if 1 <= ndim <= MAX_NDIM:
            offset = 1 + 4 * ndim
            hit = _HEADERS.get(raw[:offset])
            if hit is not None and len(raw) == offset + 8 * hit[2]:
                return hit
    return _ext_layout_slow(code, raw, path)


def _ext_layout_slow(code: int, raw: bytes, path: str) -> tuple[tuple[int, ...], int, int]:
    what = f"msgpack ext type {EXT_ARRAY} (a float64 array)"
    if code != EXT_ARRAY:
        raise SchemaError(path, what, f"ext type {code}")
    if not raw:
        raise SchemaError(path, f"{what}: ndim, dims, data", "an empty ext payload")
    ndim = raw[0]
    if not 1 <= ndim <= MAX_NDIM:
        raise SchemaError(path, f"{what} with ndim 1 to {MAX_NDIM}", f"ndim {ndim}")
    offset = 1 + 4 * ndim
    if len(raw) < offset:
        raise SchemaError(path, f"{what}: {offset} header bytes for ndim {ndim}",
                          f"{len(raw)} bytes")
    shape = tuple(struct.unpack_from(f"<{ndim}I", raw, 1))
    if max(shape) > MAX_DIM:
        raise SchemaError(path, f"{what} with every dimension at most {MAX_DIM}",
                          f"shape {shape}")
    count = math.prod(shape)
    if len(raw) != offset + 8 * count:
        raise SchemaError(path, f"{what}: 1 + 4·ndim + 8·∏dims = {offset + 8 * count} bytes "
                          f"for shape {shape}", f"{len(raw)} bytes")
    layout = (shape, offset, count)
    if len(_HEADERS) < _HEADER_CACHE_SIZE:
        _HEADERS[raw[:offset]] = layout
    return layout


def _ext_view(code: int, raw: bytes, path: str) -> FloatArray:
    """The array of an ext payload as a read-only view of `raw` (unaligned; validators copy)."""
    shape, offset, count = _ext_layout(code, raw, path)
    view: FloatArray = np.frombuffer(raw, _F8, count, offset).reshape(shape)
    return view


#: Encoded ext headers by array shape (bounded).
_SHAPE_HEADERS: dict[tuple[int, ...], bytes] = {}


def _ext_payload(array: np.ndarray) -> bytes:
    """An array as an ext type 1 payload; SchemaError if the decoder could not take it back."""
    header = _SHAPE_HEADERS.get(array.shape)
    if header is None:
        shape = array.shape
        if not 1 <= len(shape) <= MAX_NDIM or max(shape) > MAX_DIM:
            raise SchemaError("<message>", f"arrays of 1 to {MAX_NDIM} dimensions of at most "
                              f"{MAX_DIM}", f"shape {shape}")
        header = _HEADER_STRUCTS[len(shape)].pack(len(shape), *shape)
        if len(_SHAPE_HEADERS) < _HEADER_CACHE_SIZE:
            _SHAPE_HEADERS[shape] = header
    if array.dtype is not _F8:  # not (native, little-endian) float64: convert
        if array.dtype.kind not in "fiu":
            raise SchemaError("<message>", "real arrays", f"dtype {array.dtype}")
        array = array.astype(_F8)
    return header + array.tobytes()  # tobytes is C order whatever the strides


# --- encode -------------------------------------------------------------------------------------

#: Field names per model class (iterating model_fields each time costs more than this lookup).
_FIELDS: dict[type[BaseModel], tuple[str, ...]] = {}


def _fields(cls: type[BaseModel]) -> tuple[str, ...]:
    names = _FIELDS.get(cls)
    if names is None:
        names = _FIELDS[cls] = tuple(cls.model_fields)
    return names


def _msgpack_default(obj: Any) -> Any:
    """msgpack's hook for what it cannot pack itself: models, arrays, numpy scalars."""
    if isinstance(obj, np.ndarray):
        return tuple.__new__(msgpack.ExtType, (EXT_ARRAY, _ext_payload(obj)))
    if isinstance(obj, BaseModel):  # exactly model_dump(mode="python"): the fields, in order
        values: dict[str, Any] = obj.__dict__
        names = _fields(type(obj))
        if len(values) == len(names):  # pydantic keeps __dict__ = the fields, in field order
            return values
        return {name: values[name] for name in names}  # e.g. a cached_property's value too
    if isinstance(obj, np.bool_ | np.integer | np.floating):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def encode(msg: Message, format: Format = "msgpack") -> bytes:
    """`msg` as one payload in `format` ("msgpack" or "json"); see the module docstring."""
    if not isinstance(msg, Message):
        raise SchemaError("msg", "a message of schemas.messages", type(msg).__name__)
    try:
        if format == "msgpack" and type(msg) is Sample:
            out: bytes = _encode_sample(msg)
        elif format == "msgpack":
            out = msgpack.packb(msg, default=_msgpack_default)
        elif format == "json":
            out = msg.__pydantic_serializer__.to_json(msg)
        else:
            raise SchemaError("format", "'msgpack' or 'json'", _short(format))
    except (ValueError, TypeError, OverflowError, PydanticSerializationError) as exc:
        if isinstance(exc, SchemaError):
            raise
        raise SchemaError("<message>", "an encodable message", _short(str(exc), 120)) from None
    if len(out) > limits.MAX_PAYLOAD_BYTES:
        raise SchemaError("<message>", f"at most {limits.MAX_PAYLOAD_BYTES} bytes encoded",
                          f"{len(out)} bytes")
    return out


def _encode_sample(msg: Sample) -> bytes:
    """A Sample's msgpack bytes built directly: byte for byte what the general encoder writes
    (the canonical layout `_canonical_sample` reads), without its per-field hooks."""
    seq = msg.seq
    if seq < 0x80:
        seq_bytes = bytes((seq,))
    else:
        size = 1 if seq < 1 << 8 else 2 if seq < 1 << 16 else 4 if seq < 1 << 32 else 8
        seq_bytes = bytes((0xCB + size.bit_length(),)) + seq.to_bytes(size, "big")
    y, u, psi = msg.y, msg.u, msg.psi
    tpl = _canonical(y.shape[0], 0 if u is None else u.shape[0],
                     1 if psi is None else psi.shape[1])
    return b"".join((
        _CANONICAL_PREFIX, seq_bytes, _CANONICAL_T, _BE_DOUBLE.pack(msg.t),
        tpl.y, y.astype(_F8, copy=False).tobytes(),
        _U_NIL if u is None else tpl.u + u.astype(_F8, copy=False).tobytes(),
        _PSI_NIL if psi is None else tpl.psi + psi.astype(_F8, copy=False).tobytes(),
    ))


# --- ParamUpdate, directly ----------------------------------------------------------------------

_PARAM_FIELDS: Final = ("v", "plant_id", "epoch", "seq", "t", "theta", "theta_std", "x_hat",
                        "innovation", "nis")
assert tuple(ParamUpdate.model_fields) == _PARAM_FIELDS, "the direct encoder's field order"
_PARAM_MAP: Final = bytes((0x80 | len(_PARAM_FIELDS),)) + b"".join(
    msgpack.packb(x) for x in ("v", 1, "plant_id"))  # the map header, "v": 1, "plant_id"
_EPOCH_KEY: Final = msgpack.packb("epoch")
_SEQ_KEY: Final = msgpack.packb("seq")
_T_KEY: Final = msgpack.packb("t") + b"\xcb"  # "t": float64 follows
_NIS_KEY: Final = msgpack.packb("nis") + b"\xcb"
_NIS_FIELD: Final = struct.Struct(f">{len(_NIS_KEY)}sd")
_VECTOR_FIELDS: Final = ("theta", "theta_std", "x_hat", "innovation")
#: Per vector field, its key + the ext header of a (k,) array, by shape (k ≤ MAX_DIM).
_VECTOR_HEADS: Final[dict[str, dict[tuple[int, ...], bytes]]] = {
    name: {} for name in _VECTOR_FIELDS}
_THETA_HEADS, _THETA_STD_HEADS, _X_HAT_HEADS, _INNOVATION_HEADS = _VECTOR_HEADS.values()
#: Validated plant ids → the payload's bytes up to epoch's value (bounded).
_PARAM_HEADS: dict[str, bytes] = {}
_PARAM_HEADS_SIZE: Final = 1 << 16
_FIXINTS: Final = tuple(bytes((i,)) for i in range(0x80))
#: seq's key, head byte and value, and then t's key and value, in one pack; by seq's form.
_SEQ_T_FORMS: Final = tuple(
    (struct.Struct(f">{len(_SEQ_KEY) + (code > 0)}s{c}{len(_T_KEY)}sd"),
     _SEQ_KEY + (bytes((code,)) if code else b""))
    for code, c in ((0, "B"), (0xCC, "B"), (0xCD, "H"), (0xCE, "I"), (0xCF, "Q")))
_U8, _U16, _U32, _U64 = (struct.Struct(f">B{c}") for c in "BHIQ")


def _vector_head(name: str, shape: tuple[int, ...]) -> bytes | None:
    """Key and ext header of a vector field of `shape`; None if it is not one the general
    encoder writes (1-D, at most MAX_DIM long)."""
    if len(shape) != 1 or shape[0] > MAX_DIM:
        return None
    head = _VECTOR_HEADS[name].get(shape)
    if head is None:
        head = _VECTOR_HEADS[name][shape] = msgpack.packb(name) + _ext_header(shape)
    return head


def _param_head(plant_id: object) -> bytes | None:
    """The bytes of a ParamUpdate before epoch's value; None unless `plant_id` is a str the
    model accepts (exactly its pattern and length)."""
    if type(plant_id) is not str:
        return None
    head = _PARAM_HEADS.get(plant_id)
    if head is None:
        if len(plant_id) > limits.MAX_PLANT_ID_LENGTH or not PLANT_ID_PATTERN.fullmatch(
                plant_id):
            return None
        if len(_PARAM_HEADS) >= _PARAM_HEADS_SIZE:
            _PARAM_HEADS.clear()
        head = _PARAM_HEADS[plant_id] = _PARAM_MAP + msgpack.packb(plant_id) + _EPOCH_KEY
    return head


def _uint(value: object) -> bytes | None:
    """A Seq field (an int, not a bool, 0 … 2^63-1) in msgpack's shortest form, else None."""
    if type(value) is not int or value < 0:
        return None
    if value < 0x80:
        return _FIXINTS[value]
    if value < 0x100:
        return _U8.pack(0xCC, value)
    if value < 0x10000:
        return _U16.pack(0xCD, value)
    if value < 0x1_0000_0000:
        return _U32.pack(0xCE, value)
    return _U64.pack(0xCF, value) if value <= _SEQ_MAX else None


def _finite(data: bytes) -> bool:
    """Whether the float64s of `data` are all finite, from a quick look at their high bytes
    (inf and NaN have an all-ones exponent, so a last byte 0x7f or 0xff) and, only if that
    cannot tell, an exact check."""
    top = data[7::8]
    return not (0x7F in top or 0xFF in top) or _all_finite(data)


def encode_param_update(
    plant_id: str, epoch: int, seq: int, t: float, theta: FloatArray, theta_std: FloatArray,
    x_hat: FloatArray, innovation: FloatArray, nis: float,
) -> bytes:
    """``encode(ParamUpdate(plant_id=…, …))`` without building the model: the same bytes.

    Why: the service publishes a ParamUpdate per plant every few samples, up to ~10⁴ a
    second; validating a model and running the general encoder's hooks costs ~20 µs each.
    Arguments of the types the service holds (a str, ints, floats, 1-D float64 arrays) are
    checked here exactly as the model checks them and written directly; anything else
    (numpy scalars, lists, other dtypes, and every invalid value) goes through the model,
    which gives the same bytes or refuses with the SchemaError ``decode`` would raise for that
    field (``argument`` = the field name).
    """
    # Inlined on purpose (a call per field would cost a third of the time); the order of
    # the checks does not matter, any doubt takes the model path.
    head = _PARAM_HEADS.get(plant_id) if type(plant_id) is str else None
    if head is None:
        head = _param_head(plant_id)
    epoch_bytes = _FIXINTS[epoch] if type(epoch) is int and 0 <= epoch < 0x80 else _uint(epoch)
    if (head is not None and epoch_bytes is not None and type(seq) is int and 0 <= seq <= _SEQ_MAX
            and type(t) is float and _isfinite(t) and type(nis) is float and 0.0 <= nis < _INF
            and type(theta) is np.ndarray and type(theta_std) is np.ndarray
            and type(x_hat) is np.ndarray and type(innovation) is np.ndarray
            and theta.dtype is _F8 and theta_std.dtype is _F8 and x_hat.dtype is _F8
            and innovation.dtype is _F8):
        theta_head = _THETA_HEADS.get(theta.shape) or _vector_head(
            "theta", theta.shape)
        theta_std_head = _THETA_STD_HEADS.get(theta_std.shape) or _vector_head(
            "theta_std", theta_std.shape)
        x_hat_head = _X_HAT_HEADS.get(x_hat.shape) or _vector_head(
            "x_hat", x_hat.shape)
        innovation_head = _INNOVATION_HEADS.get(innovation.shape) or _vector_head(
            "innovation", innovation.shape)
        if (theta_head is not None and theta_std_head is not None and x_hat_head is not None
                and innovation_head is not None):
            theta_data = theta.tobytes()
            theta_std_data = theta_std.tobytes()
            x_hat_data = x_hat.tobytes()
            innovation_data = innovation.tobytes()
            # Whole float64s each, so one stride over the four at once sees every last byte.
            if _finite(b"".join((theta_data, theta_std_data, x_hat_data, innovation_data))):
                seq_t, seq_key = _SEQ_T_FORMS[
                    0 if seq < 0x80 else 1 if seq < 0x100 else 2 if seq < 0x10000 else 3
                    if seq < 0x1_0000_0000 else 4]
                return b"".join((
                    head, epoch_bytes, seq_t.pack(seq_key, seq, _T_KEY, t),
                    theta_head, theta_data, theta_std_head, theta_std_data, x_hat_head,
                    x_hat_data, innovation_head, innovation_data,
                    _NIS_FIELD.pack(_NIS_KEY, nis)))
    return _model_param_update(plant_id, epoch, seq, t, theta, theta_std, x_hat, innovation,
                               nis)


def _model_param_update(plant_id: object, epoch: object, seq: object, t: object, theta: object,
                        theta_std: object, x_hat: object, innovation: object,
                        nis: object) -> bytes:
    """The model path of `encode_param_update`: its verdict, its bytes, a SchemaError."""
    try:
        msg = ParamUpdate(plant_id=plant_id, epoch=epoch, seq=seq, t=t, theta=theta,
                          theta_std=theta_std, x_hat=x_hat, innovation=innovation, nis=nis)
    except ValidationError as exc:
        raise schema_error(exc) from None
    return encode(msg)


#: Exclusive upper bounds of msgpack's uint forms (fixint, uint 8, 16, 32; else uint 64).
_UINT_LIMITS: Final = np.array([0x80, 0x100, 0x10000, 0x1_0000_0000], dtype=np.uint64)
_UINT_WIDTHS: Final = (0, 1, 2, 4, 8)


def encode_param_updates(
    plant_ids: Sequence[str], epoch: npt.ArrayLike, seq: npt.ArrayLike, t: npt.ArrayLike,
    theta: FloatArray, theta_std: FloatArray, x_hat: FloatArray, innovation: FloatArray,
    nis: npt.ArrayLike,
) -> list[bytes]:
    """N ParamUpdates at once: row i is ``encode_param_update(plant_ids[i], epoch[i], …,
    nis[i])``, byte for byte.

    Why: a publishing round of the service covers many plants of one (n, p) group whose state
    sits in (N, ·) arrays; building the N payloads as rows of one byte matrix costs a fraction
    of N calls. Columns: ``epoch``, ``seq`` (N,) ints (numpy int arrays or lists of int),
    ``t``, ``nis`` (N,) float64 (arrays or lists of float), ``theta``, ``theta_std``
    (N, p) and ``x_hat``, ``innovation`` (N, n) float64 arrays. Any other form, and any
    invalid value, takes the per-row path (which raises the first invalid row's SchemaError).
    A column whose length is not N is refused (SchemaError naming it).
    """
    count = len(plant_ids)
    columns = {"epoch": epoch, "seq": seq, "t": t, "theta": theta, "theta_std": theta_std,
               "x_hat": x_hat, "innovation": innovation, "nis": nis}
    for name, column in columns.items():
        try:
            rows = len(column)  # type: ignore[arg-type]
        except TypeError:
            rows = -1
        if rows != count:
            raise SchemaError(name, f"{count} rows (one per plant id)",
                              "no rows" if rows < 0 else f"{rows} rows")
    if count == 0:
        return []
    fast = _param_columns(plant_ids, count, columns)
    if fast is None:
        cols = cast("dict[str, Any]", columns)
        return [encode_param_update(plant_ids[i], *(cols[name][i] for name in _PARAM_FIELDS[2:]))
                for i in range(count)]
    return _param_rows(count, *fast)


def _uint_column(values: object, count: int) -> npt.NDArray[np.uint64] | None:
    """An (N,) column of Seq values as uint64, if every one is valid; else None."""
    if type(values) is np.ndarray:
        if values.shape != (count,) or values.dtype.kind not in "iu":
            return None
        array: npt.NDArray[Any] = values
    elif type(values) in (list, tuple) and set(map(type, cast("list[Any]", values))) <= {int}:
        try:
            array = np.array(values, dtype=np.int64)
        except OverflowError:
            return None
    else:
        return None
    if array.min() < 0 or array.max() > _SEQ_MAX:
        return None
    return array.astype(np.uint64)


def _float_column(values: object, shape: tuple[int, ...]) -> FloatArray | None:
    """A float64 column of exactly `shape` (a list of floats for an (N,) one), if finite."""
    if type(values) is np.ndarray:
        if values.dtype is not _F8 or values.shape[:1] != shape[:1] or values.ndim != len(
                shape) or (len(shape) == 2 and values.shape[1] > MAX_DIM):
            return None
        array: FloatArray = values
    elif len(shape) == 1 and type(values) in (list, tuple) and set(
            map(type, cast("list[Any]", values))) <= {float}:
        array = np.array(values, dtype=np.float64)
    else:
        return None
    return array if np.isfinite(array).all() else None


def _param_columns(plant_ids: Sequence[str], count: int, columns: dict[str, Any]
                   ) -> tuple[list[bytes], npt.NDArray[np.uint64], npt.NDArray[np.uint64],
                              FloatArray, list[FloatArray], FloatArray] | None:
    """The validated columns of `encode_param_updates`, or None to take the per-row path."""
    if not set(map(type, plant_ids)) <= {str}:
        return None
    heads = list(map(_PARAM_HEADS.get, plant_ids))
    if None in heads:  # not seen yet (or invalid: then the per-row path reports it)
        heads = [head or _param_head(x) for head, x in zip(heads, plant_ids, strict=True)]
        if None in heads:
            return None
    epoch = _uint_column(columns["epoch"], count)
    seq = _uint_column(columns["seq"], count)
    t = _float_column(columns["t"], (count,))
    nis = _float_column(columns["nis"], (count,))
    vectors = [_float_column(columns[name], (count, 0)) for name in _VECTOR_FIELDS]
    if epoch is None or seq is None or t is None or nis is None or not (nis >= 0.0).all():
        return None
    checked = [v for v in vectors if v is not None]
    if len(checked) != len(vectors):
        return None
    return cast("list[bytes]", heads), epoch, seq, t, checked, nis


_SMALL_GROUP: Final = 16


def _rows_of(matrix: npt.NDArray[np.uint8]) -> list[bytes]:
    """The rows of a C-contiguous byte matrix as bytes objects (one void item per row:
    ~20 ns a row where slicing one bytes object costs ~90)."""
    return cast("list[bytes]", matrix.view(np.dtype((np.void, matrix.shape[1]))).ravel().tolist())


def _param_rows(count: int, heads: list[bytes], epoch: npt.NDArray[np.uint64],
                seq: npt.NDArray[np.uint64], t: FloatArray, vectors: list[FloatArray],
                nis: FloatArray) -> list[bytes]:
    """Rows of validated columns as payloads.

    What follows seq has one length and the same fixed bytes in every row: one (N, ·) byte
    matrix, filled column block by column block. What precedes it (the plant id, epoch, seq)
    varies in length; rows that share it (usually all) are completed in one matrix too, the
    few others one by one. Fewer than `_SMALL_GROUP` rows are joined from their parts one by
    one: the matrices' ≈ 40 numpy calls are most of a handful of rows' cost (a micro-batch at a
    moderate load publishes a few updates: `encode_param_updates` of 7 rows 190–247 → 60–78 µs,
    paired in one process)."""
    if count < _SMALL_GROUP:
        return _param_joined(count, heads, epoch, seq, t, vectors, nis)
    blocks = [(_T_KEY, t.astype(">f8").view(np.uint8).reshape(count, 8))]
    for name, vector in zip(_VECTOR_FIELDS, vectors, strict=True):
        head = _vector_head(name, vector.shape[1:])
        assert head is not None  # _float_column checked the width
        blocks.append((head, np.ascontiguousarray(vector).view(np.uint8).reshape(count, -1)))
    blocks.append((_NIS_KEY, nis.astype(">f8").view(np.uint8).reshape(count, 8)))
    tail = np.empty((count, sum(len(key) + part.shape[1] for key, part in blocks)), np.uint8)
    at = 0
    for key, part in blocks:
        tail[:, at : at + len(key)] = np.frombuffer(key, np.uint8)
        at += len(key)
        tail[:, at : at + part.shape[1]] = part
        at += part.shape[1]

    sizes = list(map(len, heads))
    epoch_form = np.searchsorted(_UINT_LIMITS, epoch, side="right")
    seq_form = np.searchsorted(_UINT_LIMITS, seq, side="right")
    if (sizes.count(sizes[0]) == count and epoch_form.min() == epoch_form.max()
            and seq_form.min() == seq_form.max()):  # the usual case
        return _rows_of(_param_matrix(heads, sizes[0], int(epoch_form[0]), epoch,
                                      int(seq_form[0]), seq, tail))
    head_sizes = np.array(sizes, dtype=np.int64)
    keys = (head_sizes * 5 + epoch_form) * 5 + seq_form
    out: list[bytes] = [b""] * count
    few: list[IntArray] = []
    for key in np.unique(keys).tolist():
        rows = np.flatnonzero(keys == key)
        if rows.shape[0] < _SMALL_GROUP:
            few.append(rows)
            continue
        first = int(rows[0])
        matrix = _param_matrix([heads[i] for i in rows.tolist()], sizes[first],
                               int(epoch_form[first]), epoch[rows], int(seq_form[first]),
                               seq[rows], tail[rows])
        for i, payload in zip(rows.tolist(), _rows_of(matrix), strict=True):
            out[i] = payload
    if few:
        rows = np.concatenate(few)
        for i, e, s, rest in zip(rows.tolist(), epoch[rows].tolist(), seq[rows].tolist(),
                                 _rows_of(tail[rows]), strict=True):
            out[i] = b"".join((heads[i], _uint(e) or b"", _SEQ_KEY, _uint(s) or b"", rest))
    return out


def _param_joined(count: int, heads: list[bytes], epoch: npt.NDArray[np.uint64],
                  seq: npt.NDArray[np.uint64], t: FloatArray, vectors: list[FloatArray],
                  nis: FloatArray) -> list[bytes]:
    """`_param_rows` of a few rows: each payload joined from its parts, the same bytes."""
    keys = [_vector_head(name, vector.shape[1:]) or b""
            for name, vector in zip(_VECTOR_FIELDS, vectors, strict=True)]
    widths = [8 * vector.shape[1] for vector in vectors]
    t_bytes, nis_bytes = t.astype(">f8").tobytes(), nis.astype(">f8").tobytes()
    a, b, c, d = (np.ascontiguousarray(vector).tobytes() for vector in vectors)
    wa, wb, wc, wd = widths
    ka, kb, kc, kd = keys
    return [b"".join((head, _uint(e) or b"", _SEQ_KEY, _uint(s) or b"", _T_KEY,
                      t_bytes[8 * i : 8 * i + 8], ka, a[wa * i : wa * (i + 1)],
                      kb, b[wb * i : wb * (i + 1)], kc, c[wc * i : wc * (i + 1)],
                      kd, d[wd * i : wd * (i + 1)], _NIS_KEY, nis_bytes[8 * i : 8 * i + 8]))
            for i, (head, e, s) in enumerate(zip(heads, epoch.tolist(), seq.tolist(),
                                                 strict=True))]


def _param_matrix(heads: list[bytes], size: int, epoch_form: int, epoch: npt.NDArray[np.uint64],
                  seq_form: int, seq: npt.NDArray[np.uint64], tail: npt.NDArray[np.uint8]
                  ) -> npt.NDArray[np.uint8]:
    """Whole payloads of rows that share the head length and the forms of epoch and seq."""
    widths = (_UINT_WIDTHS[epoch_form], _UINT_WIDTHS[seq_form])
    matrix = np.empty((tail.shape[0], size + sum(widths) + 2 + len(_SEQ_KEY) + tail.shape[1]),
                      np.uint8)
    matrix[:, :size] = np.frombuffer(b"".join(heads), np.uint8).reshape(-1, size)
    at = size
    for width, values, key in ((widths[0], epoch, _SEQ_KEY), (widths[1], seq, b"")):
        if width:
            matrix[:, at] = 0xCB + width.bit_length()  # 0xcc … 0xcf
            matrix[:, at + 1 : at + 1 + width] = values.astype(f">u{width}").view(
                np.uint8).reshape(-1, width)
        else:
            matrix[:, at] = values
        at += 1 + width
        matrix[:, at : at + len(key)] = np.frombuffer(key, np.uint8)
        at += len(key)
    matrix[:, at:] = tail
    return matrix


# --- msgpack parsing ----------------------------------------------------------------------------

#: First pass: container limits so small that no nesting can allocate much (msgpack creates a
#: list of the declared length before reading its elements). One Sample fits.
_SMALL_ARRAY: Final = 8
_SMALL_MAP: Final = 8
_MSGPACK_ERRORS: Final[tuple[type[Exception], ...]] = (
    ValueError, TypeError, OverflowError, msgpack.UnpackException)


def _msgpack_object(pairs: list[tuple[Any, Any]]) -> dict[str, Any]:
    """object_pairs_hook of the model path: a dict, refusing non-str and duplicate keys."""
    obj = dict(pairs)
    for key in obj:
        if type(key) is not str:
            raise SchemaError("<payload>", "str map keys", f"a {type(key).__name__} key "
                              f"{_short(key, 40)}")
    if len(obj) != len(pairs):
        _duplicate(pairs)
    return obj


def _duplicate(pairs: list[tuple[Any, Any]]) -> None:
    seen: set[Any] = set()
    for key, _ in pairs:
        if key in seen:
            raise SchemaError(str(key), "each key at most once", "a duplicate key")
        seen.add(key)


#: strict_map_key (str or bytes keys only) is msgpack's default, and so is max_ext_len = the
#: payload's length; the model path's object_pairs_hook refuses bytes keys too.
_LIMITS: Final[dict[str, Any]] = {
    "ext_hook": slice,  # (code, data) → slice(code, data): C-speed, converted where it stands
    "max_str_len": MAX_STR_BYTES,
    "max_bin_len": 0,
}
_FAST_SMALL: Final = {**_LIMITS, "max_array_len": _SMALL_ARRAY, "max_map_len": _SMALL_MAP}
_FAST_FULL: Final = {**_LIMITS, "max_array_len": MAX_ARRAY_LEN, "max_map_len": MAX_MAP_LEN}
_MODEL_SMALL: Final = {**_FAST_SMALL, "object_pairs_hook": _msgpack_object}
_MODEL_FULL: Final = {**_FAST_FULL, "object_pairs_hook": _msgpack_object}


def _unpack(payload: bytes, small: dict[str, Any], full: dict[str, Any]) -> Any:
    """Unpack one msgpack message (ext payloads as ``slice(code, data)``)."""
    try:
        return msgpack.unpackb(payload, **small)
    except SchemaError:
        raise
    except _MSGPACK_ERRORS:
        pass  # too large for the first pass, or broken: the scan says which
    _scan_msgpack(payload)
    try:
        return msgpack.unpackb(payload, **full)
    except SchemaError:
        raise
    except _MSGPACK_ERRORS as exc:
        raise SchemaError("<payload>", "one valid msgpack message",
                          _short(f"{type(exc).__name__}: {exc}", 120)) from None


# The msgpack pre-scan: a table of what each first byte is.
_FIXED: Final = 1  # a complete item of _SIZE[b] bytes
_ARRAY, _MAP, _STR, _BIN, _EXT, _BAD = 2, 3, 4, 5, 6, 7


def _tables() -> tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]]:
    kind = [_BAD] * 256
    size = [0] * 256  # _FIXED: total size; containers/str/bin/ext: bytes of the length field
    number = [0] * 256  # size of a number / nil / bool item, else 0 (for the run skipper)
    for b in range(256):
        if b <= 0x7F or b >= 0xE0 or b in (0xC0, 0xC2, 0xC3):
            kind[b], size[b], number[b] = _FIXED, 1, 1
        elif 0x80 <= b <= 0x8F:
            kind[b] = _MAP
        elif 0x90 <= b <= 0x9F:
            kind[b] = _ARRAY
        elif 0xA0 <= b <= 0xBF:
            kind[b], size[b] = _FIXED, 1 + (b & 0x1F)
    for b, n in ((0xCC, 2), (0xD0, 2), (0xCD, 3), (0xD1, 3), (0xCA, 5), (0xCE, 5), (0xD2, 5),
                 (0xCB, 9), (0xCF, 9), (0xD3, 9)):
        kind[b], size[b], number[b] = _FIXED, n, n
    for b, n in ((0xD4, 3), (0xD5, 4), (0xD6, 6), (0xD7, 10), (0xD8, 18)):  # fixext
        kind[b], size[b] = _FIXED, n
    for b, k, n in ((0xC4, _BIN, 1), (0xC5, _BIN, 2), (0xC6, _BIN, 4), (0xC7, _EXT, 1),
                    (0xC8, _EXT, 2), (0xC9, _EXT, 4), (0xD9, _STR, 1), (0xDA, _STR, 2),
                    (0xDB, _STR, 4), (0xDC, _ARRAY, 2), (0xDD, _ARRAY, 4), (0xDE, _MAP, 2),
                    (0xDF, _MAP, 4)):
        kind[b], size[b] = k, n
    return tuple(kind), tuple(size), tuple(number)


_KIND, _SIZE, _NUMBER = _tables()
_BLOBS: Final = {_STR: ("str", MAX_STR_BYTES), _BIN: ("bin", 0),
                 _EXT: ("ext", limits.MAX_PAYLOAD_BYTES)}
#: One number / nil / bool item (the run skipper's unit).
_ITEM: Final = (rb"(?:[\x00-\x7f\xc0\xc2\xc3\xe0-\xff]|\xcd..|\xcb.{8}|\xce....|\xcc.|\xd0."
                rb"|\xd1..|[\xca\xd2]....|[\xcf\xd3].{8})")
_RUNS: Final = tuple(re.compile(_ITEM + b"{%d}" % (1 << k), re.S) for k in range(13))


def _skip_numbers(data: bytes, pos: int, n: int, end: int, whole: bool) -> tuple[int, int]:
    """Skip up to `n` number items at `pos` at C speed; return (position, items left).

    With `whole` (once per array, at its first element), an array of one fixed-size type (all
    float64, all uint16, all fixints) is recognised by one strided slice. Otherwise regexes over
    2^k items, doubling while they match, then halving: O(log n) calls, work linear in the
    items skipped (so an array alternating numbers and strings stays linear too).
    """
    size = _NUMBER[data[pos]] if pos < end else 0
    if size == 0:
        return pos, n
    stop = pos + size * n
    if whole and stop <= end:
        if size == 1:
            if data[pos:stop].isascii():  # positive fixints only
                return stop, 0
        elif data[pos:stop:size].count(data[pos]) == n:  # one type byte every `size` bytes
            return stop, 0
    k = 0
    growing = True
    while n:
        while (1 << k) > n:
            k -= 1
            growing = False
        match = _RUNS[k].match(data, pos)
        if match is not None:
            pos, n = match.end(), n - (1 << k)
            if growing and k < len(_RUNS) - 1:
                k += 1
        elif k == 0:
            break
        else:
            k -= 1
            growing = False
    return pos, n


def _scan_msgpack(data: bytes) -> None:
    """Check the structure of one msgpack message without building it.

    Linear in the payload: refuses nesting deeper than MAX_DEPTH, container / str / bin / ext
    lengths over the limits or longer than the bytes that remain (each element takes at least
    one byte), the never-used byte 0xc1, truncation and trailing bytes.
    """
    end = len(data)
    pos = 0
    left = [1]  # items still to read in each open container; left[0] is the message itself
    arrays = [False]  # whether each open container is an array
    while left:
        n = left[-1]
        if n == 0:
            left.pop()
            arrays.pop()
            continue
        if pos >= end:
            raise SchemaError("<payload>", "one complete msgpack message", "truncated data")
        if n >= _SMALL_ARRAY and arrays[-1]:
            pos, n = _skip_numbers(data, pos, n, end, False)
            if n == 0:
                left[-1] = 0
                continue
            if pos >= end:
                raise SchemaError("<payload>", "one complete msgpack message", "truncated data")
        left[-1] = n - 1
        b = data[pos]
        kind = _KIND[b]
        if kind == _FIXED:
            pos += _SIZE[b]
            continue
        if kind == _BAD:
            raise SchemaError("<payload>", "valid msgpack", f"the byte 0x{b:02x} at {pos}")
        width = _SIZE[b]
        if width:
            if pos + 1 + width > end:
                raise SchemaError("<payload>", "one complete msgpack message", "truncated data")
            length = int.from_bytes(data[pos + 1 : pos + 1 + width], "big")
            pos += 1 + width
        else:
            length = b & 0x0F
            pos += 1
        room = end - pos
        if kind in (_ARRAY, _MAP):
            items = length if kind == _ARRAY else 2 * length
            limit = MAX_ARRAY_LEN if kind == _ARRAY else MAX_MAP_LEN
            if length > limit:
                what = "array" if kind == _ARRAY else "map"
                raise SchemaError("<payload>", f"a msgpack {what} of at most {limit} elements",
                                  f"{length} declared")
            if items > room:
                raise SchemaError("<payload>", "one complete msgpack message",
                                  f"{items} items declared, {room} bytes left")
            if len(left) > MAX_DEPTH:
                raise SchemaError("<payload>", f"containers nested at most {MAX_DEPTH} deep",
                                  "deeper nesting")
            if kind == _ARRAY and items >= _SMALL_ARRAY:
                pos, items = _skip_numbers(data, pos, items, end, True)
            left.append(items)
            arrays.append(kind == _ARRAY)
            continue
        what, limit = _BLOBS[kind]
        if length > limit:
            raise SchemaError("<payload>", f"a msgpack {what} of at most {limit} bytes",
                              f"{length} declared")
        length += kind == _EXT  # the ext type byte
        if length > room:
            raise SchemaError("<payload>", "one complete msgpack message",
                              f"{length} bytes declared, {room} left")
        pos += length
    if pos != end:
        raise SchemaError("<payload>", "one msgpack message",
                          f"{end - pos} bytes after its end" if pos < end else "truncated data")


# --- JSON parsing -------------------------------------------------------------------------------

_J_ATOM: Final = r'[^\[\]{}"]++|"(?:[^"\\]++|\\.)*+"'


def _nesting_pattern(depth: int) -> re.Pattern[str]:
    """Text whose brackets (outside strings) balance and nest at most `depth` deep.

    Possessive quantifiers and alternatives told apart by their first character: no
    backtracking, linear time, whatever the input.
    """
    inner = f"(?:{_J_ATOM})*+"
    for _ in range(depth):
        inner = f"(?:{_J_ATOM}|[\\[{{]{inner}[\\]}}])*+"
    return re.compile(inner, re.S)


_JSON_NESTING: Final = _nesting_pattern(MAX_DEPTH)


def _json_object(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    obj = dict(pairs)
    if len(obj) != len(pairs):
        _duplicate(pairs)
    return obj


def _json_constant(name: str) -> None:
    raise SchemaError("<payload>", "JSON numbers (no NaN or Infinity)", name)


def _load_json(payload: bytes) -> Any:
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SchemaError("<payload>", "UTF-8 text", f"invalid UTF-8 at byte {exc.start}") from None
    if text.count("[") + text.count("{") > MAX_DEPTH and _JSON_NESTING.fullmatch(text) is None:
        raise SchemaError("<payload>", f"JSON nested at most {MAX_DEPTH} deep, with balanced "
                          "brackets", "deeper nesting or unbalanced brackets")
    try:
        return json.loads(text, object_pairs_hook=_json_object, parse_constant=_json_constant)
    except SchemaError:
        raise
    except (ValueError, RecursionError) as exc:
        raise SchemaError("<payload>", "valid JSON", _short(str(exc), 120)) from None


# --- the model path -----------------------------------------------------------------------------

_PLAIN_LEAVES: Final = frozenset({str, int, float, bool, type(None)})
_NUMBERS: Final = frozenset({int, float})


def _check_text(text: str, path: str) -> None:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise SchemaError(path, "valid Unicode text", "a lone surrogate") from None


def _walk(node: dict[str, Any] | list[Any], path: str, depth: int, is_json: bool) -> None:
    """Depth, leaf types and text of plain data; ext payloads (map values) become arrays."""
    if depth > MAX_DEPTH:
        raise SchemaError(path or "<payload>", f"containers nested at most {MAX_DEPTH} deep",
                          "deeper nesting")
    if type(node) is dict:
        for key, value in node.items():
            if is_json and not key.isascii():
                _check_text(key, _join(path, "<key>"))
            kind = type(value)
            if kind is slice:
                node[key] = _ext_view(value.start, value.stop, _join(path, key))
            elif kind is dict or kind is list:
                _walk(value, _join(path, key), depth + 1, is_json)
            elif kind is str:
                if is_json and not value.isascii():
                    _check_text(value, _join(path, key))
            elif kind not in _PLAIN_LEAVES:
                _leaf_error(value, _join(path, key))
        return
    if set(map(type, node)) <= _NUMBERS:
        return
    for index, item in enumerate(node):
        kind = type(item)
        if kind is dict or kind is list:  # (mypy does not narrow `item` by `kind`)
            _walk(cast("dict[str, Any] | list[Any]", item), _join(path, index), depth + 1,
                  is_json)
        elif kind is str:
            if is_json and not item.isascii():
                _check_text(item, _join(path, index))
        elif kind is slice:
            raise SchemaError(_join(path, index), "a number (an ext array is a whole field, "
                              "never an element of an array)", "an ext array")
        elif kind not in _PLAIN_LEAVES:
            _leaf_error(item, _join(path, index))


def _leaf_error(value: object, path: str) -> None:
    raise SchemaError(path, "a number, string, boolean, nil, array, map or ext type 1",
                      type(value).__name__)


def _plain(payload: bytes, fmt: Format, what: str) -> dict[str, Any]:
    """Parse and check a payload into the plain data the models validate."""
    is_json = fmt == "json"
    obj = _load_json(payload) if is_json else _unpack(payload, _MODEL_SMALL, _MODEL_FULL)
    if type(obj) is not dict:
        raise SchemaError("<payload>", f"a map (one {what})", _short(obj))
    _walk(obj, "", 1, is_json)
    return obj


_NAMED: Final = re.compile(r"([A-Za-z_][A-Za-z0-9_]*): (.*)", re.S)
_EXPECTED_GOT: Final = re.compile(r"(?:expected )?(.*?), got (.*)", re.S)


def schema_error(exc: ValidationError) -> SchemaError:
    """The first error of a pydantic ValidationError as a SchemaError."""
    first = exc.errors(include_url=False)[0]
    loc = [str(part) for part in first["loc"]]
    kind = first["type"]
    message = first["msg"]
    value = first.get("input")
    cause = (first.get("ctx") or {}).get("error")
    if isinstance(cause, InvalidArgumentError):  # a LibraryError / SchemaError of a validator
        inner = re.sub(r"\[(\d+)\]", r".\1", cause.argument).split(".")
        if loc and inner and inner[0] == loc[-1]:
            loc.pop()
        return SchemaError(".".join(loc + inner), cause.expected, cause.received)
    if kind == "missing":
        return SchemaError(".".join(loc), "a value (the field is required)", "nothing")
    if kind == "extra_forbidden":
        return SchemaError(".".join(loc), "no such field (unknown fields are refused)",
                           _short(value))
    message = message.removeprefix("Value error, ")
    named = _NAMED.fullmatch(message) if kind == "value_error" else None
    if named is not None:  # a model validator naming the field: "y: expected …, got …"
        loc.append(named[1])
        message = named[2]
        if isinstance(value, dict):
            value = value.get(named[1], value)
    pair = _EXPECTED_GOT.fullmatch(message)
    if pair is not None:
        expected, received = pair[1], pair[2]
    else:
        expected = message.removeprefix("Input should be ").removeprefix("expected ")
        received = _short(value)
    return SchemaError(".".join(loc) or "<payload>", expected, received)


def decode(data: bytes, encoding: str, type_: type[M]) -> M:
    """Parse `data` (in the format `encoding` selects) into a validated `type_`.

    bytes → plain data (limits, depth, ext arrays) → ``type_.model_validate``. Every problem is
    a SchemaError (pydantic's first error, its location dotted: ``"spec.library.equations.1"``).
    """
    fmt = format_of(encoding)
    payload = _payload_bytes(data)
    if not (isinstance(type_, type) and issubclass(type_, Message)):
        raise SchemaError("type_", "a message class of schemas.messages", _short(type_))
    obj = _plain(payload, fmt, type_.__name__)
    try:
        with np.errstate(all="ignore"):  # validators' float warnings change no verdict
            return type_.model_validate(obj)
    except ValidationError as exc:
        raise schema_error(exc) from None


# --- the fast path ------------------------------------------------------------------------------


class FastSample(NamedTuple):
    """One decoded, validated sample (the fields of Sample, as plain values).

    Arrays are read-only, C-contiguous, aligned float64: ``y`` (n,), ``u`` (m,) or None,
    ``psi`` (n, p) or None.
    """

    seq: int
    t: float
    y: FloatArray
    u: FloatArray | None
    psi: FloatArray | None


class FastBatch(NamedTuple):
    """K decoded, validated samples, column by column (the fields of SampleBatch).

    ``seq`` (K,) int64 strictly increasing, ``t`` (K,), ``y`` (K, n), ``u`` (K, m) or None,
    ``psi`` (K, n, p) or None; read-only, C-contiguous, aligned.
    """

    seq: IntArray
    t: FloatArray
    y: FloatArray
    u: FloatArray | None
    psi: FloatArray | None

    @property
    def K(self) -> int:
        """The number of samples."""
        return int(self.seq.shape[0])


class _Plan(NamedTuple):
    """Where everything sits in one canonical Sample layout: one (n, m, p), one seq width, u and
    Ψ present or nil. Built once per layout so that the positional parsers only compare and
    slice (no offset arithmetic per payload). Offsets are from the start of the payload."""

    head: struct.Struct  # unpacks (seq, t) at once
    t_at: int  # _CANONICAL_T
    y_at: int  # y's key + ext header
    y_tpl: bytes
    y0: int  # y's values: [y0, y1)
    y1: int
    y_shape: tuple[int, ...]
    u_tpl: bytes  # at y1: u's key + ext header, or _U_NIL
    u0: int | None  # u's values [u0, u1), None if nil
    u1: int
    u_shape: tuple[int, ...]
    psi_tpl: bytes  # at u1: Ψ's key + ext header, or _PSI_NIL
    psi0: int | None  # Ψ's values [psi0, length), None if nil
    length: int
    psi_shape: tuple[int, ...]
    width: int  # bytes of seq after its head byte (0: a positive fixint)
    windows: tuple[tuple[int, np.uint64, np.uint64 | None], ...]  # see _windows


class _Plans(dict[int, _Plan]):
    """The canonical layouts of one (n, m, p, library, inputs_required), by
    ``length << 4 | seq width``. Equal and hashed by that key (which determines the contents),
    so that a SampleLayout holding it stays hashable: the service keys dicts by layout.

    ``batches`` holds the SampleBatch layouts of the same plant, built on first use per batch
    size K (see `_batch_plans`)."""

    __slots__ = ("arrays", "batches", "by_length", "key")

    def __init__(self, key: tuple[int, int, int, bool, bool], plans: list[_Plan]) -> None:
        super().__init__((plan.length << 4 | plan.width, plan) for plan in plans)
        assert len(self) == len(plans), "a length and a seq width determine the layout"
        self.key = key
        self.batches: dict[int, dict[int, _BatchPlan]] = {}
        self.by_length: dict[int, list[_Plan]] = {}
        self.arrays: dict[int, CanonicalPlans] = {}  # `canonical_plans`, by length
        for plan in plans:
            self.by_length.setdefault(plan.length, []).append(plan)

    def __hash__(self) -> int:  # type: ignore[override]  # dict says unhashable; this is not
        return hash(self.key)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Plans) and self.key == other.key

    def __ne__(self, other: object) -> bool:
        return not self == other

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickled (and copied) as its key: a SampleLayout pickles as before, and the plans
        (whose struct.Structs do not pickle) are rebuilt, or found in the cache."""
        return _plans_of, (self.key,)


def _plans_of(key: tuple[int, int, int, bool, bool]) -> _Plans:
    return _canonical(*key).plans


class _Canonical(NamedTuple):
    """The exact bytes our own encoder writes around a Sample's arrays, for one (n, m, p), and
    where each part sits in every payload a plant with these flags may send (`plans`)."""

    y: bytes
    u: bytes
    psi: bytes
    plans: _Plans


_CANONICAL: dict[tuple[int, int, int, bool, bool], _Canonical] = {}
_CANONICAL_PREFIX: Final = b"\x86\xa1v\x01\xa3seq"  # a 6-entry map, "v": 1, "seq"
_CANONICAL_T: Final = b"\xa1t\xcb"  # "t": float64
_U_NIL: Final = b"\xa1u\xc0"
_PSI_NIL: Final = b"\xa3psi\xc0"
_BE_DOUBLE: Final = struct.Struct(">d")
_UINT_SIZES: Final = {0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8}
_NO_WIDTH: Final = 15
#: seq's head byte (the payload's 9th) → bytes that follow it; _NO_WIDTH if not a msgpack uint.
_SEQ_WIDTHS: Final = bytes(0 if b < 0x80 else _UINT_SIZES.get(b, _NO_WIDTH) for b in range(256))
_SEQ_WIDTH_TABLE: Final = np.frombuffer(_SEQ_WIDTHS, np.uint8)
#: (seq, t) of a canonical payload in one unpack, by seq width.
_HEADS: Final = {0: struct.Struct(">8xB3xd"), 1: struct.Struct(">9xB3xd"),
                 2: struct.Struct(">9xH3xd"), 4: struct.Struct(">9xI3xd"),
                 8: struct.Struct(">9xQ3xd")}


def _ext_header(shape: tuple[int, ...]) -> bytes:
    count = int(np.prod(shape))
    packed: bytes = msgpack.packb(msgpack.ExtType(EXT_ARRAY, _ext_payload(np.zeros(shape))))
    return packed[: len(packed) - 8 * count]


def _plan(tpl: tuple[bytes, bytes, bytes], n: int, m: int, p: int, width: int, with_u: bool,
          with_psi: bool) -> _Plan:
    t_at = 9 + width
    y_at = t_at + 11
    y0 = y_at + len(tpl[0])
    y1 = y0 + 8 * n
    u_tpl = tpl[1] if with_u else _U_NIL
    u0 = y1 + len(u_tpl) if with_u else None
    u1 = y1 + len(u_tpl) + (8 * m if with_u else 0)
    psi_tpl = tpl[2] if with_psi else _PSI_NIL
    psi0 = u1 + len(psi_tpl) if with_psi else None
    length = u1 + len(psi_tpl) + (8 * n * p if with_psi else 0)
    fixed = [(0, _CANONICAL_PREFIX), (t_at, _CANONICAL_T), (y_at, tpl[0]), (y1, u_tpl),
             (u1, psi_tpl)]
    if width:
        fixed.append((8, bytes((0xCB + width.bit_length(),))))
    return _Plan(_HEADS[width], t_at, y_at, tpl[0], y0, y1, (n,), u_tpl, u0, u1, (m,), psi_tpl,
                 psi0, length, (n, p), width, _windows(fixed, length))


def _windows(fixed: list[tuple[int, bytes]], length: int
             ) -> tuple[tuple[int, np.uint64, np.uint64 | None], ...]:
    """The fixed bytes of a layout as 8-byte windows ``(offset, bytes, mask or None)``.

    Why: the vectorised decoder reads a window of every row at once as one (unaligned) uint64
    and compares it, with no per-byte gather and no reduction along the row; about seven
    windows cover a Sample's ~40 fixed bytes. Bytes of a window that are not fixed (seq, t)
    are masked out."""
    is_fixed = bytearray(length)
    value = bytearray(length)
    for at, part in fixed:
        is_fixed[at : at + len(part)] = b"\x01" * len(part)
        value[at : at + len(part)] = part
    windows = []
    todo = bytearray(is_fixed)
    while 1 in todo:
        at = min(todo.index(1), length - 8)
        mask = bytes(0xFF if is_fixed[at + i] else 0 for i in range(8))
        want = bytes(v & k for v, k in zip(value[at : at + 8], mask, strict=True))
        as_word = np.frombuffer(want + mask, np.uint64)
        windows.append((at, as_word[0], None if mask == b"\xff" * 8 else as_word[1]))
        todo[at : at + 8] = bytes(8)
    return tuple(windows)


def _canonical(n: int, m: int, p: int, library: bool = False, inputs_required: bool = False
               ) -> _Canonical:
    """The templates of (n, m, p) and the canonical layouts a plant with these flags accepts
    (u nil only if its inputs are not required, Ψ nil only with a library)."""
    key = (n, m, p, library, inputs_required)
    found = _CANONICAL.get(key)
    if found is None:
        if len(_CANONICAL) >= 1024:
            _CANONICAL.clear()
        tpl = (b"\xa1y" + _ext_header((n,)), b"\xa1u" + _ext_header((m,)),
               b"\xa3psi" + _ext_header((n, p)))
        plans = [_plan(tpl, n, m, p, width, with_u, with_psi)
                 for width in _HEADS for with_u in (False, True) for with_psi in (False, True)
                 if (with_u or not inputs_required) and (with_psi or library)]
        found = _CANONICAL[key] = _Canonical(*tpl, _Plans(key, plans))
    return found


class SampleLayout(NamedTuple):
    """What the fast path needs of a PlantSpec, computed once (``SampleLayout.of(spec)``).

    Passing one instead of the PlantSpec saves a few property look-ups per call.
    """

    n: int
    m: int
    p: int
    library: bool
    inputs_required: bool
    spec: PlantSpec
    canonical: _Canonical

    @classmethod
    def of(cls, spec: PlantSpec) -> SampleLayout:
        if not isinstance(spec, PlantSpec):
            raise SchemaError("spec", "a PlantSpec", type(spec).__name__)
        library = spec.library is not None
        inputs_required = library and spec.m > 0
        return cls(spec.n, spec.m, spec.p, library, inputs_required, spec,
                   _canonical(spec.n, spec.m, spec.p, library, inputs_required))


_LAYOUTS: dict[int, SampleLayout] = {}
_LAYOUT_CACHE_SIZE: Final = 4096


def _layout(spec: PlantSpec | SampleLayout) -> SampleLayout:
    if type(spec) is SampleLayout:
        return spec
    layout = _LAYOUTS.get(id(spec))
    if layout is not None and layout.spec is spec:
        return layout
    layout = SampleLayout.of(cast("PlantSpec", spec))
    if len(_LAYOUTS) >= _LAYOUT_CACHE_SIZE:
        _LAYOUTS.clear()
    _LAYOUTS[id(spec)] = layout  # the layout holds the spec: its id cannot be reused meanwhile
    return layout


_SAMPLE_FIELDS: Final = frozenset(Sample.model_fields)
_BATCH_FIELDS: Final = frozenset(SampleBatch.model_fields)


def _bytes_are_aligned() -> bool:
    """Whether CPython hands out bytes objects whose data is 8-byte aligned (it does: the data
    sits at a fixed offset of 32 (64-bit) or 16 (32-bit) from a 16-byte aligned allocation)."""
    return all(np.frombuffer(bytes(n + 16)[13 : 13 + n], _F8).flags.aligned
               for n in (8, 64, 1024, 1 << 16))


#: An ext's values sliced out of msgpack's bytes object are a new, aligned bytes object.
_ALIGNED_SLICES: Final = _bytes_are_aligned()


_SMALL_COUNT: Final = 64
#: NamedTuple construction without the generated __new__'s Python frame.
_new_tuple: Final = tuple.__new__


class _BailError(Exception):
    """Internal: the fast checks do not accept this payload outright; ask the model path."""


def _ext_fast(value: slice, ndim: int) -> FloatArray:
    """An ext type 1 payload as a read-only, aligned float64 array; _BailError on any doubt."""
    raw: bytes = value.stop  # msgpack hands ext data over as bytes
    try:
        shape, offset, count = _HEADERS[raw[: 1 + 4 * raw[0]]]
    except (KeyError, IndexError):
        try:
            shape, offset, count = _ext_layout_slow(value.start, raw, "")
        except SchemaError:
            raise _BailError from None
    if value.start != EXT_ARRAY or len(shape) != ndim or len(raw) != offset + 8 * count:
        raise _BailError
    data = raw[offset:]  # one copy, into a fresh (aligned) bytes object the array keeps
    if _ALIGNED_SLICES:
        array: FloatArray = np.ndarray(shape, _F8, data)  # read-only: bytes are immutable
    else:
        array = np.frombuffer(data, _F8).astype(np.float64).reshape(shape)
        array.setflags(write=False)
    if count > _SMALL_COUNT:
        if not np.isfinite(array).all():
            raise _BailError
    else:  # cheaper for a few values: the sign and high exponent byte of every float64
        top = data[7::8]
        if (0x7F in top or 0xFF in top) and not np.isfinite(array).all():
            raise _BailError  # an exponent ≥ 0x7f0 somewhere: only then look closer
    return array


def _list_fast(value: list[Any], ndim: int, numbers_only: bool) -> FloatArray:
    """A nested list of numbers as a read-only float64 array; _BailError on any doubt.

    The same conversion as the models' validator (np.array(value, float64)); `numbers_only`
    says the payload can hold no booleans or strings (JSON without them), otherwise the leaves
    are checked to be ints and floats first (np.array would turn True and "2" into numbers).
    """
    if not numbers_only:
        rows: list[Any] = [value]
        for _ in range(ndim - 1):
            rows = [item for row in rows for item in row]
            if not all(type(row) is list for row in rows):
                raise _BailError
        if not all(set(map(type, row)) <= _NUMBERS for row in rows):
            raise _BailError
    try:
        array: FloatArray = np.array(value, dtype=np.float64)
    except (ValueError, TypeError, OverflowError):
        raise _BailError from None
    if array.ndim != ndim or not np.isfinite(array).all():
        raise _BailError
    array.setflags(write=False)
    return array


def _fast_array(value: object, ndim: int, numbers_only: bool) -> FloatArray:
    if type(value) is slice:
        return _ext_fast(value, ndim)
    if type(value) is list:
        return _list_fast(value, ndim, numbers_only)
    raise _BailError


def _map_length(payload: bytes) -> int:
    """The entry count in the header of the top-level msgpack map (-1: not a map)."""
    b = payload[0]
    if 0x80 <= b <= 0x8F:
        return b & 0x0F
    if b == 0xDE:
        return int.from_bytes(payload[1:3], "big")
    if b == 0xDF:
        return int.from_bytes(payload[1:5], "big")
    return -1


def _fast_map(obj: Any, payload: bytes, fmt: Format, fields: frozenset[str]) -> bool:
    """The checks of the model path's parse for one sample map: a map of known str keys, each
    once, ``v`` 1. Returns whether nested lists can only hold numbers (JSON without booleans
    and strings)."""
    if type(obj) is not dict or not fields.issuperset(obj):
        raise _BailError
    version = obj.get("v", 1)
    if type(version) is not int or version != 1:
        raise _BailError
    if fmt == "msgpack":
        b = payload[0]
        if len(obj) != (b & 0x0F if 0x80 <= b <= 0x8F else _map_length(payload)):
            raise _BailError  # a duplicate key
        return False
    # JSON: the only strings are the keys (two quotes each) and no true / false literal.
    return payload.count(b'"') == 2 * len(obj) and b"true" not in payload and (
        b"false" not in payload)


def _fast_sample(obj: Any, payload: bytes, fmt: Format, layout: SampleLayout) -> FastSample:
    numbers_only = _fast_map(obj, payload, fmt, _SAMPLE_FIELDS)
    get = obj.get
    seq = get("seq")
    if type(seq) is not int or not 0 <= seq <= _SEQ_MAX:
        raise _BailError
    t = get("t")
    if type(t) is float:
        if not math.isfinite(t):
            raise _BailError
    elif type(t) is int and -_EXACT_INT_FLOAT <= t <= _EXACT_INT_FLOAT:
        t = float(t)
    else:
        raise _BailError
    y = get("y")
    y = _ext_fast(y, 1) if type(y) is slice else _fast_array(y, 1, numbers_only)
    if y.shape[0] != layout.n:
        raise _BailError
    u = get("u")
    if u is not None:
        u = _ext_fast(u, 1) if type(u) is slice else _fast_array(u, 1, numbers_only)
        if u.shape[0] != layout.m:
            raise _BailError
    elif layout.inputs_required:
        raise _BailError
    psi = get("psi")
    if psi is not None:
        psi = _ext_fast(psi, 2) if type(psi) is slice else _fast_array(psi, 2, numbers_only)
        if psi.shape != (layout.n, layout.p):
            raise _BailError
    elif not layout.library:
        raise _BailError
    return _new_tuple(FastSample, (seq, t, y, u, psi))


def _aligned_copy(shape: tuple[int, ...], dtype: np.dtype[np.float64], data: bytes) -> FloatArray:
    """A read-only, aligned copy of `data`'s float64s (for a Python whose bytes may be
    unaligned; CPython's are not, and there `np.ndarray` wraps the bytes directly)."""
    array = np.frombuffer(data, dtype).reshape(shape).copy()
    array.setflags(write=False)
    return array


#: `(shape, dtype, data)` → a read-only, aligned float64 array that keeps `data` (a fresh bytes
#: slice): bytes are immutable, so wrapping them is as safe as a copy and cheaper.
_wrap: Final = cast("Callable[[tuple[int, ...], np.dtype[np.float64], bytes], FloatArray]",
                    np.ndarray if _ALIGNED_SLICES else _aligned_copy)


def _all_finite(data: bytes) -> bool:
    """Whether every float64 in `data` is finite; called only when a quick look at the high
    bytes could not tell (see `_canonical_sample`)."""
    return bool(np.isfinite(np.frombuffer(data, _F8)).all())


def _canonical_sample(payload: bytes, layout: SampleLayout) -> FastSample | None:
    """The Sample exactly as `encode` writes it (keys in field order, seq as a msgpack uint,
    t as float64, arrays as ext 1), parsed by position without unpacking; None for any other
    payload (which then takes the general fast path). Accepts a subset of what that path does.

    The length and seq's head byte select one precomputed `_Plan` (it says where every part
    sits); the payload must then hold exactly its fixed bytes, finite values and a seq ≤ 2^63-1.
    """
    try:
        plan = layout.canonical.plans.get(len(payload) << 4 | _SEQ_WIDTHS[payload[8]])
    except IndexError:
        return None  # shorter than any Sample
    if plan is None or not payload.startswith(_CANONICAL_PREFIX):
        return None
    (head, t_at, y_at, y_tpl, y0, y1, y_shape, u_tpl, u0, u1, u_shape, psi_tpl, psi0, end,
     psi_shape, _, _) = plan
    seq, t = head.unpack_from(payload)
    if not (seq <= _SEQ_MAX and _isfinite(t) and payload.startswith(_CANONICAL_T, t_at)
            and payload.startswith(y_tpl, y_at) and payload.startswith(u_tpl, y1)
            and payload.startswith(psi_tpl, u1)):
        return None
    y = _finite_column(payload, y0, y1, y_shape)
    if y is None:
        return None
    u = None if u0 is None else _finite_column(payload, u0, u1, u_shape)
    psi = None if psi0 is None else _finite_column(payload, psi0, end, psi_shape)
    if (u is None and u0 is not None) or (psi is None and psi0 is not None):
        return None
    return _new_tuple(FastSample, (seq, t, y, u, psi))


BoolArray = npt.NDArray[np.bool_]


class CanonicalSamples(NamedTuple):
    """N single-Sample payloads of one plant layout, decoded column by column
    (:func:`decode_canonical_samples`).

    ``ok`` (N,): the rows decoded here. In an ok row every other column holds exactly what
    ``decode_sample_fast`` returns for that payload; the other rows hold anything. ``seq``
    (N,) int64, ``t`` (N,), ``y`` (N, n), ``u`` (N, m) or None (None exactly when no ok row
    carries u), ``psi`` (N, n, p) or None (likewise); ``has_u`` / ``has_psi`` (N,): the ok
    rows that carry u / Ψ (in the default uniform mode, all ok rows or none). Fresh,
    C-contiguous, aligned, writeable arrays the caller owns.
    """

    ok: BoolArray
    seq: IntArray
    t: FloatArray
    y: FloatArray
    u: FloatArray | None
    psi: FloatArray | None
    has_u: BoolArray
    has_psi: BoolArray


_BE_F8: Final = np.dtype(">f8")
_BE_UINTS: Final[dict[int, np.dtype[np.unsignedinteger[Any]]]] = {
    1: np.dtype(">u1"), 2: np.dtype(">u2"), 4: np.dtype(">u4"), 8: np.dtype(">u8")}


def _payload_lengths(payloads: Sequence[bytes]) -> list[int]:
    """Each payload's length; -1 for anything that is not exactly bytes (``decode_sample_fast``
    refuses a bytes subclass, and a bytearray is never canonical there), so that such rows are
    never decoded here and the caller's fallback reports them."""
    if set(map(type, payloads)) <= {bytes}:
        return list(map(len, payloads))
    return [len(x) if type(x) is bytes else -1 for x in payloads]


def _pick(items: Sequence[bytes], rows: IntArray) -> Sequence[bytes]:
    """``[items[i] for i in rows]``, at C speed (itemgetter; one row is no tuple there)."""
    if rows.shape[0] == 1:
        return [items[int(rows[0])]]
    return cast("tuple[bytes, ...]", operator.itemgetter(*rows.tolist())(items))


class CanonicalPlans(NamedTuple):
    """The canonical single-Sample layouts of one byte length, as arrays, for a compiled
    decoder that gives `decode_canonical_samples`' verdict (the service's). `plans` (P, 7)
    int64, one row per layout: seq width (bytes after its head byte, 0 for a positive
    fixint), where t's key starts (its big-endian value 3 bytes on), where y's, u's and Ψ's
    little-endian values start (u and Ψ: -1 if nil), and rows ``[first, end)`` of `fixed`,
    its fixed bytes as (offset, mask, want) int64 rows: the payload's byte at offset, and-ed
    with mask, must equal want. `widths` (256,) uint8: seq's width by its head byte (the
    payload's 9th); a width no layout has if it is no msgpack uint."""

    plans: IntArray
    fixed: IntArray
    widths: npt.NDArray[np.uint8]


def canonical_plans(layout: SampleLayout | PlantSpec, length: int) -> CanonicalPlans | None:
    """`CanonicalPlans` of the payloads of `length` bytes for `layout`; None if no canonical
    Sample of it has that length."""
    plans = _layout(layout).canonical.plans
    found = plans.arrays.get(length)
    if found is None and length in plans.by_length:
        rows: list[tuple[int, ...]] = []
        fixed: list[tuple[int, int, int]] = []
        for plan in plans.by_length[length]:
            first = len(fixed)
            for at, want, mask in plan.windows:  # (the windows' bytes that are fixed)
                wants = int(want).to_bytes(8, "little")
                masks = b"\xff" * 8 if mask is None else int(mask).to_bytes(8, "little")
                fixed += [(at + k, masks[k], wants[k]) for k in range(8) if masks[k]]
            rows.append((plan.width, plan.t_at, plan.y0, -1 if plan.u0 is None else plan.u0,
                         -1 if plan.psi0 is None else plan.psi0, first, len(fixed)))
        found = plans.arrays[length] = CanonicalPlans(
            np.array(rows, dtype=np.int64), np.array(fixed, dtype=np.int64), _SEQ_WIDTH_TABLE)
    return found


def decode_canonical_samples(
    payloads: Sequence[bytes], layout: SampleLayout | PlantSpec, *, mixed: bool = False
) -> CanonicalSamples:
    """Many single-Sample msgpack payloads for plants of one layout, decoded at once.

    Why: the service receives up to ~10⁵ Samples a second, each its own message; even the
    positional parser costs ~2 µs in Python per message, while these payloads, when our own
    encoder (or a device copying its layout) wrote them, differ only in their values. So the
    payloads are grouped by length and seq width, joined, and read as a (K, length) byte
    matrix: the fixed bytes are compared, seq / t / y / u / Ψ read at their fixed offsets and
    checked finite, all vectorised. The verdict depends only on the layout's n, m, p and
    library / inputs_required flags (not on the rest of its spec).

    A row is ok exactly when `_canonical_sample` (the positional parser ``decode_sample_fast``
    tries first) accepts it; then ``decode_sample_fast(payload, "application/msgpack",
    layout)`` returns bit-identical values. Every other row (valid in another form, or
    invalid, or not a bytes object) is left to the caller: ``decode_samples_fast`` per
    message gives its verdict and error. Nothing here raises for a payload.

    Payloads with and without u or Ψ may be mixed. By default the result is *uniform*: rows
    of the less common kind (fewer ok rows with u than without, or the reverse; the same for
    Ψ; on a tie, those with) are not ok, so ``u`` / ``psi`` is None or an array valid in
    every ok row. With ``mixed=True`` every canonical row is ok and ``has_u`` / ``has_psi``
    say which carry what (the others hold zeros in ``u`` / ``psi``).
    """
    layout = _layout(layout)
    count = len(payloads)
    n, m, p = layout.n, layout.m, layout.p
    ok = np.zeros(count, dtype=np.bool_)
    seq = np.zeros(count, dtype=np.int64)
    t = np.zeros(count, dtype=np.float64)
    y = np.zeros((count, n), dtype=np.float64)
    u = np.zeros((count, m), dtype=np.float64)
    psi = np.zeros((count, n, p), dtype=np.float64)
    has_u = np.zeros(count, dtype=np.bool_)
    has_psi = np.zeros(count, dtype=np.bool_)
    by_length = layout.canonical.plans.by_length
    if count:
        lengths = _payload_lengths(payloads)
        first = lengths[0]
        if first in by_length and lengths.count(first) == count:
            groups: list[tuple[int, IntArray | None]] = [(first, None)]  # the usual case
        else:
            sizes = np.array(lengths, dtype=np.int64)
            groups = [(size, np.flatnonzero(sizes == size))
                      for size in set(lengths) if size in by_length]
        for size, rows in groups:
            chosen = payloads if rows is None else _pick(payloads, rows)
            matrix = np.frombuffer(b"".join(chosen), np.uint8).reshape(-1, size)
            widths = _SEQ_WIDTH_TABLE[matrix[:, 8]]
            for plan in by_length[size]:
                where = widths == plan.width
                if where.all():
                    block, target = matrix, (slice(None) if rows is None else rows)
                elif where.any():
                    block = matrix[where]
                    target = np.flatnonzero(where) if rows is None else rows[where]
                else:
                    continue
                good = _decode_block(block, plan, target, seq, t, y, u, psi)
                ok[target] = good
                if plan.u0 is not None:
                    has_u[target] = good
                if plan.psi0 is not None:
                    has_psi[target] = good
        # Finite values, over whole columns: one quick test in the usual case (all finite,
        # the rows left out included), the per-row one only when something is not.
        for column in (t, y, u, psi):
            if not np.isfinite(column).all():
                ok &= np.isfinite(column.reshape(count, -1)).all(axis=1)
    if not mixed:
        for present in (has_u, has_psi):
            present &= ok
            with_it = int(np.count_nonzero(present))
            without = int(np.count_nonzero(ok)) - with_it
            if with_it and without:  # the fewer rows (on a tie, those with) are not ok
                ok &= present if with_it > without else ~present
    has_u &= ok
    has_psi &= ok
    return _new_tuple(CanonicalSamples, (
        ok, seq, t, y, u if has_u.any() else None, psi if has_psi.any() else None,
        has_u, has_psi))


def _decode_block(block: npt.NDArray[np.uint8], plan: _Plan, target: IntArray | slice,
                  seq: IntArray, t: FloatArray, y: FloatArray, u: FloatArray,
                  psi: FloatArray) -> BoolArray:
    """Copy the values of `block`'s rows (payloads of `plan`'s length and seq width) into the
    rows `target` of the result columns; return which rows hold the plan's fixed bytes and a
    seq ≤ 2^63-1 (finiteness is the caller's, over whole columns)."""
    good: BoolArray | None = None
    for at, want, mask in plan.windows:
        word = block[:, at : at + 8].view(np.uint64)[:, 0]
        same = word == want if mask is None else (word & mask) == want
        good = same if good is None else good & same
    assert good is not None  # every layout has fixed bytes
    width = plan.width
    if width:
        values = block[:, 9 : 9 + width].view(_BE_UINTS[width])[:, 0]
        if width == 8:
            good &= values <= _SEQ_MAX
        seq[target] = values
    else:
        seq[target] = block[:, 8]
    t[target] = block[:, plan.t_at + 3 : plan.t_at + 11].view(_BE_F8)[:, 0]
    y[target] = block[:, plan.y0 : plan.y1].view(_F8)
    if plan.u0 is not None:
        u[target] = block[:, plan.u0 : plan.u1].view(_F8)
    if plan.psi0 is not None:
        psi[target] = block[:, plan.psi0 : plan.length].view(_F8).reshape(-1, *plan.psi_shape)
    return good


def _fast_seq(seq_list: object) -> IntArray:
    """A batch's seq list as int64: ints (not bools) 0 … 2^63-1, strictly increasing."""
    if type(seq_list) is not list or not 1 <= len(seq_list) <= limits.MAX_BATCH:
        raise _BailError
    try:
        if type(sum(seq_list)) is not int:  # a float somewhere (None or str: TypeError)
            raise _BailError
        seq: IntArray = np.fromiter(seq_list, np.int64, len(seq_list))
    except (TypeError, OverflowError):
        raise _BailError from None
    if seq[0] < 0 or not (seq[1:] > seq[:-1]).all():
        raise _BailError
    # A bool would be a 0 or a 1 here; strictly increasing, only the first two can be.
    if seq[0] <= 1 and not all(type(x) is int for x in seq_list[:2]):
        raise _BailError
    seq.setflags(write=False)
    return seq


def _fast_batch(obj: Any, payload: bytes, fmt: Format, layout: SampleLayout) -> FastBatch:
    numbers_only = _fast_map(obj, payload, fmt, _BATCH_FIELDS)
    get = obj.get
    seq = _fast_seq(get("seq"))
    K = seq.shape[0]
    t = _fast_array(get("t"), 1, numbers_only)
    y = _fast_array(get("y"), 2, numbers_only)
    if t.shape[0] != K or y.shape != (K, layout.n):
        raise _BailError
    u = get("u")
    if u is not None:
        u = _fast_array(u, 2, numbers_only)
        if u.shape != (K, layout.m):
            raise _BailError
    elif layout.inputs_required:
        raise _BailError
    psi = get("psi")
    if psi is not None:
        psi = _fast_array(psi, 3, numbers_only)
        if psi.shape != (K, layout.n, layout.p):
            raise _BailError
    elif not layout.library:
        raise _BailError
    return _new_tuple(FastBatch, (seq, t, y, u, psi))


# --- the canonical SampleBatch ------------------------------------------------------------------


class _BatchPlan(NamedTuple):
    """Where everything after seq sits in one canonical SampleBatch layout: one K, u and Ψ
    present or nil. seq's ints vary in width, so offsets are from the end of the ints (the
    payload's length minus `tail`); the values lie in ``[t0, t1)``, ``[y0, y1)``, … there."""

    t_tpl: bytes  # at 0: t's key + ext header
    t0: int
    t1: int
    t_shape: tuple[int, ...]
    y_tpl: bytes  # at t1: y's key + ext header
    y0: int
    y1: int
    y_shape: tuple[int, ...]
    u_tpl: bytes  # at y1: u's key + ext header, or _U_NIL
    u0: int | None  # None if nil
    u1: int
    u_shape: tuple[int, ...]
    psi_tpl: bytes  # at u1: Ψ's key + ext header, or _PSI_NIL
    psi0: int | None  # Ψ's values [psi0, tail), None if nil
    tail: int
    psi_shape: tuple[int, ...]


#: Batch sizes whose plans one layout keeps (a device may vary K; a hostile one cannot make
#: a layout hold more than this many).
_BATCH_PLANS_SIZE: Final = 256
#: The first byte that is not a positive fixint (ends a run of them).
_HIGH_BYTE: Final = re.compile(rb"[\x80-\xff]")
#: Each byte as a bytes object (the head byte of a run, to strip).
_HEAD_BYTES: Final = tuple(bytes((b,)) for b in range(256))
#: At most this many runs of one width in seq (a strictly increasing seq in shortest form has
#: at most 5: fixint, uint 8, 16, 32, 64); more goes to the general path.
_SEQ_MAX_RUNS: Final = 8
_U1: Final = np.dtype(np.uint8)
_I8: Final = np.dtype(np.int64)


def _ext_head(shape: tuple[int, ...]) -> bytes:
    """The msgpack ext header and array header our encoder writes before the values of a
    float64 array of `shape` (what `_ext_header` gives, computed without building the array:
    a batch's Ψ may be megabytes). The ext length 1 + 4·ndim + 8·∏dims is odd, never a fixext
    size above 1, so msgpack's shortest form is ext 8/16/32."""
    size = 1 + 4 * len(shape) + 8 * math.prod(shape)
    if size <= 0xFF:
        head = bytes((0xC7, size, EXT_ARRAY))
    elif size <= 0xFFFF:
        head = b"\xc8" + size.to_bytes(2, "big") + bytes((EXT_ARRAY,))
    else:
        head = b"\xc9" + size.to_bytes(4, "big") + bytes((EXT_ARRAY,))
    return head + _HEADER_STRUCTS[len(shape)].pack(len(shape), *shape)


def _batch_plans(plans: _Plans, K: int) -> dict[int, _BatchPlan]:
    """The canonical SampleBatch layouts of K rows that `plans`' plant accepts (u nil only if
    its inputs are not required, Ψ nil only with a library), by `tail`. Cached in `plans`.

    Tails are distinct: only "u, no Ψ" and "Ψ, no u" could meet, and their lengths differ by
    8·K·(m − n·p) − 4 ± (a difference of ext header lengths, at most 3), never a multiple of 8.
    """
    n, m, p, library, inputs_required = plans.key
    t_tpl = b"\xa1t" + _ext_head((K,))
    y_tpl = b"\xa1y" + _ext_head((K, n))
    u_full = b"\xa1u" + _ext_head((K, m))
    psi_full = b"\xa3psi" + _ext_head((K, n, p))
    found: dict[int, _BatchPlan] = {}
    for with_u in (False, True):
        for with_psi in (False, True):
            if not ((with_u or not inputs_required) and (with_psi or library)):
                continue
            t0 = len(t_tpl)
            t1 = t0 + 8 * K
            y0 = t1 + len(y_tpl)
            y1 = y0 + 8 * K * n
            u_tpl = u_full if with_u else _U_NIL
            u1 = y1 + len(u_tpl) + (8 * K * m if with_u else 0)
            psi_tpl = psi_full if with_psi else _PSI_NIL
            tail = u1 + len(psi_tpl) + (8 * K * n * p if with_psi else 0)
            assert tail not in found, "a tail determines the layout"
            found[tail] = _BatchPlan(
                t_tpl, t0, t1, (K,), y_tpl, y0, y1, (K, n), u_tpl,
                y1 + len(u_tpl) if with_u else None, u1, (K, m), psi_tpl,
                u1 + len(psi_tpl) if with_psi else None, tail, (K, n, p))
    if len(plans.batches) >= _BATCH_PLANS_SIZE:
        plans.batches.clear()
    plans.batches[K] = found
    return found


def _seq_runs(payload: bytes, at: int, K: int) -> tuple[IntArray, int] | None:
    """seq's K ints at `at` when their widths vary: (int64 array, position after them), or
    None unless they are msgpack uints ≤ 2^63-1 in at most _SEQ_MAX_RUNS runs of one width.

    Why: a seq crossing 128, 256, 2^16 or 2^32 is written in two widths; each run of one
    width is measured at C speed (the head bytes at the run's stride, stripped) and read by
    one strided numpy view, and the views are joined (and converted) in one call."""
    views: list[npt.NDArray[Any]] = []
    left = K
    end = len(payload)
    for _ in range(_SEQ_MAX_RUNS):
        if at >= end:
            return None
        first = payload[at]
        width = _SEQ_WIDTHS[first]
        if width == 0:  # fixints up to the first byte ≥ 0x80 (at least one: `first`)
            high = _HIGH_BYTE.search(payload, at, at + left)
            run = (min(end, at + left) if high is None else high.start()) - at
            views.append(np.frombuffer(payload, _U1, run, at))
            at += run
        elif width != _NO_WIDTH:
            stride = width + 1
            heads = payload[at : at + stride * left : stride]
            run = len(heads) - len(heads.lstrip(_HEAD_BYTES[first]))
            if at + stride * run > end:
                run -= 1  # the last head's value is cut off
            if run == 0:
                return None
            if width == 8 and not payload[at + 1 : at + stride * run : stride].isascii():
                return None  # a uint 64 of 2^63 or more
            views.append(np.ndarray((run,), _BE_UINTS[width], payload, at + 1, (stride,)))
            at += stride * run
        else:
            return None
        left -= run
        if left == 0:
            return np.concatenate(views, dtype=_I8, casting="unsafe"), at
    return None


def _canonical_batch(payload: bytes, layout: SampleLayout) -> FastBatch | None:
    """The SampleBatch exactly as `encode` writes it (keys in field order, seq as an array of
    msgpack uints, t / y / u / Ψ as ext 1 or u / Ψ nil), parsed by position without
    unpacking; None for any other payload (which then takes the general fast path). Accepts
    a subset of what that path does, with the same values.

    Why: the service decodes every SampleBatch it receives; unpacking, the structure scan and
    the per-field checks of the general path cost ~25 µs for a 100-sample message, about four
    times what reading it by position costs. seq's array header gives K; its ints (one width:
    one strided check and view; mixed widths: `_seq_runs`) give where the rest starts; the
    bytes that remain select one `_BatchPlan`, whose fixed bytes must then be exactly there,
    every value finite, seq strictly increasing.
    """
    size = len(payload)
    head = payload[8] if size > 11 else 0
    if 0x91 <= head <= 0x9F:
        K = head - 0x90
        at = 9
    elif head == 0xDC:
        K = payload[9] << 8 | payload[10]
        at = 11
        if not 1 <= K <= limits.MAX_BATCH:
            return None
    else:
        return None
    if not payload.startswith(_CANONICAL_PREFIX):
        return None
    # seq: in the usual case one width throughout (one strided look at the head bytes).
    first = payload[at]
    width = _SEQ_WIDTHS[first]
    stride = width + 1
    end = at + stride * K
    uniform = end <= size
    if width == 0 and uniform and payload[at:end].isascii():
        seq: IntArray = np.frombuffer(payload, _U1, K, at).astype(_I8)
    elif (width and width != _NO_WIDTH and uniform
            and payload[at:end:stride].count(first) == K):
        if width == 8 and not payload[at + 1 : end : stride].isascii():
            return None  # a uint 64 of 2^63 or more
        seq = np.ndarray((K,), _BE_UINTS[width], payload, at + 1, (stride,)).astype(_I8)
    else:
        runs = _seq_runs(payload, at, K)
        if runs is None:
            return None
        seq, end = runs
    plans = layout.canonical.plans
    by_tail = plans.batches.get(K)
    if by_tail is None:
        by_tail = _batch_plans(plans, K)
    plan = by_tail.get(size - end)
    if plan is None or (K > 1 and np.count_nonzero(seq[1:] <= seq[:-1])):
        return None
    (t_tpl, t0, t1, t_shape, y_tpl, y0, y1, y_shape, u_tpl, u0, u1, u_shape, psi_tpl, psi0,
     tail, psi_shape) = plan
    if not (payload.startswith(t_tpl, end) and payload.startswith(y_tpl, end + t1)
            and payload.startswith(u_tpl, end + y1) and payload.startswith(psi_tpl, end + u1)):
        return None
    t = _finite_column(payload, end + t0, end + t1, t_shape)
    y = _finite_column(payload, end + y0, end + y1, y_shape)
    if t is None or y is None:
        return None
    u = None if u0 is None else _finite_column(payload, end + u0, end + u1, u_shape)
    psi = None if psi0 is None else _finite_column(payload, end + psi0, end + tail, psi_shape)
    if (u is None and u0 is not None) or (psi is None and psi0 is not None):
        return None
    seq.setflags(write=False)
    return _new_tuple(FastBatch, (seq, t, y, u, psi))


def _finite_column(payload: bytes, start: int, stop: int, shape: tuple[int, ...]
                   ) -> FloatArray | None:
    """The float64 column at payload[start:stop] as an array of `shape`, or None if a value
    is not finite. A float64 is inf or NaN only if its exponent is all ones, so only if its
    last (little-endian) byte is 0x7f or 0xff; only then is the exact check needed."""
    data = payload[start:stop]  # a fresh, aligned bytes object the array keeps
    top = data[7::8]
    if (0x7F in top or 0xFF in top) and not _all_finite(data):
        return None
    return _wrap(shape, _F8, data)


class BatchBlock(NamedTuple):
    """G SampleBatch payloads of one size and structure, decoded together
    (:func:`decode_canonical_batches`): ``rows`` (G,) which of the payloads, increasing;
    ``seq`` (G, K) int64, ``t`` (G, K), ``y`` (G, K, n), ``u`` (G, K, m) or None, ``psi``
    (G, K, n, p) or None. Row g holds, bit for bit, what ``decode_samples_fast`` returns for
    payload ``rows[g]``. Fresh, C-contiguous, aligned arrays the caller owns."""

    rows: IntArray
    seq: IntArray
    t: FloatArray
    y: FloatArray
    u: FloatArray | None
    psi: FloatArray | None


class CanonicalBatches(NamedTuple):
    """N SampleBatch payloads of one plant layout, decoded block by block
    (:func:`decode_canonical_batches`). ``ok`` (N,): the payloads decoded here, each in exactly
    one of ``blocks``; the others are left to the per-message path."""

    ok: BoolArray
    blocks: list[BatchBlock]


#: Payloads of one size tried as a block's reference before the size is left to the
#: per-message path (a bad first payload must not send its well-formed peers there).
_REFERENCE_TRIES: Final = 3
#: Each thread's buffer for the byte matrix of `_batch_block`, kept between calls up to
#: _SCRATCH_KEPT bytes (the service's micro-batches are at most `batch_max_bytes`, 4 MiB).
_SCRATCH: Final = threading.local()
_SCRATCH_KEPT: Final = 16 * 2**20


def _byte_matrix(chosen: Sequence[bytes], size: int) -> npt.NDArray[np.uint8]:
    """The payloads as the rows of a (len(chosen), size) uint8 matrix, in a buffer this thread
    reuses.

    Why not ``b"".join``: a micro-batch's 4 MB of payloads in fresh memory every call is ~1,000
    pages to fault in (and glibc hands them back between calls in a loop like this one: one
    measured case went from 0.05 to 0.25 µs a sample); written into a buffer kept for the
    next call, the pages are touched once. The matrix is read, never returned: every array
    `_batch_block` returns is a copy."""
    need = len(chosen) * size
    buffer: bytearray | None = getattr(_SCRATCH, "buffer", None)
    if buffer is None or len(buffer) < need:
        buffer = bytearray(need)
        if need <= _SCRATCH_KEPT:
            _SCRATCH.buffer = buffer
    view = memoryview(buffer)
    at = 0
    for payload in chosen:
        view[at : at + size] = payload
        at += size
    return np.frombuffer(buffer, np.uint8, need).reshape(len(chosen), size)


def decode_canonical_batches(payloads: Sequence[bytes], layout: SampleLayout | PlantSpec
                             ) -> CanonicalBatches:
    """Many SampleBatch msgpack payloads for plants of one layout, decoded at once.

    Why: a positional parse of one 100-sample (2, 6) batch (`_canonical_batch`) costs
    ≈ 26 µs, ≈ 0.26 µs a sample, as much as the detector, though such payloads, when our
    own encoder wrote them with one seq width throughout, differ only in their values. So
    the payloads are grouped by length; within a group, one payload the positional parser
    accepts is the reference, the group is read as a (G, length) byte matrix, and a row is
    accepted exactly when it has the reference's bytes wherever the reference has a fixed
    byte (the map and array headers, seq's uint marker before each int, the field keys and
    ext headers), seq's ints are ≤ 2^63-1 and strictly increasing, and every value is
    finite. Such a row is one `_canonical_batch` accepts (same K, same seq width, hence the
    same plan), and its values are read at the same offsets, so they are bit-identical.

    Every row not accepted (another size or structure, mixed seq widths, a bad value, not a
    bytes object) is left to the caller: ``decode_samples_fast`` per message gives its verdict
    and error. Nothing here raises for a payload.
    """
    layout = _layout(layout)
    count = len(payloads)
    ok = np.zeros(count, dtype=np.bool_)
    blocks: list[BatchBlock] = []
    lengths = _payload_lengths(payloads)
    if count and lengths.count(lengths[0]) == count:  # the usual case
        groups: list[tuple[int, IntArray | None]] = [(lengths[0], None)]
    else:
        sizes = np.array(lengths, dtype=np.int64)
        groups = [(size, np.flatnonzero(sizes == size)) for size in set(lengths)]
    for size, rows in groups:
        members = np.arange(count, dtype=np.int64) if rows is None else rows
        if size <= 11 or members.shape[0] < 2:
            continue  # (not bytes, or alone: the per-message parser is as quick)
        block = _batch_block(payloads if rows is None else _pick(payloads, rows), members,
                             size, layout)
        if block is not None:
            ok[block.rows] = True
            blocks.append(block)
    return CanonicalBatches(ok, blocks)


def _batch_block(chosen: Sequence[bytes], rows: IntArray, size: int, layout: SampleLayout
                 ) -> BatchBlock | None:
    """The rows of `chosen` (payloads `rows`, all `size` bytes long) with the structure of a
    reference among them, decoded; None if no reference was found or no row matches."""
    for index in range(min(_REFERENCE_TRIES, len(chosen))):
        structure = _batch_structure(chosen[index], layout)
        if structure is not None:
            break
    else:
        return None
    at, first, width, K, end, plan = structure
    G = len(chosen)
    matrix = _byte_matrix(chosen, size)
    reference = matrix[index]
    # The fixed bytes: headers before seq, and after it the keys / ext headers around values.
    fixed = [np.arange(at)]
    for start, stop in ((0, plan.t0), (plan.t1, plan.y0),
                        (plan.y1, plan.u1 if plan.u0 is None else plan.u0),
                        (plan.u1, plan.tail if plan.psi0 is None else plan.psi0)):
        fixed.append(np.arange(end + start, end + stop))
    where = np.concatenate(fixed)
    good = (matrix[:, where] == reference[where]).all(axis=1)
    ints = matrix[:, at:end]
    if width == 0:
        good &= (ints < 0x80).all(axis=1)
        seq = ints.astype(_I8)
    else:
        cells = ints.reshape(G, K, width + 1)
        good &= (cells[:, :, 0] == first).all(axis=1)
        values = np.ascontiguousarray(cells[:, :, 1:]).view(_BE_UINTS[width]).reshape(G, K)
        if width == 8:
            good &= (values <= np.uint64(_SEQ_MAX)).all(axis=1)
        seq = values.astype(_I8)
    if K > 1:
        good &= (seq[:, 1:] > seq[:, :-1]).all(axis=1)

    def column(start: int, stop: int, shape: tuple[int, ...]) -> FloatArray:
        values: FloatArray = np.ascontiguousarray(
            matrix[:, end + start : end + stop]).view(_F8).reshape(G, *shape)
        return values

    t = column(plan.t0, plan.t1, plan.t_shape)
    y = column(plan.y0, plan.y1, plan.y_shape)
    u = None if plan.u0 is None else column(plan.u0, plan.u1, plan.u_shape)
    psi = None if plan.psi0 is None else column(plan.psi0, plan.tail, plan.psi_shape)
    for found in (t, y, u, psi):  # one quick test in the usual case (all finite)
        if found is not None and not np.isfinite(found).all():
            good &= np.isfinite(found.reshape(G, -1)).all(axis=1)
    if good.all():
        return BatchBlock(rows, seq, t, y, u, psi)
    keep = np.flatnonzero(good)
    if keep.shape[0] == 0:
        return None
    return BatchBlock(rows[keep], seq[keep], t[keep], y[keep],
                      None if u is None else u[keep], None if psi is None else psi[keep])


def _batch_structure(payload: bytes, layout: SampleLayout
                     ) -> tuple[int, int, int, int, int, _BatchPlan] | None:
    """(where seq's ints start, their first byte, their width, K, where they end, the plan) of
    a payload `_canonical_batch` accepts with one seq width throughout; None otherwise."""
    if _canonical_batch(payload, layout) is None:
        return None
    head = payload[8]
    K, at = (head - 0x90, 9) if head != 0xDC else (payload[9] << 8 | payload[10], 11)
    first = payload[at]
    width = _SEQ_WIDTHS[first]
    end = at + (width + 1) * K
    uniform = (payload[at:end].isascii() if width == 0
               else payload[at:end:width + 1].count(first) == K)
    if not uniform:
        return None  # mixed widths (a seq crossing 128, 256, 2^16 or 2^32): per message
    return at, first, width, K, end, layout.canonical.plans.batches[K][len(payload) - end]


def _fast_plain(data: object, encoding: str) -> tuple[Any, bytes, Format]:
    """Encoding, size and parse: exactly the model path's, without its hooks (see _fast_map)."""
    fmt = _FORMATS.get(encoding) if type(encoding) is str else None
    if fmt is None:
        fmt = format_of(encoding)
    if type(data) is bytes and 0 < len(data) <= limits.MAX_PAYLOAD_BYTES:
        payload = data
    else:
        payload = _payload_bytes(data)
    if fmt == "msgpack":
        return _unpack(payload, _FAST_SMALL, _FAST_FULL), payload, fmt
    return _load_json(payload), payload, fmt


def _model_sample(payload: bytes, fmt: Format, spec: PlantSpec) -> FastSample:
    """The model path, for what the fast checks did not accept: its verdict and its errors."""
    sample = decode(payload, _ENCODING_OF[fmt], Sample)
    spec.check_sample(sample)
    return FastSample(sample.seq, sample.t, sample.y, sample.u, sample.psi)


def _model_batch(payload: bytes, fmt: Format, spec: PlantSpec) -> FastBatch:
    batch = decode(payload, _ENCODING_OF[fmt], SampleBatch)
    spec.check_batch(batch)
    seq = np.array(batch.seq, dtype=np.int64)
    seq.setflags(write=False)
    return FastBatch(seq, batch.t, batch.y, batch.u, batch.psi)


def decode_sample_fast(
    data: bytes, encoding: str, spec: PlantSpec | SampleLayout
) -> FastSample:
    """A Sample payload for the plant `spec` describes, as a FastSample, without pydantic.

    Accepts exactly what ``decode(data, encoding, Sample)`` followed by
    ``spec.check_sample(sample)`` accepts, with equal values, and raises the same SchemaError
    for the rest (those payloads are handed to that model path).
    """
    layout = spec if type(spec) is SampleLayout else _layout(spec)
    if (encoding == MSGPACK_ENCODING and type(data) is bytes
            and 0 < len(data) <= limits.MAX_PAYLOAD_BYTES):  # the hot path, inlined
        canonical = _canonical_sample(data, layout)
        if canonical is not None:
            return canonical
        payload = data
        fmt: Format = "msgpack"
        obj = _unpack(payload, _FAST_SMALL, _FAST_FULL)
    else:
        obj, payload, fmt = _fast_plain(data, encoding)
    try:
        return _fast_sample(obj, payload, fmt, layout)
    except _BailError:
        return _model_sample(payload, fmt, layout.spec)


def decode_batch_fast(data: bytes, encoding: str, spec: PlantSpec | SampleLayout) -> FastBatch:
    """A SampleBatch payload as a FastBatch; the fast twin of ``decode(…, SampleBatch)`` +
    ``spec.check_batch`` (same verdicts, values and errors).

    msgpack bytes in the layout our own encoder writes are read by position
    (`_canonical_batch`); anything else takes the general fast path."""
    layout = spec if type(spec) is SampleLayout else _layout(spec)
    if (encoding == MSGPACK_ENCODING and type(data) is bytes
            and 0 < len(data) <= limits.MAX_PAYLOAD_BYTES):
        canonical = _canonical_batch(data, layout)
        if canonical is not None:
            return canonical
    obj, payload, fmt = _fast_plain(data, encoding)
    try:
        return _fast_batch(obj, payload, fmt, layout)
    except _BailError:
        return _model_batch(payload, fmt, layout.spec)


def decode_samples_fast(
    data: bytes, encoding: str, spec: PlantSpec | SampleLayout
) -> FastBatch:
    """A Sample *or* a SampleBatch payload (the two share the ``…/sample`` key) as a FastBatch.

    A payload whose ``seq`` is an array (a msgpack / JSON array, or an ext) is a SampleBatch;
    anything else is a Sample, returned as a batch of K = 1. A SampleBatch in msgpack bytes
    as our own encoder writes it is read by position (`_canonical_batch`), as in
    :func:`decode_batch_fast`.
    """
    layout = spec if type(spec) is SampleLayout else _layout(spec)
    if (encoding == MSGPACK_ENCODING and type(data) is bytes
            and 0 < len(data) <= limits.MAX_PAYLOAD_BYTES):  # the service's hot path
        canonical = _canonical_batch(data, layout)
        if canonical is not None:
            return canonical
    obj, payload, fmt = _fast_plain(data, encoding)
    if type(obj) is dict and type(obj.get("seq")) in (list, slice):
        try:
            return _fast_batch(obj, payload, fmt, layout)
        except _BailError:
            return _model_batch(payload, fmt, layout.spec)
    try:
        one = _fast_sample(obj, payload, fmt, layout)
    except _BailError:
        one = _model_sample(payload, fmt, layout.spec)
    seq = np.array((one.seq,), dtype=np.int64)
    t = np.array((one.t,), dtype=np.float64)
    seq.setflags(write=False)
    t.setflags(write=False)
    return FastBatch(seq, t, one.y[np.newaxis], None if one.u is None else one.u[np.newaxis],
                     None if one.psi is None else one.psi[np.newaxis])
