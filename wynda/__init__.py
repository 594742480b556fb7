"""The ``wynda`` command line (`wynda.cli`); the service itself lives in `service`."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("wynda")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"

__all__ = ["__version__"]
