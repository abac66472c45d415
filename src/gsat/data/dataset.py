"""Torch dataset over cached samples: load, (train only) augment, pillarize, rasterise G, BEV labels.

Every random choice of a sample is drawn from a generator seeded by (seed, epoch, index), so a sample's
pillars and augmentation depend neither on the number of DataLoader workers, nor on the rank in DDP,
nor on whether the run was resumed. The epoch reaches persistent workers through the sampler: indices
are `(epoch, index)` pairs (see `EpochSampler`), never through mutable dataset state. The one exception
is a cache: the pitch augmentation's ground check of each raw scan, seeded by (seed, index) alone.

Also here: `ensure_cache` (a folder dataset -> a sample cache, unless `--data` already is one) and
`synthetic_drive` (a tiny folder dataset: flat ground, box obstacles, a straight drive) for tests and
benchmarks.
"""

from __future__ import annotations

import ctypes
import logging
import math
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from torch.utils.data import Dataset, Sampler

from gsat.augment import AugmentParams, GroundCheck, augment, ground_check
from gsat.batching import BatchItem
from gsat.bev import Grid, crop_points, pillar_points, project_labels
from gsat.data.frame import DataError, Frame
from gsat.data.kitti import write_sequence
from gsat.data.ontology import Ontology
from gsat.data.samples import INDEX_FILE, list_cached, read_index
from gsat.supervision import SupervisionParams, supervision_grid
from gsat.synthetic_obstacles import SYNTHETIC_OBSTACLE, ObstacleParams, add_obstacles, obstacle_params

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- parameters


GROUND_STREAM = 7  # tag of the ground checks' generators (seed, GROUND_STREAM, index)


@dataclass(frozen=True)
class SampleParams:
    """Plain arguments of sample preparation (see `sample_params`)."""

    grid: Grid  # training / model grid
    z_min: float = -2.0  # [m] crop, levelled frame
    z_max: float = 2.0  # [m]
    max_points: int = 32  # M points per pillar
    pillar_seed: int = 0  # seed of the pillar subsets
    ground_radius: float = 0.0  # [m] > 0: the 8th point feature, height above the local ground
    permeability: bool = False  # the pillars' ray permeability as a further point feature
    slope_radius: float = 0.0  # [m] > 0: the pillars' local ground slope as a further point feature
    overhang_height: float = 0.0  # [m] > 0: points this far above their local ground are dropped
    overhang_radius: float = 0.45  # [m] half-width of that local ground's window
    footprint_length: float = 1.2  # [m]
    footprint_width: float = 1.0  # [m]
    augment: AugmentParams | None = None  # None: no augmentation (validation, hypersphere passes, evaluation)
    obstacles: ObstacleParams | None = None  # synthetic obstacles of training samples; None: none
    labels: bool = True  # attach BEV labels (0/1/2) when the sample has semantic points
    seed: int = 0  # run seed (augmentation and pillar subsets of training samples)


def sample_params(cfg, grid: Grid, train: bool, labels: bool = True, seed: int | None = None) -> SampleParams:
    """Factory: sample parameters from a `Config`; `train` switches the augmentations on."""
    from gsat.augment import augment_params

    aug = augment_params(cfg.augment) if train else None
    if aug is not None and not (aug.flip or aug.yaw or aug.pitch):
        aug = None  # Table II "w/o augmentation": the same samples as validation, no draws
    obstacles = obstacle_params(cfg.augment) if train else None
    return SampleParams(
        grid=grid, z_min=cfg.grid.z_min, z_max=cfg.grid.z_max, max_points=cfg.pillars.max_points,
        pillar_seed=cfg.pillars.seed, ground_radius=cfg.model.ground_radius, permeability=cfg.model.permeability,
        slope_radius=cfg.model.slope_radius, overhang_height=cfg.pillars.overhang_height,
        overhang_radius=cfg.pillars.overhang_radius,
        footprint_length=cfg.supervision.footprint_length, footprint_width=cfg.supervision.footprint_width,
        augment=aug, obstacles=obstacles, labels=labels,
        seed=cfg.train.seed if seed is None else int(seed),
    )


