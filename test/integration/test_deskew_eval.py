"""Deskew / fusion metrics of a processed simulated drive against the simulator truth."""

import pytest


@pytest.mark.slow
def test_deskew_and_fusion_metrics_on_short_drive(processed_run, short_drive):
    from lidar_registration.evaluation import deskew
    from lidar_registration.evaluation.truth import load_truth

    truth = load_truth(short_drive / "truth")
    m = deskew.compute(processed_run, truth)
    assert m["deskew.clouds"] > 0 and m["deskew.clouds_paired"] == m["deskew.clouds"]
    # the drive accelerates from standstill: raw skew is small but measurable
    assert m["deskew.raw_rmse_m"] > 0.02
    assert m["deskew.rmse_m"] < 0.01
    assert m["deskew.rmse_m"] < m["deskew.raw_rmse_m"] / 5
    # the literal figure is bounded below by the simulated range noise
    assert m["deskew.rmse_incl_noise_m"] >= m["deskew.range_noise_rmse_m"] * 0.9
    assert m["fusion.frames_median"] == 6
    assert m["fusion.static_rmse_m"] < 0.03
