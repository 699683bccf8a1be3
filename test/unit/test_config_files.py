"""The shipped parameter files: current, valid for every node, equal to the node YAMLs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from lidar_registration.params import config_fields, config_from_dict, load_params_sections

REPO = Path(__file__).resolve().parents[2]
NODES = ["georeference", "motion_correction", "temporal_fusion", "obstacle_detection",
         "map_building"]


def test_params_yaml_is_generated_from_node_yamls() -> None:
    proc = subprocess.run([sys.executable, str(REPO / "scripts" / "make_params_yaml.py"),
                           "--check"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.parametrize("node", NODES)
def test_params_yaml_builds_each_node(node: str) -> None:
    from lidar_registration.nodes import node_class
    from lidar_registration.runtime.replay import ReplayContext

    shared, own = load_params_sections(REPO / "config" / "params.yaml", node)
    assert own, f"no section for {node}"
    instance = node_class(node)(context=ReplayContext(), parameter_overrides=own,
                                shared_overrides=shared)
    cfg = instance._config
    # the node YAML alone gives the same config
    single = load_params_sections(REPO / "config" / f"{node}.yaml", node)[1]
    assert config_from_dict(type(cfg), single) == cfg
    declared = {n for n, _, _ in config_fields(type(cfg))}
    assert set(own) <= declared | {"use_sim_time", "output_dir"}


def test_shared_section_is_lenient_node_section_strict(tmp_path: Path) -> None:
    from lidar_registration.nodes import node_class
    from lidar_registration.params import ParameterError
    from lidar_registration.runtime.replay import ReplayContext

    cls = node_class("temporal_fusion")
    node = cls(context=ReplayContext(), shared_overrides={"map_projection": "utm",
                                                          "window_size": 3})
    assert node._config.window_size == 3  # declared: applied
    with pytest.raises(ParameterError):
        cls(context=ReplayContext(), parameter_overrides={"map_projection": "utm"})
