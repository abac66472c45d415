"""Baselines the paper compares against, runnable without ROS: DEM-Trav (ETH, rule-based) and LeSTA.

Every method gives a per-scan traversability layer (nx, ny) float32 in [0, 1] (1 = traversable), NaN
for unknown cells, on a `gsat.bev.Grid`, from a levelled scan (N, >=3) or an elevation grid (e.g. a
fused map resampled with `FusedElevationMap.local_elevation`):

    dem_trav.dem_trav_predict(points, grid, params, elevation=None)
    lesta.lesta_predict(model, points, grid, params, elevation=None)

Modules: `elevation` (per-scan highest point per cell, pose-fused running mean), `dem_trav` (the ETH
filter chain, GridMap bag I/O, presets), `lesta` (features, labels, risk-weighted self-training,
log-odds fusion, checkpoints), `windows` (vectorized disk windows and the batched 3x3 eigensolver).
"""
