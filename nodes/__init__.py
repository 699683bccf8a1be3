"""ROS node wrappers, installed as ``lidar_registration.nodes``.

One thin module per node (parameters, pubs/subs, conversion, calling the library,
publishing). Each module defines one :class:`lidar_registration.runtime.Node`
subclass, whose ``CONFIG_CLASS`` is its config dataclass (declared with
``declare_config``; ``process`` and ``lidar-registration config`` read it without
building the node), and a ``main()`` entry point (``ros2 run lidar_registration <node>``).
"""

from __future__ import annotations

import importlib
from typing import Any

#: node name -> module, in pipeline order
NODE_MODULES: dict[str, str] = {
    "georeference": "lidar_registration.nodes.georeference",
    "motion_correction": "lidar_registration.nodes.motion_correction",
    "temporal_fusion": "lidar_registration.nodes.temporal_fusion",
    "obstacle_detection": "lidar_registration.nodes.obstacle_detection",
    "map_building": "lidar_registration.nodes.map_building",
}


def node_class(name: str) -> Any:
    """The Node subclass of node ``name`` (``NODE_CLASS`` in its module, else the one
    Node subclass the module defines)."""
    from lidar_registration.runtime import Node

    module = importlib.import_module(NODE_MODULES[name])
    cls = getattr(module, "NODE_CLASS", None)
    if cls is not None:
        return cls
    found = [v for v in vars(module).values()
             if isinstance(v, type) and issubclass(v, Node) and v is not Node
             and v.__module__ == module.__name__]
    if len(found) != 1:
        raise ImportError(f"{module.__name__} must define exactly one Node subclass "
                          f"(or NODE_CLASS); found {len(found)}")
    return found[0]
