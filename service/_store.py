"""The service's SQLite store: every plant's spec, epoch, counters and observer snapshot.

The service writes the fleet here from a background thread so that a restart restores every
plant and carries on from its last applied ``seq``. The store is one SQLite file of one table::

    plants(plant_id TEXT PRIMARY KEY, spec TEXT, epoch INTEGER, last_seq INTEGER NULL,
           counters TEXT, observer BLOB, format TEXT, saved_at REAL, drift BLOB NULL)

* ``spec`` is the PlantSpec as JSON (``schemas.codec``), readable with the ``sqlite3`` shell;
* ``counters`` is a JSON object of non-negative ints;
* ``observer`` is ``WyNDAObserver.snapshot()`` as msgpack, every numpy array as one ext of
  type 1 laid out as on the wire (``schemas.codec``): ``ndim`` (uint8), the dimensions (uint32
  each), then the values as float64, all little-endian. Raw bytes, so a restore is
  bit-identical; never pickle, so opening a store cannot run code.
* ``drift`` is the plant's drift-detector state and recent alerts, in the same msgpack form
  (NULL: none yet). Schema version 2 added it; a version-1 store is migrated in place (one
  ``ALTER TABLE … ADD COLUMN``, in a transaction) when it is opened.

The file is marked as ours with ``PRAGMA application_id`` and versioned with ``PRAGMA
user_version``. A file that is not SQLite, belongs to another application or has a newer schema
is refused with StoreError *before anything is written to it* (it is inspected through a
read-only connection), because the store is pointed at by a config setting and a wrong setting
must not destroy someone else's data. WAL with ``synchronous=NORMAL`` keeps the writer from
blocking readers and costs no fsync per commit; a crash loses at most the last saves, never
consistency.
"""

from __future__ import annotations

import json
import math
import sqlite3
import struct
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType, TracebackType
from typing import Any, Final, NamedTuple, Self, cast

import msgpack
import numpy as np

from schemas import codec
from schemas.codec import Format
from schemas.errors import InvalidArgumentError, SchemaError
from schemas.keys import validate_plant_id
from schemas.messages import PlantSpec
from service._errors import StoreError
from service.engine import SnapshotError, WyNDAObserver

__all__ = ["APPLICATION_ID", "SCHEMA_VERSION", "EncodedRecords", "EncodedRow", "PlantRecord",
           "Store", "pack_columns"]

APPLICATION_ID: Final = 0x57594E44  # "WYND"
SCHEMA_VERSION: Final = 2

_MAX_INT: Final = 2**63 - 1  # SQLite's INTEGER, and the protocol's Seq
_SQLITE_MAGIC: Final = b"SQLite format 3\x00"
_ARRAY_EXT: Final = 1
_MAX_NDIM: Final = 8

_CREATE_PLANTS: Final = """
CREATE TABLE plants (
    plant_id TEXT PRIMARY KEY NOT NULL,
    spec     TEXT NOT NULL,
    epoch    INTEGER NOT NULL,
    last_seq INTEGER,
    counters TEXT NOT NULL,
    observer BLOB NOT NULL,
    format   TEXT NOT NULL,
    saved_at REAL NOT NULL,
    drift    BLOB
)"""
_COLUMNS: Final = ("plant_id", "spec", "epoch", "last_seq", "counters", "observer", "format",
                   "saved_at", "drift")
_MIGRATIONS: Final = {1: "ALTER TABLE plants ADD COLUMN drift BLOB"}  # from version k to k+1
_UPSERT: Final = (
    "INSERT INTO plants (plant_id, spec, epoch, last_seq, counters, observer, format, saved_at, "
    "drift) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT (plant_id) DO UPDATE SET "
    "spec = excluded.spec, epoch = excluded.epoch, last_seq = excluded.last_seq, "
    "counters = excluded.counters, observer = excluded.observer, format = excluded.format, "
    "saved_at = excluded.saved_at, drift = excluded.drift"
)
_SELECT: Final = (
    "SELECT plant_id, spec, epoch, last_seq, counters, observer, format, drift FROM plants "
    "ORDER BY plant_id"
)
_FORMATS: Final = ("msgpack", "json")

