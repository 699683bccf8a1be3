"""The report's top-down height raster."""

from __future__ import annotations

import numpy as np

from lidar_registration.report import height_raster


def test_height_raster_keeps_the_highest_point_per_cell_and_nan_where_empty():
    rng = np.random.default_rng(4)
    pts = np.column_stack([rng.uniform(0, 10, 5000), rng.uniform(0, 4, 5000),
                           rng.normal(size=5000)])
    pts = np.vstack([pts, [[20.0, 4.0, -3.0]]])  # a lone point far east: cells between empty
    grid, extent, cell = height_raster(pts)
    assert cell == 0.2
    assert extent[0] == 0.0 or abs(extent[0] - pts[:, 0].min()) < 1e-12
    ij = ((pts[:, :2] - pts[:, :2].min(axis=0)) // cell).astype(int)
    expected = {}
    for (i, j), z in zip(map(tuple, ij), pts[:, 2]):  # reference: a plain loop
        expected[(j, i)] = max(expected.get((j, i), -np.inf), z)
    filled = ~np.isnan(grid)
    assert filled.sum() == len(expected)
    for (r, c), z in expected.items():
        assert grid[r, c] == z
    assert np.isnan(grid[-1, 60])  # between the block and the lone point
