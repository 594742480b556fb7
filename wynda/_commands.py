"""The client-side commands: ``simulate``, ``models``, ``model``, ``watch``, ``stats``, ``plot``.

Each connects a `WyndaClient` as a Zenoh client (default ``tcp/127.0.0.1:7447``, the embedded
router of ``wynda serve``), prints, and closes it. Refusals by the service (an unknown plant)
and an unreachable service are runtime failures (exit 1) with the reason on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import sys
import time
from pathlib import Path
from typing import Any, TypeAlias

from client import DEFAULT_ENDPOINT, WyndaClient
from client.simulate import SimulatedPlant
from schemas.messages import DriftAlert, ErrorReport, Message, ModelSnapshot, ParamUpdate
from wynda._output import as_json, console, print_json, print_table

__all__ = ["add_client_options", "add_commands", "open_client", "register_fresh"]

Subparsers: TypeAlias = "argparse._SubParsersAction[argparse.ArgumentParser]"


def add_client_options(parser: argparse.ArgumentParser) -> None:
    """How a command reaches the service."""
    parser.add_argument("--connect", action="append", metavar="EP",
                        help=f"Zenoh endpoint of the service or a router (default "
                             f"{DEFAULT_ENDPOINT}); repeat for several")
    parser.add_argument("--zenoh-config", type=Path, metavar="FILE",
                        help="a Zenoh config file (JSON5) to use instead of the defaults")
    parser.add_argument("--timeout", type=float, default=5.0, metavar="S",
                        help="seconds to wait for the service's answers (default 5)")


def open_client(args: argparse.Namespace) -> WyndaClient:
    connect = args.connect or (None if args.zenoh_config else DEFAULT_ENDPOINT)
    return WyndaClient(connect, zenoh_config=args.zenoh_config, timeout=args.timeout)


def add_commands(commands: Subparsers) -> None:
    _add_simulate(commands)
    _add_models(commands)
    _add_model(commands)
    _add_watch(commands)
    _add_stats(commands)
    _add_plot(commands)


# --- simulate -----------------------------------------------------------------------------------


def _drift_factor(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        if not sep:
            raise ValueError(text)
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected PARAM=FACTOR such as k=0.5, got {text!r}"
                                         ) from None


def _add_simulate(commands: Subparsers) -> None:
    from client.simulate import SYSTEM_NAMES

    cmd = commands.add_parser(
        "simulate", help="stream a simulated fleet of one benchmark system to the service",
        description="Register N simulated plants of SYSTEM (each with its own parameters "
                    "around the truth) and stream their samples, in real time or flat out.")
    cmd.add_argument("system", choices=SYSTEM_NAMES, metavar="SYSTEM",
                     help="one of: " + ", ".join(SYSTEM_NAMES))
    cmd.add_argument("--plants", type=int, default=1, metavar="N", help="fleet size (1)")
    cmd.add_argument("--duration", type=float, metavar="S",
                     help="plant seconds per plant (default: the system's horizon)")
    pace = cmd.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, metavar="X",
                      help="real time × X (default 1: each plant at its own sample rate)")
    pace.add_argument("--fast", action="store_true", help="as fast as possible")
    cmd.add_argument("--batch", type=int, default=50, metavar="K",
                     help="samples per SampleBatch message (default 50; 1 sends batches of 1)")
    cmd.add_argument("--noise", type=float, metavar="STD",
                     help="measurement-noise std (default: the system's)")
    cmd.add_argument("--spread", type=float, default=0.1, metavar="F",
                     help="relative spread of each plant's parameters around the truth (0.1)")
    cmd.add_argument("--drift-at", type=float, metavar="T",
                     help="plant time of a parameter step (with --drift)")
    cmd.add_argument("--drift", type=_drift_factor, action="append", metavar="PARAM=FACTOR",
                     help="multiply a physical parameter by FACTOR at --drift-at, e.g. k=0.5")
    cmd.add_argument("--seed", type=int, default=0, help="fixes parameters and noise (0)")
    cmd.add_argument("--id-prefix", metavar="PREFIX", help="plant ids PREFIX-000, … "
                     "(default: the system's name)")
    cmd.add_argument("--record", type=Path, metavar="FILE",
                     help="also record the ParamUpdates and alerts to FILE (JSON lines), "
                          "for `wynda plot --recording`")
    cmd.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_client_options(cmd)
    cmd.set_defaults(run=_cmd_simulate)


def register_fresh(client: WyndaClient, plant: SimulatedPlant) -> None:
    """Register `plant`; one that already has samples (a kept --data-dir, a second
    simulation) is reset, since its trajectory starts again from t = 0."""
    if client.register(plant.plant_id, plant.spec(), replace=True).samples_applied > 0:
        client.reset(plant.plant_id)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from client.plots import Recording
    from client.simulate import DriftScenario, Streamer, simulated_fleet
    from wynda._output import progress

    if (args.drift_at is None) != (args.drift is None):
        print("wynda: error: --drift-at and --drift go together", file=sys.stderr)
        return 2
    drift = None if args.drift is None else DriftScenario(
        t_change=args.drift_at, relative=dict(args.drift))
    plants = simulated_fleet(args.system, args.plants, seed=args.seed, spread=args.spread,
                             noise_std=args.noise, duration_s=args.duration, drift=drift,
                             id_prefix=args.id_prefix)
    streamer = Streamer(plants, batch=args.batch, speed=args.speed)
    recording = Recording()  # thread-safe: the subscriptions feed it directly
    if args.record is not None and not args.record.parent.is_dir():
        print(f"wynda: error: --record: {args.record.parent} is not a directory",
              file=sys.stderr)
        return 2
    with open_client(args) as client:
        client.wait_for_service(timeout=args.timeout)
        for plant in plants:
            register_fresh(client, plant)
        if args.record is not None:
            pattern = plants[0].plant_id.rsplit("-", 1)[0] + "-*"
            client.subscribe_params(pattern, recording.add_param)
            client.subscribe_alerts(pattern, recording.add_alert)
            time.sleep(0.3)  # let the subscriptions reach the router
        with progress(f"{args.system} × {len(plants)}", streamer.total_samples) as update:
            report = streamer.run(client, realtime=not args.fast,
                                  progress=lambda sent, _total: update(sent))
        if args.record is not None:
            time.sleep(1.0)  # the last updates are in flight
    if args.record is not None:
        recording.save(args.record)
    summary = {"system": args.system, "plants": len(plants), "samples": report.samples,
               "messages": report.messages, "elapsed_s": round(report.elapsed_s, 3),
               "samples_per_s": round(report.samples_per_s, 1),
               "late_s": round(report.late_s, 3),
               "plant_ids": [plant.plant_id for plant in plants]}
    if args.json:
        print_json(summary)
    else:
        console().print(
            f"sent {report.samples:,} samples of {len(plants)} {args.system} plant(s) in "
            f"{report.messages:,} messages, {report.elapsed_s:.1f} s "
            f"({report.samples_per_s:,.0f} samples/s)"
            + (f"; recorded to {args.record}" if args.record else ""))
    return 0


# --- plot ---------------------------------------------------------------------------------------


def _add_plot(commands: Subparsers) -> None:
    cmd = commands.add_parser(
        "plot", help="plot one plant's parameters over time (live or from a recording)",
        description="θ̂ ± 2σ of every term of PLANT over time (live: one panel per equation, "
                    "named terms; from a recording: θ0 … in one panel), alerts marked: from a "
                    "recording (`wynda simulate --record`) or live for --duration seconds.")
    cmd.add_argument("plant", help="the plant id")
    source = cmd.add_mutually_exclusive_group()
    source.add_argument("--recording", type=Path, metavar="FILE",
                        help="a recording written by `wynda simulate --record`")
    source.add_argument("--duration", type=float, default=10.0, metavar="S",
                        help="record the plant's live updates for S seconds (default 10)")
    cmd.add_argument("--out", type=Path, metavar="PNG", help="the image (default PLANT.png)")
    add_client_options(cmd)
    cmd.set_defaults(run=_cmd_plot)


def _cmd_plot(args: argparse.Namespace) -> int:
    from client.plots import Recording, plot_plant

    out = args.out or Path(f"{args.plant}.png")
    if args.recording is not None:
        recording = Recording.load(args.recording)
        names = None
        if args.plant not in recording.plant_ids:
            print(f"wynda: error: {args.recording} has no updates of {args.plant!r} (it has "
                  f"{', '.join(recording.plant_ids[:5]) or 'none'})", file=sys.stderr)
            return 1
    else:
        recording = Recording()
        with open_client(args) as client:
            names = client.model(args.plant).term_names
            sub = client.subscribe_params(args.plant)
            deadline = time.monotonic() + args.duration
            while (left := deadline - time.monotonic()) > 0:
                update = sub.recv(timeout=min(left, 0.5))
                if update is not None:
                    recording.add_param(update)
        if not recording.plant_ids:
            print(f"wynda: error: no updates of {args.plant!r} arrived in {args.duration:g} s",
                  file=sys.stderr)
            return 1
    path = plot_plant(recording, args.plant, out, term_names=names)
    console().print(f"wrote {path} ({len(recording.updates(args.plant))} updates)")
    return 0


# --- models -------------------------------------------------------------------------------------


def _add_models(commands: Subparsers) -> None:
    cmd = commands.add_parser("models", help="list the registered plants and their health",
                              description="One line per plant whose id matches PATTERN.")
    cmd.add_argument("pattern", nargs="?", default="*",
                     help="'*' (default), a plant id, or e.g. 'motor-*'")
    cmd.add_argument("--json", action="store_true", help="print the ModelSnapshots as JSON")
    add_client_options(cmd)
    cmd.set_defaults(run=_cmd_models)


def _cmd_models(args: argparse.Namespace) -> int:
    with open_client(args) as client:
        found = client.models(args.pattern)
        if not found and not client.services():  # "no plants" and "no service" differ
            print("wynda: error: no wynda service answered", file=sys.stderr)
            return 1
    if args.json:
        print_json([as_json(m) for m in found.values()])
        return 0
    rows = [(m.plant_id, f"{m.spec.n}×{m.spec.p}", m.epoch,
             "-" if m.last_seq is None else m.last_seq, m.samples_applied, m.rejected,
             m.duplicates, m.gaps, _open_alarms(m),
             "ok" if m.health.ok else "; ".join(m.health.problems))
            for m in found.values()]
    print_table(f"{len(rows)} plant(s)", ["plant", "n×p", "epoch", "last seq", "applied",
                                          "rejected", "dup", "gaps", "drifting", "health"],
                rows, right=("epoch", "last seq", "applied", "rejected", "dup", "gaps"))
    return 0


def _open_alarms(model: ModelSnapshot) -> str:
    """"yes" while the plant's last alarm has no cleared follow-up (of this epoch)."""
    last = model.alerts[-1] if model.alerts else None
    return "yes" if last is not None and not last.cleared and last.epoch == model.epoch else ""


