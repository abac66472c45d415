"""Objects of a world: trees, bushes, rocks, logs, fences, poles, buildings, barriers, vehicles, persons.

Every object has a RELLIS-3D class and a unique instance id (terrain: instance 0). Vegetation
(tree crowns, bushes) is porous to LiDAR rays: its faces carry an extinction density [1/m].
Shapes are built in batches (gsat.sim.shapes), positions come from gsat.sim.placement.
"""

from __future__ import annotations

import numpy as np

from gsat.sim.config import ObjectsConfig
from gsat.sim.noise import rng_for
from gsat.sim.placement import (
    HIGH_BUSH,
    KINDS,
    LOW_BUSH,
    SOLID,
    Objects,
    Placer,
    ground,
    scaled_count,
    trail_frame,
    valid,
)
from gsat.sim.shapes import box, cone, cylinder, place, prism, radial_noise, rot_y, rot_z, segment_boxes, sphere
from gsat.sim.terrain import Terrain

__all__ = ["HIGH_BUSH", "KINDS", "LOW_BUSH", "SOLID", "Objects", "build_objects"]

TREE, POLE, VEHICLE, BUILDING, LOG, PERSON, FENCE, BUSH, BARRIER, RUBBLE = 4, 5, 8, 12, 15, 17, 18, 19, 27, 34
LOW_BUSH_MAX = 0.6  # [m] bushes below this height are "low" (paper Sec. VI-A)
CROWN_DENSITY, LOW_BUSH_DENSITY, HIGH_BUSH_DENSITY = 1.6, 1.3, 1.6  # [1/m] extinction of the foliage


# ----------------------------------------------------------------------------- kinds


def add_trees(o: Objects, p: Placer, rng: np.random.Generator, n: int, cfg: ObjectsConfig) -> None:
    """Trees: trunk cylinder (solid) and a porous crown (blob or cone), some in groves."""
    if n == 0:
        return
    conifer = rng.random(n) < cfg.conifer_share
    crown_r = np.where(conifer, rng.uniform(1.0, 2.2, n), rng.uniform(1.3, 3.0, n))
    trunk_r = rng.uniform(0.12, 0.32, n)
    height = np.where(conifer, rng.uniform(5.0, 12.0, n), rng.uniform(4.5, 10.0, n))
    occ = np.maximum(trunk_r + 0.4, 0.55 * crown_r)
    n_grove = int(round(0.5 * n)) if cfg.tree_groves else 0
    xy = np.full((n, 2), np.nan)
    if n_grove:
        centres = p.sample(p.beyond > 6.0, cfg.tree_groves)
        if len(centres):
            cand = centres[rng.integers(0, len(centres), 40 * n_grove)] + rng.normal(0, 6.0, (40 * n_grove, 2))
            g = p.t.grid
            inside = np.all(np.abs(cand) < g.nx * g.resolution / 2 - 2.0, axis=1)
            cand = cand[inside]
            b = p.beyond_at(cand)
            ok = b > p.clearance + 1.0
            cand = cand[ok]
            obj = np.arange(len(cand)) % n_grove
            taken = p.accept(cand, occ[obj], n_grove)
            xy[obj[taken]] = cand[taken]
    rest = ~valid(xy)
    xy[rest] = p.place(int(rest.sum()), occ[rest], np.maximum(trunk_r[rest], 0.5), cfg.near_trail_share)
    keep = valid(xy)
    xy, conifer, crown_r, trunk_r, height = xy[keep], conifer[keep], crown_r[keep], trunk_r[keep], height[keep]
    k = len(xy)
    if k == 0:
        return
    inst = o.new_instances(k)
    z = ground(p.t, xy) - 0.15
    lean = rot_z(rng.uniform(0, 2 * np.pi, k)) @ rot_y(np.radians(rng.uniform(0, 4, k)))
    crown_base = np.where(conifer, rng.uniform(1.2, 2.0, k), height - 1.6 * crown_r)
    crown_base = np.maximum(crown_base, 1.6)
    trunk_top = np.where(conifer, height * 0.85, crown_base + 0.6 * crown_r)
    o.add_part(place(cylinder(8), np.c_[trunk_r, trunk_r, trunk_top], np.c_[xy, z], rotation=lean), TREE, inst)
    top = np.einsum("kij,kj->ki", lean, np.c_[np.zeros((k, 2)), trunk_top])[:, :2] + xy  # crown above the top
    dec = ~conifer
    if dec.any():
        tmpl = sphere(2)
        rz = np.maximum(0.5 * (height[dec] - crown_base[dec]), 0.8)
        sc = np.c_[crown_r[dec], crown_r[dec] * rng.uniform(0.8, 1.15, dec.sum()), rz]
        pos = np.c_[top[dec], z[dec] + crown_base[dec] + rz]
        deform = radial_noise(rng, tmpl, int(dec.sum()), 0.18)
        o.add_part(
            place(tmpl, sc, pos, yaw=rng.uniform(0, 2 * np.pi, dec.sum()), deform=deform),
            TREE,
            inst[dec],
            CROWN_DENSITY,
        )
    if conifer.any():
        tmpl = cone(14)
        m = int(conifer.sum())
        sc = np.c_[crown_r[conifer], crown_r[conifer], height[conifer] - crown_base[conifer]]
        pos = np.c_[top[conifer], z[conifer] + crown_base[conifer]]
        deform = radial_noise(rng, tmpl, m, 0.08, frequency=(3.0, 6.0))
        o.add_part(
            place(tmpl, sc, pos, yaw=rng.uniform(0, 2 * np.pi, m), deform=deform), TREE, inst[conifer], CROWN_DENSITY
        )
    o.add_footprint(
        x=xy[:, 0],
        y=xy[:, 1],
        yaw=0.0,
        hx=trunk_r,
        hy=trunk_r,
        rect=False,
        profile=0.0,
        height=height,
        cls=TREE,
        instance=inst,
        veg=SOLID,
    )
    o.add_rows("tree", inst, TREE, xy[:, 0], xy[:, 1], z, 0.0, 2 * crown_r, 2 * trunk_r, height)


