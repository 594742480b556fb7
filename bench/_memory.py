"""What the OS holds for an array: its pages that are mapped now (Linux).

Shared by bench/engine.py (a bank's memory per plant) and tests/test_capacity.py (spare
capacity costs no memory). RSS would count the whole process; this counts one array's pages.
"""

from __future__ import annotations

import os
import struct

import numpy as np

__all__ = ["resident_bytes"]


def resident_bytes(array: np.ndarray) -> int:
    """Bytes of `array`'s pages mapped now: the "present" bit of /proc/self/pagemap (readable
    without privileges), so a page reserved but never written counts 0."""
    page = os.sysconf("SC_PAGE_SIZE")
    first = array.ctypes.data // page
    last = (array.ctypes.data + array.nbytes - 1) // page
    with open("/proc/self/pagemap", "rb") as pagemap:
        pagemap.seek(first * 8)
        entries = pagemap.read((last - first + 1) * 8)
    return page * sum(entry >> 63 for (entry,) in struct.iter_unpack("Q", entries))
