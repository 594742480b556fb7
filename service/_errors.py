"""The service's part of wynda's exception tree (the root is `schemas.errors`).

    WyndaError
    └── ServiceError
        ├── ConfigError (ValueError)   a setting, flag, environment variable or config file is
        │                              invalid; names the setting and where it came from
        └── StoreError                 the SQLite store cannot be opened, read or written: a
                                       corrupt file, another application's database, a newer
                                       schema; names the file and what is wrong with it
"""

from __future__ import annotations

from pathlib import Path

from schemas.errors import WyndaError

__all__ = ["ConfigError", "ServiceError", "StoreError"]


class ServiceError(WyndaError):
    """Base class of errors raised by the service runtime (not by the numeric core)."""


class ConfigError(ServiceError, ValueError):
    """The service's configuration is invalid.

    Attributes:
        setting: the offending setting (``"queue_size"``), or the file for an unreadable file.
        source: where the value came from (``"--queue-size"``, ``"WYNDA_QUEUE_SIZE"``,
            ``"wynda.toml"``, ``"default"``), when known.
    """

    def __init__(self, setting: str, message: str, source: str | None = None) -> None:
        self.setting = setting
        self.source = source
        where = f" (from {source})" if source else ""
        super().__init__(f"setting {setting!r}{where}: {message}")


class StoreError(ServiceError):
    """The plant store could not be used; nothing was overwritten.

    Attributes:
        path: the database file.
        reason: what is wrong, in words (``"not a SQLite database"``, ``"belongs to another
            application (application_id 0x…)"``, ``"schema version 7 is newer than 1"``).
    """

    def __init__(self, path: Path, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"store {str(path)!r}: {reason}")