def model_grid(cfg) -> Grid:
    """The training / model grid of a `Config` (`grid` section)."""
    return Grid.centered(cfg.grid.length_x, cfg.grid.length_y, cfg.grid.resolution)


def grid_from_dict(values: dict) -> Grid:
    """A `Grid` from its dataclass dict (index.json, checkpoints)."""
    return Grid(float(values["x_min"]), float(values["y_min"]), float(values["resolution"]), int(values["nx"]),
                int(values["ny"]))


# ----------------------------------------------------------------------------- dataset


@dataclass
class EvalItem(BatchItem):
    """A `BatchItem` with the semantic classes present in each cell (per-class breakdowns of evaluation)."""

    cell_classes: np.ndarray | None = None  # (C, 2) int64 unique [linear cell ix * ny + iy, semantic id]


def cell_class_pairs(points: np.ndarray, semantic: np.ndarray, grid: Grid, keep: np.ndarray) -> np.ndarray:
    """Unique (C, 2) int64 [linear cell, semantic id] of the points (N, >=2) selected by keep (N,) bool."""
    ix, iy, inside = grid.cell_index(points)
    keep = keep & inside
    key = (ix[keep] * grid.ny + iy[keep]) << 16 | semantic[keep].astype(np.int64)
    key = np.unique(key)
    return np.stack([key >> 16, key & 0xFFFF], axis=1)


