"""The child processes of ``bench/service.py``: one role per process, driven over stdin/stdout.

    python bench/_service_roles.py raw-sub --listen EP
    python bench/_service_roles.py raw-queryable --listen EP --payload-file FILE
    python bench/_service_roles.py raw-relay --listen EP [--every K]
    python bench/_service_roles.py pub --connect EP --plants P [--undeclared]
    python bench/_service_roles.py params-sub --connect EP
    python bench/_service_roles.py getter --service EP --raw EP

Each role opens its Zenoh session, prints ``{"event": "ready", ...}`` and then executes one JSON
command per stdin line, answering with JSON event lines on stdout (`_service_common.emit`). It
exits on ``{"cmd": "quit"}`` or when stdin closes (the orchestrator died), so no role outlives
the benchmark. Diagnostics go to stderr, which the orchestrator writes to a log file.

* ``raw-sub``: a router with one wildcard subscriber on ``wynda/@v1/sample/plant/*`` whose
  callback only counts and stamps the first/last arrival (time.monotonic, which is system-wide
  on Linux, so the orchestrator can compare it with the other processes' stamps).
* ``raw-queryable``: a router whose wildcard queryable on ``…/model/plant/*`` replies a fixed
  payload (a real ModelSnapshot's bytes, fetched from the service by the orchestrator).
* ``raw-relay``: the latency phase's floor. A router like the service (a wildcard subscriber
  on the samples into a FIFO channel, a worker thread that drains it, ParamUpdates put with DROP
  from a client session connected to the router's own listener) that does none of the
  identification: every `every`-th sample of a plant it decodes and answers with a ParamUpdate
  carrying that sample's t (fixed θ̂). The same devices and ParamUpdate subscriber then measure
  what Zenoh and a Python worker thread cost on this machine, at this rate, at that moment.
* ``pub``: the devices: a client with one declared publisher per plant key (BLOCK congestion
  control), or with ``--undeclared`` plain ``session.put`` calls (BLOCK). It pre-encodes a
  job's payloads, reports ``prepared``, sends on ``go`` and reports ``done`` with the monotonic
  times of its first and last put. Each job carries every plant's next seq. The paced job
  stamps ``t = time.time()`` at send.
* ``params-sub``: a client subscribed to ``…/params/plant/*``; the callback only stores
  (time.time(), payload); decoding and the latency statistics happen on ``report``.
* ``getter``: two client sessions (service and raw queryable); sequential gets in alternating
  blocks, so that both targets see the same machine noise.
"""

from __future__ import annotations

import argparse
import functools
import json
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
import zenoh
from _service_common import (
    DT,
    ENCODING,
    SampleFactory,
    batch_payload,
    batch_pool,
    client_config,
    emit,
    plant_id,
    router_config,
    sample_key,
)

from schemas import codec, keys
from schemas.messages import ParamUpdate, PlantSpec

_BLOCK = zenoh.CongestionControl.BLOCK


def _commands() -> Iterator[dict[str, Any]]:
    """Commands from stdin until ``quit`` or EOF."""
    for line in sys.stdin:
        line = line.strip()
        if not line:
            continue
        command = json.loads(line)
        if command.get("cmd") == "quit":
            return
        yield command


def _wait_go() -> bool:
    """Block until the orchestrator says ``go`` (False on quit/EOF)."""
    return any(command.get("cmd") == "go" for command in _commands())


# --- raw subscriber -------------------------------------------------------------------------


class _Arrivals:
    def __init__(self) -> None:
        self.count = 0
        self.first = 0.0
        self.last = 0.0

    def on_sample(self, _sample: zenoh.Sample) -> None:
        now = time.monotonic()
        if self.count == 0:
            self.first = now
        self.count += 1
        self.last = now