# --- model --------------------------------------------------------------------------------------


def _add_model(commands: Subparsers) -> None:
    cmd = commands.add_parser(
        "model", help="one plant's parameters θ̂ ± σ and its identified equations",
        description="θ̂ ± σθ of every term (or of those above --threshold), the identified "
                    "equations and the recent drift alerts of PLANT.")
    cmd.add_argument("plant", help="the plant id")
    cmd.add_argument("--threshold", type=float, default=0.0, metavar="T",
                     help="show only terms with |θ̂| ≥ T (default: all)")
    cmd.add_argument("--json", action="store_true", help="print the ModelSnapshot as JSON")
    add_client_options(cmd)
    cmd.set_defaults(run=_cmd_model)


def _cmd_model(args: argparse.Namespace) -> int:
    with open_client(args) as client:
        m = client.model(args.plant)
    if args.json:
        print_json(as_json(m))
        return 0
    out = console()
    out.print(f"[bold]{m.plant_id}[/bold]  epoch {m.epoch}  last seq "
              f"{'-' if m.last_seq is None else m.last_seq}  applied {m.samples_applied}  "
              f"rejected {m.rejected}  gaps {m.gaps}  "
              f"health {'ok' if m.health.ok else '; '.join(m.health.problems)}")
    rows = [(name, f"{theta:+.6g}", f"± {std:.3g}")
            for name, theta, std in zip(m.term_names, m.theta.tolist(), m.theta_std.tolist(),
                                        strict=True)
            if abs(theta) >= args.threshold]
    print_table(None, ["term", "θ̂", "σθ"], rows, right=("θ̂", "σθ"))
    if m.equations:
        out.print("\n[bold]equations[/bold]")
        for line in m.equations:
            out.print("  " + line)
    if m.alerts:
        out.print("\n[bold]recent alerts[/bold]")
        for alert in m.alerts:
            out.print("  " + _alert_line(alert))
    return 0


