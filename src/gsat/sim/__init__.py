"""Off-road simulator: procedural worlds, Ouster LiDAR, wheeled and legged platforms, recorded logs."""

from __future__ import annotations

from typing import Any

__all__ = ["simulate", "build_world", "sim_config"]


def __getattr__(name: str) -> Any:
    """Lazy access to the main entry points (keeps `import gsat.sim.config` light)."""
    if name == "simulate":
        from gsat.sim.drive import simulate

        return simulate
    if name == "build_world":
        from gsat.sim.world import build_world

        return build_world
    if name == "sim_config":
        from gsat.sim.config import sim_config

        return sim_config
    raise AttributeError(f"module 'gsat.sim' has no attribute {name!r}")
