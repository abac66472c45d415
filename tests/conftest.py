"""Shared test helpers: the fixtures folder (tests skip with a reason when it is absent)."""

from __future__ import annotations

import pytest

from gsat.fixtures import fixture


@pytest.fixture
def rellis_scan():
    """Paths (bin, label) of the real RELLIS-3D scan; skips when ../shared/fixtures is absent."""
    bin_path = fixture("rellis3d/000104.bin")
    label_path = fixture("rellis3d/000104.label")
    if bin_path is None or label_path is None:
        pytest.skip("../shared/fixtures/rellis3d is absent (a user's fresh clone has no fixtures)")
    return bin_path, label_path