# One plant as `save` writes it: id, spec JSON, epoch, last seq, counters JSON, observer blob,
# format, saved-at time, drift blob.
EncodedRow = tuple[str, str, int, int | None, str, bytes, str, float, bytes | None]


# --- records ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class PlantRecord:
    """One plant as stored: what the service needs to re-create it exactly.

    Validated on construction, so a bad record is refused where it is made rather than when the
    writer thread saves it (InvalidArgumentError naming the field). `counters` is copied into a
    read-only mapping, since the record is a snapshot handed to another thread. `observer`
    should be a fresh ``WyNDAObserver.snapshot()`` (whose arrays are already copies); it is
    checked when saved. Equality is identity: field-wise ``==`` would compare numpy arrays.
    """

    plant_id: str
    spec: PlantSpec
    epoch: int
    last_seq: int | None
    counters: Mapping[str, int]
    observer: Mapping[str, Any]
    format: Format = "msgpack"  # the encoding the plant registered with (its replies, params)
    drift: Mapping[str, Any] | None = None  # drift-detector state and recent alerts

    def __post_init__(self) -> None:
        validate_plant_id(self.plant_id)
        if not isinstance(self.spec, PlantSpec):
            raise InvalidArgumentError("spec", "a PlantSpec", type(self.spec).__name__)
        _check_int(self.epoch, "epoch")
        if self.last_seq is not None:
            _check_int(self.last_seq, "last_seq")
        object.__setattr__(self, "counters", MappingProxyType(_checked_counters(self.counters)))
        if self.format not in _FORMATS:
            raise InvalidArgumentError("format", "'msgpack' or 'json'", _short(self.format))
        if not isinstance(self.observer, Mapping):
            raise InvalidArgumentError("observer", "a mapping (WyNDAObserver.snapshot())",
                                       type(self.observer).__name__)
        if self.drift is not None and not isinstance(self.drift, Mapping):
            raise InvalidArgumentError("drift", "a mapping or None", type(self.drift).__name__)


def _check_int(value: object, name: str) -> int:
    if type(value) is not int or not 0 <= value <= _MAX_INT:
        raise InvalidArgumentError(name, f"an int in [0, {_MAX_INT}]", _short(value))
    return value


def _check_ints(values: Sequence[object], name: str) -> None:
    """`_check_int` of each of `values`: at C speed when all are in range (a checkpoint
    checks seven a plant), value by value to name the first that is not."""
    if not values:
        return
    if set(map(type, values)) == {int}:
        ints = cast("Sequence[int]", values)
        if min(ints) >= 0 and max(ints) <= _MAX_INT:
            return
    for value in values:
        _check_int(value, name)


def _checked_counters(counters: object) -> dict[str, int]:
    if not isinstance(counters, Mapping):
        raise InvalidArgumentError("counters", "a mapping of str to int",
                                   type(counters).__name__)
    return {_check_counter_name(key): _check_int(value, f"counters.{key}")
            for key, value in counters.items()}


def _check_counter_name(key: object) -> str:
    if not isinstance(key, str) or not key.isidentifier():
        raise InvalidArgumentError("counters", "identifiers as keys", _short(key))
    return key


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


# --- the observer blob -----------------------------------------------------------------------


# An array's ext header (ndim, then each extent as uint32) by shape: a fleet's snapshots
# have a handful of shapes, and packing the header was a third of the hook's time.
_ARRAY_HEADERS: dict[tuple[int, ...], bytes] = {}
# ExtType is a namedtuple whose Python-level __new__ re-checks what the hook already knows
# (an int code, a bytes payload): built through tuple.__new__ it is the same object, in half
# the time (the hook runs 8 times a plant at every checkpoint).
_new_ext: Final = tuple.__new__


def _pack_default(obj: object) -> object:
    """msgpack's hook for what it cannot pack itself: numpy arrays and numpy scalars."""
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "fiu" or obj.ndim > _MAX_NDIM:
            raise TypeError(f"an array of {obj.dtype} with {obj.ndim} dimensions")
        shape = obj.shape
        header = _ARRAY_HEADERS.get(shape)
        if header is None:
            header = struct.pack(f"<B{obj.ndim}I", obj.ndim, *shape)
            if len(_ARRAY_HEADERS) < 4096:
                _ARRAY_HEADERS[shape] = header
        # tobytes() is row-major whatever the array's layout; astype only if not float64 LE.
        return _new_ext(msgpack.ExtType,
                        (_ARRAY_EXT, header + obj.astype("<f8", copy=False).tobytes()))
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    raise TypeError(f"a {type(obj).__name__}")


