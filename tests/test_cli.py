"""The ``wynda`` command line: help and version, flags -> settings overrides, exit codes.

The service itself is never started here: where a test runs ``serve`` to the end, the lazily
imported `service.serve` is replaced by a recorder.
"""

from __future__ import annotations

import logging
import subprocess
import sys
from collections.abc import Iterator
from importlib.metadata import version
from pathlib import Path

import pytest

import service
from service._settings import ServiceSettings
from wynda.cli import (
    EXIT_OK,
    EXIT_USAGE,
    LOG_FORMAT,
    SERVE_FLAGS,
    build_parser,
    main,
    serve_overrides,
    settings_from_args,
)

pytestmark = pytest.mark.usefixtures("clean_env")  # tests/conftest.py


@pytest.fixture
def fake_serve(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[ServiceSettings]]:
    """Record the settings `wynda serve` hands over instead of running a service; restore the
    root logger that the command configures."""
    calls: list[ServiceSettings] = []

    def record(settings: ServiceSettings) -> int:
        calls.append(settings)
        return 0

    monkeypatch.setattr(service, "serve", record)
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield calls
    for handler in root.handlers:
        if handler not in handlers:
            root.removeHandler(handler)
    for handler in handlers:
        if handler not in root.handlers:
            root.addHandler(handler)
    root.setLevel(level)


def run_wynda(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "wynda", *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


# --- help and version (a real process) ------------------------------------------------------


def test_help_lists_the_serve_command() -> None:
    done = run_wynda("--help")
    assert done.returncode == 0, done.stderr
    assert "serve" in done.stdout
    assert "--version" in done.stdout


def test_serve_help_lists_every_flag() -> None:
    done = run_wynda("serve", "--help")
    assert done.returncode == 0, done.stderr
    for flag in ["--config", *(f.flag for f in SERVE_FLAGS)]:
        assert flag in done.stdout, flag
    assert "WYNDA_QUEUE_SIZE" in done.stdout  # the help says which variable sets each flag


def test_version() -> None:
    done = run_wynda("--version")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"wynda {version('wynda')}"


def test_no_command_is_a_usage_error() -> None:
    done = run_wynda()
    assert done.returncode == EXIT_USAGE
    assert "COMMAND" in done.stderr


# --- flags -> overrides ---------------------------------------------------------------------


def test_given_flags_become_overrides() -> None:
    args = build_parser().parse_args(
        [
            "serve",
            "--mode", "peer",
            "--listen", "tcp/127.0.0.1:1",
            "--listen", "tcp/127.0.0.1:2",
            "--connect", "tcp/10.0.0.1:7447",
            "--zenoh-config", "z.json5",
            "--data-dir", "store",
            "--queue-size", "5",
            "--batch-max", "6",
            "--batch-wait-ms", "0.5",
            "--batch-linger-ms", "0.25",
            "--snapshot-interval", "3",
            "--log-level", "debug",
        ]
    )  # fmt: skip
    assert serve_overrides(args) == {
        "zenoh_mode": "peer",
        "listen": ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"],
        "connect": ["tcp/10.0.0.1:7447"],
        "zenoh_config": Path("z.json5"),
        "data_dir": Path("store"),
        "queue_size": 5,
        "batch_max": 6,
        "batch_wait_ms": 0.5,
        "batch_linger_ms": 0.25,
        "snapshot_interval_s": 3.0,
        "log_level": "debug",
    }


def test_absent_flags_are_not_overrides() -> None:
    args = build_parser().parse_args(["serve"])
    assert serve_overrides(args) == {}
    assert not hasattr(args, "config_file")
    assert settings_from_args(args) == ServiceSettings()


def test_every_flag_targets_a_setting() -> None:
    assert {f.field for f in SERVE_FLAGS} <= set(ServiceSettings.model_fields)


def test_absent_flags_leave_env_and_toml_in_force(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    toml = tmp_path / "wynda.toml"
    toml.write_text('batch_max = 100\nerror_burst = 7\nlisten = ["tcp/127.0.0.1:7001"]\n')
    monkeypatch.setenv("WYNDA_QUEUE_SIZE", "1234")
    monkeypatch.setenv("WYNDA_BATCH_MAX", "200")
    args = build_parser().parse_args(
        ["serve", "--config", str(toml), "--queue-size", "99", "--mode", "client"]
    )
    s = settings_from_args(args)
    assert s.queue_size == 99  # flag beats env
    assert s.batch_max == 200  # env beats TOML
    assert s.error_burst == 7  # TOML beats default
    assert s.listen == ["tcp/127.0.0.1:7001"]
    assert s.zenoh_mode == "client"
    assert s.max_plants == 100_000  # default


def test_serve_hands_the_settings_to_the_service(
    fake_serve: list[ServiceSettings], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["serve", "--queue-size", "5", "--log-level", "warning"]) == EXIT_OK
    (settings,) = fake_serve
    assert settings.queue_size == 5
    assert settings.log_level == "WARNING"
    root = logging.getLogger()
    assert root.level == logging.WARNING
    formats = [h.formatter._fmt for h in root.handlers if h.formatter is not None]
    assert LOG_FORMAT in formats


# --- errors and exit codes ------------------------------------------------------------------


def test_bad_flag_value_exits_2_naming_flag_and_setting(
    fake_serve: list[ServiceSettings], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["serve", "--queue-size", "0"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.startswith("wynda: error: ")
    assert "queue_size" in err
    assert "--queue-size" in err
    assert fake_serve == []


def test_non_numeric_flag_value_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["serve", "--queue-size", "lots"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "--queue-size" in err
    assert "lots" in err


def test_bad_env_value_exits_2_naming_the_variable(
    monkeypatch: pytest.MonkeyPatch,
    fake_serve: list[ServiceSettings],
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setenv("WYNDA_BATCH_MAX", "-3")
    assert main(["serve"]) == EXIT_USAGE
    assert "WYNDA_BATCH_MAX" in capsys.readouterr().err
    assert fake_serve == []


def test_missing_config_file_exits_2(
    tmp_path: Path, fake_serve: list[ServiceSettings], capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "absent.toml"
    assert main(["serve", "--config", str(missing)]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert str(missing) in err
    assert "--config" in err
    assert fake_serve == []


def test_malformed_endpoint_exits_2_before_the_service_starts(
    fake_serve: list[ServiceSettings], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["serve", "--listen", "localhost:7447"]) == EXIT_USAGE
    assert "listen" in capsys.readouterr().err
    assert fake_serve == []


def test_unknown_flag_and_bad_choice_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["serve", "--no-such-flag"]) == EXIT_USAGE
    assert "--no-such-flag" in capsys.readouterr().err
    assert main(["serve", "--mode", "mesh"]) == EXIT_USAGE
    assert "mesh" in capsys.readouterr().err