def add_bushes(
    o: Objects, xy: np.ndarray, radius: np.ndarray, height: np.ndarray, rng: np.random.Generator, terrain: Terrain
) -> None:
    """Porous bush blobs (flattened, noisy ellipsoids); low (< 0.6 m) or high by height."""
    keep = valid(xy)
    xy, radius, height = xy[keep], radius[keep], height[keep]
    k = len(xy)
    if k == 0:
        return
    inst = o.new_instances(k)
    tmpl = sphere(2)
    z = ground(terrain, xy)
    ry = radius * rng.uniform(0.7, 1.0, k)
    yaw = rng.uniform(0, 2 * np.pi, k)
    deform = radial_noise(rng, tmpl, k, 0.2, frequency=(1.5, 3.5))
    low = height < LOW_BUSH_MAX
    sc = np.c_[radius, ry, 0.58 * height]
    density = np.where(low, LOW_BUSH_DENSITY, HIGH_BUSH_DENSITY)
    o.add_part(place(tmpl, sc, np.c_[xy, z + 0.42 * height], yaw=yaw, deform=deform), BUSH, inst, density)
    o.add_footprint(
        x=xy[:, 0],
        y=xy[:, 1],
        yaw=yaw,
        hx=radius,
        hy=ry,
        rect=False,
        profile=4.0,
        height=height,
        cls=BUSH,
        instance=inst,
        veg=np.where(low, LOW_BUSH, HIGH_BUSH).astype(np.uint8),
    )
    o.add_rows(
        "bush_low", inst[low], BUSH, xy[low, 0], xy[low, 1], z[low], yaw[low], 2 * radius[low], 2 * ry[low], height[low]
    )
    o.add_rows(
        "bush_high",
        inst[~low],
        BUSH,
        xy[~low, 0],
        xy[~low, 1],
        z[~low],
        yaw[~low],
        2 * radius[~low],
        2 * ry[~low],
        height[~low],
    )


