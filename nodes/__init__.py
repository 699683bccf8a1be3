"""ROS node wrappers (installed as lidar_registration.nodes)."""
