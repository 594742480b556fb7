"""Service settings: defaults, the flag > env > TOML > default precedence, errors that name the
setting and its source, and the Zenoh configuration built from them (no session is opened)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pydantic
import pytest

from service._errors import ConfigError
from service._settings import (
    CONFIG_ENV_VAR,
    LINK_BATCH_BYTES,
    LINK_DATA_QUEUE_BATCHES,
    ServiceSettings,
    env_var_name,
    load_settings,
    zenoh_config,
)

pytestmark = pytest.mark.usefixtures("clean_env")  # tests/conftest.py


def write_toml(tmp_path: Path, text: str, name: str = "wynda.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def zenoh_json(config: Any, key: str) -> Any:
    return json.loads(config.get_json(key))


# --- defaults -------------------------------------------------------------------------------


def test_defaults() -> None:
    s = load_settings()
    assert s.zenoh_mode == "router"
    assert s.listen == ["tcp/127.0.0.1:7447"]
    assert s.connect == []
    assert s.zenoh_config is None
    assert s.data_dir == Path("wynda-data")
    assert (s.queue_size, s.batch_max, s.batch_wait_ms) == (200_000, 8192, 2.0)
    assert s.batch_linger_ms == 1.0
    assert (s.snapshot_interval_s, s.stats_interval_s) == (10.0, 10.0)
    assert (s.error_reports_per_s, s.error_burst, s.max_plants) == (2.0, 5, 100_000)
    assert s.log_level == "INFO"
    assert s.model_fields_set == set()


def test_settings_are_frozen() -> None:
    s = load_settings()
    with pytest.raises(pydantic.ValidationError):
        s.queue_size = 1  # type: ignore[misc]


def test_default_lists_are_not_shared() -> None:
    a, b = load_settings(), load_settings()
    assert a.listen == b.listen
    assert a.listen is not b.listen


def test_log_level_accepts_lower_case(monkeypatch: pytest.MonkeyPatch) -> None:
    assert load_settings(log_level="debug").log_level == "DEBUG"
    monkeypatch.setenv("WYNDA_LOG_LEVEL", "warning")
    assert load_settings().log_level == "WARNING"


# --- precedence -----------------------------------------------------------------------------

# field, value as a keyword override, as an environment string, as TOML, and the parsed values
PRECEDENCE: list[tuple[str, Any, str, str, Any, Any, Any]] = [
    ("queue_size", 11, "22", "33", 11, 22, 33),
    ("batch_wait_ms", 0.5, "1.5", "2.5", 0.5, 1.5, 2.5),
    ("batch_linger_ms", 0.0, "0.5", "3", 0.0, 0.5, 3.0),
    ("zenoh_mode", "client", "peer", '"client"', "client", "peer", "client"),
    ("data_dir", Path("a"), "b", '"c"', Path("a"), Path("b"), Path("c")),
    (
        "listen",
        ["tcp/127.0.0.1:1"],
        '["tcp/127.0.0.1:2", "tcp/127.0.0.1:3"]',
        '["tcp/127.0.0.1:4"]',
        ["tcp/127.0.0.1:1"],
        ["tcp/127.0.0.1:2", "tcp/127.0.0.1:3"],
        ["tcp/127.0.0.1:4"],
    ),
]


@pytest.mark.parametrize(
    ("field", "kwarg", "env", "toml", "from_kwarg", "from_env", "from_toml"), PRECEDENCE
)
def test_precedence_flag_env_toml_default(
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
    field: str,
    kwarg: Any,
    env: str,
    toml: str,
    from_kwarg: Any,
    from_env: Any,
    from_toml: Any,
) -> None:
    default = ServiceSettings.model_fields[field].get_default(call_default_factory=True)
    path = write_toml(tmp_path, f"{field} = {toml}\n")

    assert getattr(load_settings(), field) == default
    assert getattr(load_settings(path), field) == from_toml
    monkeypatch.setenv(env_var_name(field), env)
    assert getattr(load_settings(path), field) == from_env
    assert getattr(load_settings(path, **{field: kwarg}), field) == from_kwarg
    monkeypatch.delenv(env_var_name(field))
    assert getattr(load_settings(path, **{field: kwarg}), field) == from_kwarg


def test_layers_only_supply_what_they_name(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    path = write_toml(tmp_path, 'queue_size = 5\nbatch_max = 6\nconnect = ["tcp/10.0.0.1:7447"]\n')
    monkeypatch.setenv("WYNDA_BATCH_MAX", "7")
    s = load_settings(path, error_burst=9)
    assert (s.queue_size, s.batch_max, s.error_burst) == (5, 7, 9)
    assert s.connect == ["tcp/10.0.0.1:7447"]
    assert s.max_plants == 100_000
    assert s.model_fields_set == {"queue_size", "batch_max", "connect", "error_burst"}


def test_wynda_config_env_selects_the_toml_file(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    by_env = write_toml(tmp_path, "queue_size = 41\n", "env.toml")
    explicit = write_toml(tmp_path, "queue_size = 42\n", "explicit.toml")
    monkeypatch.setenv(CONFIG_ENV_VAR, str(by_env))
    assert load_settings().queue_size == 41
    assert ServiceSettings().queue_size == 41  # direct construction reads the same sources
    assert load_settings(explicit).queue_size == 42


def test_an_explicit_default_value_counts_as_set() -> None:
    s = load_settings(zenoh_mode="router")
    assert "zenoh_mode" in s.model_fields_set


# --- errors ---------------------------------------------------------------------------------


def test_invalid_keyword_argument_names_setting_and_flag() -> None:
    with pytest.raises(ConfigError) as info:
        load_settings(queue_size=0)
    assert (info.value.setting, info.value.source) == ("queue_size", "keyword argument")
    with pytest.raises(ConfigError) as info:
        load_settings(flag_names={"queue_size": "--queue-size"}, queue_size=0)
    assert info.value.source == "--queue-size"
    assert "greater than or equal to 1" in str(info.value)
    assert "got 0" in str(info.value)


def test_invalid_env_var_names_setting_and_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WYNDA_BATCH_WAIT_MS", "-1")
    with pytest.raises(ConfigError) as info:
        load_settings()
    assert (info.value.setting, info.value.source) == ("batch_wait_ms", "WYNDA_BATCH_WAIT_MS")
    assert "WYNDA_BATCH_WAIT_MS" in str(info.value)


def test_env_list_that_is_not_json_is_explained(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WYNDA_LISTEN", "tcp/127.0.0.1:7448")
    with pytest.raises(ConfigError) as info:
        load_settings()
    assert (info.value.setting, info.value.source) == ("listen", "WYNDA_LISTEN")
    assert "JSON array" in str(info.value)


def test_invalid_toml_value_names_setting_and_file(tmp_path: Path) -> None:
    path = write_toml(tmp_path, 'log_level = "LOUD"\n')
    with pytest.raises(ConfigError) as info:
        load_settings(path)
    assert (info.value.setting, info.value.source) == ("log_level", str(path))
    assert "LOUD" in str(info.value)


def test_invalid_list_item_is_located(tmp_path: Path) -> None:
    path = write_toml(tmp_path, 'connect = ["tcp/10.0.0.1:7447", 5]\n')
    with pytest.raises(ConfigError) as info:
        load_settings(path)
    assert (info.value.setting, info.value.source) == ("connect", str(path))
    assert "[1]" in str(info.value)


def test_the_winning_source_is_blamed(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """A bad env value under a good flag is not reported: the flag's value is the one used."""
    path = write_toml(tmp_path, "max_plants = 0\n")
    monkeypatch.setenv("WYNDA_MAX_PLANTS", "-5")
    assert load_settings(path, max_plants=3).max_plants == 3
    with pytest.raises(ConfigError) as info:
        load_settings(path)
    assert info.value.source == "WYNDA_MAX_PLANTS"