def pack_columns(template: Mapping[str, Any], count: int) -> list[bytes]:
    """`count` blobs at once: blob i is exactly what `Store.encode` writes for the mapping in
    which each numpy array of `template` (at any depth) is replaced by its row i, and every
    other value is as given: a per-row float64 column (count,) → a float, a bool column →
    a bool, (count, *shape) float64 → an array of `shape`.

    Why: a checkpoint encodes every plant, and packing each plant's snapshot (17 values, 8
    of them arrays through `_pack_default`) costs ≈ 25 µs; the blobs of plants of one shape
    differ only in their values, which sit at the same offsets in every blob. So the
    template is packed once into constant bytes and value columns, and the values are
    written into a (count, length) byte matrix, column by column.

    Why a plan per structure (`_Plan`, cached by `_structure`): the service packs a few
    plants at a time (a checkpoint step, `service._app`), and packing the template's keys and
    constants anew, segment by segment, was ≈ 0.15 ms of each call whatever its row count:
    most of a step of 8 plants. A fleet has a few structures (one per shape, variant and
    detector configuration), so the constant bytes are laid out once and each call writes
    only its value columns.
    """
    packer = msgpack.Packer(default=_pack_default, use_bin_type=True)
    leaves: list[np.ndarray] = []
    structure = _structure(packer, template, count, leaves)
    plan = _PLANS.get(structure)
    if plan is None:
        plan = _Plan.of(packer, structure)
        if len(_PLANS) < _MAX_PLANS:
            _PLANS[structure] = plan
    width = plan.blank.shape[0]
    matrix = np.empty((count, width), dtype=np.uint8)
    matrix[:] = plan.blank
    for start, leaf in zip(plan.starts, leaves, strict=True):
        column = _leaf_bytes(leaf, count)
        matrix[:, start : start + column.shape[1]] = column
    data = matrix.tobytes()
    return [data[i * width : (i + 1) * width] for i in range(count)]


@dataclass(frozen=True, slots=True)
class _Plan:
    """How `pack_columns` lays out the blobs of one template structure: `blank`, a blob with
    zeros where the values go, and `starts`, where each value column (the template's arrays,
    in order) begins in it."""

    blank: np.ndarray
    starts: tuple[int, ...]

    @classmethod
    def of(cls, packer: msgpack.Packer, structure: tuple[object, ...]) -> _Plan:
        """The layout of `structure` (`_structure`'s tokens, in packing order)."""
        parts: list[bytes] = []
        starts: list[int] = []
        for token in structure:
            if isinstance(token, _Column):
                width = 1 if token.boolean else 8 * math.prod(token.shape)
                if token.shape:  # an array ext: its header is the same for every row
                    ext = packer.pack(_pack_default(np.zeros(token.shape)))
                    parts.append(ext[: len(ext) - width])
                elif not token.boolean:  # msgpack's float 64: 0xcb, then big-endian
                    parts.append(b"\xcb")
                starts.append(sum(map(len, parts)))  # (once per structure)
                parts.append(bytes(width))
            elif isinstance(token, int):  # a map of that many items
                parts.append(packer.pack_map_header(token))
            elif isinstance(token, str):  # a key
                parts.append(packer.pack(token))
            elif isinstance(token, bytes):  # a constant, packed
                parts.append(token)
            else:  # a constant, as (type, value)
                parts.append(packer.pack(cast("tuple[type, object]", token)[1]))
        return cls(np.frombuffer(b"".join(parts), dtype=np.uint8), tuple(starts))


class _Column(NamedTuple):
    """A template array in `_structure`'s tokens: its kind and its row shape."""

    boolean: bool
    shape: tuple[int, ...]


