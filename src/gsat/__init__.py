"""gsat: self-supervised geometric traversability estimation with a positive hypersphere (GSAT)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("gsat")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"
