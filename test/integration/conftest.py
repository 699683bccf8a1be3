"""Shared simulated drives and processed runs for the integration tests (made once)."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def short_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4 s urban vlp16 drive (RTK, tactical IMU), coarse columns to stay fast."""
    from lidar_registration.sim import SimConfig, simulate_drive, write_drive

    out = tmp_path_factory.mktemp("short_drive")
    cfg = SimConfig(scenario="urban", sensor="vlp16", duration_s=4.0, seed=7,
                    horizontal_resolution_deg=0.4, stationary_start_s=1.0)
    write_drive(simulate_drive(cfg), out)
    return out


@pytest.fixture(scope="session")
def processed_run(short_drive: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``process`` over the short drive (all available nodes)."""
    from lidar_registration.offline import process_bag

    out = tmp_path_factory.mktemp("processed_run")
    process_bag(short_drive, out, progress=False)
    return out
