"""Seeded smooth noise: lattice noise with cubic interpolation, multi-octave (fBm) fields."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

# Independent RNG streams of one seed (np.random.default_rng([seed, stream])).
STREAMS = {
    "terrain": 1,
    "trails": 2,
    "patches": 3,
    "objects": 4,
    "shapes": 5,
    "route": 11,
    "speed": 12,
    "tracking": 13,
    "drift": 14,
    "lidar": 21,
}


def rng_for(seed: int, stream: str, *extra: int) -> np.random.Generator:
    """The generator of a named stream of `seed` (extra ints select sub-streams, e.g. a frame index)."""
    return np.random.default_rng([int(seed), STREAMS[stream], *[int(e) for e in extra]])


def lattice_noise(rng: np.random.Generator, shape: tuple[int, int], res: float, wavelength: float) -> np.ndarray:
    """Smooth noise (nx, ny) with unit std: a random lattice of spacing wavelength/2, cubic interpolation."""
    nx, ny = shape
    spacing = max(wavelength / 2.0, res)  # [m]
    lx = int(np.ceil(nx * res / spacing)) + 4
    ly = int(np.ceil(ny * res / spacing)) + 4
    lattice = rng.standard_normal((lx, ly))
    offset = rng.uniform(0.0, 1.0, size=2)  # sub-lattice shift, so octaves do not align
    gx = (np.arange(nx) + 0.5) * res / spacing + 1.5 + offset[0]  # lattice coordinates
    gy = (np.arange(ny) + 0.5) * res / spacing + 1.5 + offset[1]
    coords = np.stack(np.meshgrid(gx, gy, indexing="ij"))  # (2, nx, ny)
    field = ndimage.map_coordinates(lattice, coords, order=3, mode="nearest")  # (nx, ny)
    std = field.std()
    return (field - field.mean()) / (std if std > 0 else 1.0)


def fbm(
    rng: np.random.Generator,
    shape: tuple[int, int],
    res: float,
    wavelength: float,
    octaves: int,
    persistence: float = 0.5,
) -> np.ndarray:
    """Multi-octave noise (nx, ny): sum of lattice noises, wavelength halved and amplitude scaled per octave."""
    out = np.zeros(shape)
    amp = 1.0
    for k in range(octaves):
        lam = wavelength / 2.0**k
        if lam < 2.0 * res:
            break
        out += amp * lattice_noise(rng, shape, res, lam)
        amp *= persistence
    return out


def noise_1d(rng: np.random.Generator, n: int, step: float, wavelength: float) -> np.ndarray:
    """Smooth 1-D noise (n,) with unit std at sample spacing `step` [m]."""
    spacing = max(wavelength / 2.0, step)
    m = int(np.ceil(n * step / spacing)) + 4
    lattice = rng.standard_normal(m)
    coords = np.arange(n) * step / spacing + 1.5
    field = ndimage.map_coordinates(lattice, coords[None, :], order=3, mode="nearest")
    std = field.std()
    return (field - field.mean()) / (std if std > 0 else 1.0)