def add_low_bush_patches(o: Objects, p: Placer, rng: np.random.Generator, n_patch: int, per: int) -> None:
    """Patches of overlapping low bushes right beside the trails (legged robots walk through them)."""
    if n_patch == 0:
        return
    pr = rng.uniform(2.5, 5.0, n_patch)
    centres = p.place(n_patch, pr * 0.9, pr * 0.6 - p.clearance + 0.4, 1.0, near_width=2.0, extra=None)
    xy, rad, hgt = [], [], []
    for c, r in zip(centres, pr, strict=True):
        if not np.isfinite(c[0]):
            continue
        m = per
        a = rng.uniform(0, 2 * np.pi, m)
        d = r * np.sqrt(rng.uniform(0, 1, m))
        pts = c + np.c_[d * np.cos(a), d * np.sin(a)]
        rb = rng.uniform(0.35, 0.9, m)
        ok = p.beyond_at(pts) > 0.3 + 0.5 * rb
        xy.append(pts[ok])
        rad.append(rb[ok])
        hgt.append(rng.uniform(0.25, 0.55, m)[ok])
    if xy:
        add_bushes(o, np.concatenate(xy), np.concatenate(rad), np.concatenate(hgt), rng, p.t)


def add_rocks(o: Objects, p: Placer, rng: np.random.Generator, n: int, n_piles: int, cfg) -> None:
    """Irregular rocks 0.2-1.5 m and rubble piles of small rocks (one instance per pile)."""
    size = 0.2 + 1.3 * rng.uniform(0, 1, n) ** 1.8  # [m] largest extent
    xy = p.place(n, 0.5 * size, 0.5 * size, cfg.near_trail_share, allow_wet=False)
    keep = valid(xy)
    xy, size = xy[keep], size[keep]
    inst = o.new_instances(len(xy))
    owner = np.arange(len(xy))
    # Rubble piles: 6-14 small rocks around a centre, sharing the pile's instance.
    pile_c = p.place(n_piles, np.full(n_piles, 1.4), np.full(n_piles, 1.4), cfg.near_trail_share)
    pile_c = pile_c[valid(pile_c)]
    pile_inst = o.new_instances(len(pile_c))
    counts = rng.integers(6, 15, len(pile_c))
    pile_owner = np.repeat(np.arange(len(pile_c)), counts)
    a = rng.uniform(0, 2 * np.pi, len(pile_owner))
    d = 1.1 * np.sqrt(rng.uniform(0, 1, len(pile_owner)))
    pxy = pile_c[pile_owner] + np.c_[d * np.cos(a), d * np.sin(a)] if len(pile_c) else np.zeros((0, 2))
    psize = rng.uniform(0.15, 0.45, len(pile_owner))
    all_xy = np.concatenate([xy, pxy])
    all_size = np.concatenate([size, psize])
    all_inst = np.concatenate([inst[owner], pile_inst[pile_owner]]) if len(all_xy) else np.zeros(0, np.uint32)
    k = len(all_xy)
    if k == 0:
        return
    tmpl = sphere(2)
    aspect = np.c_[np.ones(k), rng.uniform(0.6, 1.0, k), rng.uniform(0.45, 0.8, k)]
    sc = 0.5 * all_size[:, None] * aspect
    z = ground(p.t, all_xy) + sc[:, 2] * rng.uniform(0.1, 0.4, k)
    yaw = rng.uniform(0, 2 * np.pi, k)
    tilt = rot_z(yaw) @ rot_y(np.radians(rng.uniform(-15, 15, k)))
    deform = radial_noise(rng, tmpl, k, 0.28, waves=7, frequency=(1.5, 5.0))
    o.add_part(place(tmpl, sc, np.c_[all_xy, z], rotation=tilt, deform=deform), RUBBLE, all_inst)
    top = z + sc[:, 2] * deform.max(axis=1) - ground(p.t, all_xy)
    o.add_footprint(
        x=all_xy[:, 0],
        y=all_xy[:, 1],
        yaw=yaw,
        hx=sc[:, 0] * 0.95,
        hy=sc[:, 1] * 0.95,
        rect=False,
        profile=2.0,
        height=np.maximum(top, 0.05),
        cls=RUBBLE,
        instance=all_inst,
        veg=SOLID,
    )
    o.add_rows("rock", inst, RUBBLE, xy[:, 0], xy[:, 1], z[: len(xy)], yaw[: len(xy)], size, size, top[: len(xy)])
    if len(pile_c):
        o.add_rows("rubble", pile_inst, RUBBLE, pile_c[:, 0], pile_c[:, 1], ground(p.t, pile_c), 0.0, 2.2, 2.2, 0.4)


