"""Ouster OS1 LiDAR model: Embree ray casting, porous vegetation, noise, dropout, RELLIS-3D organization.

Organization (reproduced from the real RELLIS-3D scan `fixtures/rellis3d/000104.bin`): point
index = column * beams + beam, i.e. `points.reshape(columns, beams, 4)` is [column, beam]; beam 0 is
the top beam (+17.0 deg on the OS1-64); column c fires at azimuth -360 c / columns + offset[beam]
degrees (column 0 looks along +x, columns turn clockwise seen from above). A no-return is exactly
(0, 0, 0, 0) with label 0. Intensity is small like RELLIS-3D's raw / 65535 (about 1e-4 .. 1e-2).

Porous vegetation follows Beer-Lambert. Bushes and tree crowns are meshed shells: a ray entering
one through a front face draws a stopping depth d ~ Exp(density) [1/m]; if the next surface along
the ray is farther than d the ray returns from inside the foliage, otherwise it continues from that
surface. Surviving rays are re-cast from beyond their hit, all at once, for `porous_rounds` rounds.
Grass is a slab of the ground face's layer thickness h on the ground: a ray reaching the ground
crossed a chord h / |cos(incidence)| of grass and returns from inside it when d < chord (else from
the ground under the grass, also labelled grass).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh
from scipy.spatial.transform import Rotation

from gsat import usable_cores
from gsat.sim.config import LidarConfig
from gsat.sim.world import WorldMesh

PUDDLE = 31
EPS = 1e-3  # [m] re-cast rays start this far beyond their last hit
MIN_RAYS_PER_THREAD = 1024  # smaller batches are cast in the calling thread alone (~0.2 ms of rays or less)


def cast_threads() -> int:
    """Default ray-casting threads: the CPUs this process may use, at most 4."""
    return max(1, min(4, usable_cores()))

# Beam tables of the Ouster OS1-64 gen 1 of RELLIS-3D, measured from the real scan 000104.bin
# (elevation and azimuth offset per beam, top beam first) [deg].
OS1_64_ELEVATION = np.array(
    [
        17.024,
        16.401,
        15.841,
        15.277,
        14.819,
        14.226,
        13.665,
        13.12,
        12.668,
        12.1,
        11.543,
        10.996,
        10.55,
        9.981,
        9.434,
        8.882,
        8.449,
        7.888,
        7.341,
        6.794,
        6.356,
        5.789,
        5.253,
        4.701,
        4.261,
        3.712,
        3.158,
        2.614,
        2.17,
        1.618,
        1.071,
        0.52,
        0.076,
        -0.472,
        -1.022,
        -1.572,
        -2.018,
        -2.562,
        -3.111,
        -3.664,
        -4.106,
        -4.664,
        -5.199,
        -5.759,
        -6.212,
        -6.763,
        -7.307,
        -7.864,
        -8.307,
        -8.852,
        -9.403,
        -9.976,
        -10.422,
        -10.962,
        -11.523,
        -12.091,
        -12.553,
        -13.099,
        -13.656,
        -14.243,
        -14.709,
        -15.267,
        -15.836,
        -16.439,
    ]
)
OS1_64_AZIMUTH = np.array(
    [
        -3.02,
        -0.84,
        1.32,
        3.45,
        -3.01,
        -0.86,
        1.26,
        3.38,
        -3.01,
        -0.87,
        1.23,
        3.33,
        -3.02,
        -0.9,
        1.2,
        3.27,
        -3.03,
        -0.94,
        1.16,
        3.24,
        -3.05,
        -0.97,
        1.12,
        3.2,
        -3.07,
        -0.98,
        1.1,
        3.17,
        -3.09,
        -1.01,
        1.07,
        3.14,
        -3.13,
        -1.04,
        1.04,
        3.12,
        -3.15,
        -1.06,
        1.01,
        3.09,
        -3.18,
        -1.1,
        0.99,
        3.08,
        -3.2,
        -1.13,
        0.96,
        3.05,
        -3.25,
        -1.15,
        0.94,
        3.05,
        -3.32,
        -1.18,
        0.91,
        3.04,
        -3.35,
        -1.23,
        0.88,
        3.04,
        -3.41,
        -1.26,
        0.88,
        3.04,
    ]
)

# Relative reflectivity per class (scales the intensity).
REFLECTIVITY = np.full(256, 0.6, dtype=np.float32)
for _cid, _r in {
    1: 0.8,
    3: 1.0,
    4: 0.55,
    5: 0.6,
    8: 0.9,
    10: 0.35,
    12: 0.8,
    15: 0.5,
    17: 0.7,
    18: 0.45,
    19: 0.9,
    23: 0.9,
    27: 1.3,
    31: 0.25,
    33: 0.3,
    34: 0.7,
}.items():
    REFLECTIVITY[_cid] = _r


@dataclass(frozen=True)
class SensorModel:
    """Beam table and timing of a spinning LiDAR."""

    name: str
    elevation_deg: np.ndarray  # (B,) top beam first
    azimuth_offset_deg: np.ndarray  # (B,)
    columns: int
    period: float = 0.1  # [s] one revolution (10 Hz)

    @property
    def beams(self) -> int:
        """Number of beams B."""
        return len(self.elevation_deg)

    @cached_property
    def directions(self) -> np.ndarray:
        """Unit ray directions (W, B, 3) float64 in the sensor frame, [column, beam]."""
        col = np.arange(self.columns)[:, None]
        az = np.radians(-360.0 * col / self.columns + self.azimuth_offset_deg[None, :])  # (W, B)
        el = np.radians(np.broadcast_to(self.elevation_deg[None, :], az.shape))
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)

    @cached_property
    def directions_f32(self) -> np.ndarray:
        """`directions` as float32 (W, B, 3)."""
        return self.directions.astype(np.float32)

    @property
    def column_times(self) -> np.ndarray:
        """Firing time (W,) [s] of each column after the scan's stamp."""
        return np.arange(self.columns) * self.period / self.columns