class SampleDataset(Dataset):
    """Cached samples of some sequences as `BatchItem`s; index with `i` or `(epoch, i)`.

    Training samples (params.augment set) are augmented and re-rasterised every epoch. Other samples
    reuse the cached supervision grid and BEV labels when the cache was built on the same grid
    (else they are recomputed from the trajectory and the semantic points).
    """

    def __init__(self, cache: Path, sequences: Sequence[str], params: SampleParams, ontology: Ontology | None = None,
                 class_cells: bool = False):
        self.cache = Path(cache)
        self.class_cells = class_cells  # return `EvalItem`s (semantic samples, no augmentation)
        self.sequences = list(sequences)
        self.params = params
        self.files = list_cached(self.cache, self.sequences)  # error naming the missing index.json
        if not self.files:
            raise DataError(f"{self.cache}: sequences {', '.join(self.sequences)} hold no samples")
        self.lut = (ontology or Ontology()).lut()
        same = {}
        for seq in self.sequences:
            index = read_index(self.cache, seq) or {}
            g = index.get("grid")
            same[seq] = g is not None and grid_from_dict(g) == params.grid
            if g is not None and not same[seq]:
                cached = grid_from_dict(g)
                log.info("%s: cache grid %s differs from the training grid %s; rasterising G and labels again",
                         self.cache / seq / INDEX_FILE, cached, params.grid)
                if max(cached.x_max, cached.y_max) < max(params.grid.x_max, params.grid.y_max) - 1e-6:
                    log.warning("%s: cache was prepared for a smaller grid (%.1f m); points beyond it are missing. "
                                "Run `gsat prepare --force` with the training grid", self.cache / seq, cached.x_max)
        self.cached_grids = np.array([same[f.parent.name] for f in self.files])  # (S,) cached G/labels usable
        self.grounds: dict[int, GroundCheck] = {}  # sample -> ground check of its raw scan (pitch), filled on use

    def __len__(self) -> int:
        return len(self.files)

    def sequence_of(self, i: int) -> str:
        """Sequence name of sample i."""
        return self.files[i].parent.name

    def scan_index(self, i: int) -> int:
        """Scan index (in its sequence) of sample i."""
        return int(self.files[i].stem)

    def _load(self, i: int, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
        path = self.files[i]
        try:
            with np.load(path) as z:  # members are read only when accessed
                return {k: z[k] for k in keys if k in z.files}
        except (OSError, ValueError, EOFError) as exc:
            raise DataError(f"{path}: cannot read cached sample ({exc}); run `gsat prepare --force`") from exc

    def ground(self, i: int, points: np.ndarray) -> GroundCheck | None:
        """The pitch augmentation's ground check of sample i's raw scan (N, >=3): RANSAC once per scan and
        process (seeded by the run's seed and i), not once per epoch (~1.3 ms of ~9 ms per sample); None
        without the pitch augmentation."""
        if self.params.augment is None or not self.params.augment.pitch:
            return None
        if i not in self.grounds:
            rng = np.random.default_rng([self.params.seed, GROUND_STREAM, i])
            self.grounds[i] = ground_check(points, rng, self.params.augment)
        return self.grounds[i]

    def __getitem__(self, key: int | tuple[int, int]) -> BatchItem:
        epoch, i = key if isinstance(key, tuple) else (0, key)
        p = self.params
        train = p.augment is not None or p.obstacles is not None
        use_cache = not train and bool(self.cached_grids[i])
        keys = ("points", "traj", "tau")
        if p.labels:
            keys += ("bev_labels",) if use_cache else ("semantic",)
        if use_cache:
            keys += ("supervision",)
        if self.class_cells:
            keys += ("semantic",)
        arr = self._load(i, keys)
        for k in ("points", "traj", "tau"):
            if k not in arr:
                raise DataError(f"{self.files[i]}: cached sample lacks '{k}'; run `gsat prepare --force`")
        points, traj = arr["points"], arr["traj"]  # (N, 4), (K, 4) levelled frame [m, rad]
        if train:
            seq = np.random.SeedSequence([p.seed, p.pillar_seed, epoch, i])
            aug_seed, pil_seed, obs_seed = seq.spawn(3)  # fixed order: the streams do not depend on the options
            aug_rng, pil_rng = np.random.default_rng(aug_seed), np.random.default_rng(pil_seed)
            if p.augment is not None:
                points, traj, _ = augment(points, traj, aug_rng, p.augment, self.ground(i, points))
        else:
            pil_rng = np.random.default_rng([p.pillar_seed, i])  # the same pillars every pass
        if use_cache:
            g = arr["supervision"]  # (nx, ny) float32, -1 unvisited
        else:
            g = supervision_grid(traj, arr["tau"], p.grid, p.footprint_length, p.footprint_width)
        if train and p.obstacles is not None:
            points, obstacle_cells = add_obstacles(points, g, p.grid, np.random.default_rng(obs_seed), p.obstacles)
            g = np.where(obstacle_cells, np.float32(SYNTHETIC_OBSTACLE), g)
        pillars = pillar_points(points, p.grid, p.z_min, p.z_max, p.max_points, pil_rng,
                                p.ground_radius, p.permeability, p.slope_radius,  # compact: (K, 7..10) in a batch
                                p.overhang_height, p.overhang_radius)
        labels = None
        if p.labels:
            if "bev_labels" in arr:
                labels = arr["bev_labels"]
            elif "semantic" in arr:
                inside = crop_points(points, p.grid, p.z_min, p.z_max)  # (N,) same crop as the pillars
                labels = project_labels(points[inside], self.lut[arr["semantic"][inside]], p.grid)
        if not self.class_cells:
            return BatchItem(pillars=pillars, supervision=g, labels=labels)
        pairs = None
        if "semantic" in arr:
            sem = arr["semantic"]
            keep = crop_points(points, p.grid, p.z_min, p.z_max) & (self.lut[sem] != 0)  # (N,) not ignored
            pairs = cell_class_pairs(points, sem, p.grid, keep)
        return EvalItem(pillars=pillars, supervision=g, labels=labels, cell_classes=pairs)


class EpochSampler(Sampler):
    """Yields `(epoch, index)` pairs from an inner sampler (e.g. a DistributedSampler); `set_epoch` forwards."""

    def __init__(self, inner: Sampler | Sequence[int]):
        self.inner = inner
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Epoch of the next iteration (also the inner sampler's, when it has `set_epoch`)."""
        self.epoch = int(epoch)
        if hasattr(self.inner, "set_epoch"):
            self.inner.set_epoch(self.epoch)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch = self.epoch
        return ((epoch, int(i)) for i in self.inner)

    def __len__(self) -> int:
        return len(self.inner)


# ----------------------------------------------------------------------------- worker threads


_BLAS_SETTERS = ("openblas_set_num_threads", "scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads")
_BLAS_GETTERS = ("openblas_get_num_threads", "scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads")


def _openblas_libraries() -> list[ctypes.CDLL]:
    """The OpenBLAS builds loaded in this process (numpy's and scipy's wheels bundle their own); Linux only."""
    try:
        with open("/proc/self/maps") as fh:
            paths = {line.split()[-1] for line in fh if "openblas" in line.lower()}
    except OSError:
        return []
    libs = []
    for path in sorted(paths):
        try:
            libs.append(ctypes.CDLL(path))  # already loaded: returns the same handle
        except OSError:
            continue
    return libs


def set_blas_threads(n: int) -> int | None:
    """Set the thread count of every loaded OpenBLAS; returns the previous count (None when none was found).

    The augmentations and pillarization multiply (N, 3) point arrays; on a busy 2-core machine a
    multi-threaded OpenBLAS call waits for a descheduled thread (0.2 ms becomes 15 ms), so data loading
    runs it single-threaded, as torch does for its own intra-op pool in DataLoader workers.
    """
    previous = None
    for lib in _openblas_libraries():
        get = next((getattr(lib, g) for g in _BLAS_GETTERS if hasattr(lib, g)), None)
        put = next((getattr(lib, g) for g in _BLAS_SETTERS if hasattr(lib, g)), None)
        if get is not None and previous is None:
            previous = int(get())
        if put is not None:
            put(int(n))
    return previous


def worker_init(worker_id: int) -> None:
    """DataLoader `worker_init_fn`: single-threaded BLAS in data workers."""
    set_blas_threads(1)


# ----------------------------------------------------------------------------- cache


def is_cache(path: Path, sequences: Sequence[str]) -> bool:
    """True when `path` holds a prepared cache of every sequence (`<seq>/index.json`)."""
    return all((Path(path) / s / INDEX_FILE).is_file() for s in sequences)


def warn_supervision_mismatch(cache: Path, sequences: Sequence[str], wanted: dict) -> list[str]:
    """Warn (and return the messages) for each cached sequence prepared with other supervision settings.

    A cache given as --data is used as it is: its G and trajectories were made when it was prepared. A
    setting the cache does not record was added to gsat after it was prepared: the cache has its default.
    """
    defaults = asdict(SupervisionParams())
    messages = []
    for s in dict.fromkeys(sequences):
        stored = (read_index(cache, s) or {}).get("supervision")
        if stored is None:
            msg = (f"{cache / s / INDEX_FILE}: prepared by an older gsat that did not record its supervision "
                   "settings (before the 15 s trajectory window); run `gsat prepare --force` to rebuild it")
        else:
            stored = {**defaults, **stored}
            diff = {k: (stored.get(k), v) for k, v in wanted.items() if stored.get(k) != v}
            if not diff:
                continue
            msg = (f"{cache / s / INDEX_FILE}: prepared with other supervision settings ("
                   + ", ".join(f"{k} {a!r} in the cache, {b!r} in the config" for k, (a, b) in diff.items())
                   + "); the cache's are used, run `gsat prepare --force` to rebuild it")
        log.warning(msg)
        messages.append(msg)
    return messages


def ensure_cache(data: Path, sequences: Sequence[str], cache: Path, cfg, progress: bool = True) -> Path:
    """`data` itself when it is a cache of the sequences, else `gsat prepare` of the folder dataset into `cache`."""
    from gsat.data.ontology import load_ontology
    from gsat.data.prepare import prepare
    from gsat.supervision import supervision_params

    data = Path(data)
    if is_cache(data, sequences):
        warn_supervision_mismatch(data, sequences, asdict(supervision_params(cfg.supervision)))
        return data
    if not data.exists():
        raise DataError(f"{data}: no such dataset or cache folder")
    log.info("%s is not a sample cache of %s: preparing it into %s", data, ",".join(sequences), cache)
    prepare(data, list(sequences), Path(cache), model_grid(cfg), (cfg.grid.z_min, cfg.grid.z_max),
            supervision_params(cfg.supervision), load_ontology(cfg.data.ontology), cfg.supervision.drop_near_points,
            progress=progress)
    return Path(cache)


# ----------------------------------------------------------------------------- synthetic data


DIRT, GRASS, OBJECT = 1, 3, 9  # RELLIS-3D ids: normal, normal, anomalous


def synthetic_drive(
    root: Path, sequence: str = "00", frames: int = 12, points: int = 3000, extent: float = 8.0,
    boxes: int = 8, seed: int = 0, speed: float = 1.0, period: float = 0.3, heading: float = 0.0,
    sensor_height: float = 1.0,
) -> Path:
    """Write a folder sequence of a straight drive over flat ground with box obstacles; returns its folder.

    World: ground z = 0 (dirt, grass where y > 2 m), `boxes` axis-aligned boxes (class object, 0.6-1.2 m
    high) kept clear of the driven lane |y| < 1.5 m. The sensor, `sensor_height` [m] above the ground,
    drives along `heading` [rad] at `speed` [m/s], one scan every `period` [s] (commanded = measured
    speed, tau ~ 0.98). Each scan holds `points` points within `extent` [m]: range uniform in
    [0.5, extent] (LiDAR-like density ~ 1/r), 20 % of them on the boxes in range.
    """
    rng = np.random.default_rng(seed)
    length = speed * period * frames + extent
    side = rng.choice([-1, 1], boxes) * rng.uniform(2.0, extent, boxes)  # (B,) lateral offsets [m]
    centre = np.c_[rng.uniform(-extent / 2, length, boxes), side]  # (B, 2) lane frame [m]
    half = rng.uniform(0.2, 0.6, (boxes, 2))  # (B, 2) half sizes [m]
    top = rng.uniform(0.6, 1.2, boxes)  # (B,) heights [m]
    c, s = math.cos(heading), math.sin(heading)
    out = []
    for t in range(frames):
        pos = np.array([speed * period * t, 0.0])  # along the lane, lane frame
        n_box = int(0.2 * points)
        r = rng.uniform(0.5, extent, points - n_box)
        a = rng.uniform(-math.pi, math.pi, points - n_box)
        ground = np.c_[pos[0] + r * np.cos(a), r * np.sin(a), np.zeros(len(r))]  # lane frame
        near = np.flatnonzero(np.linalg.norm(centre - pos, axis=1) < extent)
        k = rng.choice(near, n_box) if len(near) else np.zeros(0, np.int64)
        u = rng.uniform(-1, 1, (len(k), 3))
        face = rng.integers(0, 3, len(k))  # push one coordinate to a face: x side, y side or top
        u[np.arange(len(k)), face] = np.sign(u[np.arange(len(k)), face])
        box = np.c_[centre[k] + u[:, :2] * half[k], (0.5 + 0.5 * u[:, 2]) * top[k]]
        xyz = np.r_[ground, box]  # (N, 3) lane frame
        cls = np.r_[np.where(ground[:, 1] > 2.0, GRASS, DIRT), np.full(len(box), OBJECT)].astype(np.uint32)
        # The sensor's axes are the lane's (world = R_z(heading) lane), so p_sensor = p_lane - sensor position.
        pts = xyz - np.r_[pos, sensor_height]  # (N, 3) sensor frame
        pose = np.eye(4)  # world <- sensor
        pose[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        pose[:3, 3] = [c * pos[0], s * pos[0], sensor_height]
        out.append(Frame(points=np.c_[pts, rng.random(len(pts))].astype(np.float32), pose=pose, stamp=period * t,
                         labels=cls, cmd_vel=np.array([speed, 0.0, 0.0]), meas_vel=np.array([speed, 0.0, 0.0])))
    return write_sequence(Path(root) / sequence, out)