def add_logs(o: Objects, p: Placer, rng: np.random.Generator, n: int, cfg) -> None:
    """Fallen logs: horizontal cylinders 1.5-6 m long lying on the ground."""
    length = rng.uniform(1.5, 6.0, n)
    radius = rng.uniform(0.12, 0.35, n)
    xy = p.place(n, 0.5 * length, 0.5 * length, cfg.near_trail_share)
    keep = valid(xy)
    xy, length, radius = xy[keep], length[keep], radius[keep]
    k = len(xy)
    if k == 0:
        return
    inst = o.new_instances(k)
    yaw = rng.uniform(0, 2 * np.pi, k)
    d = np.c_[np.cos(yaw), np.sin(yaw)]
    ends = np.concatenate([xy - 0.5 * length[:, None] * d, xy + 0.5 * length[:, None] * d])
    zg = ground(p.t, np.concatenate([xy, ends]))
    z = np.mean(np.stack([zg[:k], zg[k : 2 * k], zg[2 * k :]]), axis=0) + 0.7 * radius
    start = np.c_[xy - 0.5 * length[:, None] * d, z]
    rot = rot_z(yaw) @ rot_y(np.full(k, np.pi / 2))
    o.add_part(place(cylinder(10), np.c_[radius, radius, length], start, rotation=rot), LOG, inst)
    o.add_footprint(
        x=xy[:, 0],
        y=xy[:, 1],
        yaw=yaw,
        hx=0.5 * length,
        hy=radius,
        rect=True,
        profile=0.0,
        height=1.7 * radius,
        cls=LOG,
        instance=inst,
        veg=SOLID,
    )
    o.add_rows("log", inst, LOG, xy[:, 0], xy[:, 1], z, yaw, length, 2 * radius, 1.7 * radius)


def add_fences(o: Objects, p: Placer, rng: np.random.Generator, n: int, tries: int = 60) -> None:
    """Fence lines beside the trails: posts every 2.5 m and two rails, following the trail's curve."""
    spacing = 2.5
    placed = 0
    for _ in range(n * tries):
        if placed == n:
            break
        posts = _fence_posts(p, rng, spacing)
        if posts is None:
            continue
        placed += 1
        npost = len(posts)
        p.reserve(posts, np.full(npost, 1.0))
        inst = o.new_instances(1)
        zg = ground(p.t, posts)
        o.add_part(
            place(cylinder(6), np.tile([0.05, 0.05, 1.45], (npost, 1)), np.c_[posts, zg - 0.25]),
            FENCE,
            np.repeat(inst, npost),
        )
        for hz in (0.45, 1.0):
            a = np.c_[posts[:-1], zg[:-1] + hz]
            b = np.c_[posts[1:], zg[1:] + hz]
            o.add_part(segment_boxes(a, b, 0.02, 0.05), FENCE, np.repeat(inst, npost - 1))
        mid = 0.5 * (posts[:-1] + posts[1:])
        seg = posts[1:] - posts[:-1]
        o.add_footprint(
            x=mid[:, 0],
            y=mid[:, 1],
            yaw=np.arctan2(seg[:, 1], seg[:, 0]),
            hx=0.5 * np.linalg.norm(seg, axis=1),
            hy=0.05,
            rect=True,
            profile=0.0,
            height=1.2,
            cls=FENCE,
            instance=np.repeat(inst, npost - 1),
            veg=SOLID,
        )
        o.add_rows(
            "fence",
            inst,
            FENCE,
            posts[:1, 0],
            posts[:1, 1],
            zg[:1],
            0.0,
            float(np.linalg.norm(seg, axis=1).sum()),
            0.1,
            1.2,
        )


def _fence_posts(p: Placer, rng: np.random.Generator, spacing: float) -> np.ndarray | None:
    """Posts (P, 2) of one candidate fence line beside a random trail, or None if it does not fit."""
    t = p.t.trails[int(rng.integers(0, len(p.t.trails)))]
    length = rng.uniform(5.0, 30.0)
    npost = int(length / spacing) + 1
    step = int(spacing / 0.1)
    if len(t.points) < npost * step + 2:
        return None
    k0 = int(rng.integers(0, len(t.points) - npost * step))
    idx = k0 + step * np.arange(npost)
    tang = t.points[np.minimum(idx + 1, len(t.points) - 1)] - t.points[np.maximum(idx - 1, 0)]
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-9)
    side = rng.choice([-1.0, 1.0])
    off = t.half_width[idx] + p.clearance + rng.uniform(1.0, 2.5)
    posts = t.points[idx] + side * off[:, None] * np.c_[-tang[:, 1], tang[:, 0]]
    g = p.t.grid
    inside = np.all(np.abs(posts) < g.nx * g.resolution / 2 - 2.0)
    if not inside or not (p.beyond_at(posts) > p.clearance + 0.3).all():
        return None
    if len(p.xy) and np.any(np.hypot(*(p.xy[None] - posts[:, None]).transpose(2, 0, 1)) < p.r[None] + 1.0):
        return None
    return posts


