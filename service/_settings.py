"""The service's configuration: one frozen `ServiceSettings`, resolved from four layers.

Precedence, highest first:

1. explicit keyword arguments to `load_settings` — the ``wynda serve`` flags;
2. environment variables ``WYNDA_<FIELD>`` (``WYNDA_QUEUE_SIZE=50000``); list settings take a
   JSON array (``WYNDA_LISTEN='["tcp/127.0.0.1:7448"]'``);
3. a TOML file whose top-level keys are the field names, chosen by ``config_file=`` (``--config``)
   or else by the ``WYNDA_CONFIG`` environment variable;
4. the defaults below.

A layer only supplies the settings it names, so a flag overrides one field and leaves the rest to
the lower layers. The merge itself is pydantic-settings' (`settings_customise_sources`); this
module only chooses the sources and turns their failures into a `ConfigError` that names the
setting and the layer it came from, because "queue_size must be >= 1" is not actionable until
the operator knows whether to fix a flag, a unit file's environment or the TOML file.

Relative paths (``data_dir``, ``zenoh_config``) are relative to the working directory, not to the
TOML file, just as they are on the command line.
"""

from __future__ import annotations

import json
import os
import re
import tomllib
from collections.abc import Mapping
from contextvars import ContextVar
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal

import zenoh
from pydantic import Field, ValidationError, field_validator
from pydantic.fields import FieldInfo
from pydantic_core import ErrorDetails
from pydantic_settings import (
    BaseSettings,
    EnvSettingsSource,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    SettingsError,
    TomlConfigSettingsSource,
)

from schemas import limits
from service._errors import ConfigError

__all__ = [
    "CONFIG_ENV_VAR",
    "ENV_PREFIX",
    "ServiceSettings",
    "env_var_name",
    "load_settings",
    "zenoh_config",
]

ENV_PREFIX = "WYNDA_"
"""Prefix of the environment variables that set fields (``WYNDA_QUEUE_SIZE``)."""

CONFIG_ENV_VAR = "WYNDA_CONFIG"
"""Environment variable naming the TOML file when no ``config_file`` is given."""

ZenohMode = Literal["router", "peer", "client"]
LogLevel = Literal["DEBUG", "INFO", "WARNING", "ERROR"]


def env_var_name(field: str) -> str:
    """The environment variable that sets `field` (``queue_size`` -> ``WYNDA_QUEUE_SIZE``)."""
    return f"{ENV_PREFIX}{field}".upper()


@dataclass
class _TomlRequest:
    """The TOML file for one resolution, where its path came from, and (once read) its keys."""

    path: Path
    origin: str
    keys: frozenset[str] = frozenset()


@dataclass(frozen=True)
class _Loading:
    """What `load_settings` decided before handing over to pydantic-settings."""

    toml: _TomlRequest | None


# settings_customise_sources is a classmethod without a way to pass arguments, so
# load_settings hands it the chosen TOML file through a context variable (safe across threads).
_LOADING: ContextVar[_Loading | None] = ContextVar("wynda_settings_loading", default=None)


def _toml_request(config_file: Path | None, origin: str) -> _TomlRequest | None:
    """The explicit file if given, else the one `WYNDA_CONFIG` names, else none."""
    if config_file is not None:
        return _TomlRequest(Path(config_file).expanduser(), origin)
    from_env = os.environ.get(CONFIG_ENV_VAR)
    if from_env:
        return _TomlRequest(Path(from_env).expanduser(), CONFIG_ENV_VAR)
    return None