def _alert_line(alert: DriftAlert) -> str:
    if alert.cleared:
        return f"{alert.plant_id}  t={alert.t:.3f}  cleared ({alert.alert_id})"
    top = ", ".join(f"{c.term} {c.before:+.4g}→{c.now:+.4g} ({c.delta_sigma:+.1f}σ)"
                    for c in alert.changes[:3])
    change = "" if alert.change_t is None else f" change at t={alert.change_t:.3f}"
    return (f"{alert.plant_id}  DRIFT at t={alert.t:.3f}{change}  {alert.detector} "
            f"{alert.statistic:.1f} > {alert.threshold:.1f}  action {alert.action}  {top}")


# --- watch --------------------------------------------------------------------------------------


def _add_watch(commands: Subparsers) -> None:
    cmd = commands.add_parser(
        "watch", help="follow parameter updates, drift alerts and errors as they come",
        description="Print each message the service publishes for plants matching PATTERN "
                    "until Ctrl-C, --count messages or --duration seconds.")
    cmd.add_argument("pattern", nargs="?", default="*", help="'*' (default), an id, 'motor-*'")
    cmd.add_argument("--params", action="store_true", help="parameter updates")
    cmd.add_argument("--alerts", action="store_true", help="drift alerts")
    cmd.add_argument("--errors", action="store_true", help="error reports")
    cmd.add_argument("--count", type=int, metavar="N", help="stop after N messages")
    cmd.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    cmd.add_argument("--json", action="store_true", help="one JSON object per line")
    add_client_options(cmd)
    cmd.epilog = "Without --params/--alerts/--errors: params and alerts."
    cmd.set_defaults(run=_cmd_watch)


