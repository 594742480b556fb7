"""The client package: what runs on the device side of wynda.

- `WyndaClient` registers plants, publishes their samples (through Zenoh AdvancedPublishers,
  with a cache of recent messages for recovery), subscribes to parameter updates and drift alerts
  and reads models and service stats.
- The exception tree (`ClientError` and below) maps the service's ErrorReports onto types.
- :mod:`client.systems` holds pure, seeded simulators of the WyNDA benchmark systems (numpy in,
  numpy out), for tests, demos and synthetic device fleets.
"""

from client._client import DEFAULT_CACHE_SIZE, WyndaClient
from client._errors import (
    ClientClosedError,
    ClientError,
    RateLimitedError,
    RemoteError,
    ServiceUnavailableError,
    SpecConflictError,
    UnknownPlantError,
)
from client._subscription import Subscription
from client._transport import DEFAULT_ENDPOINT, Transport, ZenohTransport, client_config
from client.systems import SYSTEMS, BenchmarkSystem, Trajectory, drifting_msd, get_system, msd

__all__ = [
    "DEFAULT_CACHE_SIZE",
    "DEFAULT_ENDPOINT",
    "SYSTEMS",
    "BenchmarkSystem",
    "ClientClosedError",
    "ClientError",
    "RateLimitedError",
    "RemoteError",
    "ServiceUnavailableError",
    "SpecConflictError",
    "Subscription",
    "Trajectory",
    "Transport",
    "UnknownPlantError",
    "WyndaClient",
    "ZenohTransport",
    "client_config",
    "drifting_msd",
    "get_system",
    "msd",
]
