"""`wynda serve` hands memory a burst left free back to the system (`_release_freed_memory`,
glibc's malloc_trim): without it, RSS ratchets up with every new peak of the ingest queue."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from service._app import (
    _MALLOC_TRIM,
    _TRIM_AFTER_DEPTH,
    _TRIM_EVERY_S,
    _TRIM_QUIET_S,
    _release_freed_memory,
    _Trim,
)


def _rss_bytes() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS in /proc/self/status")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim")
def test_freed_heap_memory_goes_back_to_the_system() -> None:
    assert _MALLOC_TRIM is not None  # glibc: found
    # 200 MB in 2 kB blocks (from glibc's heap, not pymalloc's or mmap's), then a block
    # allocated after them that stays alive: freeing the others leaves a hole below it,
    # which glibc does not return by itself.
    burst = [bytes(2048) + bytes([i % 256]) for i in range(100_000)]
    sentinel = bytes(2048) + b"x"
    with_burst = _rss_bytes()
    del burst
    freed = _rss_bytes()
    _release_freed_memory()
    trimmed = _rss_bytes()
    assert sentinel
    assert with_burst - freed < 50e6  # glibc kept the freed blocks: the ratchet
    assert freed - trimmed > 150e6  # and the trim handed them back


def test_trimmed_once_bursts_stop_and_now_and_then_in_an_overload() -> None:
    """The worker trims once the queue is empty and has not held `_TRIM_AFTER_DEPTH`
    messages for `_TRIM_QUIET_S`, else every `_TRIM_EVERY_S`: never while a burst the queue
    absorbs is being worked off, nor between bursts that follow each other closely (the
    pages trimmed are the ones the next burst uses again); and every `_TRIM_EVERY_S` while
    the queue drops messages."""
    trim = _Trim()
    assert trim.due(0, 0, 0.0)  # the first check
    assert not trim.due(0, 0, _TRIM_EVERY_S - 0.1)
    assert trim.due(0, 0, _TRIM_EVERY_S)  # now and then
    start = 2 * _TRIM_EVERY_S
    for tick in range(400):  # a 40 s burst: messages wait at every check, none dropped
        assert not trim.due(_TRIM_AFTER_DEPTH + tick, 0, start + tick * 0.1)
    deep = start + 39.9  # its last check
    # Empty again, but bursts may follow: kept through the quiet spell, however long ago the
    # last trim was, then handed back at once.
    assert not any(trim.due(0, 0, deep + 0.1 * k) for k in range(1, 50))
    over = deep + _TRIM_QUIET_S
    assert trim.due(0, 0, over)
    assert not trim.due(0, 0, over + _TRIM_QUIET_S)  # no new peak: back to now and then
    # Bursts 3 s apart, for a minute: never trimmed between them.
    bursts = [over + 1.0 + 3.0 * b for b in range(20)]
    for b in bursts:
        assert not trim.due(_TRIM_AFTER_DEPTH, 0, b)
        assert not any(trim.due(0, 0, b + 0.1 * k) for k in range(1, 30))
    last = bursts[-1]
    assert not trim.due(0, 0, last + _TRIM_QUIET_S - 0.1)
    assert trim.due(0, 0, last + _TRIM_QUIET_S)  # they stopped
    # A shallow queue is no burst: now and then, as before.
    assert not trim.due(_TRIM_AFTER_DEPTH - 1, 0, last + _TRIM_QUIET_S + 1.0)
    assert not trim.due(0, 0, last + _TRIM_QUIET_S + _TRIM_EVERY_S - 0.1)
    assert trim.due(0, 0, last + _TRIM_QUIET_S + _TRIM_EVERY_S)
    # an overload: the queue is full and drops at every check
    start = last + 3 * _TRIM_EVERY_S
    ticks = round(_TRIM_EVERY_S / 0.1)
    trims = [k for k in range(3 * ticks) if trim.due(200_000, 1 + k, start + k * 0.1)]
    assert trims == [0, ticks, 2 * ticks]  # every _TRIM_EVERY_S of it
    later = start + 3 * _TRIM_EVERY_S
    assert trim.due(200_000, 3 * ticks, later)  # (drops since the last trim)
    assert not trim.due(200_000, 3 * ticks, later + _TRIM_EVERY_S)  # none since