# `pack_columns`' plans by template structure (`_structure`); bounded, as a cache whose keys
# come from data must be.
_PLANS: dict[tuple[object, ...], _Plan] = {}
_MAX_PLANS: Final = 256
# Constants whose value and type alone say how they pack (a float does not: -0.0 == 0.0).
_PLAIN_CONSTANTS: Final = frozenset({str, int, bool, type(None)})


def _structure(packer: msgpack.Packer, template: Mapping[str, Any], count: int,
               leaves: list[np.ndarray]) -> tuple[object, ...]:
    """What the bytes of `template`'s blobs depend on but its arrays' values, as a hashable
    key, in packing order (the map headers' sizes, the keys, the constants as (type, value)
    or packed, each array's kind and row shape as a `_Column`); the arrays are appended to
    `leaves` in the same order. `_Plan.of` lays the blobs out from it."""
    tokens: list[object] = []
    _tokens(packer, template, count, leaves, tokens)
    return tuple(tokens)


def _tokens(packer: msgpack.Packer, value: object, count: int, leaves: list[np.ndarray],
            tokens: list[object]) -> None:
    # (a module function, not a closure: a recursive closure is a reference cycle, and each
    # call's arrays then waited for the cyclic collector, 6 MB of them in a 10⁴-plant
    # checkpoint)
    if isinstance(value, np.ndarray):
        _check_leaf(value, count)
        leaves.append(value)
        tokens.append(_Column(bool(value.dtype == np.bool_), value.shape[1:]))
    elif type(value) is dict:
        tokens.append(len(value))
        for key, item in value.items():
            if not isinstance(key, str):
                raise InvalidArgumentError("template", "str keys", _short(key))
            tokens.append(key)
            _tokens(packer, item, count, leaves, tokens)
    elif type(value) in _PLAIN_CONSTANTS:  # (its type too: 1, 1.0 and True are equal)
        tokens.append((type(value), value))
    else:  # a float (-0.0 == 0.0, nan != nan), a list, ...: as packed
        tokens.append(packer.pack(value))


def _check_leaf(value: np.ndarray, count: int) -> None:
    if value.shape[:1] != (count,) or (value.dtype.kind != "f" and not (
            value.dtype == np.bool_ and value.ndim == 1)):
        raise InvalidArgumentError("template", f"float (or 1-D bool) columns of {count} rows",
                                   f"{value.dtype} of shape {value.shape}")


def _leaf_bytes(value: np.ndarray, count: int) -> np.ndarray:
    """A template array's values as they appear in the blobs, a (count, k) uint8 matrix: a
    bool as msgpack's true/false, a float as msgpack's float 64 (big-endian, after its 0xcb
    marker), an array's elements little-endian (after its ext header)."""
    if value.dtype == np.bool_:
        return np.where(value, 0xC3, 0xC2).astype(np.uint8)[:, None]
    if value.ndim == 1:
        return value.astype(">f8").view(np.uint8).reshape(count, 8)
    return value.astype("<f8").reshape(count, -1).view(np.uint8)


def _unpack_ext(code: int, data: bytes) -> np.ndarray:
    """The inverse of `_pack_default` for arrays; the declared shape must match the length."""
    if code != _ARRAY_EXT:
        raise ValueError(f"unknown msgpack ext type {code}")
    if not data or data[0] > _MAX_NDIM:
        raise ValueError("array ext: bad ndim")
    ndim = data[0]
    offset = 1 + 4 * ndim
    if len(data) < offset:
        raise ValueError("array ext: truncated shape")
    shape = struct.unpack_from(f"<{ndim}I", data, 1)
    if len(data) != offset + 8 * math.prod(shape):
        raise ValueError(f"array ext: {len(data)} bytes do not hold shape {shape}")
    return np.frombuffer(data, dtype="<f8", offset=offset).reshape(shape).astype(np.float64)


def _encode_blob(packer: msgpack.Packer, snapshot: Mapping[str, Any],
                 field: str = "observer") -> bytes:
    for key in snapshot:
        if not isinstance(key, str):
            raise InvalidArgumentError(field, "str keys", _short(key))
    try:
        blob: bytes = packer.pack(snapshot if type(snapshot) is dict else dict(snapshot))
    except (TypeError, ValueError, OverflowError) as exc:
        packer.reset()
        raise InvalidArgumentError(
            field, "plain data and float arrays (a snapshot)", str(exc)
        ) from None
    return blob


