"""lidar_registration: a ROS 2 node suite for mobile mapping vehicles.

The algorithm library (this package) takes numpy arrays and per-point times and
returns numpy; it imports no middleware. Node wrappers live in
``lidar_registration.nodes`` (the repository's ``nodes/`` folder), the runtime
and its backends in ``lidar_registration.runtime``.
"""

__version__ = "0.1.0"