@pytest.mark.parametrize(
    ("field", "bad"),
    [
        ("batch_max", 0),
        ("error_burst", 0),
        ("max_plants", 0),
        ("snapshot_interval_s", 0.0),
        ("stats_interval_s", -1.0),
        ("error_reports_per_s", 0.0),
        ("batch_wait_ms", float("nan")),
        ("batch_linger_ms", -1.0),
        ("zenoh_mode", "mesh"),
    ],
)
def test_out_of_range_values_are_refused(field: str, bad: Any) -> None:
    with pytest.raises(ConfigError) as info:
        load_settings(**{field: bad})
    assert info.value.setting == field


def test_unknown_toml_key_is_refused(tmp_path: Path) -> None:
    path = write_toml(tmp_path, "queue_size = 5\nqueue_sise = 6\n")
    with pytest.raises(ConfigError) as info:
        load_settings(path)
    assert (info.value.setting, info.value.source) == ("queue_sise", str(path))
    assert "unknown setting" in str(info.value)


def test_unknown_keyword_argument_is_refused() -> None:
    with pytest.raises(ConfigError) as info:
        load_settings(queue_sise=5)
    assert info.value.setting == "queue_sise"


def test_malformed_toml_names_the_file(tmp_path: Path) -> None:
    path = write_toml(tmp_path, "queue_size = = 5\n")
    with pytest.raises(ConfigError) as info:
        load_settings(path, flag_names={"config_file": "--config"})
    assert info.value.setting == str(path)
    assert info.value.source == "--config"
    assert "TOML" in str(info.value)


