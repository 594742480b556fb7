"""The ``wynda`` command: ``wynda serve`` runs the identification service.

Layout, so that further subcommands (demo, simulate, models, …) slot in without touching the
others: `build_parser` creates the top-level parser and calls one ``_add_<command>`` function per
subcommand, which declares that command's flags and binds its ``_cmd_<command>`` function; `main`
parses, runs the bound function and maps wynda's errors to exit codes.

``serve`` settings come, highest precedence first, from the flags, the ``WYNDA_<FIELD>``
environment variables, the TOML file (``--config`` or ``WYNDA_CONFIG``) and the defaults
(`service._settings`). Only the flags actually given become overrides, so a flag left out never
hides an environment variable or a key of the TOML file.

Exit codes:
    0    the command finished (``serve``: the service stopped on SIGINT or SIGTERM)
    1    runtime failure: the service could not start or run (e.g. a StoreError for a database
         that cannot be used), no service answered, the service refused (an unknown plant), or
         a file could not be read or written
    2    usage or configuration error: an unknown flag or subcommand, or an invalid value from a
         flag, the environment or the TOML file (InvalidArgumentError, ConfigError)
    130  interrupted by Ctrl-C before the service took over signal handling
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from schemas.errors import InvalidArgumentError, WyndaError
from service._errors import ConfigError
from service._settings import (
    CONFIG_ENV_VAR,
    ServiceSettings,
    env_var_name,
    load_settings,
    zenoh_config,
)
from wynda import __version__
from wynda._commands import add_commands
from wynda._demo import add_demo

__all__ = [
    "EXIT_FAILURE",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "EXIT_USAGE",
    "SERVE_FLAGS",
    "Flag",
    "build_parser",
    "main",
    "serve_overrides",
    "settings_from_args",
]

EXIT_OK: Final = 0
EXIT_FAILURE: Final = 1
EXIT_USAGE: Final = 2
EXIT_INTERRUPTED: Final = 130

LOG_FORMAT: Final = "%(asctime)s %(levelname)s %(name)s: %(message)s"

Command = Callable[[argparse.Namespace], int]


@dataclass(frozen=True)
class Flag:
    """One ``serve`` flag and the settings field it overrides (its argparse ``dest``)."""

    flag: str
    field: str
    metavar: str | None = None
    type: Callable[[str], Any] = str
    repeat: bool = False
    choices: tuple[str, ...] | None = None


SERVE_FLAGS: Final[tuple[Flag, ...]] = (
    Flag("--mode", "zenoh_mode", choices=("router", "peer", "client")),
    Flag("--listen", "listen", "EP", repeat=True),
    Flag("--connect", "connect", "EP", repeat=True),
    Flag("--zenoh-config", "zenoh_config", "FILE", Path),
    Flag("--data-dir", "data_dir", "DIR", Path),
    Flag("--inbox-size", "inbox_size", "N", int),
    Flag("--queue-size", "queue_size", "N", int),
    Flag("--queue-max-bytes", "queue_max_bytes", "B", int),
    Flag("--batch-max", "batch_max", "N", int),
    Flag("--batch-max-bytes", "batch_max_bytes", "B", int),
    Flag("--batch-wait-ms", "batch_wait_ms", "MS", float),
    Flag("--batch-linger-ms", "batch_linger_ms", "MS", float),
    Flag("--snapshot-interval", "snapshot_interval_s", "S", float),
    Flag("--error-reports-per-s", "error_reports_per_s", "R", float),
    Flag("--error-burst", "error_burst", "N", int),
    Flag("--max-plants", "max_plants", "N", int),
    Flag("--register-rate", "register_rate_per_s", "R", float),
    Flag("--register-burst", "register_burst", "N", int),
    Flag("--stats-interval", "stats_interval_s", "S", float),
    Flag("--reorder-window-ms", "reorder_window_ms", "MS", float),
    Flag("--log-level", "log_level", "LEVEL"),
)
"""The settings a ``serve`` flag can set; the rest come from the environment or the TOML file."""

_CONFIG_FLAG: Final = "--config"


def build_parser() -> argparse.ArgumentParser:
    """The whole command line: global options and one subparser per command."""
    parser = argparse.ArgumentParser(
        prog="wynda",
        description="Online identification of device fleets over Zenoh.",
        epilog="Exit codes: 0 ok, 1 runtime failure, 2 usage or configuration error.",
    )
    parser.add_argument("--version", action="version", version=f"wynda {__version__}")
    commands = parser.add_subparsers(title="commands", dest="command", metavar="COMMAND")
    commands.required = True
    _add_serve(commands)
    add_demo(commands)
    add_commands(commands)
    return parser


def _add_serve(commands: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``wynda serve``: flags default to SUPPRESS, so only those given reach the namespace."""
    serve = commands.add_parser(
        "serve",
        help="run the service until SIGINT or SIGTERM",
        description=(
            "Run the wynda service: one adaptive observer per registered plant. Settings "
            f"precedence: flags > {env_var_name('<field>')} environment variables > the TOML "
            "file > defaults."
        ),
        argument_default=argparse.SUPPRESS,
    )
    serve.add_argument(
        _CONFIG_FLAG,
        dest="config_file",
        metavar="FILE",
        type=Path,
        help=f"TOML file whose keys are the setting names (env {CONFIG_ENV_VAR})",
    )
    for flag in SERVE_FLAGS:
        serve.add_argument(
            flag.flag,
            dest=flag.field,
            metavar=flag.metavar,
            type=flag.type,
            choices=flag.choices,
            action="append" if flag.repeat else "store",
            help=_flag_help(flag),
        )
    serve.set_defaults(run=_cmd_serve)


