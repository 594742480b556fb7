"""Spare capacity costs no memory (`service/engine/_capacity.py`): a bank's, a detector bank's
and the Fleet's per-slot arrays have resident pages for the rows in use, not for the rows a
doubling added. That must hold whatever glibc's allocator has seen before, which is what
``np.zeros`` does not promise."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

from schemas.messages import PlantSpec
from service._fleet import Fleet, observer_from_spec
from service.engine import DriftBank, ObserverBank
from service.engine._capacity import zeros

sys.path.append(str(Path(__file__).resolve().parents[1] / "bench"))  # after the product's
from _memory import resident_bytes

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="reads /proc/self/pagemap")

PAGE = os.sysconf("SC_PAGE_SIZE")


def _dirty_the_allocator() -> None:
    """What a running service does to glibc's malloc before a bank grows: it frees a large
    mmapped block (which raises the dynamic mmap threshold to that block's size) and megabyte
    blocks on the heap (which calloc then reuses and must clear page by page)."""
    big = np.ones(24 << 20, dtype=np.uint8)
    del big
    blocks = [np.ones(m << 20, dtype=np.uint8) for m in (1, 2, 3, 4, 6, 8)]
    keep = np.ones(1, dtype=np.uint8)  # (a block above them: the heap's top stays put)
    del blocks
    assert keep[0] == 1


def test_zeros_is_np_zeros() -> None:
    for shape, dtype in (((3, 4), np.float64), (5, np.int64), ((70_000,), bool),
                         ((9_000, 13), np.float64), ((1 << 17,), np.int64)):
        array = zeros(shape, dtype=dtype)
        expected = np.zeros(shape, dtype=dtype)
        assert array.shape == expected.shape
        assert array.dtype == expected.dtype
        assert array.flags.c_contiguous
        assert array.flags.writeable
        assert not array.any()
        array.reshape(-1)[-1] = 1  # writable to the end
        assert array.sum() == 1


def test_spare_rows_of_a_large_array_are_not_resident() -> None:
    _dirty_the_allocator()
    array = zeros((1 << 14, 98))  # 12.25 MiB: a detector bank of 16,384 (2, 6) rows
    array[:100] = 1.0
    assert resident_bytes(array) <= 100 * 98 * 8 + 2 * PAGE
    array[-1] = 2.0  # and a row written later is there
    assert resident_bytes(array) <= 100 * 98 * 8 + 4 * PAGE
    assert array[-1, 0] == 2.0
    assert array[100:-1].sum() == 0.0


def test_banks_that_grew_are_resident_for_their_plants_only() -> None:
    _dirty_the_allocator()
    observers = ObserverBank(2, 6, capacity=4096)
    detectors = DriftBank(2, 6, 4096)
    plants = 4097  # one past the capacity: doubled to 8,192 rows
    observer = observer_from_spec(PlantSpec(n_states=2, n_params=6, dt=0.01))
    for _ in range(plants):
        observers.add(observer)
    detectors.fit(observers.capacity)
    assert observers.capacity == 8192
    assert detectors.capacity == 8192
    states = observers._states
    assert resident_bytes(states) <= plants * states.shape[1] * 8 + 2 * PAGE
    # (its first 4,096 rows were copied when it grew: the rows a doubling added are spare)
    assert resident_bytes(detectors._states[4096:]) <= 2 * PAGE


def test_fleet_per_slot_arrays_hold_pages_for_used_slots_only() -> None:
    _dirty_the_allocator()
    fleet = Fleet(max_plants=20_000)
    spec = PlantSpec(n_states=2, n_params=6, dt=0.01)
    plants = 8_193  # the per-slot arrays doubled to 16,384 rows on the last one
    for i in range(plants):
        fleet.register(f"cap-{i:05d}", spec)
    group = fleet.plants["cap-00000"].group
    assert group.bank.capacity == 16_384
    for name in ("theta", "theta_std", "x_hat", "applied"):
        array = getattr(group, name)
        used = plants * array.nbytes // array.shape[0]
        assert resident_bytes(array) <= used + 2 * PAGE, name


def test_slots_are_handed_out_lowest_first_and_freed_ones_reused_first() -> None:
    """The bank keeps no list of its spare slots (a Python int each): a freed slot is reused
    first, the last freed first, then the lowest never used; growth and copies keep that."""
    bank = ObserverBank(2, 6, capacity=4)
    observer = observer_from_spec(PlantSpec(n_states=2, n_params=6, dt=0.01))
    assert [bank.add(observer) for _ in range(3)] == [0, 1, 2]
    bank.remove(1)
    bank.remove(0)
    assert bank.add(observer) == 0
    assert bank.add(observer) == 1
    assert [bank.add(observer) for _ in range(3)] == [3, 4, 5]  # (grew from 4 to 8 at 4)
    assert bank.capacity == 8
    assert len(bank) == 6
    bank.remove(4)
    twin = bank.copy(rows=5)  # slots 0-4: 4 free, none unused
    assert twin.capacity == 5
    assert twin.add(observer) == 4
    assert twin.add(observer) == 5
    assert twin.capacity == 10
    whole = bank.copy()
    assert [whole.add(observer) for _ in range(3)] == [4, 6, 7]
    taken = bank.take([0, 2])
    assert len(taken) == 2
    assert taken.add(observer) == 2


def test_large_arrays_are_private_memory() -> None:
    """Anonymous and private, like the heap: not shared memory (Python's default for an
    anonymous mmap), which a forked child would write through instead of copying."""
    def shared_kb() -> int:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("RssShmem:"):
                return int(line.split()[1])
        raise AssertionError("no RssShmem in /proc/self/status")

    array = zeros((1 << 20,))  # 8 MiB
    before = shared_kb()
    array[:] = 1.0
    assert shared_kb() - before < 1024  # not these 8 MiB
    child = os.fork()
    if child == 0:  # pragma: no cover - the child
        array[0] = 5.0
        os._exit(0)
    os.waitpid(child, 0)
    assert array[0] == 1.0  # the child's write was its own copy
