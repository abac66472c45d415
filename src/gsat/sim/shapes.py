"""Batched mesh primitives: unit templates deformed, scaled, rotated and placed for K instances at once.

A `Part` holds triangles of K instances of one shape: vertices (K, V, 3) [m] in the world frame and
template faces (F, 3); `Part.flat()` gives the concatenated mesh with the owner instance of each face.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import trimesh


@dataclass
class Part:
    """K instances of one template: vertices (K, V, 3) float64 [m], faces (F, 3) int64 into V."""

    vertices: np.ndarray
    faces: np.ndarray

    def flat(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vertices (K*V, 3), faces (K*F, 3) and the instance (K*F,) of each face."""
        k, v, _ = self.vertices.shape
        faces = (self.faces[None, :, :] + (np.arange(k) * v)[:, None, None]).reshape(-1, 3)
        owner = np.repeat(np.arange(k), len(self.faces))
        return self.vertices.reshape(-1, 3), faces, owner


# ----------------------------------------------------------------------------- templates


@lru_cache(maxsize=8)
def sphere(subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: vertices (V, 3), faces (F, 3) pointing outwards."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


@lru_cache(maxsize=8)
def cylinder(sections: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Closed unit cylinder, radius 1, z from 0 to 1: vertices (2S + 2, 3), faces (4S, 3)."""
    a = 2 * np.pi * np.arange(sections) / sections
    ring = np.stack([np.cos(a), np.sin(a)], axis=1)
    v = np.concatenate([np.c_[ring, np.zeros(sections)], np.c_[ring, np.ones(sections)], [[0, 0, 0], [0, 0, 1]]])
    i = np.arange(sections)
    j = (i + 1) % sections
    s = sections
    side = np.concatenate([np.stack([i, j, s + j], 1), np.stack([i, s + j, s + i], 1)])
    bottom = np.stack([np.full(s, 2 * s), j, i], 1)
    top = np.stack([np.full(s, 2 * s + 1), s + i, s + j], 1)
    return v, np.concatenate([side, bottom, top]).astype(np.int64)


@lru_cache(maxsize=8)
def cone(sections: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Closed unit cone: base radius 1 at z = 0, apex at z = 1."""
    a = 2 * np.pi * np.arange(sections) / sections
    v = np.concatenate([np.c_[np.cos(a), np.sin(a), np.zeros(sections)], [[0, 0, 1], [0, 0, 0]]])
    i = np.arange(sections)
    j = (i + 1) % sections
    side = np.stack([i, j, np.full(sections, sections)], 1)
    base = np.stack([np.full(sections, sections + 1), j, i], 1)
    return v, np.concatenate([side, base]).astype(np.int64)


@lru_cache(maxsize=2)
def box() -> tuple[np.ndarray, np.ndarray]:
    """Unit cube [-0.5, 0.5]^3 with outward faces; vertex order: bit 0 = x, bit 1 = y, bit 2 = z."""
    v = np.array([[(i & 1) - 0.5, ((i >> 1) & 1) - 0.5, ((i >> 2) & 1) - 0.5] for i in range(8)])
    f = np.array(
        [
            [0, 2, 1],
            [1, 2, 3],
            [4, 5, 6],
            [5, 7, 6],  # z- z+
            [0, 1, 4],
            [1, 5, 4],
            [2, 6, 3],
            [3, 6, 7],  # y- y+
            [0, 4, 2],
            [2, 4, 6],
            [1, 3, 5],
            [3, 7, 5],  # x- x+
        ]
    )
    return v, f.astype(np.int64)


@lru_cache(maxsize=2)
def prism() -> tuple[np.ndarray, np.ndarray]:
    """Gable-roof prism: base [-0.5, 0.5]^2 at z = 0, ridge along x at z = 1."""
    v = np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0], [-0.5, 0, 1], [0.5, 0, 1]])
    f = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 5], [0, 5, 4], [3, 4, 5], [3, 5, 2], [0, 4, 3], [1, 2, 5]])
    return v.astype(np.float64), f.astype(np.int64)


# ----------------------------------------------------------------------------- transforms


def rot_z(yaw: np.ndarray) -> np.ndarray:
    """Rotations (K, 3, 3) about z by yaw (K,) [rad]."""
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def rot_y(pitch: np.ndarray) -> np.ndarray:
    """Rotations (K, 3, 3) about y by pitch (K,) [rad]."""
    c, s = np.cos(pitch), np.sin(pitch)
    z, o = np.zeros_like(pitch), np.ones_like(pitch)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def place(
    template: tuple[np.ndarray, np.ndarray],
    scale: np.ndarray,
    position: np.ndarray,
    yaw: np.ndarray | None = None,
    rotation: np.ndarray | None = None,
    deform: np.ndarray | None = None,
) -> Part:
    """K instances: template vertices * deform (K, V) * scale (K, 3), rotated, then moved to position (K, 3)."""
    v, f = template
    k = len(position)
    verts = np.broadcast_to(v, (k, *v.shape)).copy()  # (K, V, 3)
    if deform is not None:
        verts *= deform[:, :, None]
    verts *= np.asarray(scale, dtype=np.float64).reshape(k, 1, 3)
    rot = rotation if rotation is not None else rot_z(np.zeros(k) if yaw is None else np.asarray(yaw))
    verts = np.einsum("kij,kvj->kvi", rot, verts) + np.asarray(position).reshape(k, 1, 3)
    return Part(verts, f)


def radial_noise(
    rng: np.random.Generator,
    template: tuple[np.ndarray, np.ndarray],
    k: int,
    amplitude: float,
    waves: int = 5,
    frequency: tuple[float, float] = (1.5, 4.0),
) -> np.ndarray:
    """Radial factors (K, V): 1 + amplitude * a sum of random plane waves over the unit directions."""
    v = template[0] / np.maximum(np.linalg.norm(template[0], axis=1, keepdims=True), 1e-9)
    u = rng.standard_normal((k, waves, 3))
    u /= np.linalg.norm(u, axis=2, keepdims=True)
    freq = rng.uniform(*frequency, (k, waves, 1))
    phase = rng.uniform(0, 2 * np.pi, (k, waves, 1))
    waves_kv = np.sin(freq * np.einsum("kwj,vj->kwv", u, v) + phase)  # (K, W, V)
    return np.maximum(1.0 + amplitude * waves_kv.sum(axis=1) / np.sqrt(waves), 0.3)


def segment_boxes(p0: np.ndarray, p1: np.ndarray, half_width: float, half_height: float) -> Part:
    """Boxes (K) from p0 (K, 3) to p1 (K, 3), horizontal width and vertical height about the segment."""
    d = p1 - p0
    side = np.stack([-d[:, 1], d[:, 0], np.zeros(len(d))], 1)
    side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-9)
    up = np.array([0.0, 0.0, 1.0])
    corners = []
    for i in range(8):  # same vertex order as box(): bit 0 = along, bit 1 = side, bit 2 = up
        end = p1 if i & 1 else p0
        sy = (((i >> 1) & 1) - 0.5) * 2 * half_width
        sz = (((i >> 2) & 1) - 0.5) * 2 * half_height
        corners.append(end + sy * side + sz * up)
    return Part(np.stack(corners, axis=1), box()[1])
