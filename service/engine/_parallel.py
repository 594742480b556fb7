"""Whether the compiled kernels may split a large micro-batch over the machine's cores.

A micro-batch's plants are independent: split into disjoint groups of plants ("parts"), each
part's rows can be stepped on a core of its own, in its own order, with results equal bit for
bit to the serial loop (each row's arithmetic is the same; only which core runs it changes).
One parallel region per kernel call, not per round, so the threads meet once per micro-batch.

Only with a thread-safe numba threading layer (OpenMP or TBB): the service's worker is not the
only thread that may call a kernel (tests and embedding programs run several fleets at once),
and numba's fallback layer ("workqueue") aborts the process on concurrent launches. Where none
is available, or numba has one thread, `PARTS` is 1 and the serial kernels run unchanged.

OpenMP's threads are told to sleep, not spin, between regions (``OMP_WAIT_POLICY=PASSIVE``
unless already set): a spinning thread would take a core from Zenoh's receive threads and the
devices for every micro-batch, and one region per micro-batch makes the wake-up cost small.
"""

from __future__ import annotations

import importlib
import os
from typing import Final

import numba.core.config as numba_config

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before numba loads libgomp


def _threadsafe_layer_available() -> bool:
    chosen = os.environ.get("NUMBA_THREADING_LAYER", "").lower()
    if chosen and chosen not in ("omp", "tbb", "threadsafe", "safe", "default"):
        return False  # the user chose a layer that is not safe for concurrent launches
    for module in ("numba.np.ufunc.omppool", "numba.np.ufunc.tbbpool"):
        try:
            importlib.import_module(module)
        except (ImportError, OSError):  # no libgomp / libtbb on this machine
            continue
        return True
    return False


_THREADS: Final[int] = int(getattr(numba_config, "NUMBA_NUM_THREADS", 1))
PARTS: Final[int] = _THREADS if _THREADS > 1 and _threadsafe_layer_available() else 1
if PARTS > 1 and not os.environ.get("NUMBA_THREADING_LAYER"):
    # read by numba at its first parallel launch
    setattr(numba_config, "THREADING_LAYER", "threadsafe")  # noqa: B010 (untyped module)

# Below this many rows a micro-batch runs serially: waking the second thread (tens of µs)
# costs more than it saves (a (2, 6) row is ≈ 0.5 µs of stepping and ≈ 0.4 µs of detection).
PARALLEL_MIN_ROWS: Final = 2048
