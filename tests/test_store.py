"""Tests of the service's SQLite store, `service._store`, on real files in tmp_path.

What matters most: a restored observer steps bit-identically to the saved one; a save is all or
nothing; a file that is not ours (garbage, another application's database, a newer schema) is
refused with StoreError and left byte-for-byte as it was; a damaged row is reported with the
plant and field, never skipped.
"""

from __future__ import annotations

import os
import sqlite3
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from schemas.errors import InvalidArgumentError
from schemas.messages import PlantSpec
from service._errors import StoreError
from service._store import APPLICATION_ID, SCHEMA_VERSION, PlantRecord, Store, pack_columns
from service.engine import WyNDAObserver

SPEC = PlantSpec(n_states=2, n_params=6, dt=0.01)
COUNTERS = {"samples_applied": 3, "duplicates": 1, "gaps": 0, "unrecovered": 0, "rejected": 2}


def make_observer(steps: int = 5, seed: int = 0) -> WyNDAObserver:
    observer = WyNDAObserver(2, 6, 0.995, 0.999, 0.1 * np.eye(2), 1000 * np.eye(6), np.eye(2),
                             np.eye(2), np.zeros(2), np.zeros(6))
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        observer.step(rng.normal(size=2), rng.normal(size=(2, 6)))
    return observer


def make_record(plant_id: str = "pump-1", epoch: int = 0, last_seq: int | None = 4,
                observer: WyNDAObserver | None = None, **kwargs: Any) -> PlantRecord:
    snapshot = (observer or make_observer()).snapshot()
    return PlantRecord(plant_id, kwargs.get("spec", SPEC), epoch, last_seq,
                       kwargs.get("counters", COUNTERS), kwargs.get("snapshot", snapshot),
                       drift=kwargs.get("drift"))


def summary(records: list[PlantRecord]) -> list[tuple[str, int, int | None, dict[str, int]]]:
    return [(r.plant_id, r.epoch, r.last_seq, dict(r.counters)) for r in records]


def same_snapshot(a: Any, b: Any) -> bool:
    """Equal keys, equal scalars, arrays equal bit for bit (and of equal shape)."""
    if a.keys() != b.keys():
        return False
    for key in a:
        x, y = a[key], b[key]
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
            if x.shape != y.shape or x.tobytes() != y.tobytes():
                return False
        elif type(x) is not type(y) or x != y:
            return False
    return True


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    with Store.open(tmp_path) as opened:
        yield opened


def db_path(tmp_path: Path) -> Path:
    return tmp_path / Store.FILENAME


def files_next_to(path: Path) -> list[str]:
    return sorted(p.name for p in path.parent.iterdir())


# --- round trips -----------------------------------------------------------------------------


def test_round_trip_restores_an_observer_that_steps_bit_identically(tmp_path: Path) -> None:
    original = make_observer(steps=7)
    with Store.open(tmp_path) as store:
        assert store.save([make_record("pump-1", epoch=3, last_seq=41, observer=original)]) == 1
    with Store.open(tmp_path) as store:
        (record,) = store.load()
    assert summary([record]) == [("pump-1", 3, 41, COUNTERS)]
    assert record.spec == SPEC
    assert same_snapshot(record.observer, original.snapshot())
    restored = WyNDAObserver.from_snapshot(record.observer)
    rng = np.random.default_rng(99)
    for _ in range(25):
        y, Psi = rng.normal(size=2), rng.normal(size=(2, 6))
        original.step(y, Psi)
        restored.step(y, Psi)
        assert restored.theta_hat.tobytes() == original.theta_hat.tobytes()
    assert same_snapshot(restored.snapshot(), original.snapshot())


def test_special_floats_and_a_none_last_seq_survive(store: Store) -> None:
    snapshot = make_observer().snapshot()
    snapshot["P_theta"][0, 1] = snapshot["P_theta"][1, 0] = -0.0
    snapshot["Gamma"][1, 5] = 5e-324  # the smallest subnormal
    store.save([make_record("a", last_seq=None, snapshot=snapshot)])
    (record,) = store.load()
    assert record.last_seq is None
    assert same_snapshot(record.observer, snapshot)
    assert np.signbit(record.observer["P_theta"][0, 1])


def test_load_is_sorted_by_plant_id_and_persists_across_reopen(tmp_path: Path) -> None:
    ids = ["zeta", "Alpha", "m.3", "m-2", "b_1"]
    with Store.open(tmp_path) as store:
        store.save([make_record(plant_id) for plant_id in ids])
    with Store(db_path(tmp_path)) as store:
        assert [r.plant_id for r in store.load()] == sorted(ids)


