"""Platform tracking model: measured velocity from commanded velocity on terrain, and the GT tau raster.

One model serves the recording and the ground truth. At a ground point with robot heading psi:

    s_a = grad(h) . (cos psi, sin psi)          slope along the heading (tan), uphill > 0
    s_c = grad(h) . (-sin psi, cos psi)         cross slope (tan), ground rising to the left > 0
    th_a = atan(s_a); th_e = th_a if th_a > 0 else downhill_factor * |th_a|
    eta_slope = 1 - clip((th_e - slope_free) / (slope_stop - slope_free), 0, 1)
    slide     = slide_gain * clip((th - slide_onset) / (max_slope - slide_onset), 0, 1)^2
                th = atan(|grad h|): near the limit the wheels lose grip and the platform slides down the
                fall line; its share along the heading, |s_a| / |grad h|, is lost from eta_slope (uphill as
                lost speed, downhill as overspeed: the same tracking error) and its share across it,
                -s_c / |grad h|, adds to the lateral slip. Off by default (slide_gain 0); measured on the Husky in
                docs/results.md ("A Husky that slides near its slope limit").
    eta_rough = 1 / (1 + (rho / roughness_scale)^2)   rho: rms residual to the contact patch's plane [m]
    eta_step  = max(0, 1 - step_loss * (h_step / max_step)^2)   h_step: largest jump in the patch [m]
    eta_veg   = exp(-c * h_veg)        c = grass_drag (grass) or bush_drag (bushes) [1/m], h_veg [m]
    eta_surf  = mud_efficiency (mud), puddle_efficiency (puddle), else 1
    eta       = eta_slope * eta_rough * eta_step * eta_veg * eta_surf          (0 where blocked)

and the robot's velocity, for a command (vx*, 0, wz*):

    vx = eta * vx* + gait_amplitude * sin(2 pi f t) + n_v
    vy = -side_slip * sin(atan(s_c)) * |vx*| + 0.7 gait_amplitude * sin(pi f t) + n_v'
    wz = (0.5 + 0.5 eta) * wz* + n_w,   n ~ N(0, sigma^2), sigma = noise * (1 + 3 (1 - eta))

A point is blocked (eta = 0) in high bushes, in vegetation at least max_veg_height tall, on steps
above max_step and on slopes (any direction) above max_slope_deg; solid objects (rocks, trunks, ...)
count as steps of their height, so only objects lower than max_step can be driven over.
At a pose, eta and vy are averaged over five contact points (centre and the four corners of 80 %
of the footprint). The ground-truth raster is the expected tau of driving a cell at nominal_speed:
tau = sigmoid(-20 (0.5 |v - v*|^2 - 0.2)) (gsat.supervision.tau_from_velocity) of the noise-free
model, averaged over 8 headings (0, 45, ..., 315 deg), and 0 on blocked cells.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from gsat.bev import Grid
from gsat.sim.config import PlatformConfig
from gsat.sim.terrain import MUD, PUDDLE, bilinear, nearest_cell
from gsat.supervision import tau_from_velocity

GRASS_VEG, LOW_BUSH_VEG, HIGH_BUSH_VEG = 1, 2, 3
CONTACT = 0.6  # [m] contact patch over which relief and steps are measured
DETREND = 1.0  # [m] std of the smoothing that gives the hill slope a step is measured against
GT_HEADINGS = 8


@dataclass
class TerrainFactors:
    """Platform-independent terrain rasters (nx, ny) the model reads."""

    grid: Grid
    gx: np.ndarray  # float32 dh/dx of the contact-scale ground
    gy: np.ndarray  # float32 dh/dy
    rho: np.ndarray  # float32 [m] relief std over the contact patch
    step: np.ndarray  # float32 [m] relief range over the contact patch
    veg_height: np.ndarray  # float32 [m]
    veg_kind: np.ndarray  # uint8: 0 none, 1 grass, 2 low bush, 3 high bush
    surface: np.ndarray  # uint8 RELLIS-3D class of the ground
    obstacle: np.ndarray  # float32 [m] height of a solid object above the ground (0 = none)


def relief_stats(height: np.ndarray, res: float) -> tuple[np.ndarray, np.ndarray]:
    """Relief std rho and step height (nx, ny) [m] of a heightfield over 3 x 3-cell contact patches.

    rho: rms residual to the patch's least-squares plane. step: the largest height jump between
    4-neighbours inside the patch beyond what the hill slope (smoothed over DETREND) explains.
    """
    h = np.pad(height, 1, mode="edge")
    nx, ny = height.shape
    win = np.stack([h[1 + di : 1 + di + nx, 1 + dj : 1 + dj + ny] for di in (-1, 0, 1) for dj in (-1, 0, 1)])
    di = np.repeat([-1.0, 0.0, 1.0], 3)[:, None, None]  # (9, 1, 1) offsets of the window cells
    dj = np.tile([-1.0, 0.0, 1.0], 3)[:, None, None]
    mean = win.mean(axis=0)
    bx = (di * win).sum(axis=0) / 6.0  # [m per cell] least-squares plane over the 3 x 3 window
    by = (dj * win).sum(axis=0) / 6.0
    rho = np.sqrt(((win - mean - bx * di - by * dj) ** 2).mean(axis=0))
    sm = ndimage.gaussian_filter(height, DETREND / res)
    gx, gy = np.gradient(sm)  # [m per cell]
    jump_x = np.abs(np.diff(height, axis=0)) - np.abs(0.5 * (gx[1:] + gx[:-1]))  # (nx-1, ny)
    jump_y = np.abs(np.diff(height, axis=1)) - np.abs(0.5 * (gy[:, 1:] + gy[:, :-1]))  # (nx, ny-1)
    jump = np.zeros_like(height)
    jump[1:] = np.maximum(jump[1:], jump_x)
    jump[:-1] = np.maximum(jump[:-1], jump_x)
    jump[:, 1:] = np.maximum(jump[:, 1:], jump_y)
    jump[:, :-1] = np.maximum(jump[:, :-1], jump_y)
    k = max(3, int(round(CONTACT / res)) | 1)
    return rho, ndimage.maximum_filter(np.maximum(jump, 0.0), k)


def terrain_factors(
    grid: Grid,
    height: np.ndarray,
    surface: np.ndarray,
    veg_height: np.ndarray,
    veg_kind: np.ndarray,
    obstacle: np.ndarray,
) -> TerrainFactors:
    """Slope gradient, relief std and step rasters of a heightfield (nx, ny) [m]."""
    res = grid.resolution
    smooth = ndimage.gaussian_filter(height, 0.5 * CONTACT / res)
    gx, gy = np.gradient(smooth, res)
    rho, step = relief_stats(height, res)
    f32 = np.float32
    return TerrainFactors(
        grid,
        gx.astype(f32),
        gy.astype(f32),
        rho.astype(f32),
        step.astype(f32),
        veg_height.astype(f32),
        veg_kind.astype(np.uint8),
        surface,
        obstacle.astype(f32),
    )


class PlatformModel:
    """The tracking model of one platform on one world's terrain factors."""

    def __init__(self, name: str, cfg: PlatformConfig, factors: TerrainFactors):
        if cfg.slide_gain > 0.0 and not 0.0 <= cfg.slide_onset_deg < cfg.max_slope_deg:
            raise ValueError(f"platform {name}: slide_onset_deg {cfg.slide_onset_deg} must lie in [0, max_slope_deg = "
                             f"{cfg.max_slope_deg}) when slide_gain > 0")
        self.name = name
        self.cfg = cfg
        self.f = factors
        c = cfg
        veg_drag = np.where(factors.veg_kind == GRASS_VEG, c.grass_drag, c.bush_drag)
        step = np.maximum(factors.step, factors.obstacle)  # low solid objects count as steps
        eta = (
            1.0
            / (1.0 + (factors.rho / c.roughness_scale) ** 2)
            * np.maximum(0.0, 1.0 - c.step_loss * (step / c.max_step) ** 2)
            * np.exp(-veg_drag * factors.veg_height)
            * np.where(factors.surface == MUD, c.mud_efficiency, 1.0)
            * np.where(factors.surface == PUDDLE, c.puddle_efficiency, 1.0)
        )
        slope = np.hypot(factors.gx, factors.gy)
        self.tall_vegetation = (factors.veg_kind == HIGH_BUSH_VEG) | (
            (factors.veg_kind >= LOW_BUSH_VEG) & (factors.veg_height >= c.max_veg_height)
        )  # (nx, ny) bool: vegetation that stops the platform (high bushes, or too tall)
        self.obstructed = self.tall_vegetation | (step > c.max_step)  # (nx, ny) bool: blocked whatever the slope
        self.steep = slope > np.tan(np.radians(c.max_slope_deg))  # (nx, ny) bool: steeper than max_slope_deg
        self.blocked = self.obstructed | self.steep  # (nx, ny) bool
        self.static_eta = np.where(self.blocked, 0.0, eta).astype(np.float32)  # (nx, ny)

    def slope_terms(self, gx: np.ndarray, gy: np.ndarray, heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """eta_slope and the lateral slip per unit command (both (N,)) from gradients and headings [rad]."""
        c = self.cfg
        cos, sin = np.cos(heading), np.sin(heading)
        th_a = np.arctan(gx * cos + gy * sin)
        th_c = np.arctan(-gx * sin + gy * cos)
        th_e = np.where(th_a > 0, th_a, -c.downhill_factor * th_a)
        free, stop = np.radians(c.slope_free_deg), np.radians(c.slope_stop_deg)
        eta = 1.0 - np.clip((th_e - free) / (stop - free), 0.0, 1.0)
        slip = -c.side_slip * np.sin(th_c)
        if c.slide_gain > 0.0:
            grad = np.hypot(gx, gy)
            onset, limit = np.radians(c.slide_onset_deg), np.radians(c.max_slope_deg)
            share = np.clip((np.arctan(grad) - onset) / (limit - onset), 0.0, 1.0)  # validate(): onset < limit
            slide = c.slide_gain * share**2  # [m/s per m/s] down the fall line
            safe = np.maximum(grad, 1e-9)
            eta = np.maximum(0.0, eta - slide * np.abs(gx * cos + gy * sin) / safe)
            slip = slip - slide * (-gx * sin + gy * cos) / safe
        return eta, slip

    def point_efficiency(self, xy: np.ndarray, heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """eta (N,) and lateral slip per unit command (N,) at ground points (N, 2) with headings (N,)."""
        g = self.f.grid
        gx, gy = bilinear(g, self.f.gx, xy), bilinear(g, self.f.gy, xy)
        eta_s, slip = self.slope_terms(gx, gy, heading)
        ix, iy = nearest_cell(g, xy)
        return self.static_eta[ix, iy] * eta_s, slip

    def contact_points(self, x: float, y: float, yaw: float) -> np.ndarray:
        """Centre and four corners (5, 2) [m] of 80 % of the footprint at a pose."""
        c = self.cfg
        local = np.array([[0, 0], [1, 1], [1, -1], [-1, 1], [-1, -1]]) * [0.4 * c.length, 0.4 * c.width]
        cs, sn = np.cos(yaw), np.sin(yaw)
        return np.c_[x + cs * local[:, 0] - sn * local[:, 1], y + sn * local[:, 0] + cs * local[:, 1]]

    def efficiency(self, x: float, y: float, yaw: float) -> tuple[float, float]:
        """Footprint-averaged eta and lateral slip per unit command at a pose."""
        eta, slip = self.point_efficiency(self.contact_points(x, y, yaw), np.full(5, yaw))
        return float(eta.mean()), float(slip.mean())

    def measured(
        self, cmd: np.ndarray, x: float, y: float, yaw: float, t: float, rng: np.random.Generator
    ) -> np.ndarray:
        """Measured body velocity (3,) [vx, vy m/s, wz rad/s] for a command (3,) at a pose, time t [s]."""
        c = self.cfg
        eta, slip = self.efficiency(x, y, yaw)
        scale = 1.0 + 3.0 * (1.0 - eta)
        n = rng.standard_normal(3)
        phase = 2 * np.pi * c.gait_frequency * t
        vx = eta * cmd[0] + c.gait_amplitude * np.sin(phase) + c.noise_v * scale * n[0]
        vy = slip * abs(cmd[0]) + 0.7 * c.gait_amplitude * np.sin(0.5 * phase) + c.noise_v * scale * n[1]
        wz = (0.5 + 0.5 * eta) * cmd[2] + c.noise_w * scale * n[2]
        return np.array([vx, vy, wz])

    def gt_raster(self) -> np.ndarray:
        """Expected tau (nx, ny) float32 of driving each cell at nominal speed (mean over 8 headings)."""
        v = self.cfg.nominal_speed
        gx, gy = self.f.gx.ravel(), self.f.gy.ravel()
        eta_static = self.static_eta.ravel()
        total = np.zeros(len(gx))
        cmd = np.zeros((len(gx), 2))
        cmd[:, 0] = v
        for k in range(GT_HEADINGS):
            psi = np.full(len(gx), 2 * np.pi * k / GT_HEADINGS)
            eta_s, slip = self.slope_terms(gx, gy, psi)
            meas = np.stack([eta_static * eta_s * v, slip * v], axis=1)
            total += tau_from_velocity(cmd, meas)
        gt = total / GT_HEADINGS
        gt[self.blocked.ravel()] = 0.0
        return gt.reshape(self.f.gx.shape).astype(np.float32)

    def tau_samples(self, xy: np.ndarray, rng: np.random.Generator, speed: float | None = None) -> np.ndarray:
        """tau (N,) of single noisy model draws at points (N, 2), random headings, at `speed` [m/s]."""
        c = self.cfg
        v = c.nominal_speed if speed is None else speed
        heading = rng.uniform(0, 2 * np.pi, len(xy))
        eta, slip = self.point_efficiency(xy, heading)
        scale = c.noise_v * (1.0 + 3.0 * (1.0 - eta))
        n = rng.standard_normal((len(xy), 2))
        meas = np.stack([eta * v + scale * n[:, 0], slip * v + scale * n[:, 1]], axis=1)
        cmd = np.zeros_like(meas)
        cmd[:, 0] = v
        return tau_from_velocity(cmd, meas)
