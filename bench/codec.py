"""Codec benchmark: msgpack and JSON side by side, model path and fast path.

    python bench/codec.py            # full
    python bench/codec.py --quick    # a few seconds, for smoke runs
    python bench/codec.py --tiny     # only checks that it runs; add --json PATH for the report

For a (2, 6) plant without a library (every sample carries Ψ), prints per case the median time
of `--repeats` timed runs (each of many calls) and the spread of those runs (min-max), in µs:
decode + validate of one Sample through the model path (``decode`` + ``PlantSpec.check_sample``)
and the fast path (``decode_sample_fast``, given the PlantSpec and given a precomputed
SampleLayout), the same for a 1,000-sample SampleBatch (µs per sample), and encode.
Then the service's hot paths (msgpack only): 2,000 single-Sample messages of as many plants
(seq of mixed widths) decoded one by one and at once (``decode_canonical_samples``), µs per
sample; a 100-sample SampleBatch with Ψ as the worker decodes it (``decode_samples_fast``:
the positional parser of our own layout, "after"), the same call with that parser switched
off (the general fast path it falls back to, "before") and the model path, µs per message
(and per sample in a summary line); 300 distinct such batches (4 MB, as in one micro-batch of
the worker's: out of cache) one by one and at once (``decode_canonical_batches``), µs per
sample; and a ParamUpdate encoded through the model, directly
(``encode_param_update``) and 1,000 at once (``encode_param_updates``, µs per message).
Targets (issue "wire contract"): single Sample ≤ 3 µs, batch ≤ 0.1 µs/sample, fast path,
msgpack; 2,000 singles at once ≤ 0.3 µs/sample; a 100-sample batch ≤ 8 µs per message
(≥ 10⁶ samples/s end to end); a direct ParamUpdate ≤ 2 µs.
"""

from __future__ import annotations

import argparse
import gc
import platform
import re
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
# _results from here, after the root: bench/service.py must not shadow the service package.
sys.path.append(str(Path(__file__).resolve().parent))

from _results import Results, add_output_args, command_line

from schemas import codec
from schemas.codec import (
    FastBatch,
    SampleLayout,
    decode,
    decode_batch_fast,
    decode_canonical_batches,
    decode_canonical_samples,
    decode_sample_fast,
    decode_samples_fast,
    encode,
    encode_param_update,
    encode_param_updates,
    encoding_for,
)
from schemas.messages import ParamUpdate, PlantSpec, Sample, SampleBatch

TARGETS = {("decode single", "fast (PlantSpec)"): 3.0, ("decode batch", "fast (PlantSpec)"): 0.1,
           ("decode 2000 singles", "decode_canonical_samples"): 0.3,
           ("decode 100-batch", "decode_samples_fast"): 8.0,
           ("encode ParamUpdate", "encode_param_update"): 2.0}
SINGLES = 2000  # messages of the "decode 2000 singles" case
WORKER_K = 100  # samples of the "decode 100-batch" case (per message: one call)
BATCHES = 300  # messages of WORKER_K samples of the "decode 300 batches" case
UPDATES = 1000  # rows of encode_param_updates
#: Items one call of a case handles (its time is divided by this; 0: the batch's K), and the
#: unit printed; other cases handle one message.
PER: dict[str, tuple[int, str]] = {"decode batch": (0, "per sample"),
                                   "encode batch": (0, "per sample"),
                                   "decode 2000 singles": (SINGLES, "per sample"),
                                   "decode 300 batches": (BATCHES * WORKER_K, "per sample")}


def per_call(case: str, path: str) -> tuple[int, str]:
    if path.startswith("×"):  # a vectorised encoder: µs per message
        return UPDATES, "per message"
    return PER.get(case, (1, "per message"))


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
    out.update(hot_paths(rng, layout))
    return out