def _flag_help(flag: Flag) -> str:
    """The field's description, its default and its environment variable, for ``--help``."""
    info = ServiceSettings.model_fields[flag.field]
    default = info.get_default(call_default_factory=True)
    shown = json.dumps(default) if isinstance(default, list) else str(default).lower()
    text = f"{info.description}; default {shown}; env {env_var_name(flag.field)}"
    if flag.repeat:
        text += "; repeat for several"
    return text.replace("%", "%%")


def serve_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The settings the user gave as ``serve`` flags, by field name; absent flags are absent."""
    given = [flag.field for flag in SERVE_FLAGS if hasattr(args, flag.field)]
    return {field: getattr(args, field) for field in given}


def settings_from_args(args: argparse.Namespace) -> ServiceSettings:
    """Resolve the settings for parsed ``serve`` arguments (flags > env > TOML > defaults).

    Raises:
        ConfigError: an invalid value; errors name the flag when a flag supplied it.
    """
    names: Mapping[str, str] = {flag.field: flag.flag for flag in SERVE_FLAGS} | {
        "config_file": _CONFIG_FLAG
    }
    config_file: Path | None = getattr(args, "config_file", None)
    return load_settings(config_file, flag_names=names, **serve_overrides(args))


def _configure_logging(level: str) -> None:
    """One format for every logger, to stderr (journald and containers collect it there)."""
    logging.basicConfig(level=level, format=LOG_FORMAT, stream=sys.stderr, force=True)


def _cmd_serve(args: argparse.Namespace) -> int:
    settings = settings_from_args(args)
    # Build the Zenoh configuration once here, so a malformed endpoint is a usage error (exit
    # 2) reported before anything starts, not a start-up failure.
    zenoh_config(settings)
    _configure_logging(settings.log_level)
    from service import serve  # lazy: only this command needs the service's runtime

    return serve(settings)


def main(argv: list[str] | None = None) -> int:
    """Run the ``wynda`` command line with `argv` (default ``sys.argv[1:]``); the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version and usage errors; keep main() returning
        if exc.code is None:
            return EXIT_OK
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    run: Command = args.run
    try:
        return run(args)
    except (ConfigError, InvalidArgumentError) as exc:  # a value the user gave is unusable
        _report(exc)
        return EXIT_USAGE
    except (WyndaError, OSError) as exc:  # the service refused, is unreachable; a file
        _report(exc)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


def _report(exc: Exception) -> None:
    print(f"wynda: error: {exc}", file=sys.stderr)