def raw_sub(listen: str) -> None:
    arrivals = _Arrivals()
    with zenoh.open(router_config(listen)) as session:
        subscriber = session.declare_subscriber(keys.plant_wildcard("sample"),
                                                arrivals.on_sample)
        emit("ready")
        for command in _commands():
            if command["cmd"] != "expect":
                continue
            n, timeout, idle = int(command["n"]), float(command["timeout"]), 3.0
            arrivals.count = 0
            emit("armed")
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline and arrivals.count < n:
                if arrivals.count and time.monotonic() - arrivals.last > idle:
                    break  # the stream stopped short of n: report what arrived
                time.sleep(0.002)
            count, first, last = arrivals.count, arrivals.first, arrivals.last
            rate = (count - 1) / (last - first) if count > 1 and last > first else 0.0
            emit("result", count=count, first=first, last=last, rate=rate)
        subscriber.undeclare()


# --- raw queryable --------------------------------------------------------------------------


def raw_queryable(listen: str, payload_file: Path) -> None:
    payload = payload_file.read_bytes()

    def on_query(query: zenoh.Query) -> None:
        with query:
            query.reply(query.key_expr, payload, encoding=ENCODING)

    with zenoh.open(router_config(listen)) as session:
        queryable = session.declare_queryable(keys.plant_wildcard("model"), on_query)
        emit("ready", size=len(payload))
        for _ in _commands():
            pass
        queryable.undeclare()


# --- raw relay ------------------------------------------------------------------------------


def raw_relay(listen: str, every: int) -> None:
    """Samples in, a ParamUpdate out for every `every`-th sample of a plant (see the module
    docstring). The plant first seen k-th starts its count at k % every, as the latency
    phase's stagger does for the service, so the updates are spread over the phase."""
    params_head = keys.plant_key("x", "params")[:-1]
    sample_head = len(keys.plant_key("x", "sample")) - 1
    theta = np.linspace(0.1, 0.6, 6)
    std, x_hat, innovation = np.full(6, 1e-3), np.zeros(2), np.zeros(2)
    count: dict[str, int] = {}
    stop = False

    def work(inbox: zenoh.handlers.Handler[zenoh.Sample], out: zenoh.Session) -> None:
        drop = zenoh.CongestionControl.DROP
        layout = codec.SampleLayout.of(PlantSpec(n_states=2, n_params=6, dt=DT))
        while not stop:
            try:
                first = inbox.recv()
            except zenoh.ZError:
                return
            batch = [first]
            while (sample := inbox.try_recv()) is not None:  # what else arrived meanwhile
                batch.append(sample)
            for sample in batch:
                plant = str(sample.key_expr)[sample_head:]
                k = count.get(plant)
                k = len(count) % every if k is None else k + 1
                count[plant] = k
                if k % every == every - 1:
                    got = codec.decode_sample_fast(sample.payload.to_bytes(), ENCODING, layout)
                    out.put(params_head + plant, codec.encode_param_update(
                        plant, 0, got.seq, got.t, theta, std, x_hat, innovation, 0.0),
                        encoding=ENCODING, congestion_control=drop)

    with zenoh.open(router_config(listen)) as session, \
            zenoh.open(client_config(listen)) as outbound:
        subscriber = session.declare_subscriber(
            keys.plant_wildcard("sample"), zenoh.handlers.FifoChannel(1 << 16))
        worker = threading.Thread(target=work, args=(subscriber.handler, outbound), daemon=True)
        worker.start()
        emit("ready")
        for _ in _commands():
            pass
        stop = True
        subscriber.undeclare()
        worker.join(5.0)


# --- publisher ------------------------------------------------------------------------------


Sender = Callable[[bytes], object]


def _send(items: list[tuple[Sender, bytes]]) -> tuple[float, float]:
    first = time.monotonic()
    for put, payload in items:
        put(payload)
    return first, time.monotonic()