def test_load_of_a_new_store_is_empty_and_the_directory_is_created(tmp_path: Path) -> None:
    with Store.open(tmp_path / "a" / "b") as store:
        assert store.load() == []
        assert store.path == tmp_path / "a" / "b" / Store.FILENAME
    assert store.path.is_file()


def test_an_empty_file_is_initialised(tmp_path: Path) -> None:
    path = tmp_path / "empty.sqlite3"
    path.touch()
    with Store(path) as store:
        store.save([make_record()])
        assert len(store.load()) == 1


def test_save_replaces_an_existing_plant(store: Store) -> None:
    store.save([make_record("p1", epoch=0, last_seq=1), make_record("p2")])
    newer = make_observer(steps=9, seed=1)
    counters = {"samples_applied": 10, "rejected": 0}
    assert store.save([make_record("p1", epoch=2, last_seq=None, observer=newer,
                                   counters=counters)]) == 1
    first, second = store.load()
    assert summary([first]) == [("p1", 2, None, counters)]
    assert same_snapshot(first.observer, newer.snapshot())
    assert summary([second]) == [("p2", 0, 4, COUNTERS)]


def test_a_plant_given_twice_in_one_save_keeps_the_last(store: Store) -> None:
    assert store.save([make_record("p", epoch=1), make_record("p", epoch=2)]) == 2
    assert [r.epoch for r in store.load()] == [2]


def test_encode_then_save_encoded_equals_save(tmp_path: Path) -> None:
    """The two halves of save (encoding without the database, then one transaction) store
    what save stores; encoding writes nothing, and a bad record is refused while encoding."""
    records = [make_record("p1", epoch=1, last_seq=7), make_record("p2", last_seq=None)]
    whole = Store.open(tmp_path / "whole")
    halves = Store.open(tmp_path / "halves")
    try:
        whole.save(records)
        encoded = Store.encode(records)
        assert len(encoded) == 2
        assert halves.load() == []  # nothing written before save_encoded
        assert halves.save_encoded(encoded) == 2
        a, b = whole.load(), halves.load()
        assert summary(a) == summary(b)
        for x, y in zip(a, b, strict=True):
            assert same_snapshot(x.observer, y.observer)
        with pytest.raises(InvalidArgumentError):
            Store.encode([records[0], "not a record"])  # type: ignore[list-item]
    finally:
        whole.close()
        halves.close()


def test_delete(store: Store) -> None:
    store.save([make_record("p1"), make_record("p2")])
    assert store.delete("p1") is True
    assert store.delete("p1") is False
    assert [r.plant_id for r in store.load()] == ["p2"]


def test_saves_from_several_threads(store: Store) -> None:
    errors: list[BaseException] = []
    observer = make_observer()

    def work(k: int) -> None:
        try:
            for i in range(5):
                store.save([make_record(f"t{k}-{i}", observer=observer)])
                store.load()
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    assert len(store.load()) == 20


# --- atomicity -------------------------------------------------------------------------------


def test_a_save_whose_iterable_raises_changes_nothing(store: Store) -> None:
    store.save([make_record("p1", epoch=0)])

    def records() -> Iterator[PlantRecord]:
        yield make_record("p1", epoch=5)
        yield make_record("p2")
        raise RuntimeError("source failed")

    with pytest.raises(RuntimeError, match="source failed"):
        store.save(records())
    assert summary(store.load()) == [("p1", 0, 4, COUNTERS)]


def test_a_save_that_sqlite_refuses_midway_is_rolled_back(tmp_path: Path) -> None:
    with Store.open(tmp_path) as store:
        store.save([make_record("p1", epoch=0)])
    with sqlite3.connect(db_path(tmp_path)) as conn:  # fail the 3rd row, inside executemany
        conn.execute("CREATE TRIGGER boom BEFORE INSERT ON plants WHEN NEW.plant_id = 'boom' "
                     "BEGIN SELECT RAISE(ABORT, 'boom'); END")
    conn.close()
    with Store.open(tmp_path) as store:
        with pytest.raises(StoreError, match="boom"):
            store.save([make_record("p1", epoch=7), make_record("p2"), make_record("boom")])
        assert summary(store.load()) == [("p1", 0, 4, COUNTERS)]


