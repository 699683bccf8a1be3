# temporal_fusion: the last K deskewed clouds in the newest frame, with an `age` field
# (docs/MOTION.md). Topics: points/deskewed, odom (or odometry/georeferenced via remap),
# /tf_static -> points/fused.
temporal_fusion:
  ros__parameters:
    window_size: 6                 # K, the newest included (the paper's six frames)
    max_age_s: 1.0                 # older clouds are dropped from the window
    max_gap_s: 0.35                # a longer gap between clouds resets the window
    age_field: age                 # 0 = newest, 1 = the previous cloud, ...
    age_dtype: uint8               # uint8 | uint16
    max_extrapolation_s: 0.05      # odometry extrapolated at most this far
    max_wait_s: 0.2                # a cloud waits this long (data time) for odometry
    buffer_s: 5.0
    base_frame: base_link
    odom_scale: 1.0                # true distance = odom_scale x odometry distance (calibration)
    max_points: 100000             # point budget of the fused cloud (4layer fuses 6, VLP-16 3-4, HDL-64 1); 0: none
