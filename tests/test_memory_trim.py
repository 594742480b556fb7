"""`wynda serve` hands memory a burst left free back to the system (`_release_freed_memory`,
glibc's malloc_trim): without it, RSS ratchets up with every new peak of the ingest queue."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from service._app import _MALLOC_TRIM, _TRIM_IDLE_S, _IdleTrim, _release_freed_memory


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


def test_trimmed_once_per_quiet_spell() -> None:
    """The worker trims only after `_TRIM_IDLE_S` without a queued message, once per quiet
    spell: never during a burst (the pages trimmed are the ones the burst uses again)."""
    trim = _IdleTrim(now=0.0)
    idle = _TRIM_IDLE_S
    assert not trim.due(False, idle - 0.1)
    assert trim.due(False, idle)  # quiet since the start
    assert not trim.due(False, idle + 1.0)  # once per spell
    assert not trim.due(False, 10 * idle)
    busy_until = 10 * idle + 5.0
    for tick in range(50):  # a burst: messages wait at every check
        assert not trim.due(True, 10 * idle + tick * 0.1)
    assert not trim.due(True, busy_until)
    assert not trim.due(False, busy_until + idle - 0.1)
    assert trim.due(False, busy_until + idle)
    assert not trim.due(False, busy_until + 2 * idle)