class ServiceSettings(BaseSettings):
    """Everything the long-running service needs to start; immutable once resolved."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX,
        case_sensitive=False,
        extra="forbid",
        frozen=True,
    )

    zenoh_mode: ZenohMode = Field("router", description="Zenoh session mode")
    listen: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"],
        description="Zenoh endpoints to listen on",
    )
    connect: list[str] = Field(
        default_factory=list, description="Zenoh endpoints to connect to (e.g. zenohd routers)"
    )
    zenoh_config: Path | None = Field(
        None, description="a full Zenoh config file (json5) to start from"
    )
    data_dir: Path = Field(Path("wynda-data"), description="directory of the SQLite store")
    queue_size: int = Field(200_000, ge=1, description="ingest queue capacity, in messages")
    queue_max_bytes: int = Field(
        256 * 2**20, ge=limits.MAX_PAYLOAD_BYTES,
        description="ingest queue capacity, in payload bytes (at least one largest message); "
        "whichever of the two limits is reached first drops new messages",
    )
    inbox_size: int = Field(
        16_384, ge=1,
        description="Zenoh's receive channel, in messages: what arrives while the worker is on "
        "one micro-batch waits there (a full channel makes Zenoh wait, not drop)",
    )
    batch_max: int = Field(8192, ge=1, description="max messages per worker micro-batch")
    batch_max_bytes: int = Field(
        4 * 2**20, ge=1,
        description="a worker micro-batch takes no more messages once their payloads reach "
        "this many bytes (≈ 33,000 (2, 6) samples with Ψ: bounds its arrays)",
    )
    batch_wait_ms: float = Field(
        2.0, gt=0, allow_inf_nan=False,
        description="longest the idle worker sleeps between queue checks, ms (an arriving "
        "sample wakes it at once)",
    )
    batch_linger_ms: float = Field(
        1.0, ge=0, allow_inf_nan=False,
        description="micro-batches start at most this often, ms: under a moderate load a "
        "sample that finds the worker just started waits this long for others instead of "
        "paying a micro-batch's fixed cost alone (0: start each as soon as the last ends)",
    )
    snapshot_interval_s: float = Field(
        10.0, gt=0, allow_inf_nan=False, description="period of the snapshot to SQLite, s"
    )
    error_reports_per_s: float = Field(
        2.0, gt=0, allow_inf_nan=False, description="per-plant rate limit of ErrorReports, per s"
    )
    error_burst: int = Field(5, ge=1, description="token-bucket burst of those ErrorReports")
    max_plants: int = Field(100_000, ge=1, description="registrations beyond this are refused")
    register_rate_per_s: float = Field(
        1000.0, gt=0, allow_inf_nan=False,
        description="new plants created per second at most (re-registering is free)")
    register_burst: int = Field(10_000, ge=1, description="token-bucket burst of new plants")
    log_level: LogLevel = Field("INFO", description="DEBUG, INFO, WARNING or ERROR (any case)")
    stats_interval_s: float = Field(
        10.0, gt=0, allow_inf_nan=False, description="period of the throughput log line, s"
    )
    history_max_samples: int = Field(
        0, ge=0,
        description="on start (and for each device publisher that appears), fetch at most this "
        "many cached messages per plant from the devices' advanced-publisher caches; 0: "
        "everything the caches hold (already applied samples are dropped as duplicates)",
    )
    history_max_age_s: float | None = Field(
        None, gt=0, allow_inf_nan=False,
        description="fetch only cached messages younger than this, s; unset: any age",
    )
    reorder_window_ms: float = Field(
        2000.0, ge=0, allow_inf_nan=False,
        description="after a hole in a plant's seq, hold its later samples back this long for "
        "the missing ones (the devices' caches answer a history or repair fetch within "
        "milliseconds to a few hundred; Zenoh notices a lost last sample at the next 1 s "
        "heartbeat) before counting the hole as a gap, ms; 0: a jump is a gap at once",
    )
    reorder_max_samples: int = Field(
        4096, ge=1,
        description="samples one plant may hold back at most; past it, its lowest hole is "
        "counted as a gap",
    )
    reorder_max_bytes: int = Field(
        64 * 1024**2, ge=1,
        description="bytes all held-back samples may take together (values plus ~640 B "
        "each); past it, a plant's hole is counted as a gap rather than waited for",
    )

    @field_validator("log_level", mode="before")
    @classmethod
    def _upper_case_level(cls, value: object) -> object:
        """Accept ``info`` as well as ``INFO``: operators type both."""
        return value.upper() if isinstance(value, str) else value

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        """Keyword arguments > environment > TOML file (> defaults, added by pydantic-settings).

        No dotenv or secrets directory: the service is configured by its unit file or container
        environment, and a stray ``.env`` in the working directory should not change it.
        """
        loading = _LOADING.get()
        toml = loading.toml if loading is not None else _toml_request(None, CONFIG_ENV_VAR)
        sources: list[PydanticBaseSettingsSource] = [init_settings, _EnvSource(settings_cls)]
        if toml is not None:
            sources.append(_TomlSource(settings_cls, toml))
        return tuple(sources)


class _EnvSource(EnvSettingsSource):
    """The environment, but a list variable that is not JSON reaches validation as a string.

    pydantic-settings would raise a `SettingsError` that names the field only in prose; passed
    through, the value fails validation like any other bad value and is reported the same way.
    """

    def decode_complex_value(self, field_name: str, field: FieldInfo, value: Any) -> Any:
        try:
            return super().decode_complex_value(field_name, field, value)
        except ValueError:
            return value


class _TomlSource(TomlConfigSettingsSource):
    """The TOML file, which must exist and parse: a mistyped ``--config`` is an error, not a
    silent fall-back to the defaults (pydantic-settings skips missing files)."""

    def __init__(self, settings_cls: type[BaseSettings], request: _TomlRequest) -> None:
        self._request = request
        path = request.path
        if not path.exists():
            raise ConfigError(str(path), "config file not found", request.origin)
        if not path.is_file():
            raise ConfigError(str(path), "config file is not a regular file", request.origin)
        super().__init__(settings_cls, toml_file=path)
        request.keys = frozenset(str(key).lower() for key in self.toml_data)

    def _read_file(self, file_path: Any) -> dict[str, Any]:
        try:
            return super()._read_file(file_path)
        except OSError as exc:
            reason = exc.strerror or str(exc)
            raise ConfigError(
                str(file_path), f"cannot read config file: {reason}", self._request.origin
            ) from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(
                str(file_path), f"not a valid TOML file: {exc}", self._request.origin
            ) from exc


def load_settings(
    config_file: Path | None = None,
    *,
    flag_names: Mapping[str, str] | None = None,
    **overrides: Any,
) -> ServiceSettings:
    """Resolve the settings from `overrides`, the environment, the TOML file and the defaults.

    Args:
        config_file: the TOML file; if None, the one ``WYNDA_CONFIG`` names, if any.
        flag_names: how the caller spelled each override, for error messages (the CLI passes
            ``{"queue_size": "--queue-size", "config_file": "--config", ...}``); an override
            without a name is reported as a keyword argument.
        **overrides: field values that beat every other source; pass only those the user set.

    Raises:
        ConfigError: a value from any source is invalid, the TOML file has an unknown key, or
            the file is missing, unreadable or not TOML.
    """
    names = dict(flag_names or {})
    toml = _toml_request(config_file, names.get("config_file", "config_file argument"))
    token = _LOADING.set(_Loading(toml))
    try:
        return ServiceSettings(**overrides)
    except ValidationError as exc:
        raise _config_error(exc, overrides, names, toml) from exc
    except SettingsError as exc:  # a source failed in a way _EnvSource does not absorb
        raise ConfigError("settings", str(exc)) from exc
    finally:
        _LOADING.reset(token)


def _config_error(
    exc: ValidationError,
    overrides: Mapping[str, Any],
    names: Mapping[str, str],
    toml: _TomlRequest | None,
) -> ConfigError:
    """The first validation failure as a ConfigError naming the setting and its source."""
    errors = exc.errors()
    first = errors[0]
    loc = first["loc"]
    setting = str(loc[0]) if loc else "settings"
    source = _source_of(setting, overrides, names, toml)
    message = _describe(first, from_env=source.upper() == env_var_name(setting))
    if len(errors) > 1:
        message += f" (and {len(errors) - 1} more invalid setting(s))"
    return ConfigError(setting, message, source)


def _source_of(
    setting: str,
    overrides: Mapping[str, Any],
    names: Mapping[str, str],
    toml: _TomlRequest | None,
) -> str:
    """The highest-precedence layer that supplies `setting`: the one whose value was used."""
    if setting in overrides:
        return names.get(setting, "keyword argument")
    wanted = env_var_name(setting)
    for name in os.environ:
        if name.upper() == wanted:
            return name
    if toml is not None and setting.lower() in toml.keys:
        return str(toml.path)
    return "default"


def _describe(error: ErrorDetails, *, from_env: bool) -> str:
    """One pydantic error in words, with the offending input."""
    if error["type"] == "extra_forbidden":
        known = ", ".join(ServiceSettings.model_fields)
        return f"unknown setting; the settings are: {known}"
    where = "".join(f"[{part}]" for part in error["loc"][1:])
    text = f"{'item ' + where + ': ' if where else ''}{error['msg']}, got {error['input']!r}"
    if from_env and error["type"] == "list_type":
        text += " (a list in an environment variable is a JSON array, e.g. '[\"tcp/host:7447\"]')"
    return text


# The largest batch the service's links negotiate (Zenoh's default: 65,535 B). Zenoh receives
# each batch into a buffer of this size, and a buffer stays allocated while any message read
# from it waits in the inbox: with small batches (a device sending single Samples), a backlog
# of 16,384 messages held ~30 MB of mostly empty 64 kB buffers, and the service's RSS rose and
# fell by that much with every backlog (seen in bench/soak.py). 16 kB keeps a SampleBatch of
# ~130 (2, 6) samples with Ψ in one batch (larger messages are fragmented and reassembled by
# Zenoh), and cuts that transient memory by four.
LINK_BATCH_BYTES: Final = 16_384

# Batches in each link's queue of data-priority messages (Zenoh's default: 2). A put with
# CongestionControl.DROP (every ParamUpdate) is dropped when this queue stays full for 1 ms,
# and a quarter-size batch fills four times sooner: with 2 batches of 16 kB, a client that
# paused reading for a moment (its callbacks waiting for the GIL) lost ParamUpdates that
# 2 x 64 kB had held. 8 x 16 kB queues as many bytes as Zenoh's default did, and Zenoh allocates
# a queue's batches only as they are needed.
LINK_DATA_QUEUE_BATCHES: Final = 8

_ZENOH_KEYS: tuple[tuple[str, str], ...] = (
    ("zenoh_mode", "mode"),
    ("listen", "listen/endpoints"),
    ("connect", "connect/endpoints"),
)


def zenoh_config(settings: ServiceSettings) -> zenoh.Config:
    """The Zenoh session configuration these settings describe.

    Without ``zenoh_config`` the session starts from Zenoh's defaults with multicast scouting
    off (a service should join the routers it is told about, not whatever answers on the LAN)
    and batches of at most `LINK_BATCH_BYTES`, `LINK_DATA_QUEUE_BATCHES` of them queued per
    link, then takes mode, listen and connect from the settings. With a file, the file is the
    base and only the mode/listen/connect the user set explicitly (any layer but the defaults)
    replace its values, so a file's own endpoints are not clobbered by our defaults.

    Raises:
        ConfigError: the Zenoh file cannot be loaded, or Zenoh rejects a value (a malformed
            endpoint such as ``"localhost:7447"``).
    """
    if settings.zenoh_config is None:
        config = zenoh.Config()
        _insert(config, "scouting/multicast/enabled", False, "zenoh_config")
        _insert(config, "transport/link/tx/batch_size", LINK_BATCH_BYTES, "zenoh_config")
        _insert(config, "transport/link/tx/queue/size/data", LINK_DATA_QUEUE_BATCHES,
                "zenoh_config")
        chosen = [field for field, _ in _ZENOH_KEYS]
    else:
        try:
            config = zenoh.Config.from_file(settings.zenoh_config)
        except zenoh.ZError as exc:
            reason = _zenoh_reason(exc)
            path = str(settings.zenoh_config)
            raise ConfigError(
                "zenoh_config", f"cannot load Zenoh config file {path!r}: {reason}"
            ) from exc
        chosen = [field for field, _ in _ZENOH_KEYS if field in settings.model_fields_set]
    for field, key in _ZENOH_KEYS:
        if field in chosen:
            _insert(config, key, getattr(settings, field), field)
    return config


def _insert(config: zenoh.Config, key: str, value: object, setting: str) -> None:
    """Set one Zenoh key, turning Zenoh's refusal into a ConfigError for `setting`."""
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ConfigError(
            setting, f"Zenoh rejects {value!r} for {key!r}: {_zenoh_reason(exc)}"
        ) from exc


def _zenoh_reason(exc: Exception) -> str:
    """Zenoh's message without the Rust source location it appends (``at …/config.rs:86.``)."""
    text = str(exc)
    quoted = re.search(r'msg: "(.*?)(?: at \S+\.rs:\d+\.)?"', text, flags=re.S)
    if quoted:
        text = quoted.group(1)
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", text).strip()
