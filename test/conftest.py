"""Shared fixtures: paths to the real recordings in ``<repo>/../shared/data``.

CI runs in a fresh clone with a copy of ``shared/`` beside it, so the path is built
from this file's location; tests that need a recording skip with a clear reason
when it is absent.
"""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_DIR = Path(__file__).resolve().parents[1]
SHARED_DATA_DIR = (REPO_DIR / ".." / "shared" / "data").resolve()

VLP16_BAG = SHARED_DATA_DIR / "vlp16_velodyne_driver_layout"
VLP32_BAG = SHARED_DATA_DIR / "vlp32_autoware_layout"
HUSKY_BAG = SHARED_DATA_DIR / "husky_gnss_imu_odom"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real recording {path.name} not found at {path} "
                    f"(expected <repo>/../shared/data/)")
    return path


@pytest.fixture(scope="session")
def shared_data_dir() -> Path:
    """``<repo>/../shared/data`` (skips when absent)."""
    return _need(SHARED_DATA_DIR)


@pytest.fixture(scope="session")
def vlp16_bag() -> Path:
    """rosbag2 folder: Velodyne VLP-16, ROS velodyne driver layout (point_step 22)."""
    return _need(VLP16_BAG)


@pytest.fixture(scope="session")
def vlp32_bag() -> Path:
    """rosbag2 folder: Velodyne VLP-32C, Autoware PointXYZIRCAEDT layout (point_step 32)."""
    return _need(VLP32_BAG)


@pytest.fixture(scope="session")
def husky_bag() -> Path:
    """rosbag2 folder: Husky GNSS / IMU / odometry drive."""
    return _need(HUSKY_BAG)


@pytest.fixture(autouse=True)
def _restore_package_log_levels():
    """A test (or a module fixture) that quietens the package's loggers must not silence
    the next test's log assertions: every ``lidar_registration*`` logger is back to NOTSET
    (inherit) after each test."""
    import logging

    yield
    for name in ["lidar_registration"] + [
            n for n in logging.root.manager.loggerDict if n.startswith("lidar_registration.")]:
        logging.getLogger(name).setLevel(logging.NOTSET)
