"""Arrays with spare capacity that costs no memory until it is used.

The banks (`ObserverBank`, `DriftBank`) and the Fleet's per-slot arrays hold one row per plant
and double when full, so up to half of their rows are spare. Those rows should cost address
space, not memory: the OS maps a zero page on the first write to it, and not before.

``np.zeros`` does not promise that. It asks calloc, and glibc serves a request with a fresh,
lazily mapped ``mmap`` only above its *dynamic* mmap threshold, which rises to the size of any
mmapped block the process frees (up to 32 MiB). Below it, calloc reuses a heap block and
zeroes it with memset, which makes every page resident. In a service that has freed a few
megabyte-sized micro-batches, a bank that grows is then resident in full. Measured with 10⁴
(2, 6) plants in banks of 16,384 rows: 19.3 MiB resident against 16.3 MiB of rows in use
(+313 B a plant). With `zeros` it is the rows in use, to the page.

An anonymous ``mmap`` of our own is zero and unmapped until written, whatever the allocator
has seen. It is unmapped when the array is freed, so the old arrays of a bank that grew go back
to the OS at once, not into a heap that only ``malloc_trim`` would return.
"""

from __future__ import annotations

import math
import mmap

import numpy as np

__all__ = ["zeros"]

# Below this, calloc is as good: a block this small is at most a page or two of spare rows.
_MMAP_MIN_BYTES = 1 << 16
# (Windows has no flags: its anonymous mappings are private to the process.)
_PRIVATE: dict[str, int] = (
    {"flags": mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS} if hasattr(mmap, "MAP_PRIVATE") else {})


def zeros(shape: int | tuple[int, ...], dtype: type | np.dtype = np.float64) -> np.ndarray:
    """``np.zeros(shape, dtype)``, C-ordered and writable, whose pages are mapped on first
    write (module docstring). Small arrays are plain ``np.zeros``."""
    dims = (shape,) if isinstance(shape, int) else tuple(shape)
    kind = np.dtype(dtype)
    count = math.prod(dims)
    size = count * kind.itemsize
    if size < _MMAP_MIN_BYTES:
        return np.zeros(dims, dtype=kind)
    # Private: Python's default for an anonymous mapping is MAP_SHARED, which is shared memory
    # (counted as such, and written through by a forked child instead of copied on write).
    # The array keeps the mapping alive (its base); freeing the array unmaps it.
    buffer = mmap.mmap(-1, size, **_PRIVATE)
    return np.frombuffer(buffer, dtype=kind, count=count).reshape(dims)