def sensor_model(name: str = "os1-64", columns: int = 1024) -> SensorModel:
    """Ouster OS1-64 gen 1 (RELLIS-3D beam table) or OS1-32 gen 1 (+15.9 .. -16.9 deg, uniform)."""
    if columns not in (512, 1024, 2048):
        raise ValueError(f"columns must be 512, 1024 or 2048, got {columns}")
    if name == "os1-64":
        return SensorModel(name, OS1_64_ELEVATION.copy(), OS1_64_AZIMUTH.copy(), columns)
    if name == "os1-32":
        # Azimuth stagger: the OS1-64's four-beam pattern (an approximation for the 32-beam unit).
        return SensorModel(name, np.linspace(15.9, -16.9, 32), np.tile(OS1_64_AZIMUTH[:4], 8), columns)
    raise ValueError(f"unknown lidar {name!r} (known: os1-64, os1-32)")


class Raycaster:
    """Embree scene of a world mesh (built once) answering first-hit queries for ray batches.

    threads: a large batch is split into that many interleaved shares cast at once, one of them in the
    calling thread (Embree runs without the GIL); each ray's result does not depend on the split, so scans
    are identical for any count. None: `cast_threads()`.
    """

    def __init__(self, mesh: WorldMesh, threads: int | None = None):
        self.mesh = mesh
        self.threads = cast_threads() if threads is None else int(threads)
        if self.threads < 1:
            raise ValueError(f"Raycaster threads must be at least 1, got {threads}")
        self._pool: ThreadPoolExecutor | None = None
        self._pool_pid = -1
        v = mesh.vertices.astype(np.float64)
        self.origin = np.floor(v.min(axis=0))  # shift to keep float32 precision near the data
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(
            scene=self.scene, vertices=(v - self.origin).astype(np.float32), indices=mesh.faces.astype(np.int32)
        )

    def first_hit(self, origins: np.ndarray, dirs: np.ndarray, max_dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance t (N,) [m] (inf on a miss) and face (N,) (-1 on a miss) of rays (N, 3) from world origins."""
        return self.first_hit_local(origins - self.origin, dirs, max_dist)

    def first_hit_local(
        self, origins: np.ndarray, dirs: np.ndarray, max_dist: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """`first_hit` for origins already shifted by `self.origin` (float32 in, float32 t out)."""
        t, face, _ = self.hit_with_cos(origins, dirs, max_dist)
        return t, face

    def hit_with_cos(
        self, origins: np.ndarray, dirs: np.ndarray, max_dist: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """t (N,), face (N,) and the signed cosine (N,) between ray and face normal (< 0: front face)."""
        n = len(origins)
        if n == 0:
            return np.zeros(0, np.float32), np.zeros(0, np.int64), np.zeros(0, np.float32)
        k = min(self.threads, n // MIN_RAYS_PER_THREAD)
        if k < 2:
            return self._cast(origins, dirs, max_dist)
        # Ray i goes to thread i % k: neighbouring rays cost alike, so the threads finish together
        # (contiguous halves of a scan can differ twofold: open sky on one side, a slope on the other).
        pool = self._executor()
        futures = [pool.submit(self._cast, origins[i::k], dirs[i::k], max_dist[i::k]) for i in range(1, k)]
        t = np.empty(n, np.float32)
        face = np.empty(n, np.int64)
        cos = np.empty(n, np.float32)
        t[::k], face[::k], cos[::k] = self._cast(origins[::k], dirs[::k], max_dist[::k])  # share 0 here
        for i, f in enumerate(futures, start=1):
            t[i::k], face[i::k], cos[i::k] = f.result()
        return t, face, cos

    def _executor(self) -> ThreadPoolExecutor:
        """The caster's thread pool, made anew in a forked child (a pool's threads do not survive a fork)."""
        if self._pool is None or self._pool_pid != os.getpid():
            self._pool = ThreadPoolExecutor(self.threads - 1, thread_name_prefix="raycast")
            self._pool_pid = os.getpid()
        return self._pool

    def _cast(self, origins: np.ndarray, dirs: np.ndarray, max_dist: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`hit_with_cos` in the calling thread."""
        d = np.ascontiguousarray(dirs, dtype=np.float32)
        res = self.scene.run(
            np.ascontiguousarray(origins, dtype=np.float32),
            d,
            dists=np.array(max_dist, dtype=np.float32),  # a copy: Embree writes the hit distances into it
            output=1,
        )
        face = res["primID"].astype(np.int64)
        miss = res["geomID"] < 0
        face[miss] = -1
        t = res["tfar"]
        t[miss] = np.inf
        ng = res["Ng"]  # (N, 3) geometric normal, unnormalized: cross(v1 - v0, v2 - v0) (outward faces)
        cos = np.einsum("ij,ij->i", ng, d) / np.maximum(np.sqrt(np.einsum("ij,ij->i", ng, ng)), 1e-20)
        return t, face, cos


