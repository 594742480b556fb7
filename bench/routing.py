"""Router CPU per outbound put against the key layout: why plant keys are `<topic>/plant/<id>`.

    .venv/bin/python bench/routing.py            # 10,000 declared device publishers, ~1.5 min
    .venv/bin/python bench/routing.py --quick    # 2,000
    .venv/bin/python bench/routing.py --tiny     # 200: only checks that it runs

The service's topology, reduced to its routing: this process is the router (a router session
listening on 127.0.0.1 with a wildcard subscriber on the sample keys, as the service's) and
holds a client session connected to it, the service's outbound session. A device process
(this script, ``--devices``) connects as a client and declares one publisher per plant on its
sample key — plain publishers, or advanced ones with a cache, miss detection and a liveliness
token as `client.WyndaClient` declares them. Then the outbound session puts N messages
round-robin on the plants' params keys (nobody subscribes to them, as in the ingest benchmark
without a dashboard), and this process's CPU time (`time.process_time`, every thread) per put is
the figure: the router's route lookup plus the put itself.

Two layouts, side by side in one run with the same devices: ``wynda/@v1/<topic>/<id>`` (the
previous draft) and the current `schemas.keys` layout ``wynda/@v1/<topic>/plant/<id>``. Zenoh's
lookup for a key nobody declared visits every child of each level it descends through and, at
a child that does not match, still loops over that child's children (zenoh 1.10,
``Resource::get_matches``): with the first layout each put walks the devices' keys under
``sample/``; with the second, ``sample/`` has one child. The baseline row has no device
connected. All traffic is on 127.0.0.1 (ports picked by binding port 0, multicast scouting
off); the device process is stopped by its PID; every loop is bounded.
"""

from __future__ import annotations

import argparse
import select
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import zenoh
import zenoh.ext as zenoh_ext
from _service_common import client_config, router_config
from _service_procs import _stop_pid, endpoint

from schemas import keys

PREVIOUS: Final = "previous draft: <topic>/<id>"
CURRENT: Final = "current: <topic>/plant/<id>"
PAYLOAD: Final = b"x" * 200  # about a ParamUpdate's size
_READY_TIMEOUT_S: Final = 300.0  # declaring 10⁴ advanced publishers takes ~20 s


def layout_key(layout: str, topic: str, index: int) -> str:
    plant = f"bench-{index:05d}"
    if layout == PREVIOUS:
        return f"{keys.PREFIX}/{topic}/{plant}"
    return keys.plant_key(plant, topic)


def sample_wildcard(layout: str) -> str:
    return f"{keys.PREFIX}/sample/*" if layout == PREVIOUS else keys.plant_wildcard("sample")


def devices(connect: str, layout: str, kind: str, plants: int) -> None:
    """Child: declare the publishers, say ready, hold them until stdin closes (≤ 600 s)."""
    with zenoh.open(client_config(connect)) as session:
        made: list[Any] = []
        for i in range(plants):
            key = layout_key(layout, "sample", i)
            if kind == "advanced":
                miss = zenoh_ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=1.0)
                made.append(zenoh_ext.declare_advanced_publisher(
                    session, key, cache=zenoh_ext.CacheConfig(100),
                    sample_miss_detection=miss, publisher_detection=True))
            else:
                made.append(session.declare_publisher(key))
        print("ready", flush=True)
        # EOF, a line or 600 s: done (the parent also stops us by its PID)
        select.select([sys.stdin], [], [], 600.0)


def cpu_per_put(put: Callable[[int], None], n: int, settle_s: float) -> float:
    """This process's CPU seconds per call of `put(i)`, i = 0 .. n-1 (and `settle_s` after)."""
    before = time.process_time()  # (every thread of this process)
    for i in range(n):
        put(i)
    time.sleep(settle_s)  # the router finishes routing what was queued
    return (time.process_time() - before) / n


def measure(layout: str, kind: str | None, plants: int, n: int, settle_s: float) -> float:
    """µs of CPU per outbound put with `plants` declared device publishers of `kind`."""
    ep = endpoint()
    with zenoh.open(router_config(ep)) as router:
        router.declare_subscriber(sample_wildcard(layout), lambda sample: None)
        child = None
        try:
            if kind is not None:
                child = subprocess.Popen(
                    [sys.executable, __file__, "--devices", ep, "--layout", layout, "--kind",
                     kind, "--plants", str(plants)],
                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                assert child.stdout is not None
                ready, _, _ = select.select([child.stdout], [], [], _READY_TIMEOUT_S)
                line = child.stdout.readline() if ready else "(nothing in time)"
                if line.strip() != "ready":
                    raise RuntimeError(f"device process did not start: {line!r}")
                time.sleep(2 * settle_s)  # its declarations reach the router
            with zenoh.open(client_config(ep)) as outbound:
                time.sleep(settle_s)
                params = [layout_key(layout, "params", i) for i in range(plants)]
                drop = zenoh.CongestionControl.DROP

                def put(i: int) -> None:
                    outbound.put(params[i % plants], PAYLOAD, congestion_control=drop)

                cpu_per_put(put, n // 10, settle_s)  # warm-up: first routes, buffers
                return 1e6 * cpu_per_put(put, n, settle_s)
        finally:
            if child is not None:
                _stop_pid(child, 5.0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="2,000 device publishers")
    mode.add_argument("--tiny", action="store_true", help="200: only checks that it runs")
    parser.add_argument("--devices", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--layout", help=argparse.SUPPRESS)
    parser.add_argument("--kind", help=argparse.SUPPRESS)
    parser.add_argument("--plants", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.devices:
        devices(args.devices, args.layout, args.kind, args.plants)
        return 0
    plants = 200 if args.tiny else 2_000 if args.quick else 10_000
    n = 2_000 if args.tiny else 20_000
    settle_s = 0.1 if args.tiny else 1.0
    print(f"router CPU per outbound put, µs ({plants:,} plants, {n:,} puts round-robin on "
          f"their params keys; this process = router + outbound session)", flush=True)
    rows = [("no device connected", None), ("declared publishers", "plain"),
            ("advanced publishers (WyndaClient's)", "advanced")]
    print(f"{'device publishers':40s} {PREVIOUS:>30s} {CURRENT:>30s}   ratio")
    for label, kind in rows:
        figures = [measure(layout, kind, plants, n, settle_s) for layout in (PREVIOUS, CURRENT)]
        print(f"{label:40s} {figures[0]:30.2f} {figures[1]:30.2f}   "
              f"{figures[1] / figures[0]:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