def _cmd_watch(args: argparse.Namespace) -> int:
    kinds = [k for k in ("params", "alerts", "errors") if getattr(args, k)] or ["params",
                                                                             "alerts"]
    inbox: queue.Queue[tuple[str, Message]] = queue.Queue()
    deadline = math.inf if args.duration is None else time.monotonic() + args.duration
    seen = 0
    with open_client(args) as client:
        if "params" in kinds:
            client.subscribe_params(args.pattern, lambda m: inbox.put(("params", m)))
        if "alerts" in kinds:
            client.subscribe_alerts(args.pattern, lambda m: inbox.put(("alert", m)))
        if "errors" in kinds:
            client.subscribe_errors(args.pattern, lambda m: inbox.put(("error", m)))
        while args.count is None or seen < args.count:
            wait = min(0.2, deadline - time.monotonic())
            if wait <= 0:
                break
            try:
                kind, message = inbox.get(timeout=wait)
            except queue.Empty:
                continue
            seen += 1
            if args.json:
                sys.stdout.write(json.dumps({"kind": kind, "message": as_json(message)}) + "\n")
            else:
                sys.stdout.write(_watch_line(kind, message) + "\n")
            sys.stdout.flush()
    return 0


def _watch_line(kind: str, message: Message) -> str:
    if isinstance(message, ParamUpdate):
        theta = " ".join(f"{v:+.4g}" for v in message.theta[:8].tolist())
        more = " …" if message.theta.shape[0] > 8 else ""
        return (f"params {message.plant_id} seq {message.seq} t {message.t:.3f} "
                f"nis {message.nis:.2f} θ̂ [{theta}{more}]")
    if isinstance(message, DriftAlert):
        return "alert  " + _alert_line(message)
    if isinstance(message, ErrorReport):
        return (f"error  {message.plant_id} {message.code} seq {message.seq} "
                f"{message.field or ''}: {message.message}")
    return f"{kind} {message!r}"


# --- stats --------------------------------------------------------------------------------------


def _add_stats(commands: Subparsers) -> None:
    cmd = commands.add_parser("stats", help="the services' counters, queue and rates",
                              description="ServiceStats of every reachable wynda service.")
    cmd.add_argument("--json", action="store_true", help="print the ServiceStats as JSON")
    add_client_options(cmd)
    cmd.set_defaults(run=_cmd_stats)


_STATS_FIELDS = ("plants", "samples_received", "samples_applied", "samples_rejected",
                 "duplicates", "gaps", "queue_depth", "queue_capacity", "queue_dropped",
                 "samples_held", "params_published", "alerts_published", "errors_published")


def _cmd_stats(args: argparse.Namespace) -> int:
    with open_client(args) as client:
        found = client.stats()
    if not found:
        print("wynda: error: no wynda service answered", file=sys.stderr)
        return 1
    if args.json:
        print_json([as_json(s) for s in found])
        return 0
    for stats in found:
        data: dict[str, Any] = as_json(stats)
        rows = [("uptime", f"{stats.uptime_s:.1f} s")]
        rows += [(name.replace("_", " "), data[name]) for name in _STATS_FIELDS if name in data]
        rows += [(name.replace("_", " "), f"{value:.1f}") for name, value in data.items()
                 if name.endswith("_per_s")]
        print_table(f"service {stats.zid}", ["", "value"], rows, right=("value",))
    return 0
