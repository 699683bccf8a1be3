lever_arm_m: [0.42, -0.18, 1.35]
boresight_rpy_deg: [0.35, -0.25, 0.45]
gnss_lever_arm_m: [-0.35, 0.12, 1.25]
lidar_clock_offset_s: 0.0042
odom_scale: 1.015
