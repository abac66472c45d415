"""Locate the shared conformance fixtures (`../shared/fixtures/` beside the project root)."""

from __future__ import annotations

import os
from pathlib import Path


def fixtures_dir() -> Path | None:
    """The shared fixtures folder: $GSAT_FIXTURES, else ../shared/fixtures of the repo or of the cwd."""
    env = os.environ.get("GSAT_FIXTURES")
    candidates = [Path(env)] if env else []
    repo_root = Path(__file__).resolve().parents[2]
    candidates += [repo_root.parent / "shared" / "fixtures", Path.cwd().parent / "shared" / "fixtures"]
    for cand in candidates:
        if cand.is_dir():
            return cand
    return None


def fixture(relative: str) -> Path | None:
    """Path of one fixture file, or None when the fixtures are not available."""
    root = fixtures_dir()
    if root is None:
        return None
    path = root / relative
    return path if path.exists() else None