def test_an_unencodable_observer_is_refused_and_nothing_written(store: Store) -> None:
    snapshot: dict[str, Any] = dict(make_observer().snapshot(), extra=object())
    with pytest.raises(InvalidArgumentError, match="observer"):
        store.save([make_record("p1"), make_record("p2", snapshot=snapshot)])
    complex_snapshot = dict(make_observer().snapshot(), theta_hat=np.zeros(6, dtype=complex))
    with pytest.raises(InvalidArgumentError, match="observer"):
        store.save([make_record("p3", snapshot=complex_snapshot)])
    assert store.load() == []


# --- invalid inputs --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "kwargs"),
    [
        ("plant_id", {"plant_id": "bad/id"}),
        ("plant_id", {"plant_id": ""}),
        ("epoch", {"epoch": -1}),
        ("epoch", {"epoch": True}),
        ("last_seq", {"last_seq": 2**63}),
        ("last_seq", {"last_seq": 1.0}),
        ("counters", {"counters": {"gaps": -1}}),
        ("counters", {"counters": {"not an identifier": 1}}),
        ("spec", {"spec": {"n_states": 2}}),
        ("observer", {"snapshot": [1, 2]}),
    ],
)
def test_invalid_records_are_refused_on_construction(field: str, kwargs: dict[str, Any]) -> None:
    with pytest.raises(InvalidArgumentError) as info:
        make_record(**kwargs)
    assert info.value.argument.startswith(field)


def test_invalid_save_and_delete_arguments_write_nothing(store: Store) -> None:
    store.save([make_record("p1")])
    with pytest.raises(InvalidArgumentError, match=r"records\[1\]"):
        store.save([make_record("p2"), "p3"])  # type: ignore[list-item]
    with pytest.raises(InvalidArgumentError, match="plant_id"):
        store.delete("bad/id")
    assert [r.plant_id for r in store.load()] == ["p1"]


def test_counters_are_a_read_only_copy() -> None:
    counters = {"gaps": 1}
    record = make_record(counters=counters)
    counters["gaps"] = 5
    assert record.counters == {"gaps": 1}
    with pytest.raises(TypeError):
        record.counters["gaps"] = 2  # type: ignore[index]


# --- the file --------------------------------------------------------------------------------


def test_the_file_is_wal_and_marked_as_ours(store: Store) -> None:
    store.save([make_record()])
    with sqlite3.connect(store.path) as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert conn.execute("PRAGMA application_id").fetchone()[0] == APPLICATION_ID
        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        saved_at = conn.execute("SELECT saved_at FROM plants").fetchone()[0]
    conn.close()
    assert isinstance(saved_at, float)
    assert saved_at > 1.6e9
    assert store._conn is not None
    assert store._conn.execute("PRAGMA synchronous").fetchone()[0] == 1  # NORMAL


def test_close_is_idempotent_and_a_closed_store_refuses_use(tmp_path: Path) -> None:
    store = Store.open(tmp_path)
    store.close()
    store.close()
    with pytest.raises(StoreError, match="closed"):
        store.load()
    with pytest.raises(StoreError, match="closed"):
        store.save([make_record()])


def _garbage(tmp_path: Path) -> bytes:
    return np.random.default_rng(5).bytes(8192)


def _header_then_garbage(tmp_path: Path) -> bytes:
    return b"SQLite format 3\x00" + np.random.default_rng(6).bytes(8192 - 16)


