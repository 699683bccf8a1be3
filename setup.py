"""ament_python / pip setup for lidar_registration."""

import os
from glob import glob

from setuptools import find_packages, setup

package_name = "lidar_registration"

NODES = {
    "georeference": "georeference",
    "motion_correction": "motion_correction",
    "temporal_fusion": "temporal_fusion",
    "obstacle_detection": "obstacle_detection",
    "map_building": "map_building",
}

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=["lidar_registration", "lidar_registration.*"])
    + ["lidar_registration.nodes"],
    package_dir={"lidar_registration.nodes": "nodes"},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        (os.path.join("share", package_name, "config"),
         glob("config/*.yaml") + glob("config/*.xml")),
        (os.path.join("share", package_name, "launch"), glob("launch/*.launch.py")),
    ],
    install_requires=[
        "numpy>=1.24",
        "scipy>=1.10",
        "open3d>=0.18",
        "filterpy>=1.4.5",
        "mcap>=1.1",
        "mcap-ros2-support>=0.5",
        "rosbags>=0.10",
        "pyproj>=3.4",
        "laspy>=2.4",
        "matplotlib>=3.6",
        "PyYAML>=6",
    ],
    extras_require={
        "dds": ["cyclonedds==11.0.1"],
        "test": ["pytest>=7", "hypothesis>=6", "ruff>=0.4"],
    },
    zip_safe=True,
    maintainer="lidar_registration developers",
    maintainer_email="maintainers@lidar-registration.invalid",
    description="ROS 2 node suite for mobile mapping: georeferencing, deskew, fusion, "
    "obstacles, mapping",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": ["lidar-registration = lidar_registration.cli:entry"]
        + [f"{exe} = lidar_registration.nodes.{mod}:main" for exe, mod in NODES.items()],
    },
)
