"""ROS 2 launch file: the five lidar_registration nodes as one mapping graph.

    ros2 launch lidar_registration mapping.launch.py \
        params_file:=/path/params.yaml use_sim_time:=true \
        points_topic:=/velodyne_points imu_topic:=/imu/data gnss_fix_topic:=/gnss/fix \
        odom_topic:=/odom

Without ROS 2 the same graph runs as processes with ``lidar-registration launch`` (same
executables, same parameters file, ``--use-sim-time``, ``--remap``).
"""

from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription

PACKAGE = "lidar_registration"

# executable -> (input remappings it takes from the launch arguments)
NODES = {
    "georeference": ("points", "imu/data", "gnss/fix", "gnss/vel", "odom"),
    "motion_correction": ("points", "imu/data", "odom"),
    "temporal_fusion": ("odom",),
    "obstacle_detection": (),
    "map_building": (),
}

# launch argument -> (relative topic it remaps, default)
TOPIC_ARGS = {
    "points_topic": ("points", "/points"),
    "imu_topic": ("imu/data", "/imu/data"),
    "gnss_fix_topic": ("gnss/fix", "/gnss/fix"),
    "gnss_vel_topic": ("gnss/vel", "/gnss/vel"),
    "odom_topic": ("odom", "/odom"),
}


def generate_launch_description():
    params_file = LaunchConfiguration("params_file")
    use_sim_time = LaunchConfiguration("use_sim_time")
    args = [
        DeclareLaunchArgument(
            "params_file",
            default_value=PathJoinSubstitution([FindPackageShare(PACKAGE), "config",
                                                "params.yaml"]),
            description="parameters of every node (node_name: ros__parameters: ...)"),
        DeclareLaunchArgument("use_sim_time", default_value="false",
                              description="follow /clock (ros2 bag play --clock)"),
        DeclareLaunchArgument("namespace", default_value="",
                              description="namespace of every node and relative topic"),
    ]
    for name, (_topic, default) in TOPIC_ARGS.items():
        args.append(DeclareLaunchArgument(name, default_value=default,
                                          description=f"input topic remapped to {_topic}"))
    for name in NODES:
        args.append(DeclareLaunchArgument(f"start_{name}", default_value="true",
                                          description=f"start {name}"))

    nodes = []
    for executable, inputs in NODES.items():
        remappings = [(TOPIC_ARGS[arg][0], LaunchConfiguration(arg))
                      for arg in TOPIC_ARGS if TOPIC_ARGS[arg][0] in inputs]
        nodes.append(Node(
            package=PACKAGE,
            executable=executable,
            name=executable,
            namespace=LaunchConfiguration("namespace"),
            output="screen",
            emulate_tty=True,
            parameters=[params_file, {"use_sim_time": use_sim_time}],
            remappings=remappings,
            condition=IfCondition(LaunchConfiguration(f"start_{executable}")),
        ))
    return LaunchDescription(args + nodes)