def _paced(senders: list[Sender], factory: SampleFactory, lo: int, seq: list[int],
           rate: float, total: int, limit_s: float) -> dict[str, Any]:
    """Send `total` samples round-robin over plants [lo, lo + len(seq)) at `rate`/s, with
    ``t = time.time()`` at send; stops at `limit_s` whatever was sent."""
    plants = len(seq)
    payload, wall = factory.payload, time.time
    sent, max_backlog = 0, 0
    first = time.monotonic()
    deadline = first + limit_s
    while sent < total:
        now = time.monotonic()
        if now > deadline:
            break
        due = min(total, int((now - first) * rate) + 1)
        max_backlog = max(max_backlog, due - sent)
        while sent < due:
            j = sent % plants
            senders[lo + j](payload(lo + j, seq[j] + sent // plants, wall()))
            sent += 1
        time.sleep(0.0005)
    last = time.monotonic()
    return {"n": sent, "first": first, "last": last,
            "rate": sent / (last - first) if last > first else 0.0, "max_backlog": max_backlog}


def pub(connect: str, plants: int, undeclared: bool) -> None:
    """Devices: one declared publisher per plant key, or (`undeclared`) ``session.put``."""
    with zenoh.open(client_config(connect)) as session:
        started = time.monotonic()
        publishers: list[zenoh.Publisher] = []
        senders: list[Sender]
        if undeclared:
            senders = [functools.partial(session.put, sample_key(i), encoding=ENCODING,
                                         congestion_control=_BLOCK) for i in range(plants)]
        else:
            publishers = [session.declare_publisher(sample_key(i), encoding=ENCODING,
                                                    congestion_control=_BLOCK)
                          for i in range(plants)]
            senders = [publisher.put for publisher in publishers]
        declared = time.monotonic() - started
        factory = SampleFactory(plants)
        factory.verify()
        emit("ready", declare_s=declared, spliced=factory.spliced,
             size=len(factory.payload(0, 2**20, 1.0)))
        pool = batch_pool()
        for command in _commands():
            kind = command["cmd"]
            lo = int(command.get("lo", 0))
            seq = [int(s) for s in command["seq"]]  # next seq of plants lo, lo + 1, ...
            hi = lo + len(seq)
            items: list[tuple[Sender, bytes]] = []
            if kind == "single":  # plant i gets per_plant + i % stagger samples
                per_plant, stagger = int(command["per_plant"]), int(command.get("stagger", 1))
                items = [(senders[i], factory.payload(i, seq[i - lo] + k,
                                                      (seq[i - lo] + k) * DT))
                         for k in range(per_plant + stagger - 1) for i in range(lo, hi)
                         if k < per_plant + i % stagger]
            elif kind == "batch":
                K, batches = int(command["K"]), int(command["batches"])
                items = [(senders[i], batch_payload(i, seq[i - lo] + b * K, K, pool))
                         for b in range(batches) for i in range(lo, hi)]
            elif kind != "paced":
                emit("error", message=f"unknown command {kind!r}")
                continue
            emit("prepared", n=len(items), bytes=sum(len(p) for _, p in items))
            if not _wait_go():
                return
            if kind == "paced":
                emit("done", **_paced(senders, factory, lo, seq, float(command["rate"]),
                                      int(command["total"]), float(command["limit_s"])))
            else:
                first, last = _send(items)
                emit("done", n=len(items), first=first, last=last,
                     rate=len(items) / (last - first) if last > first else 0.0)
            del items
        for publisher in publishers:
            publisher.undeclare()


# --- ParamUpdate subscriber -----------------------------------------------------------------


def params_sub(connect: str) -> None:
    # Each arrival is one bytes object, the arrival time (a float64) then the payload: bytes
    # are not tracked by the garbage collector, so this process's collections stay short
    # however many updates a phase brings (a collection is a pause in which arrivals are
    # stamped late). With a list of (time, bytes) tuples, one run measured p99 29.8 ms where
    # a second subscriber of the same updates measured 13.6 ms; with this, the two agree.
    arrivals: list[bytes] = []
    wall, stamp = time.time, struct.Struct("<d")

    def on_sample(sample: zenoh.Sample) -> None:
        arrivals.append(stamp.pack(wall()) + sample.payload.to_bytes())

    with zenoh.open(client_config(connect)) as session:
        subscriber = session.declare_subscriber(keys.plant_wildcard("params"), on_sample)
        emit("ready")
        for command in _commands():
            if command["cmd"] == "clear":
                arrivals.clear()
                emit("cleared")
            elif command["cmd"] == "report":
                since = float(command["since"])
                got = [(stamp.unpack_from(item)[0], item[stamp.size:]) for item in list(arrivals)]
                latencies, stamps, bad, early = [], [], 0, 0
                for received, payload in got:
                    try:
                        update = codec.decode(payload, ENCODING, ParamUpdate)
                    except Exception:
                        bad += 1
                        continue
                    if update.t < since:
                        early += 1  # a plant clock from an earlier phase
                        continue
                    latencies.append(received - update.t)
                    stamps.append(received - since)
                lat = np.asarray(latencies) * 1e3
                at = np.asarray(stamps)
                summary: dict[str, Any] = {"count": len(got), "used": int(lat.size),
                                           "undecodable": bad, "earlier": early}
                if lat.size:
                    summary |= {f"p{q:g}": float(np.percentile(lat, q))
                                for q in (50, 90, 99, 99.9)}
                    summary |= {"max": float(lat.max()), "min": float(lat.min())}
                    # the worst latency of each 0.5 s of arrival time: when stalls happened
                    bins = (at / 0.5).astype(np.int64)
                    summary["worst_by_half_s"] = [
                        round(float(lat[bins == b].max()), 1) if (bins == b).any() else None
                        for b in range(int(bins.max()) + 1)]
                emit("report", **summary)
        subscriber.undeclare()


# --- model getter ---------------------------------------------------------------------------


def _one_get(session: zenoh.Session, key: str, timeout: float) -> tuple[float, int, bool]:
    start = time.perf_counter()
    replies = list(session.get(key, timeout=timeout))
    elapsed = time.perf_counter() - start
    ok = [r.ok for r in replies if r.ok is not None]
    return elapsed, (len(ok[0].payload.to_bytes()) if ok else 0), len(ok) == 1


def getter(service: str, raw: str) -> None:
    with zenoh.open(client_config(service)) as to_service, \
            zenoh.open(client_config(raw)) as to_raw:
        sessions = {"service": to_service, "raw": to_raw}
        emit("ready")
        for command in _commands():
            ids = [plant_id(i) for i in command["plants"]]
            warmup, blocks, per_block = (int(command[k]) for k in ("warmup", "blocks",
                                                                   "per_block"))
            timeout = float(command.get("timeout", 5.0))
            rtt: dict[str, list[float]] = {"service": [], "raw": []}
            size: dict[str, int] = {"service": 0, "raw": 0}
            failed = {"service": 0, "raw": 0}
            for session in sessions.values():
                for k in range(warmup):
                    _one_get(session, keys.plant_key(ids[k % len(ids)], "model"), timeout)
            k = 0
            for block in range(blocks):
                order = ("raw", "service") if block % 2 == 0 else ("service", "raw")
                for name in order:
                    for _ in range(per_block):
                        key = keys.plant_key(ids[k % len(ids)], "model")
                        k += 1
                        elapsed, nbytes, ok = _one_get(sessions[name], key, timeout)
                        if ok:
                            rtt[name].append(elapsed * 1e6)
                            size[name] = nbytes
                        else:
                            failed[name] += 1
            emit("result", rtt_us=rtt, size=size, failed=failed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("role", choices=("raw-sub", "raw-queryable", "raw-relay", "pub",
                                         "params-sub", "getter"))
    parser.add_argument("--listen")
    parser.add_argument("--connect")
    parser.add_argument("--service")
    parser.add_argument("--raw")
    parser.add_argument("--plants", type=int, default=10_000)
    parser.add_argument("--payload-file", type=Path)
    parser.add_argument("--every", type=int, default=10,
                        help="raw-relay: a ParamUpdate every EVERY samples of a plant")
    parser.add_argument("--undeclared", action="store_true",
                        help="pub: session.put per message instead of declared publishers")
    args = parser.parse_args()
    try:
        if args.role == "raw-sub":
            raw_sub(args.listen)
        elif args.role == "raw-queryable":
            raw_queryable(args.listen, args.payload_file)
        elif args.role == "raw-relay":
            raw_relay(args.listen, args.every)
        elif args.role == "pub":
            pub(args.connect, args.plants, args.undeclared)
        elif args.role == "params-sub":
            params_sub(args.connect)
        else:
            getter(args.service, args.raw)
    except KeyboardInterrupt:
        pass
    except Exception as exc:  # tell the orchestrator instead of hanging it
        emit("error", message=f"{type(exc).__name__}: {exc}")
        raise


if __name__ == "__main__":
    main()
