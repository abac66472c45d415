"""On-disk cache of prepared samples (`gsat prepare`): one npz per sample plus an index.

Layout: CACHE/<sequence>/<scan index:06d>.npz with arrays
  points (N, 4) float32 levelled, traj (K, 4) float32, tau (K,) float32, semantic (N,) uint16 (optional),
  supervision (nx, ny) float32 on the training grid, bev_labels (nx, ny) uint8 (optional), stamp ();
and CACHE/<sequence>/index.json: {"version", "fingerprint", "source", "grid", "samples": [indices]}.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from gsat.data.frame import DataError, Sample
from gsat.data.kitti import atomic_write_bytes, atomic_write_text

INDEX_FILE = "index.json"
CACHE_VERSION = 1


def sample_path(cache: Path, sequence: str, index: int) -> Path:
    """Where sample `index` of `sequence` lives in a cache."""
    return Path(cache) / sequence / f"{index:06d}.npz"


def save_sample(path: Path, sample: Sample, supervision: np.ndarray, bev_labels: np.ndarray | None) -> None:
    """Write one sample (and its precomputed grids) atomically as an npz.

    Uncompressed: LiDAR floats deflate by only ~13 %, and inflating them cost ~5 ms per sample, a sixth
    of a training step at 160 x 160 on 2 cores. Compressed caches of earlier versions still load.
    """
    arrays = {
        "points": np.asarray(sample.points, np.float32),
        "traj": np.asarray(sample.traj, np.float32).reshape(-1, 4),
        "tau": np.asarray(sample.tau, np.float32),
        "supervision": np.asarray(supervision, np.float32),
        "stamp": np.float64(sample.stamp),
    }
    if sample.semantic is not None:
        arrays["semantic"] = np.asarray(sample.semantic, np.uint16)
    if bev_labels is not None:
        arrays["bev_labels"] = np.asarray(bev_labels, np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(Path(path), buf.getvalue())


def load_sample_arrays(path: Path) -> dict[str, np.ndarray]:
    """All arrays of a cached sample."""
    path = Path(path)
    try:
        with np.load(path) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError) as exc:
        raise DataError(f"{path}: cannot read cached sample ({exc}); run `gsat prepare` again") from exc


def load_sample(path: Path, sequence: str = "") -> Sample:
    """A cached sample as a `Sample`."""
    path = Path(path)
    arr = load_sample_arrays(path)
    for key in ("points", "traj", "tau"):
        if key not in arr:
            raise DataError(f"{path}: cached sample lacks '{key}'; run `gsat prepare` again")
    return Sample(
        points=arr["points"], traj=arr["traj"], tau=arr["tau"], semantic=arr.get("semantic"),
        sequence=sequence or path.parent.name, index=int(path.stem), stamp=float(arr.get("stamp", 0.0)),
    )


def read_index(cache: Path, sequence: str) -> dict | None:
    """The index of a cached sequence, or None when absent or unreadable."""
    path = Path(cache) / sequence / INDEX_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def write_index(cache: Path, sequence: str, index: dict) -> None:
    """Write a sequence's index atomically (last, so an interrupted prepare is redone)."""
    atomic_write_text(Path(cache) / sequence / INDEX_FILE, json.dumps(index, indent=1))


def list_cached(cache: Path, sequences: list[str]) -> list[Path]:
    """Sample files of the given cached sequences, in order; error naming what is missing."""
    cache = Path(cache)
    out: list[Path] = []
    for seq in sequences:
        index = read_index(cache, seq)
        if index is None:
            known = sorted(p.name for p in cache.iterdir() if (p / INDEX_FILE).is_file()) if cache.is_dir() else []
            raise DataError(
                f"{cache / seq / INDEX_FILE}: sequence '{seq}' is not prepared "
                f"(prepared: {', '.join(known) or 'none'}); run `gsat prepare`"
            )
        out += [sample_path(cache, seq, i) for i in index["samples"]]
    return out
