# georeference node: GNSS/INS fusion + per-point direct georeferencing (docs/GEOREFERENCE.md)
# Noise figures below are for a tactical-grade IMU (the simulator's default); for a MEMS
# IMU use e.g. accel_noise 0.02, gyro_noise 5.0e-4, init_accel_bias_sigma 0.05,
# init_gyro_bias_sigma 0.002.
georeference:
  ros__parameters:
    map_frame: map
    base_frame: base_link
    lidar_frame: lidar
    map_projection: enu          # enu | utm
    datum_lat_deg: .nan          # NaN: the first good fix is the datum
    datum_lon_deg: .nan
    datum_h_m: .nan
    utm_epsg: 0                  # 0: zone of the datum
    calibration_file: ""
    use_tf_static: true          # mounting from /tf_static when no calibration is configured
    slice_s: 0.0002              # interpolation node spacing (error <= (w d)^2/8 r)
    max_waiting_clouds: 40
    max_wait_s: 5.0
    odometry_rate_hz: 50.0
    fix_covariance_floor: true   # published position covariance >= the last fix's (GNSS errors are correlated)
    publish_tf: true
    offline_smoothing: false     # true: RTS-smoothed trajectory, clouds published at the end
    spool_memory_mb: 1024.0      # offline: clouds held in memory up to this, beyond on disk (.npy)
    finalize_worker: true        # offline: finalize's georeferencing ahead in a forked worker
    output_dir: ""
    calibration:
      lever_arm_m: [0.0, 0.0, 0.0]
      boresight_rpy_deg: [0.0, 0.0, 0.0]
      gnss_lever_arm_m: [0.0, 0.0, 0.0]
      lidar_clock_offset_s: 0.0
      odom_scale: 1.0
    fusion:
      gravity_mps2: 9.80665
      accel_noise: 0.002         # m/s^2/sqrt(Hz)
      gyro_noise: 0.0001         # rad/s/sqrt(Hz)
      accel_bias_rw: 2.0e-5      # m/s^3/sqrt(Hz)
      gyro_bias_rw: 5.0e-7       # rad/s^2/sqrt(Hz)
      init_accel_bias_sigma: 0.01
      init_gyro_bias_sigma: 2.0e-5
      init_velocity_sigma: 0.5
      init_roll_pitch_sigma_deg: 1.0
      init_yaw_sigma_deg: 0.5
      initial_yaw_deg: .nan
      alignment_s: 1.0
      heading_init_distance_m: 5.0
      heading_init_min_speed_mps: 1.0
      imu_rotation_rpy_deg: [0.0, 0.0, 0.0]
      fix_sigma_unknown_m: [3.0, 1.0, 0.05]
      fix_vertical_factor: 2.0
      fix_min_sigma_m: 0.005
      fix_gate_chi2: 40.0
      gnss_error_tau_s: 0.0      # > 0: Gauss-Markov GNSS error state (correlation time, s)
      gnss_error_correlated_fraction: 0.9
      use_gnss_velocity: true
      gnss_velocity_sigma_mps: 0.05
      odometry_mode: outage      # always | outage | never
      odom_sigma_mps: 0.05
      nonholonomic_sigma_mps: 0.1
      zupt_speed_mps: 0.0        # > 0: zero-velocity + zero-rate update when odometry speed <= this (stationary)
      zupt_sigma_mps: 0.005
      zupt_max_rate_radps: 0.005 # IMU still: mean |rate - bias| since the last odometry <= this
      outage_after_s: 1.5
      max_imu_gap_s: 0.5
      max_measurement_delay_s: 1.0
      max_pending_s: 5.0
      history_s: 120.0
      store_for_smoothing: false