def _truncated_store(tmp_path: Path) -> bytes:
    with Store.open(tmp_path / "src") as store:
        store.save([make_record(f"p{i}") for i in range(100)])
    data = (tmp_path / "src" / Store.FILENAME).read_bytes()
    return data[: len(data) // 2]


def _short_file(tmp_path: Path) -> bytes:
    return b"SQLite format"


@pytest.mark.parametrize("make", [_garbage, _header_then_garbage, _truncated_store, _short_file])
def test_a_corrupt_file_is_refused_and_left_unchanged(tmp_path: Path, make: Any) -> None:
    path = tmp_path / "bad.sqlite3"
    data = make(tmp_path)
    path.write_bytes(data)
    with pytest.raises(StoreError) as info:
        Store(path)
    assert info.value.path == path
    assert "not a SQLite database" in info.value.reason or "corrupt" in info.value.reason
    assert path.read_bytes() == data
    assert not any(name.startswith("bad.sqlite3-") for name in os.listdir(tmp_path))


def _foreign_db(path: Path, application_id: int = 0, user_version: int = 0) -> bytes:
    with sqlite3.connect(path) as conn:
        conn.execute("CREATE TABLE songs (title TEXT, artist TEXT)")
        conn.execute("INSERT INTO songs VALUES ('a', 'b')")
        conn.execute(f"PRAGMA application_id = {application_id}")
        conn.execute(f"PRAGMA user_version = {user_version}")
    conn.close()
    return path.read_bytes()


@pytest.mark.parametrize(
    ("application_id", "shown"), [(0, "0x00000000"), (0x1234ABCD, "0x1234ABCD")]
)
def test_another_applications_database_is_refused_and_left_unchanged(
    tmp_path: Path, application_id: int, shown: str
) -> None:
    path = tmp_path / "music.db"
    data = _foreign_db(path, application_id)
    with pytest.raises(StoreError, match="another application") as info:
        Store(path)
    assert shown in info.value.reason
    assert path.read_bytes() == data
    assert files_next_to(path) == ["music.db"]


def test_a_foreign_database_without_tables_but_with_an_id_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.db"
    with sqlite3.connect(path) as conn:
        conn.execute("PRAGMA application_id = 42")
    conn.close()
    data = path.read_bytes()
    with pytest.raises(StoreError, match="0x0000002A"):
        Store(path)
    assert path.read_bytes() == data


def test_a_newer_schema_is_refused_and_left_unchanged(tmp_path: Path) -> None:
    with Store.open(tmp_path) as store:
        store.save([make_record()])
    path = db_path(tmp_path)
    with sqlite3.connect(path) as conn:
        conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    conn.close()
    data = path.read_bytes()
    with pytest.raises(StoreError, match="newer") as info:
        Store(path)
    assert str(SCHEMA_VERSION + 1) in info.value.reason
    assert path.read_bytes() == data


# --- damaged rows ----------------------------------------------------------------------------


def _corrupt(tmp_path: Path, sql: str, *args: Any) -> None:
    with Store.open(tmp_path) as store:
        store.save([make_record("aaa"), make_record("pump-7"), make_record("zzz")])
    with sqlite3.connect(db_path(tmp_path)) as conn:
        conn.execute(sql, args)
    conn.close()


@pytest.mark.parametrize(
    ("field", "sql", "args"),
    [
        ("observer", "UPDATE plants SET observer = ? WHERE plant_id = 'pump-7'",
         (b"\xc1 not msgpack",)),
        ("observer", "UPDATE plants SET observer = ? WHERE plant_id = 'pump-7'", (b"\x93\x01",)),
        ("observer", "UPDATE plants SET observer = substr(observer, 1, 100) "
                     "WHERE plant_id = 'pump-7'", ()),
        ("observer", "UPDATE plants SET observer = 'text' WHERE plant_id = 'pump-7'", ()),
        ("spec", "UPDATE plants SET spec = '{\"dt\": -1}' WHERE plant_id = 'pump-7'", ()),
        ("spec", "UPDATE plants SET spec = 3 WHERE plant_id = 'pump-7'", ()),
        ("epoch", "UPDATE plants SET epoch = -4 WHERE plant_id = 'pump-7'", ()),
        ("last_seq", "UPDATE plants SET last_seq = 2.5 WHERE plant_id = 'pump-7'", ()),
        ("counters", "UPDATE plants SET counters = '[1]' WHERE plant_id = 'pump-7'", ()),
        ("counters", "UPDATE plants SET counters = '{\"gaps\": -1}' "
                     "WHERE plant_id = 'pump-7'", ()),
        ("plant_id", "UPDATE plants SET plant_id = 'pump/7' WHERE plant_id = 'pump-7'", ()),
    ],
)
def test_a_damaged_row_names_the_plant_and_field(
    tmp_path: Path, field: str, sql: str, args: tuple[Any, ...]
) -> None:
    _corrupt(tmp_path, sql, *args)
    with Store.open(tmp_path) as store, pytest.raises(StoreError) as info:
        store.load()
    assert "pump" in info.value.reason
    assert f"field '{field}" in info.value.reason


def test_an_observer_of_the_wrong_shape_is_reported(store: Store) -> None:
    snapshot = make_observer().snapshot()
    snapshot["theta_hat"] = np.zeros(5)
    store.save([make_record("pump-7", snapshot=snapshot)])
    with pytest.raises(StoreError, match=r"plant 'pump-7': field 'observer.theta_hat'"):
        store.load()


def test_an_observer_that_does_not_fit_its_spec_is_reported(store: Store) -> None:
    store.save([make_record("pump-7", spec=PlantSpec(n_states=3, n_params=6, dt=0.01))])
    with pytest.raises(StoreError, match=r"plant 'pump-7': field 'observer'.*does not match"):
        store.load()


# --- the drift column and the version-1 → 2 migration -----------------------------------------


def test_drift_state_round_trips_bit_identically(store: Store) -> None:
    drift = {"detector": {"cusum": np.array([0.1, -2.5e-300, np.inf]), "count": 7},
             "alerts": [{"alert_id": "a-1", "t": 2.5}]}
    store.save([make_record("with-drift", drift=drift), make_record("without")])
    loaded = {r.plant_id: r for r in store.load()}
    assert loaded["without"].drift is None
    got = loaded["with-drift"].drift
    assert got is not None
    assert got["detector"]["count"] == 7
    assert got["alerts"] == [{"alert_id": "a-1", "t": 2.5}]
    assert got["detector"]["cusum"].tobytes() == drift["detector"]["cusum"].tobytes()


def test_a_version_1_store_is_migrated_and_keeps_its_plants(tmp_path: Path) -> None:
    path = tmp_path / Store.FILENAME
    with Store.open(tmp_path) as new:
        new.save([make_record("old-1")])
    # Turn it into what wynda with schema version 1 wrote: no drift column.
    conn = sqlite3.connect(path)
    conn.execute("ALTER TABLE plants DROP COLUMN drift")
    conn.execute("PRAGMA user_version = 1")
    conn.commit()
    conn.close()
    with Store.open(tmp_path) as migrated:
        [record] = migrated.load()
        assert record.plant_id == "old-1"
        assert record.drift is None
        migrated.save([make_record("old-1", drift={"alerts": []})])
        assert migrated.load()[0].drift == {"alerts": []}
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 2
    conn.close()


def test_a_bad_drift_blob_is_reported_with_the_plant(tmp_path: Path) -> None:
    with Store.open(tmp_path) as store:
        store.save([make_record("broken")])
    conn = sqlite3.connect(tmp_path / Store.FILENAME)
    conn.execute("UPDATE plants SET drift = x'c1'")
    conn.commit()
    conn.close()
    with Store.open(tmp_path) as store, pytest.raises(StoreError, match=r"broken.*drift"):
        store.load()


@pytest.mark.parametrize("shape", [(3,), (2, 6), (6, 6), (2, 3, 4)])
def test_array_ext_is_the_documented_layout(shape: tuple[int, ...]) -> None:
    """An array in a blob is msgpack ext 1: ndim (u8), each extent (u32 LE), then float64 LE
    row-major; built the fast way (cached header, tuple.__new__) it is a true ExtType, packs
    to the same bytes as msgpack.ExtType(...) and unpacks to the same values (a transposed,
    non-contiguous array too)."""
    import struct

    import msgpack

    from service._store import _pack_default, _unpack_ext

    a = np.arange(int(np.prod(shape)), dtype=np.float64).reshape(shape) * 0.5 - 1.0
    b = a.T if a.ndim == 2 else a
    want = msgpack.ExtType(1, struct.pack(f"<B{b.ndim}I", b.ndim, *b.shape)
                           + np.ascontiguousarray(b).tobytes())
    for _ in range(2):  # the second time the header comes from the cache
        ext = _pack_default(b)
        assert type(ext) is msgpack.ExtType
        assert ext == want
        assert msgpack.packb(ext) == msgpack.packb(want)
        assert isinstance(ext, msgpack.ExtType)
        np.testing.assert_array_equal(_unpack_ext(ext.code, ext.data), b)


def test_pack_columns_packs_each_row_as_the_store_does() -> None:
    """pack_columns: blob i is byte for byte what Store.encode packs for row i of the
    template (floats, bools, arrays of several shapes, nested maps, constants); a column of
    another kind, or of another length, is refused."""
    rng = np.random.default_rng(7)
    count = 6
    template = {"format": "x", "version": 2, "n": 3, "lam": rng.normal(size=count),
                "on": rng.random(count) > 0.5, "R": rng.normal(size=(count, 2, 2)),
                "v": rng.normal(size=(count, 6)),
                "inner": {"s": rng.normal(size=(count, 130)), "none": None, "list": []}}
    template["lam"][2] = -0.0

    def row(value: Any, i: int) -> Any:
        if isinstance(value, dict):
            return {key: row(item, i) for key, item in value.items()}
        if isinstance(value, np.ndarray):
            item = value[i]
            return item if value.ndim > 1 else bool(item) if value.dtype == bool else float(item)
        return value

    for i, blob in enumerate(pack_columns(template, count)):
        record = PlantRecord("p", PlantSpec(n_states=1, n_params=1, dt=0.1), 0, None, {},
                             row(template, i))
        assert blob == Store.encode([record]).rows[0][5], i
    with pytest.raises(InvalidArgumentError, match="template"):
        pack_columns({"k": np.arange(count)}, count)  # ints: packed as ints one by one
    with pytest.raises(InvalidArgumentError, match="template"):
        pack_columns({"k": np.zeros(count + 1)}, count)


def test_pack_columns_lays_out_each_structure_apart() -> None:
    """pack_columns keeps one layout per template structure: templates that differ only in
    a constant (a string, an int where a bool was, -0.0 where 0.0 was, a list's items), or in
    an array's kind or row shape, each get their own bytes, every call (the second call of
    each uses the layout the first one kept)."""
    rng = np.random.default_rng(11)
    count = 4
    variants: list[dict[str, Any]] = [
        {"tag": "a", "flag": True, "zero": 0.0, "list": [1], "v": rng.normal(size=count)},
        {"tag": "b", "flag": True, "zero": 0.0, "list": [1], "v": rng.normal(size=count)},
        {"tag": "a", "flag": 1, "zero": 0.0, "list": [1], "v": rng.normal(size=count)},
        {"tag": "a", "flag": True, "zero": -0.0, "list": [1], "v": rng.normal(size=count)},
        {"tag": "a", "flag": True, "zero": 0.0, "list": [2], "v": rng.normal(size=count)},
        {"tag": "a", "flag": True, "zero": 0.0, "list": [1], "v": rng.random(count) > 0.5},
        {"tag": "a", "flag": True, "zero": 0.0, "list": [1], "v": rng.normal(size=(count, 2))},
        {"tag": "a", "flag": True, "zero": 0.0, "list": [1], "v": rng.normal(size=(count, 3))},
    ]

    def row(value: Any, i: int) -> Any:
        if isinstance(value, np.ndarray):
            item = value[i]
            return item if value.ndim > 1 else bool(item) if value.dtype == bool else float(item)
        return value

    for _ in range(2):
        for template in variants:
            blobs = pack_columns(template, count)
            for i, blob in enumerate(blobs):
                record = PlantRecord("p", PlantSpec(n_states=1, n_params=1, dt=0.1), 0, None, {},
                                     {key: row(value, i) for key, value in template.items()})
                assert blob == Store.encode([record]).rows[0][5], (template, i)


def test_encode_columns_makes_the_rows_encode_makes() -> None:
    """encode_columns: row i is what encode makes of the PlantRecord of item i of each
    column (but the time saved), with a NULL last_seq and a drift blob or none; columns of
    another length and values a PlantRecord refuses are refused, naming the column."""
    records = [make_record("p1", epoch=1, last_seq=7),
               make_record("p2", last_seq=None, observer=make_observer(seed=3),
                           drift={"detector": {"s": np.arange(3.0)}, "alerts": []})]
    reference = Store.encode(records).rows
    names = list(COUNTERS)
    columns: dict[str, Any] = {
        "plant_ids": [r.plant_id for r in records], "spec_texts": [row[1] for row in reference],
        "epochs": [r.epoch for r in records], "last_seqs": [r.last_seq for r in records],
        "counters": {name: [r.counters[name] for r in records] for name in names},
        "observers": [row[5] for row in reference], "formats": ["msgpack", "msgpack"],
        "drifts": [row[8] for row in reference]}
    rows = Store.encode_columns(**columns).rows
    assert [row[:7] + row[8:] for row in rows] == [row[:7] + row[8:] for row in reference]
    assert Store.encode_columns(**(columns | {"counters": {}})).rows[0][4] == "{}"
    bad: list[tuple[str, Any, str]] = [
        ("epochs", [1], "epochs"), ("epochs", [1, -1], "epochs"),
        ("last_seqs", [True, None], "last_seqs"), ("plant_ids", ["p1", "a b"], "plant"),
        ("counters", {"gaps": [0, 2**63]}, "counters.gaps"),
        ("counters", {"not-a-name": [0, 0]}, "counters"), ("formats", ["msgpack", "xml"],
                                                          "formats")]
    for name, value, field in bad:
        with pytest.raises(InvalidArgumentError, match=field):
            Store.encode_columns(**(columns | {name: value}))