def _decode_blob(blob: bytes) -> dict[str, Any]:
    try:
        data = msgpack.unpackb(blob, raw=False, ext_hook=_unpack_ext, strict_map_key=True)
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise ValueError(f"undecodable msgpack: {exc}") from None
    if not isinstance(data, dict) or not all(isinstance(key, str) for key in data):
        raise ValueError(f"expected a map with str keys, got {type(data).__name__}")
    return data


def _plausible_header(header: bytes) -> bool:
    """The fixed fields of a SQLite header (page size, format versions, payload fractions):
    unless they hold, the application_id and user_version next to them are noise."""
    (page_size,) = struct.unpack_from(">H", header, 16)
    return (
        (page_size == 1 or (512 <= page_size <= 32768 and page_size & (page_size - 1) == 0))
        and header[18] in (1, 2)
        and header[19] in (1, 2)
        and header[21:24] == b"\x40\x20\x20"
    )


# --- the store -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class EncodedRecords:
    """PlantRecords encoded for `Store.save_encoded` (made by `Store.encode`)."""

    rows: list[EncodedRow]

    def __len__(self) -> int:
        return len(self.rows)


class Store:
    """The plants of one service in one SQLite file; safe to share between threads.

    One connection, serialised by a lock: the service saves from its writer thread and loads
    from the main thread at startup, and SQLite itself needs no more concurrency than that.
    Every method raises StoreError for what SQLite refuses (and for use after `close`).
    """

    FILENAME: Final = "wynda.sqlite3"

    @classmethod
    def open(cls, data_dir: Path) -> Store:
        """The store in `data_dir` (created, with its parents, if missing)."""
        path = Path(data_dir) / cls.FILENAME
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(path, f"cannot create its directory: {exc}") from exc
        return cls(path)

    def __init__(self, path: Path) -> None:
        """Open the store at `path`, creating it if it is missing or an empty file.

        Raises:
            StoreError: the file is not SQLite, is corrupt, belongs to another application or
                has a newer schema; the file is then left exactly as it was.
        """
        self._path = Path(path)
        self._lock = threading.Lock()
        version = self._inspect()
        try:
            conn = sqlite3.connect(self._path, isolation_level=None, check_same_thread=False)
        except sqlite3.Error as exc:
            raise StoreError(self._path, f"cannot open: {exc}") from exc
        try:
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise StoreError(self._path, f"cannot use WAL journal mode (got {mode!r})")
            conn.execute("PRAGMA synchronous = NORMAL")
            conn.execute("PRAGMA busy_timeout = 5000")
            if version is None:
                self._initialise(conn)
            elif version < SCHEMA_VERSION:
                self._migrate(conn, version)
        except BaseException as exc:
            conn.close()
            if isinstance(exc, sqlite3.Error):
                raise StoreError(self._path, f"cannot initialise: {exc}") from exc
            raise
        self._conn: sqlite3.Connection | None = conn

    @property
    def path(self) -> Path:
        return self._path

    # --- opening ---------------------------------------------------------------------------

    def _inspect(self) -> int | None:
        """Check the file before anything writes to it; its schema version, or None if it is
        new (to initialise).

        The header is read directly first (cheap, and refuses most foreign files before SQLite
        opens them), then through a read-only connection, which cannot checkpoint or roll back
        anything into the file.
        """
        path = self._path
        try:
            with path.open("rb") as file:
                header = file.read(100)
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise StoreError(path, f"cannot read: {exc}") from exc
        has_wal = path.with_name(path.name + "-wal").exists()
        if header:
            if len(header) < 100 or not header.startswith(_SQLITE_MAGIC):
                raise StoreError(path, "not a SQLite database (no SQLite header)")
            if not _plausible_header(header):
                raise StoreError(path, "not a SQLite database (invalid header)")
            (user_version,) = struct.unpack_from(">i", header, 60)  # signed, as SQLite reads it
            (application_id,) = struct.unpack_from(">I", header, 68)
            self._check_marks(application_id, user_version, has_tables=False)
        elif not has_wal:
            return None  # an empty file: SQLite's empty database
        # Without a WAL file the main file is the whole database: read it as immutable, so
        # that not even a -shm or -wal file appears next to a file we may refuse.
        mode = "ro" if has_wal else "ro&immutable=1"
        try:
            conn = sqlite3.connect(f"{path.absolute().as_uri()}?mode={mode}", uri=True,
                                   isolation_level=None)
        except sqlite3.Error as exc:
            raise StoreError(path, f"cannot open: {exc}") from exc
        try:
            application_id = conn.execute("PRAGMA application_id").fetchone()[0] & 0xFFFFFFFF
            user_version = conn.execute("PRAGMA user_version").fetchone()[0]
            tables = {row[0] for row in conn.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table'"
            )}
            self._check_marks(application_id, user_version, has_tables=bool(tables))
            if application_id == 0:
                return None  # an empty, unmarked SQLite file: ours to initialise
            problems = [row[0] for row in conn.execute("PRAGMA quick_check(5)")]
            if problems != ["ok"]:
                raise StoreError(path, f"corrupt database: {'; '.join(map(str, problems))}")
            columns = tuple(row[1] for row in conn.execute("PRAGMA table_info(plants)"))
            expected = _COLUMNS[: len(_COLUMNS) - (SCHEMA_VERSION - user_version)]
            if columns != expected:
                raise StoreError(path, f"table 'plants' has columns {columns}, expected "
                                       f"{expected}")
        except sqlite3.Error as exc:
            raise StoreError(path, f"not a SQLite database or corrupt: {exc}") from exc
        finally:
            conn.close()
        return int(user_version)

    def _check_marks(self, application_id: int, user_version: int, *, has_tables: bool) -> None:
        """Refuse a file whose application_id / user_version / tables are not a wynda store."""
        if application_id != APPLICATION_ID and (application_id != 0 or has_tables
                                                  or user_version != 0):
            raise StoreError(
                self._path,
                f"belongs to another application (application_id 0x{application_id:08X}, "
                f"user_version {user_version}; wynda's is 0x{APPLICATION_ID:08X})",
            )
        if application_id == APPLICATION_ID and user_version > SCHEMA_VERSION:
            raise StoreError(self._path, f"schema version {user_version} is newer than "
                                         f"{SCHEMA_VERSION}, the newest this wynda reads")
        if application_id == APPLICATION_ID and user_version not in _MIGRATIONS \
                and user_version != SCHEMA_VERSION:
            raise StoreError(self._path, f"unknown schema version {user_version}")

    @staticmethod
    def _migrate(conn: sqlite3.Connection, version: int) -> None:
        """Bring a store of an older schema version up to date, in one transaction."""
        conn.execute("BEGIN IMMEDIATE")
        try:
            for step in range(version, SCHEMA_VERSION):
                conn.execute(_MIGRATIONS[step])
            conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise

    @staticmethod
    def _initialise(conn: sqlite3.Connection) -> None:
        """Create the table and mark the file, in one transaction: a file is either unmarked
        and empty or a complete store."""
        conn.execute("BEGIN IMMEDIATE")
        try:
            conn.execute(_CREATE_PLANTS)
            conn.execute(f"PRAGMA application_id = {APPLICATION_ID}")
            conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise

    # --- reading and writing ---------------------------------------------------------------

    def _connection(self) -> sqlite3.Connection:
        if self._conn is None:
            raise StoreError(self._path, "the store is closed")
        return self._conn

    def load(self) -> list[PlantRecord]:
        """Every stored plant, sorted by plant_id, each checked as thoroughly as a restore.

        Raises:
            StoreError: naming the plant and the field, for the first row that cannot be
                restored (a row is never skipped: dropping a plant silently would lose it at
                the next save).
        """
        with self._lock:
            try:
                rows = self._connection().execute(_SELECT).fetchall()
            except sqlite3.Error as exc:
                raise StoreError(self._path, f"cannot read: {exc}") from exc
        specs: dict[object, PlantSpec] = {}  # fleets share specs: decode each text once
        return [self._record(row, specs) for row in rows]

    def _record(self, row: tuple[Any, ...], specs: dict[object, PlantSpec]) -> PlantRecord:
        plant_id, spec_text, epoch, last_seq, counters_text, blob, fmt, drift_blob = row

        def fail(field: str, reason: object) -> StoreError:
            return StoreError(self._path, f"plant {plant_id!r}: field {field!r}: {reason}")

        try:
            validate_plant_id(plant_id)
        except InvalidArgumentError as exc:
            raise fail("plant_id", exc) from None
        spec = specs.get(spec_text)
        if spec is None:
            if not isinstance(spec_text, str):
                raise fail("spec", f"expected JSON text, got {type(spec_text).__name__}")
            try:
                spec = codec.decode(spec_text.encode(), "application/json", PlantSpec)
            except (SchemaError, UnicodeError) as exc:
                raise fail("spec", exc) from None
            specs[spec_text] = spec
        for name, value in (("epoch", epoch), ("last_seq", last_seq)):
            if value is not None or name == "epoch":
                try:
                    _check_int(value, name)
                except InvalidArgumentError as exc:
                    raise fail(name, exc) from None
        try:
            if not isinstance(counters_text, str):
                raise ValueError(f"expected JSON text, got {type(counters_text).__name__}")
            counters = _checked_counters(json.loads(counters_text))
        except (ValueError, InvalidArgumentError) as exc:
            raise fail("counters", exc) from None
        if not isinstance(blob, bytes):
            raise fail("observer", f"expected a blob, got {type(blob).__name__}")
        try:
            observer = _decode_blob(blob)
            restored = WyNDAObserver.from_snapshot(observer)
        except SnapshotError as exc:
            raise fail(f"observer.{exc.field}", exc) from None
        except (ValueError, InvalidArgumentError) as exc:
            raise fail("observer", exc) from None
        if (restored.n_states, restored.n_params) != (spec.n, spec.p):
            raise fail("observer", f"shape (n, p) = {(restored.n_states, restored.n_params)} "
                                   f"does not match the spec's {(spec.n, spec.p)}")
        if fmt not in _FORMATS:
            raise fail("format", f"expected 'msgpack' or 'json', got {_short(fmt)}")
        drift = None
        if drift_blob is not None:
            if not isinstance(drift_blob, bytes):
                raise fail("drift", f"expected a blob, got {type(drift_blob).__name__}")
            try:
                drift = _decode_blob(drift_blob)
            except ValueError as exc:
                raise fail("drift", exc) from None
        return PlantRecord(plant_id, spec, epoch, last_seq, counters, observer, fmt, drift)

    def save(self, records: Iterable[PlantRecord]) -> int:
        """Insert or replace every record, all in one transaction; the number saved.

        All or nothing: the records are encoded before the transaction starts, so a bad record
        or an iterable that raises leaves the store as it was, and a failing write is rolled
        back. A plant_id given twice keeps its last record.

        Raises:
            InvalidArgumentError: an item is not a PlantRecord or its observer cannot be
                encoded (nothing written).
            StoreError: SQLite refused the write (nothing written).
        """
        return self.save_encoded(self.encode(records))

    @staticmethod
    def encode(records: Iterable[PlantRecord]) -> EncodedRecords:
        """The records as the rows `save_encoded` writes: the Python half of `save` (the
        service does it on its worker thread, between micro-batches, so that no second thread
        competes with the worker for the GIL), without touching the database.

        Raises:
            InvalidArgumentError: as `save`.
        """
        packer = msgpack.Packer(default=_pack_default, use_bin_type=True)
        saved_at = time.time()
        rows: list[EncodedRow] = []
        spec_texts: dict[int, str] = {}  # a fleet shares spec objects: encode each once
        for index, record in enumerate(records):
            if not isinstance(record, PlantRecord):
                raise InvalidArgumentError(f"records[{index}]", "a PlantRecord",
                                           type(record).__name__)
            rows.append((
                record.plant_id,
                spec_texts.get(id(record.spec)) or spec_texts.setdefault(
                    id(record.spec), codec.encode(record.spec, "json").decode()),
                record.epoch,
                record.last_seq,
                json.dumps(dict(record.counters), separators=(",", ":")),
                _encode_blob(packer, record.observer),
                record.format,
                saved_at,
                None if record.drift is None else _encode_blob(packer, record.drift, "drift"),
            ))
        return EncodedRecords(rows)

    @staticmethod
    def encode_columns(plant_ids: Sequence[str], spec_texts: Sequence[str],
                       epochs: Sequence[int], last_seqs: Sequence[int | None],
                       counters: Mapping[str, Sequence[int]], observers: Sequence[bytes],
                       formats: Sequence[Format], drifts: Sequence[bytes | None]
                       ) -> EncodedRecords:
        """The rows `encode` makes of the PlantRecords these columns describe (record i from
        item i of each: ``spec_texts[i]`` its spec as ``codec.encode(spec, "json")`` text,
        ``counters[name][i]`` its counters, ``observers[i]`` and ``drifts[i]`` its snapshots
        already packed as `encode` packs them, e.g. by `pack_columns`), byte for byte.

        Why: the service's checkpoint writes every streaming plant every snapshot interval,
        on the worker's thread between micro-batches, and a PlantRecord a plant (its checks,
        a read-only mapping, ``json.dumps`` of the counters) cost ≈ 15 µs of the ≈ 30 µs a
        plant took: the worker's stall in the latency tail. The same checks run here on
        columns (ids, ints in range, counter names, formats); the blobs are the caller's.

        Raises:
            InvalidArgumentError: columns of different lengths, or a value `PlantRecord`
                would refuse (nothing encoded).
        """
        count = len(plant_ids)
        names = list(counters)
        columns: dict[str, Sequence[Any]] = {
            "spec_texts": spec_texts, "epochs": epochs, "last_seqs": last_seqs,
            "observers": observers, "formats": formats, "drifts": drifts,
            **{f"counters.{name}": counters[name] for name in names}}
        for name, column in columns.items():
            if len(column) != count:
                raise InvalidArgumentError(name, f"{count} items (one per plant id)",
                                           f"{len(column)}")
        for plant_id in plant_ids:
            validate_plant_id(plant_id)
        for name in names:
            _check_counter_name(name)
        for name in ("epochs", *(f"counters.{name}" for name in names)):
            _check_ints(columns[name], name)
        _check_ints([seq for seq in last_seqs if seq is not None], "last_seqs")
        for fmt in set(formats):
            if fmt not in _FORMATS:
                raise InvalidArgumentError("formats", "'msgpack' or 'json'", _short(fmt))
        # json.dumps(counters, separators=(",", ":")) for ints, without its call per plant
        template = "{" + ",".join(f"{json.dumps(name)}:%d" for name in names) + "}"
        counter_texts = ([template % values for values in zip(
            *(counters[name] for name in names), strict=True)] if names else ["{}"] * count)
        saved_at = time.time()
        return EncodedRecords([
            (plant_id, spec, epoch, last_seq, counter_text, observer, fmt, saved_at, drift)
            for plant_id, spec, epoch, last_seq, counter_text, observer, fmt, drift in zip(
                plant_ids, spec_texts, epochs, last_seqs, counter_texts, observers, formats,
                drifts, strict=True)])

    def save_encoded(self, encoded: EncodedRecords) -> int:
        """Write what `encode` made, in one transaction (all or nothing); the number saved.

        Raises:
            StoreError: SQLite refused the write (nothing written).
        """
        rows = encoded.rows
        with self._lock:
            conn = self._connection()
            try:
                conn.execute("BEGIN IMMEDIATE")
                try:
                    conn.executemany(_UPSERT, rows)
                    conn.execute("COMMIT")
                except BaseException:
                    conn.execute("ROLLBACK")
                    raise
            except sqlite3.Error as exc:
                raise StoreError(self._path, f"cannot save: {exc}") from exc
        return len(rows)

    def delete(self, plant_id: str) -> bool:
        """Forget one plant; True if it was stored."""
        validate_plant_id(plant_id)
        with self._lock:
            try:
                cursor = self._connection().execute(
                    "DELETE FROM plants WHERE plant_id = ?", (plant_id,)
                )
            except sqlite3.Error as exc:
                raise StoreError(self._path, f"cannot delete: {exc}") from exc
            return cursor.rowcount > 0

    def close(self) -> None:
        """Close the file (idempotent); later calls other than `close` raise StoreError."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
