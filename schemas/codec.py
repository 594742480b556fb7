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
    same errors; it is only faster on the accepted ones.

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
import re
import struct
from collections.abc import Mapping
from typing import Any, Final, Literal, NamedTuple, TypeVar, cast

import msgpack
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ValidationError
from pydantic_core import PydanticSerializationError

from schemas import limits
from schemas.errors import InvalidArgumentError, SchemaError
from schemas.messages import Message, PlantSpec, Sample, SampleBatch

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
    "FastBatch",
    "FastSample",
    "Format",
    "SampleLayout",
    "decode",
    "decode_batch_fast",
    "decode_sample_fast",
    "decode_samples_fast",
    "encode",
    "encoding_for",
    "format_of",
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
        if kind is dict or kind is list:
            _walk(item, _join(path, index), depth + 1, is_json)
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


def _schema_error(exc: ValidationError) -> SchemaError:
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
        raise _schema_error(exc) from None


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


class _Canonical(NamedTuple):
    """The exact bytes our own encoder writes around a Sample's arrays, for one (n, m, p)."""

    y: bytes
    u: bytes
    psi: bytes


_CANONICAL: dict[tuple[int, int, int], _Canonical] = {}
_CANONICAL_PREFIX: Final = b"\x86\xa1v\x01\xa3seq"  # a 6-entry map, "v": 1, "seq"
_CANONICAL_T: Final = b"\xa1t\xcb"  # "t": float64
_U_NIL: Final = b"\xa1u\xc0"
_PSI_NIL: Final = b"\xa3psi\xc0"
_BE_DOUBLE: Final = struct.Struct(">d")
_UINT_SIZES: Final = {0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8}


def _ext_header(shape: tuple[int, ...]) -> bytes:
    count = int(np.prod(shape))
    packed: bytes = msgpack.packb(msgpack.ExtType(EXT_ARRAY, _ext_payload(np.zeros(shape))))
    return packed[: len(packed) - 8 * count]


def _canonical(n: int, m: int, p: int) -> _Canonical:
    key = (n, m, p)
    found = _CANONICAL.get(key)
    if found is None:
        if len(_CANONICAL) >= 1024:
            _CANONICAL.clear()
        found = _CANONICAL[key] = _Canonical(
            b"\xa1y" + _ext_header((n,)),
            b"\xa1u" + _ext_header((m,)),
            b"\xa3psi" + _ext_header((n, p)),
        )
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
        return cls(spec.n, spec.m, spec.p, library, library and spec.m > 0, spec,
                   _canonical(spec.n, spec.m, spec.p))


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


def _canonical_array(payload: bytes, pos: int, shape: tuple[int, ...], count: int
                     ) -> FloatArray | None:
    """A read-only, aligned float64 array of the payload's values, or None if one is not
    finite."""
    data = payload[pos : pos + 8 * count]  # a fresh, aligned bytes object the array keeps
    if len(data) != 8 * count:
        return None  # truncated
    if _ALIGNED_SLICES:
        array: FloatArray = np.ndarray(shape, _F8, data)  # read-only: bytes are immutable
    else:
        array = np.frombuffer(data, _F8).reshape(shape).copy()
        array.setflags(write=False)
    top = data[7::8]  # sign + high exponent bits of every float64: 0x7f / 0xff if inf or NaN
    if (0x7F in top or 0xFF in top) and not np.isfinite(array).all():
        return None  # an exponent of all ones somewhere (only then look closer)
    return array


def _canonical_sample(payload: bytes, layout: SampleLayout) -> FastSample | None:
    """The Sample exactly as `encode` writes it (keys in field order, seq as a msgpack uint,
    t as float64, arrays as ext 1), parsed by position without unpacking; None for any other
    payload (which then takes the general fast path). Accepts a subset of what that path does.
    """
    if not payload.startswith(_CANONICAL_PREFIX):
        return None
    pos = len(_CANONICAL_PREFIX)
    head = payload[pos] if len(payload) > pos else -1
    if 0 <= head < 0x80:
        seq = head
        pos += 1
    else:
        size = _UINT_SIZES.get(head, 0)
        if not size:
            return None
        seq = int.from_bytes(payload[pos + 1 : pos + 1 + size], "big")
        pos += 1 + size
        if seq > _SEQ_MAX:
            return None
    if not payload.startswith(_CANONICAL_T, pos) or len(payload) < pos + 11:
        return None
    (t,) = _BE_DOUBLE.unpack_from(payload, pos + 3)
    if not math.isfinite(t):
        return None
    pos += 11
    tpl = layout.canonical
    n, m, p = layout.n, layout.m, layout.p
    if not payload.startswith(tpl.y, pos):
        return None
    pos += len(tpl.y)
    y = _canonical_array(payload, pos, (n,), n)
    if y is None:
        return None
    pos += 8 * n
    u: FloatArray | None = None
    if payload.startswith(_U_NIL, pos):
        if layout.inputs_required:
            return None
        pos += len(_U_NIL)
    elif payload.startswith(tpl.u, pos):
        pos += len(tpl.u)
        u = _canonical_array(payload, pos, (m,), m)
        if u is None:
            return None
        pos += 8 * m
    else:
        return None
    psi: FloatArray | None = None
    if payload.startswith(_PSI_NIL, pos):
        if not layout.library:
            return None
        pos += len(_PSI_NIL)
    elif payload.startswith(tpl.psi, pos):
        pos += len(tpl.psi)
        psi = _canonical_array(payload, pos, (n, p), n * p)
        if psi is None:
            return None
        pos += 8 * n * p
    else:
        return None
    if pos != len(payload):
        return None
    return _new_tuple(FastSample, (seq, t, y, u, psi))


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
    ``spec.check_batch`` (same verdicts, values and errors)."""
    layout = _layout(spec)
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
    anything else is a Sample, returned as a batch of K = 1.
    """
    layout = _layout(spec)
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
