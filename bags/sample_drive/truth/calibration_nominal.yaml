lever_arm_m: [0.39, -0.14, 1.3]
boresight_rpy_deg: [0.0, 0.0, 0.0]
gnss_lever_arm_m: [-0.31, 0.09, 1.3]
lidar_clock_offset_s: 0.0
odom_scale: 1.0