def hot_paths(rng: np.random.Generator, layout: SampleLayout
              ) -> dict[tuple[str, str], dict[str, Callable[[], object]]]:
    """The service's msgpack-only cases: many single Samples, and ParamUpdates."""
    enc = encoding_for("msgpack")
    singles = [encode(Sample(seq=int(seq), t=0.01 * i, y=rng.normal(size=2),
                             psi=rng.normal(size=(2, 6))))
               for i, seq in enumerate(rng.integers(0, 2**20, SINGLES))]

    def one_by_one() -> None:
        for payload in singles:
            decode_sample_fast(payload, enc, layout)

    def at_once() -> None:
        assert decode_canonical_samples(singles, layout).ok.all()

    batch = SampleBatch(seq=list(range(100_000, 100_000 + WORKER_K)),
                        t=0.01 * np.arange(WORKER_K), y=rng.normal(size=(WORKER_K, 2)),
                        psi=rng.normal(size=(WORKER_K, 2, 6)))
    worker = encode(batch)
    assert codec._canonical_batch(worker, layout) is not None

    def positional() -> FastBatch:
        return decode_samples_fast(worker, enc, layout)

    def general() -> FastBatch:
        """The same call with the positional parser off (the attribute swap costs ~0.1 µs)."""
        parser = codec._canonical_batch
        codec._canonical_batch = _not_canonical
        try:
            return decode_samples_fast(worker, enc, layout)
        finally:
            codec._canonical_batch = parser

    def model_path() -> None:
        layout.spec.check_batch(decode(worker, enc, SampleBatch))

    many = [encode(SampleBatch(seq=list(range(first, first + WORKER_K)),
                               t=0.01 * np.arange(WORKER_K), y=rng.normal(size=(WORKER_K, 2)),
                               psi=rng.normal(size=(WORKER_K, 2, 6))))
            for first in range(100_000, 100_000 + BATCHES * WORKER_K, WORKER_K)]

    def batches_one_by_one() -> None:
        for payload in many:
            decode_samples_fast(payload, enc, layout)

    def batches_at_once() -> None:
        assert decode_canonical_batches(many, layout).ok.all()

    a, b = positional(), general()
    assert all(x is y is None or (x is not None and y is not None and x.tobytes() == y.tobytes())
               for x, y in zip(a, b, strict=True)), "the two paths disagree"

    n, p = 2, 6
    ids = [f"plant-{i:05d}" for i in range(UPDATES)]
    columns = (np.arange(UPDATES) % 3, 100_000 + 10 * np.arange(UPDATES), rng.normal(size=UPDATES),
               rng.normal(size=(UPDATES, p)), rng.random((UPDATES, p)),
               rng.normal(size=(UPDATES, n)), rng.normal(size=(UPDATES, n)), rng.random(UPDATES))
    row = ("plant-00007", 1, 123_456, 1234.56, *(c[7] for c in columns[3:7]), 0.8)
    fields = dict(zip(("plant_id", "epoch", "seq", "t", "theta", "theta_std", "x_hat",
                       "innovation", "nis"), row, strict=True))
    update = ParamUpdate(**fields)
    assert encode_param_update(*row) == encode(update)
    return {
        ("decode 2000 singles", "decode_sample_fast ×N"): {"msgpack": one_by_one},
        ("decode 2000 singles", "decode_canonical_samples"): {"msgpack": at_once},
        ("decode 100-batch", "model path"): {"msgpack": model_path},
        ("decode 100-batch", "general fast path"): {"msgpack": general},
        ("decode 100-batch", "decode_samples_fast"): {"msgpack": positional},
        ("decode 300 batches", "decode_samples_fast ×N"): {"msgpack": batches_one_by_one},
        ("decode 300 batches", "decode_canonical_batches"): {"msgpack": batches_at_once},
        ("encode ParamUpdate", "model + encode"): {
            "msgpack": lambda: encode(ParamUpdate(**fields))},
        ("encode ParamUpdate", "encode (built model)"): {"msgpack": lambda: encode(update)},
        ("encode ParamUpdate", "encode_param_update"): {
            "msgpack": lambda: encode_param_update(*row)},
        ("encode ParamUpdate", f"×{UPDATES} at once"): {
            "msgpack": lambda: encode_param_updates(ids, *columns)},
    }


