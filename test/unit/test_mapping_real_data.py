"""The real VLP-16 / VLP-32 clouds of ../shared/data register without error (no truth)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lidar_registration.mapping import MapBuildingConfig, Mapper

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
BAGS = [("vlp16_velodyne_driver_layout", "/velodyne_points"),
        ("vlp32_autoware_layout", "/sensing/lidar/front/pointcloud_raw_ex")]


@pytest.mark.parametrize("folder,topic", BAGS)
def test_real_scans_register(folder, topic):
    path = DATA / folder
    if not path.exists():
        pytest.skip(f"{path} not available")
    from lidar_registration.io.bags import BagReader
    from lidar_registration.msgs import pointcloud2 as pc2
    from lidar_registration.msgs import stamp_to_ns

    mapper = Mapper(MapBuildingConfig(input_mode="sensor", min_range_m=0.5))
    n = 0
    for bm in BagReader(path).messages(topics=[topic]):
        msg = bm.message()
        xyz, _ = pc2.read_xyz(msg)
        times = pc2.point_stamps_ns(msg)
        frac = None
        if times.stamps_ns is not None:
            t = times.stamps_ns[np.isfinite(pc2.read_points_numpy(
                msg, ["x", "y", "z"])).all(axis=1)].astype(float)
            frac = (t - t.min()) / max(t.max() - t.min(), 1.0) if len(t) == len(xyz) else None
        rec = mapper.process(stamp_to_ns(msg.header.stamp), xyz, point_fractions=frac)
        n += 1
        assert np.all(np.isfinite(rec.T_map_base))
    assert n >= 4
    # consecutive scans of a (nearly) static sensor register with a good fit
    accepted = [r for r in mapper.records if r.accepted]
    assert len(accepted) == n - 1
    assert min(r.fitness for r in accepted) > 0.5
    assert mapper.map.n_points > 1000
