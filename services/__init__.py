"""The selfcal processes: one module per service, the wire format, the launcher and the CLI."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("selfcal")
except PackageNotFoundError:  # run from a source tree that was not installed
    __version__ = "0+unknown"