def _compact(cell: str) -> str:
    """A table cell without the terminal's alignment padding: "1.000 [0.900-1.100]"."""
    return re.sub(r"([\[-])\s+", r"\1", " ".join(cell.split()))


def _not_canonical(payload: bytes, layout: SampleLayout) -> None:
    """Stands in for `codec._canonical_batch` to time the general path."""
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_output_args(parser)
    parser.add_argument("--repeats", type=int, default=None, help="timed runs per case")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    repeats = args.repeats or (1 if args.tiny else 5 if args.quick else 21)
    single_calls = 50 if args.tiny else 2_000 if args.quick else 20_000
    batch_calls = 1 if args.tiny else 5 if args.quick else 40
    K = 1000
    print(f"wynda codec benchmark — Python {platform.python_version()}, numpy {np.__version__}, "
          f"{platform.machine()}; (2, 6) plant, batch K = {K}; median [min-max] of {repeats} runs")
    header = f"{'case':19s} {'path':25s} {'msgpack µs':>24s} {'JSON µs':>24s}  unit"
    print(header)
    print("-" * len(header))
    results: dict[tuple[str, str, str], float] = {}
    report = Results("codec", "Codec: decode and encode, msgpack and JSON", command_line(),
                     how=f"(2, 6) plant, Ψ sent by the device, batch K = {K}; median of "
                         f"{repeats} timed runs of many calls each [min-max], gc off")
    table = report.section("µs per message or per sample (see each figure), median [min-max]",
                           ["JSON"], column="msgpack")
    for (case, path), by_format in cases(K).items():
        per, unit = per_call(case, path)
        per = per or K
        batchy = per > 1
        cells = []
        for fmt in ("msgpack", "json"):
            if fmt not in by_format:
                cells.append("—")
                continue
            calls = batch_calls if batchy else single_calls
            if fmt == "json" or path.startswith("model"):
                calls = max(1, calls // (4 if batchy else 5))
            median, low, high = timed(by_format[fmt], calls, repeats, per)
            results[(case, path, fmt)] = median
            cells.append(f"{median:8.3f} [{low:7.3f}-{high:7.3f}]")
        print(f"{case:19s} {path:25s} {cells[0]:>24s} {cells[1]:>24s}  {unit}")
        target = TARGETS.get((case, path))
        got = results.get((case, path, "msgpack"))
        table.row(f"{case}, {path} ({unit})", _compact(cells[0]),
                  peers={"JSON": _compact(cells[1])},
                  target="" if target is None else f"≤ {target} µs",
                  ok=None if target is None or got is None else got <= target,
                  value=None if got is None else got * 1e-6,
                  limit=None if target is None else target * 1e-6)
    print()
    before = results[("decode 100-batch", "general fast path", "msgpack")]
    after = results[("decode 100-batch", "decode_samples_fast", "msgpack")]
    print(f"{WORKER_K}-sample (2, 6) batch with Ψ, decode_samples_fast: before (general fast "
          f"path) {before:.2f} µs/message = {before / WORKER_K:.3f} µs/sample; after "
          f"(positional) {after:.2f} µs/message = {after / WORKER_K:.3f} µs/sample "
          f"({before / after:.1f}×)")
    for (case, path), target in TARGETS.items():
        got = results[(case, path, "msgpack")]
        verdict = "meets" if got <= target else "misses"
        print(f"target {case}, {path}, msgpack: ≤ {target} µs — {got:.3f} µs ({verdict})")
    report.notes.append(f"{WORKER_K}-sample batch with Ψ as the worker decodes it: "
                        f"{after / WORKER_K:.3f} µs/sample with the positional parser, "
                        f"{before / WORKER_K:.3f} µs/sample with the general fast path")
    report.elapsed_s = time.perf_counter() - started
    if args.json:
        report.save(args.json)
    return 2 if report.failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
