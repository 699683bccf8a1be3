# motion_correction: deskew every sweep to one target time (docs/MOTION.md).
# Topics: points, imu/data, odom (remap odom:=odometry/georeferenced to use the
# georeference node's odometry), /tf_static -> points/deskewed.
motion_correction:
  ros__parameters:
    target_time: end               # start | middle | end (of the per-point times) | header
    time_source: auto              # auto (time field, else azimuth) | field | azimuth | column_index
    # used only for derived times (no time field): TS_i = TS_frame + column_i * dt / N
    stamp_convention: start        # the header stamp marks the sweep start | middle | end
    scan_period_s: 0.1             # dt (4-layer sensor: 0.08)
    rotation_direction: cw         # cw (Velodyne, Ouster, the simulator) | ccw
    sweep_start_azimuth_deg: 180.0 # azimuth atan2(y, x) where a sweep starts (4-layer: 72.5)
    fov_deg: 360.0                 # horizontal field of view of one sweep (4-layer: 145)
    n_columns: 0                   # > 0: quantise azimuth into N columns (4-layer: 580)
    column_field: ''               # time_source column_index: point field with column_i
    lidar_clock_offset_s: 0.0      # t_imu = t_lidar + offset (calibration lidar_clock_offset_s)
    odom_scale: 1.0                # true distance = odom_scale x odometry distance (calibration)
    # ego-motion during the sweep
    use_imu: true                  # rotation from the IMU angular rate
    translation_source: pose       # pose | twist (odometry body velocity x IMU attitude) | none
    max_imu_gap_s: 0.05            # longer IMU gap inside a sweep: odometry rotation instead
    max_extrapolation_s: 0.03      # ego-motion extrapolated at most this far past the data
    max_wait_s: 0.1                # a sweep waits this long (data time) for IMU/odometry
    buffer_s: 2.0
    constant_velocity_fallback: true   # no IMU and no odometry: KISS-ICP-style, announced
    cv_voxel_m: 0.5
    cv_max_correspondence_m: 1.5
    max_sweep_s: 0.5               # reject clouds whose per-point times span more
    time_quantum_ns: 10000         # per-point pose grid (0 = exact pose per point)
    output_frame: ''               # '' = the input frame; else base frame (points moved by TF)
    base_frame: base_link
    add_time_field: true           # append float32 `time` when the input layout has none