def test_malformed_toml_from_env_names_the_variable(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    path = write_toml(tmp_path, "[unclosed\n")
    monkeypatch.setenv(CONFIG_ENV_VAR, str(path))
    with pytest.raises(ConfigError) as info:
        load_settings()
    assert (info.value.setting, info.value.source) == (str(path), CONFIG_ENV_VAR)


def test_missing_toml_file_is_an_error(tmp_path: Path) -> None:
    missing = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as info:
        load_settings(missing)
    assert info.value.setting == str(missing)
    assert "not found" in str(info.value)
    with pytest.raises(ConfigError, match="not a regular file"):
        load_settings(tmp_path)


def test_config_error_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="queue_size"):
        load_settings(queue_size=-1)


# --- zenoh_config ---------------------------------------------------------------------------


def test_zenoh_config_without_file() -> None:
    config = zenoh_config(load_settings())
    assert zenoh_json(config, "mode") == "router"
    assert zenoh_json(config, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert zenoh_json(config, "connect/endpoints") == []
    assert zenoh_json(config, "scouting/multicast/enabled") is False
    # small link batches: a backlog in the inbox holds small receive buffers (_settings.py)
    assert zenoh_json(config, "transport/link/tx/batch_size") == LINK_BATCH_BYTES == 16_384
    # ... queued 8 deep, as many bytes as Zenoh's default 2 x 64 kB: ParamUpdates, sent with
    # DROP, are dropped when the queue stays full for 1 ms (seen with 2 x 16 kB on loaded CI)
    assert zenoh_json(config, "transport/link/tx/queue/size/data") == LINK_DATA_QUEUE_BATCHES
    assert LINK_DATA_QUEUE_BATCHES * LINK_BATCH_BYTES >= 2 * 65_535


def test_zenoh_config_applies_mode_listen_connect() -> None:
    s = load_settings(
        zenoh_mode="peer", listen=["tcp/127.0.0.1:7500"], connect=["tcp/10.1.2.3:7447"]
    )
    config = zenoh_config(s)
    assert zenoh_json(config, "mode") == "peer"
    assert zenoh_json(config, "listen/endpoints") == ["tcp/127.0.0.1:7500"]
    assert zenoh_json(config, "connect/endpoints") == ["tcp/10.1.2.3:7447"]


ZENOH_FILE = """{
  // a small deployment file
  mode: "peer",
  listen: { endpoints: ["tcp/127.0.0.1:7600"] },
  connect: { endpoints: ["tcp/10.0.0.9:7447"] },
}
"""


def test_zenoh_file_endpoints_survive_defaults(tmp_path: Path) -> None:
    path = tmp_path / "zenoh.json5"
    path.write_text(ZENOH_FILE)
    config = zenoh_config(load_settings(zenoh_config=path))
    assert zenoh_json(config, "mode") == "peer"
    assert zenoh_json(config, "listen/endpoints") == ["tcp/127.0.0.1:7600"]
    assert zenoh_json(config, "connect/endpoints") == ["tcp/10.0.0.9:7447"]
    # the file is the base: multicast scouting and the batch size are left as the file (here:
    # Zenoh's defaults) has them
    assert zenoh_json(config, "scouting/multicast/enabled") is not False
    assert zenoh_json(config, "transport/link/tx/batch_size") == 65_535


def test_zenoh_file_values_yield_to_explicit_settings(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    path = tmp_path / "zenoh.json5"
    path.write_text(ZENOH_FILE)
    monkeypatch.setenv("WYNDA_CONNECT", '["tcp/10.0.0.10:7447"]')
    s = load_settings(zenoh_config=path, zenoh_mode="router", listen=["tcp/127.0.0.1:7601"])
    config = zenoh_config(s)
    assert zenoh_json(config, "mode") == "router"  # explicit, although it equals the default
    assert zenoh_json(config, "listen/endpoints") == ["tcp/127.0.0.1:7601"]
    assert zenoh_json(config, "connect/endpoints") == ["tcp/10.0.0.10:7447"]


def test_zenoh_config_refuses_malformed_endpoint() -> None:
    with pytest.raises(ConfigError) as info:
        zenoh_config(load_settings(listen=["localhost:7447"]))
    assert info.value.setting == "listen"
    assert "localhost:7447" in str(info.value)


def test_zenoh_config_refuses_bad_zenoh_file(tmp_path: Path) -> None:
    broken = tmp_path / "broken.json5"
    broken.write_text('{ mode: "peer", ')
    with pytest.raises(ConfigError) as info:
        zenoh_config(load_settings(zenoh_config=broken))
    assert info.value.setting == "zenoh_config"
    assert str(broken) in str(info.value)
    with pytest.raises(ConfigError, match="zenoh_config"):
        zenoh_config(load_settings(zenoh_config=tmp_path / "missing.json5"))