@dataclass
class Scan:
    """One organized scan: points (W*B, 4) float32 in the sensor frame and labels (W*B,) uint32."""

    points: np.ndarray
    labels: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """Mask (W*B,) of returns."""
        return ~(self.points[:, :3] == 0).all(axis=1)


def trace(
    caster: Raycaster,
    origins: np.ndarray,
    dirs: np.ndarray,
    max_range: float,
    rounds: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Range (N,) [m] (inf: no return), face (N,) and incidence cosine (N,) of rays through porous media.

    origins (N, 3) world frame, dirs (N, 3) unit vectors. Rays inside foliage are cast no farther
    than their stopping depth, so that the re-casting rounds stay cheap.
    """
    n = len(origins)
    dens = caster.mesh.density
    org = np.ascontiguousarray(origins - caster.origin, dtype=np.float32)  # (N, 3) scene frame
    dirs = np.ascontiguousarray(dirs, dtype=np.float32)
    # Round 1 on all rays with whole-array operations.
    t, face, cos = caster.hit_with_cos(org, dirs, np.full(n, max_range, np.float32))
    hit = face >= 0
    porous = hit & (dens[np.maximum(face, 0)] > 0)
    solid = hit & ~porous
    out_t = np.where(solid, t, np.float32(np.inf))
    out_face = np.where(solid, face, -1)
    out_cos = np.abs(cos).astype(np.float32)
    travelled = np.zeros(n, dtype=np.float32)  # [m] from the sensor to org
    in_med = np.zeros(n, dtype=bool)
    med_face = np.full(n, -1, dtype=np.int64)
    depth = np.full(n, np.inf, dtype=np.float32)  # [m] stopping depth left inside the current foliage
    alive = np.flatnonzero(porous)
    t, face, cos = t[alive], face[alive], cos[alive]
    for r in range(rounds):
        a = alive
        if r > 0:
            if len(a) == 0:
                break
            reach = np.minimum(max_range - travelled[a], depth[a] + EPS)
            t, face, cos = caster.hit_with_cos(org[a], dirs[a], np.maximum(reach, EPS))
            # Returns from inside foliage: the stopping depth comes before the next surface.
            stop_med = in_med[a] & (depth[a] < t)
            sm = a[stop_med]
            out_t[sm] = travelled[sm] + depth[sm]
            out_face[sm] = med_face[sm]
            out_cos[sm] = 0.6
            go = ~stop_med & np.isfinite(t)
            a, t, face, cos = a[go], t[go], face[go], cos[go]
            depth[a] -= t
            porous = dens[face] > 0
            solid = ~porous
            s = a[solid]
            out_t[s] = travelled[s] + t[solid]
            out_face[s] = face[solid]
            out_cos[s] = np.abs(cos[solid])
            a, t, face, cos = a[porous], t[porous], face[porous], cos[porous]
        # a: rays at a porous face; entering foliage through a front face, leaving through a back face.
        front = cos < 0
        in_med[a] = front
        pf = a[front]
        med_face[pf] = face[front]
        depth[pf] = rng.standard_exponential(len(pf), dtype=np.float32) / dens[face[front]]
        depth[a[~front]] = np.inf
        step = t + EPS
        org[a] += dirs[a] * step[:, None]
        travelled[a] += step
        alive = a
    # Rays still inside foliage after the last round return from where they are.
    last = alive[in_med[alive]]
    out_t[last] = travelled[last]
    out_face[last] = med_face[last]
    out_cos[last] = 0.6
    # Grass: a porous slab of the face's layer thickness on the ground; chord = layer / |cos|.
    ground = np.flatnonzero(out_face >= 0)
    ground = ground[caster.mesh.layer[out_face[ground]] > 0]
    if len(ground):
        chord = np.minimum(caster.mesh.layer[out_face[ground]] / np.maximum(out_cos[ground], 1e-3), 20.0)
        stop = rng.standard_exponential(len(ground), dtype=np.float32) / np.float32(caster.mesh.layer_density)
        inside = stop < chord
        g = ground[inside]
        out_t[g] = np.maximum(out_t[g] - chord[inside] + stop[inside], EPS)
        out_cos[g] = 0.6
    return out_t, out_face, out_cos


def column_poses(pose0: np.ndarray, pose1: np.ndarray | None, sensor: SensorModel) -> tuple[np.ndarray, np.ndarray]:
    """Sensor rotations (W, 3, 3) and positions (W, 3) at the columns' firing times (world <- sensor)."""
    w = sensor.columns
    if pose1 is None:
        return np.broadcast_to(pose0[:3, :3], (w, 3, 3)), np.broadcast_to(pose0[:3, 3], (w, 3))
    s = sensor.column_times / sensor.period  # (W,) in [0, 1)
    return slerp_rotations(pose0[:3, :3], pose1[:3, :3], s), pose0[:3, 3] + s[:, None] * (pose1[:3, 3] - pose0[:3, 3])


def slerp_rotations(r0: np.ndarray, r1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Rotations (S, 3, 3) r0 exp(s log(r0^T r1)) at fractions s (S,): the geodesic from r0 to r1 (= scipy's Slerp).

    One axis-angle of the relative rotation, then Rodrigues' formula for all fractions as arrays (scipy's
    `Slerp` of 512 columns: ~0.5 ms a scan; this a quarter of it).
    """
    r0 = Rotation.from_matrix(r0).as_matrix()  # orthonormalized, as Slerp's quaternions are
    omega = Rotation.from_matrix(r0.T @ r1).as_rotvec()  # (3,) [rad]
    angle = float(np.linalg.norm(omega))
    if angle < 1e-12:
        return np.broadcast_to(r0, (len(s), 3, 3)).copy()
    kx, ky, kz = omega / angle
    k = np.array([[0.0, -kz, ky], [kz, 0.0, -kx], [-ky, kx, 0.0]])  # (3, 3) cross-product matrix of the axis
    a = np.asarray(s, dtype=np.float64)[:, None, None] * angle  # (S, 1, 1)
    r0k = r0 @ k
    return r0 + np.sin(a) * r0k + (1.0 - np.cos(a)) * (r0k @ k)  # r0 (I + sin a K + (1 - cos a) K^2)


def simulate_scan(
    caster: Raycaster,
    sensor: SensorModel,
    pose0: np.ndarray,
    pose1: np.ndarray | None,
    cfg: LidarConfig,
    rng: np.random.Generator,
) -> Scan:
    """One organized scan from the sensor pose at the stamp (pose0) moving to pose1 over the revolution."""
    rots, pos = column_poses(pose0, pose1 if cfg.motion_distortion else None, sensor)
    local = sensor.directions  # (W, B, 3)
    dirs = np.matmul(local, np.transpose(rots, (0, 2, 1))).reshape(-1, 3)  # (N, 3) world frame
    origins = np.repeat(pos, sensor.beams, axis=0)  # (N, 3)
    t, face, cos = trace(caster, origins, dirs, cfg.range_max, cfg.porous_rounds, rng)
    n = len(t)
    hit = np.flatnonzero(np.isfinite(t))
    fh = face[hit]
    cls = caster.mesh.cls[fh]
    r = t[hit] + np.float32(cfg.range_noise) * rng.standard_normal(len(hit), dtype=np.float32)  # [m]
    p_drop = (
        cfg.dropout
        + cfg.far_dropout * np.clip((r - 40.0) / (cfg.range_max - 40.0), 0.0, 1.0)
        + cfg.grazing_dropout * (cos[hit] < 0.05)
        + cfg.puddle_dropout * (cls == PUDDLE)
    )
    ok = (r >= cfg.range_min) & (r <= cfg.range_max) & (rng.random(len(hit), dtype=np.float32) >= p_drop)
    keep, r, cls, fk = hit[ok], r[ok], cls[ok], fh[ok]
    pts = np.zeros((n, 4), dtype=np.float32)
    pts[keep, :3] = sensor.directions_f32.reshape(-1, 3)[keep] * r[:, None]
    inten = (
        REFLECTIVITY[cls]
        * (0.25 + 0.75 * cos[keep])
        * 0.016
        / (1.0 + (r / 10.0) ** 2)
        * np.exp(np.float32(cfg.intensity_noise) * rng.standard_normal(len(r), dtype=np.float32))
    )
    pts[keep, 3] = np.clip(inten, 1e-5, 1.0)
    labels = np.zeros(n, dtype=np.uint32)
    labels[keep] = (caster.mesh.instance[fk].astype(np.uint32) << 16) | cls.astype(np.uint32)
    return Scan(points=pts, labels=labels)