def add_poles(o: Objects, p: Placer, rng: np.random.Generator, n: int) -> None:
    """Poles (lamp posts, utility poles) close beside the trails."""
    r = rng.uniform(0.08, 0.15, n)
    h = rng.uniform(3.0, 8.0, n)
    xy = p.place(n, r + 0.5, r + 0.3, 0.8, near_width=2.0)
    keep = valid(xy)
    xy, r, h = xy[keep], r[keep], h[keep]
    if len(xy) == 0:
        return
    inst = o.new_instances(len(xy))
    z = ground(p.t, xy)
    o.add_part(place(cylinder(8), np.c_[r, r, h + 0.3], np.c_[xy, z - 0.3]), POLE, inst)
    o.add_footprint(
        x=xy[:, 0],
        y=xy[:, 1],
        yaw=0.0,
        hx=r,
        hy=r,
        rect=False,
        profile=0.0,
        height=h,
        cls=POLE,
        instance=inst,
        veg=SOLID,
    )
    o.add_rows("pole", inst, POLE, xy[:, 0], xy[:, 1], z, 0.0, 2 * r, 2 * r, h)


def _aligned_boxes(
    o: Objects,
    p: Placer,
    kind: str,
    cls: int,
    xy: np.ndarray,
    yaw: np.ndarray,
    sx: np.ndarray,
    sy: np.ndarray,
    sz: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Footprints and table rows of box-like objects; returns instances, ground z and the base z."""
    k = len(xy)
    inst = o.new_instances(k)
    c, s = np.cos(yaw), np.sin(yaw)
    corners = np.stack(
        [
            xy + np.c_[c * ax * sx / 2 - s * ay * sy / 2, s * ax * sx / 2 + c * ay * sy / 2]
            for ax in (-1, 1)
            for ay in (-1, 1)
        ],
        axis=1,
    )  # (K, 4, 2)
    zc = ground(p.t, corners.reshape(-1, 2)).reshape(k, 4)
    z = ground(p.t, xy)
    o.add_footprint(
        x=xy[:, 0],
        y=xy[:, 1],
        yaw=yaw,
        hx=sx / 2,
        hy=sy / 2,
        rect=True,
        profile=0.0,
        height=sz,
        cls=cls,
        instance=inst,
        veg=SOLID,
    )
    o.add_rows(kind, inst, cls, xy[:, 0], xy[:, 1], z, yaw, sx, sy, sz)
    return inst, z, zc.min(axis=1)


def add_buildings(o: Objects, p: Placer, rng: np.random.Generator, n: int) -> None:
    """Buildings: boxes 6-14 m x 5-10 m, 3-6 m high, gable roofs, aligned with the nearest trail."""
    if n == 0:
        return
    sx, sy = rng.uniform(6.0, 14.0, n), rng.uniform(5.0, 10.0, n)
    h = rng.uniform(3.0, 6.0, n)
    xy = np.full((n, 2), np.nan)
    for _ in range(4):  # smaller footprints when a small world has no room
        todo = ~valid(xy)
        if not todo.any():
            break
        rad = 0.5 * np.hypot(sx[todo], sy[todo])
        xy[todo] = p.place(int(todo.sum()), rad + 1.0, rad + 2.0, 0.5, near_width=6.0)
        sx[~valid(xy)] *= 0.75
        sy[~valid(xy)] *= 0.75
    keep = valid(xy)
    xy, sx, sy, h = xy[keep], sx[keep], sy[keep], h[keep]
    if len(xy) == 0:
        return
    yaw, _ = trail_frame(p.t, xy)
    inst, z, zmin = _aligned_boxes(o, p, "building", BUILDING, xy, yaw, sx, sy, h)
    k = len(xy)
    base = zmin - 0.5
    top = z + h
    o.add_part(place(box(), np.c_[sx, sy, top - base], np.c_[xy, 0.5 * (top + base)], yaw=yaw), BUILDING, inst)
    roof = rng.uniform(1.0, 2.5, k)
    o.add_part(place(prism(), np.c_[sx * 1.04, sy * 1.08, roof], np.c_[xy, top], yaw=yaw), BUILDING, inst)


def add_barriers(o: Objects, p: Placer, rng: np.random.Generator, n: int) -> None:
    """Rows of 2-4 jersey barriers (2 m x 0.6 m x 0.8 m) along a trail edge, one instance each."""
    if n == 0:
        return
    rows = max(1, n // 3)
    starts = p.place(rows, np.full(rows, 3.5), np.full(rows, 0.5), 1.0, near_width=1.0)
    xy, yaw = [], []
    for c in starts[valid(starts)]:
        head, _ = trail_frame(p.t, c[None])
        m = int(rng.integers(2, 5))
        d = np.array([np.cos(head[0]), np.sin(head[0])])
        xy.append(c + (np.arange(m) - (m - 1) / 2)[:, None] * 2.05 * d)
        yaw.append(np.full(m, head[0]))
    if not xy:
        return
    xy, yaw = np.concatenate(xy), np.concatenate(yaw)
    ok = p.beyond_at(xy) > p.clearance + 0.3
    xy, yaw = xy[ok], yaw[ok]
    k = len(xy)
    if k == 0:
        return
    sx, sy, sz = np.full(k, 2.0), np.full(k, 0.6), np.full(k, 0.8)
    inst, z, zmin = _aligned_boxes(o, p, "barrier", BARRIER, xy, yaw, sx, sy, sz)
    v, f = box()
    taper = np.where(v[:, 2] > 0, 0.4, 1.0)  # narrower top (jersey profile)
    tmpl = (v * np.c_[np.ones(8), taper, np.ones(8)], f)
    o.add_part(place(tmpl, np.c_[sx, sy, sz + 0.2], np.c_[xy, zmin + 0.5 * sz - 0.1], yaw=yaw), BARRIER, inst)


def add_vehicles(o: Objects, p: Placer, rng: np.random.Generator, n: int) -> None:
    """Parked cars beside roads / trails: body, tapered cabin and four wheels."""
    if n == 0:
        return
    length, width = rng.uniform(4.2, 4.8, n), rng.uniform(1.7, 1.9, n)
    roads = np.isin(p.t.trail_id, [i for i, t in enumerate(p.t.trails) if t.kind == "road"])
    extra = roads if roads.any() else None
    xy = p.place(n, 0.5 * length, 0.5 * width + 0.2, 1.0, near_width=1.5, extra=extra)
    keep = valid(xy)
    xy, length, width = xy[keep], length[keep], width[keep]
    k = len(xy)
    if k == 0:
        return
    yaw, _ = trail_frame(p.t, xy)
    yaw = yaw + rng.normal(0, 0.08, k) + np.pi * (rng.random(k) < 0.5)
    height = np.full(k, 1.5)
    inst, z, zmin = _aligned_boxes(o, p, "vehicle", VEHICLE, xy, yaw, length, width, height)
    base = 0.5 * (z + zmin)
    o.add_part(place(box(), np.c_[length, width, np.full(k, 0.7)], np.c_[xy, base + 0.7], yaw=yaw), VEHICLE, inst)
    v, f = box()
    taper = np.where(v[:, 2] > 0, 0.75, 1.0)
    tmpl = (v * np.c_[taper, np.where(v[:, 2] > 0, 0.85, 1.0), np.ones(8)], f)
    c, s = np.cos(yaw), np.sin(yaw)
    back = -0.1 * length
    cab = xy + np.c_[c * back, s * back]
    o.add_part(
        place(tmpl, np.c_[0.5 * length, 0.92 * width, np.full(k, 0.5)], np.c_[cab, base + 1.3], yaw=yaw), VEHICLE, inst
    )
    wheels_xy, wheels_inst, wheel_yaw = [], [], []
    for ax in (-0.33, 0.33):
        for ay in (-0.5, 0.5):
            off = np.c_[c * ax * length - s * ay * (width - 0.22), s * ax * length + c * ay * (width - 0.22)]
            wheels_xy.append(xy + off - 0.11 * np.c_[-s, c])
            wheels_inst.append(inst)
            wheel_yaw.append(yaw)
    wxy, winst, wyaw = np.concatenate(wheels_xy), np.concatenate(wheels_inst), np.concatenate(wheel_yaw)
    rot = rot_z(wyaw) @ _rot_x(np.full(len(wxy), -np.pi / 2))
    o.add_part(
        place(
            cylinder(10), np.tile([0.33, 0.33, 0.22], (len(wxy), 1)), np.c_[wxy, np.tile(base + 0.33, 4)], rotation=rot
        ),
        VEHICLE,
        winst,
    )


def _rot_x(a: np.ndarray) -> np.ndarray:
    """Rotations (K, 3, 3) about x by a (K,) [rad]."""
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def add_persons(o: Objects, p: Placer, rng: np.random.Generator, n: int) -> None:
    """Standing people beside the trails: legs, torso, arms (cylinders) and a head."""
    s = rng.uniform(0.95, 1.12, n)
    xy = p.place(n, np.full(n, 0.35), np.full(n, 0.4), 1.0, near_width=2.0)
    keep = valid(xy)
    xy, s = xy[keep], s[keep]
    k = len(xy)
    if k == 0:
        return
    inst = o.new_instances(k)
    yaw = rng.uniform(0, 2 * np.pi, k)
    z = ground(p.t, xy)
    c, sn = np.cos(yaw), np.sin(yaw)
    side = np.c_[-sn, c]
    for off, r, z0, h in (
        (0.1, 0.07, 0.0, 0.87),
        (-0.1, 0.07, 0.0, 0.87),
        (0.0, 0.17, 0.85, 0.62),
        (0.23, 0.045, 0.85, 0.6),
        (-0.23, 0.045, 0.85, 0.6),
    ):
        pos = np.c_[xy + off * s[:, None] * side, z + (z0 - 0.05) * s]
        o.add_part(place(cylinder(8), np.c_[r * s, r * s, h * s + 0.05], pos), PERSON, inst)
    o.add_part(place(sphere(1), np.c_[0.11 * s, 0.1 * s, 0.12 * s], np.c_[xy, z + 1.58 * s]), PERSON, inst)
    o.add_footprint(
        x=xy[:, 0],
        y=xy[:, 1],
        yaw=yaw,
        hx=0.3 * s,
        hy=0.2 * s,
        rect=False,
        profile=0.0,
        height=1.7 * s,
        cls=PERSON,
        instance=inst,
        veg=SOLID,
    )
    o.add_rows("person", inst, PERSON, xy[:, 0], xy[:, 1], z, yaw, 0.5 * s, 0.35 * s, 1.7 * s)


def build_objects(seed: int, terrain: Terrain, cfg: ObjectsConfig) -> Objects:
    """Place every object kind of the configuration into the terrain (deterministic)."""
    rng = rng_for(seed, "objects")
    size = terrain.grid.nx * terrain.grid.resolution
    n = {
        f: scaled_count(getattr(cfg, f), size)
        for f in (
            "trees",
            "low_bush_patches",
            "high_bushes",
            "rocks",
            "rubble_piles",
            "logs",
            "fences",
            "poles",
            "buildings",
            "barriers",
            "vehicles",
            "persons",
        )
    }
    o = Objects()
    p = Placer(terrain, rng, cfg.trail_clearance)
    # Large and linear objects first, so that they find room.
    add_buildings(o, p, rng, n["buildings"])
    add_fences(o, p, rng, n["fences"])
    add_vehicles(o, p, rng, n["vehicles"])
    add_barriers(o, p, rng, n["barriers"])
    add_low_bush_patches(o, p, rng, n["low_bush_patches"], cfg.low_bushes_per_patch)
    add_trees(o, p, rng, n["trees"], cfg)
    hb = n["high_bushes"]
    rad, hgt = rng.uniform(0.5, 1.5, hb), rng.uniform(0.7, 2.0, hb)
    add_bushes(o, p.place(hb, rad, 0.6 * rad, cfg.near_trail_share), rad, hgt, rng, terrain)
    add_rocks(o, p, rng, n["rocks"], n["rubble_piles"], cfg)
    add_logs(o, p, rng, n["logs"], cfg)
    add_poles(o, p, rng, n["poles"])
    add_persons(o, p, rng, n["persons"])
    return o
