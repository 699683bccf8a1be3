"""Small numpy helpers shared by the algorithm modules."""

from __future__ import annotations

import numpy as np

__all__ = ["finite_rows"]


def finite_rows(points: np.ndarray) -> np.ndarray:
    """(N,) mask of the rows of (N, 3) points whose three coordinates are finite.

    The row sum is finite iff all three are (a NaN or inf stays; only absurd coordinates
    above 1e307 m overflow, and are invalid); about 10x faster than
    ``np.isfinite(points).all(axis=1)``, whose reduction over a length-3 axis is slow.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        return np.isfinite(points[:, 0] + points[:, 1] + points[:, 2])
