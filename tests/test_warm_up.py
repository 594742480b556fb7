"""`wynda serve` loads every compiled kernel before it listens (`service._app._warm_up`): the
first real micro-batches (single samples, a sample alone, a batch alone, batches large
enough for the several-core path) must not need another version of any kernel. numba
compiles one version per array layout (and read-only arrays are another type); a warm-up
with the wrong layouts made the first large micro-batch compile for half a minute with the
fleet's lock held, and registrations timed out.

Run in a fresh interpreter: a kernel's `signatures` there list only the versions that process
has loaded (from numba's on-disk cache, or compiled)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_SCRIPT = """
import json, sys
sys.path.insert(0, "tests")
from service._app import _warm_up
from service import _singles
from service.engine import _drift, _kernel
from test_fleet import device_stream, fleet_with, psi_spec
kernels = {"step_bank": _kernel.step_bank, "step_bank_runs": _kernel.step_bank_runs,
           "step_bank_runs_parts": _kernel.step_bank_runs_parts, "step_one": _kernel.step_one,
           "update_rows": _drift._update_rows, "update_parts": _drift._update_parts,
           "step_singles": _singles.step_singles}
def versions():
    return {name: sorted(map(str, k.signatures)) for name, k in kernels.items()}
_warm_up()
warm = versions()
streams = [device_stream(f"w{i}", i, 70) for i in range(50)]
fleet = fleet_with(streams, psi_spec())
fleet.ingest([s.batch(0, 60) for s in streams], 0.0)      # 3,000 rows: the several-core path
fleet.ingest([s.sample(0) for s in streams[:3]], 0.0)     # a few single samples (duplicates)
fleet.ingest([s.batch(1, 3) for s in streams[:3]], 0.0)
fleet.ingest([streams[0].sample(60)], 0.0)                # one row: contiguous outputs
fleet.ingest([streams[1].batch(60, 64)], 0.0)             # a batch alone: read-only arrays
fleet.ingest([s.sample(64) for s in streams[1:4]], 0.0)   # a few new single samples
fleet.ingest([s.batch(65, 70) for s in streams], 0.0)     # a block of batches, in slot order
print(json.dumps({"warm": warm, "used": versions(),
                  "applied": sum(fleet.model(s.plant_id).samples_applied for s in streams)}))
"""


def test_a_real_ingest_needs_no_kernel_version_the_warm_up_did_not_load() -> None:
    out = subprocess.run([sys.executable, "-c", _SCRIPT], cwd=ROOT, capture_output=True,
                         text=True, timeout=600, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["applied"] == 50 * 60 + 1 + 4 + 3 + 50 * 5
    for name, used in result["used"].items():
        assert used == result["warm"][name], f"{name}: loaded again by the real ingest"
    assert all(result["warm"][name] for name in ("step_bank_runs", "update_rows",
                                                 "step_singles"))
