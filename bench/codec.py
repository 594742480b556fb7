"""Codec benchmark: msgpack and JSON side by side, model path and fast path.

    python bench/codec.py            # full
    python bench/codec.py --quick    # a few seconds, for smoke runs

For a (2, 6) plant without a library (every sample carries Ψ), prints per case the median time
of `--repeats` timed runs (each of many calls) and the spread of those runs (min-max), in µs:
decode + validate of one Sample through the model path (``decode`` + ``PlantSpec.check_sample``)
and the fast path (``decode_sample_fast``, given the PlantSpec and given a precomputed
SampleLayout), the same for a 1,000-sample SampleBatch (µs per sample), and encode.
Targets (issue "wire contract"): single Sample ≤ 3 µs, batch ≤ 0.1 µs/sample, fast path,
msgpack.
"""

from __future__ import annotations

import argparse
import gc
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from schemas.codec import (
    SampleLayout,
    decode,
    decode_batch_fast,
    decode_sample_fast,
    encode,
    encoding_for,
)
from schemas.messages import PlantSpec, Sample, SampleBatch

TARGETS = {("decode single", "fast (PlantSpec)"): 3.0, ("decode batch", "fast (PlantSpec)"): 0.1}


def timed(fn: Callable[[], object], calls: int, repeats: int, per: int) -> tuple[float, ...]:
    """(median, min, max) µs per call / per `per` items, over `repeats` runs of `calls` calls."""
    fn()  # warm caches
    runs = []
    gc.disable()
    try:
        for _ in range(repeats):
            start = time.perf_counter_ns()
            for _ in range(calls):
                fn()
            runs.append((time.perf_counter_ns() - start) / 1e3 / calls / per)
    finally:
        gc.enable()
    return statistics.median(runs), min(runs), max(runs)


def cases(K: int) -> dict[tuple[str, str], dict[str, Callable[[], object]]]:
    rng = np.random.default_rng(0)
    spec = PlantSpec(n_states=2, n_params=6, dt=0.01)
    layout = SampleLayout.of(spec)
    sample = Sample(seq=123_456, t=1234.56, y=rng.normal(size=2),
                    psi=rng.normal(size=(2, 6)))
    batch = SampleBatch(seq=list(range(100_000, 100_000 + K)), t=np.arange(K) * 0.01,
                        y=rng.normal(size=(K, 2)), psi=rng.normal(size=(K, 2, 6)))
    out: dict[tuple[str, str], dict[str, Callable[[], object]]] = {}
    for fmt in ("msgpack", "json"):
        enc = encoding_for(fmt)
        one, many = encode(sample, fmt), encode(batch, fmt)

        def model_one(one: bytes = one, enc: str = enc) -> None:
            spec.check_sample(decode(one, enc, Sample))

        def model_many(many: bytes = many, enc: str = enc) -> None:
            spec.check_batch(decode(many, enc, SampleBatch))

        rows = {
            ("decode single", "model path"): model_one,
            ("decode single", "fast (PlantSpec)"): (
                lambda one=one, enc=enc: decode_sample_fast(one, enc, spec)),
            ("decode single", "fast (SampleLayout)"): (
                lambda one=one, enc=enc: decode_sample_fast(one, enc, layout)),
            ("decode batch", "model path"): model_many,
            ("decode batch", "fast (PlantSpec)"): (
                lambda many=many, enc=enc: decode_batch_fast(many, enc, spec)),
            ("encode single", "encode"): lambda fmt=fmt: encode(sample, fmt),
            ("encode batch", "encode"): lambda fmt=fmt: encode(batch, fmt),
        }
        for key, fn in rows.items():
            out.setdefault(key, {})[fmt] = fn
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer, shorter runs")
    parser.add_argument("--repeats", type=int, default=None, help="timed runs per case")
    args = parser.parse_args(argv)
    repeats = args.repeats or (5 if args.quick else 21)
    single_calls = 2_000 if args.quick else 20_000
    batch_calls = 5 if args.quick else 40
    K = 1000
    print(f"wynda codec benchmark — Python {platform.python_version()}, numpy {np.__version__}, "
          f"{platform.machine()}; (2, 6) plant, batch K = {K}; median [min-max] of {repeats} runs")
    header = f"{'case':15s} {'path':21s} {'msgpack µs':>24s} {'JSON µs':>24s}  unit"
    print(header)
    print("-" * len(header))
    results: dict[tuple[str, str, str], float] = {}
    for (case, path), by_format in cases(K).items():
        batchy = "batch" in case
        cells = []
        for fmt in ("msgpack", "json"):
            calls = batch_calls if batchy else single_calls
            if fmt == "json" or path == "model path":
                calls = max(1, calls // (4 if batchy else 5))
            median, low, high = timed(by_format[fmt], calls, repeats, K if batchy else 1)
            results[(case, path, fmt)] = median
            cells.append(f"{median:8.3f} [{low:7.3f}-{high:7.3f}]")
        unit = "per sample" if batchy else "per message"
        print(f"{case:15s} {path:21s} {cells[0]:>24s} {cells[1]:>24s}  {unit}")
    print()
    for (case, path), target in TARGETS.items():
        got = results[(case, path, "msgpack")]
        verdict = "meets" if got <= target else "misses"
        print(f"target {case}, {path}, msgpack: ≤ {target} µs — {got:.3f} µs ({verdict})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
