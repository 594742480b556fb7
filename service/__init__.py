"""The wynda service: the numeric core (`service.engine`) and the I/O shell around it.

`WyndaService` is one running instance (a Zenoh session, a fleet of observers, a SQLite store);
`serve` runs one until SIGINT/SIGTERM; `ServiceSettings` / `load_settings` configure it. The
Zenoh key space and messages are in `schemas` (see docs/PROTOCOL.md).
"""

from service._app import WyndaService, serve
from service._errors import ConfigError, ServiceError, StoreError
from service._fleet import Fleet
from service._settings import ServiceSettings, load_settings, zenoh_config
from service._store import PlantRecord, Store

__all__ = [
    "ConfigError",
    "Fleet",
    "PlantRecord",
    "ServiceError",
    "ServiceSettings",
    "Store",
    "StoreError",
    "WyndaService",
    "load_settings",
    "serve",
    "zenoh_config",
]
