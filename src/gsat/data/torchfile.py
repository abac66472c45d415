"""Reading torch-saved files (checkpoints) safely, with one short error that names the file."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from gsat.data.frame import DataError


def short_reason(exc: BaseException) -> str:
    """The informative line of a torch.load error: torch's weights-only advice dropped, first line otherwise."""
    text = str(exc).strip()
    if "WeightsUnpickler error:" in text:  # the unpickler's own message follows torch's paragraph of advice
        tail = text.split("WeightsUnpickler error:", 1)[1].strip().splitlines()
        text = tail[0].strip() if tail else ""
    line = text.splitlines()[0].strip() if text else ""
    return f"{type(exc).__name__}: {line}" if line else type(exc).__name__


def read_torch_file(path: str | Path, what: str, map_location: str = "cpu") -> Any:
    """torch.load(weights_only=True) of path; DataError '<path>: not a readable <what> (<reason>)' on any failure.

    A missing file raises FileNotFoundError naming it. weights_only: plain tensors and containers only, so
    a foreign or corrupt file cannot run code and fails with a short reason instead of torch's advice to
    disable the check.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no {what}")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt, truncated or foreign files
        raise DataError(f"{path}: not a readable {what} (a corrupt, truncated or foreign file; "
                        f"{short_reason(exc)})") from exc
