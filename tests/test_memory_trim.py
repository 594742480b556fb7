"""`wynda serve` hands memory a burst left free back to the system (`_release_freed_memory`,
glibc's malloc_trim): without it, RSS ratchets up with every new peak of the ingest queue."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from service._app import _MALLOC_TRIM, _release_freed_memory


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
