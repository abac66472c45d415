"""gsat: self-supervised geometric traversability estimation with a positive hypersphere (GSAT)."""

import os
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("gsat")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
