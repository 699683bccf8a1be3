"""Typed config: dataclass schema <-> ROS parameters <-> YAML, and rejection of bad values."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest
import yaml

from lidar_registration import params
from lidar_registration.params import ParameterError
from lidar_registration.runtime import parse_node_args
from lidar_registration.runtime.replay import ReplayContext


@dataclass(frozen=True)
class CalibSection:
    lever_arm_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    boresight_rpy_deg: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    clock_offset_s: float = 0.0

    def __post_init__(self) -> None:
        if len(self.lever_arm_m) != 3:
            raise ValueError("lever_arm_m needs 3 values")


@dataclass(frozen=True)
class DemoConfig:
    enabled: bool = True
    max_points: int = 1000
    voxel_m: float = 0.2
    frame: str = "map"
    rings: list[int] = field(default_factory=lambda: [0, 1])
    topics: list[str] = field(default_factory=lambda: ["points"])
    calibration: CalibSection = field(default_factory=CalibSection)

    def __post_init__(self) -> None:
        if self.voxel_m <= 0:
            raise ValueError("voxel_m must be > 0")


YAML = """
/**:
  ros__parameters:
    use_sim_time: true
    frame: odom
    voxel_m: 0.5
demo:
  ros__parameters:
    voxel_m: 0.25
    max_points: 7
    rings: [3, 4, 5]
    calibration:
      lever_arm_m: [0.45, -0.2, 0.75]
      clock_offset_s: 1
other:
  ros__parameters:
    frame: not_for_demo
"""


def test_config_fields_lists_dotted_names_with_defaults():
    fields = {name: default for name, _tp, default in params.config_fields(DemoConfig)}
    assert fields["calibration.lever_arm_m"] == [0.0, 0.0, 0.0]
    assert fields["voxel_m"] == 0.2 and fields["enabled"] is True
    assert "calibration" not in fields


def test_load_params_file_merges_wildcard_and_node_section(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text(YAML)
    flat = params.load_params_file(path, "demo")
    assert flat == {"use_sim_time": True, "frame": "odom", "voxel_m": 0.25, "max_points": 7,
                    "rings": [3, 4, 5], "calibration.lever_arm_m": [0.45, -0.2, 0.75],
                    "calibration.clock_offset_s": 1}
    cfg = params.config_from_dict(DemoConfig, flat)
    assert cfg.voxel_m == 0.25 and cfg.frame == "odom" and cfg.max_points == 7
    assert cfg.calibration.lever_arm_m == [0.45, -0.2, 0.75]
    assert cfg.calibration.clock_offset_s == 1.0 and isinstance(cfg.calibration.clock_offset_s,
                                                                 float)
    # a node without its own section gets only /**
    assert params.load_params_file(path, "nobody") == {"use_sim_time": True, "frame": "odom",
                                                        "voxel_m": 0.5}
    # fully qualified node names find the same section
    assert params.load_params_file(path, "/demo")["max_points"] == 7


def test_missing_ros__parameters_is_rejected(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("demo:\n  voxel_m: 0.3\n")
    with pytest.raises(ParameterError) as err:
        params.load_params_file(path, "demo")
    assert err.value.key == "demo"


@pytest.mark.parametrize("key,value", [
    ("bogus", 1),
    ("calibration.bogus", 1.0),
    ("calibration", {"lever_arm_m": [1, 2, 3]}),
])
def test_unknown_keys_are_rejected_naming_the_key(key, value):
    with pytest.raises(ParameterError) as err:
        params.config_from_dict(DemoConfig, {key: value})
    assert key.split(".")[0] in err.value.key
    assert err.value.key in str(err.value)


@pytest.mark.parametrize("key,value", [
    ("enabled", 1),                      # int is not a bool
    ("max_points", 1.5),                 # float is not an int
    ("max_points", True),                # bool is not an int
    ("voxel_m", "0.2"),                  # a string is not a number
    ("voxel_m", False),
    ("frame", 3),
    ("rings", 3),                        # a scalar is not a list
    ("rings", [1, "two"]),
    ("topics", ["a", 2]),
    ("calibration.lever_arm_m", [0.1, "x", 0.3]),
    ("calibration.clock_offset_s", "late"),
])
def test_wrong_types_are_rejected_naming_the_key(key, value):
    with pytest.raises(ParameterError) as err:
        params.config_from_dict(DemoConfig, {key: value})
    assert err.value.key.startswith(key)


def test_validation_errors_become_parameter_errors():
    with pytest.raises(ParameterError, match="voxel_m must be > 0"):
        params.config_from_dict(DemoConfig, {"voxel_m": -1.0})
    with pytest.raises(ParameterError, match="lever_arm_m needs 3") as err:
        params.config_from_dict(DemoConfig, {"calibration.lever_arm_m": [1.0, 2.0]})
    assert err.value.key == "calibration"


def test_dump_yaml_round_trip():
    cfg = params.config_from_dict(DemoConfig, {"voxel_m": 0.3, "rings": [9],
                                               "calibration.boresight_rpy_deg": [0.3, -0.2, 0.4]})
    text = params.dump_yaml({"demo": cfg})
    doc = yaml.safe_load(text)
    assert doc["demo"]["ros__parameters"]["calibration"]["boresight_rpy_deg"] == \
        [0.3, -0.2, 0.4]
    back = params.config_from_dict(DemoConfig, params.load_params_dict(doc, "demo"))
    assert back == cfg
    assert params.config_to_dict(back)["calibration.boresight_rpy_deg"] == [0.3, -0.2, 0.4]


def test_node_declare_config_with_overrides():
    from lidar_registration.runtime import Node

    ctx = ReplayContext()
    node = Node("demo", context=ctx, parameter_overrides={"voxel_m": 0.4,
                                                          "calibration.lever_arm_m": [1, 2, 3],
                                                          "use_sim_time": True})
    cfg = node.declare_config(DemoConfig)
    assert cfg.voxel_m == 0.4 and cfg.calibration.lever_arm_m == [1.0, 2.0, 3.0]
    assert node.get_parameter("calibration.lever_arm_m").value == [1, 2, 3]
    assert node.get_parameter("max_points").value == 1000  # default from the dataclass
    assert node.get_parameter("use_sim_time").value is True
    assert node.effective_parameters()["calibration.lever_arm_m"] == [1.0, 2.0, 3.0]

    class DemoNode(Node):
        def __init__(self, **kw):
            super().__init__("demo_node", **kw)
            self.config = self.declare_config(DemoConfig)
            self.declare_parameter("declared_later", 1)  # order must not matter

    assert DemoNode(context=ctx, parameter_overrides={"declared_later": 2}).get_parameter(
        "declared_later").value == 2
    with pytest.raises(ParameterError) as err:
        DemoNode(context=ctx, parameter_overrides={"voxle_m": 0.4})
    assert err.value.key == "voxle_m"
    with pytest.raises(ParameterError) as err:
        DemoNode(context=ctx, parameter_overrides={"max_points": "many"})
    assert err.value.key == "max_points"


def test_parse_node_args_ros_form(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text(YAML)
    ns = parse_node_args(["--backend", "replay", "--ros-args", "-p", "voxel_m:=0.3",
                          "-p", "rings:=[1, 2]", "-p", "frame:=base_link", "-p",
                          "enabled:=false", "-r", "points:=/velodyne_points",
                          "-r", "__ns:=/car", "-r", "__node:=demo_x", "--params-file",
                          str(path), "--", "ignored"])
    assert ns.backend == "replay"
    assert ns.overrides == {"voxel_m": 0.3, "rings": [1, 2], "frame": "base_link",
                            "enabled": False}
    assert ns.remappings == {"points": "/velodyne_points"}
    assert ns.namespace == "/car" and ns.node_name == "demo_x"
    assert ns.params_file == [str(path)]
    ns2 = parse_node_args(["--params-file", "a.yaml", "--output-dir", "/tmp/x"])
    assert ns2.params_file == ["a.yaml"] and ns2.output_dir == "/tmp/x" and ns2.overrides == {}
