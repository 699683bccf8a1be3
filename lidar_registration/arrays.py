"""Small numpy helpers shared by the algorithm modules."""

from __future__ import annotations

import numpy as np

__all__ = ["BLAS_SERIAL_MNK", "finite_rows"]

#: the largest matrix product (m n k multiply-adds) OpenBLAS runs on one thread; above, it
#: hands the product to all its threads, which on the shared cores costs more than it saves
#: (the planar map's RANSAC and the mapper's scan transform work on blocks below it)
BLAS_SERIAL_MNK = 1 << 18


def finite_rows(points: np.ndarray) -> np.ndarray:
    """(N,) mask of the rows of (N, 3) points whose three coordinates are finite.

    The row sum is finite iff all three are (a NaN or inf stays; only absurd coordinates
    above 1e307 m overflow, and are invalid); about 10x faster than
    ``np.isfinite(points).all(axis=1)``, whose reduction over a length-3 axis is slow.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        return np.isfinite(points[:, 0] + points[:, 1] + points[:, 2])
