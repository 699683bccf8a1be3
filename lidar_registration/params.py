"""One typed config schema for nodes, CLI and YAML.

Each node's configuration is a frozen dataclass (defaults + ``__post_init__``
validation). This module walks such a dataclass to

- list its ROS parameters (dotted names for nested sections:
  ``calibration.lever_arm_m``) with their defaults, for ``Node.declare_config``;
- build it from a flat ``{dotted_name: value}`` dict with strict type checks
  (:func:`config_from_dict`), raising :class:`ParameterError` naming the key;
- load ROS 2 parameter YAML (``node_name: ros__parameters:`` and ``/**:``)
  (:func:`load_params_file`) and write it back (:func:`dump_yaml`).
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from typing import Any

import yaml

__all__ = [
    "ParameterError",
    "RESERVED_PARAMETERS",
    "config_fields",
    "config_from_dict",
    "config_to_dict",
    "load_params_file",
    "load_params_dict",
    "load_params_sections",
    "dump_yaml",
    "flatten",
]

#: parameters every node has, handled by the runtime rather than a node's schema
RESERVED_PARAMETERS = {"use_sim_time": False}


class ParameterError(ValueError):
    """A parameter that is unknown, of the wrong type, or fails validation."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"parameter {key!r}: {message}")
        self.key = key


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _field_default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def config_fields(cls: type, prefix: str = "", defaults: Any = None
                  ) -> list[tuple[str, Any, Any]]:
    """``[(dotted_name, type, default), ...]`` of a config dataclass, nested flattened.

    A nested section's defaults come from the parent's default instance when it gives
    one (``planes: PlanarMapConfig = PlanarMapConfig(enabled=False)``), else from the
    section class.
    """
    out: list[tuple[str, Any, Any]] = []
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        if not f.init or f.name.startswith("_"):
            continue
        tp = hints[f.name]
        name = prefix + f.name
        default = getattr(defaults, f.name) if defaults is not None else _field_default(f)
        if dataclasses.is_dataclass(tp):
            sub = default if dataclasses.is_dataclass(default) else None
            out.extend(config_fields(tp, name + ".", sub))
            continue
        if default is dataclasses.MISSING:
            raise TypeError(f"config field {name} needs a default")
        out.append((name, tp, default))
    return out


def _check_value(key: str, tp: Any, value: Any) -> Any:
    origin = typing.get_origin(tp)
    if tp is bool:
        if not isinstance(value, bool):
            raise ParameterError(key, f"expected a bool, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParameterError(key, f"expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(key, f"expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ParameterError(key, f"expected a string, got {value!r}")
        return value
    if origin in (list, tuple):
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ParameterError(key, f"expected a list, got {value!r}")
        inner = args[0] if args else Any
        items = [_check_value(f"{key}[{i}]", inner, v) if inner is not Any else v
                 for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    return value


def config_from_dict(cls: type, values: dict[str, Any] | None = None, prefix: str = "",
                     strict: bool = True) -> Any:
    """Build config ``cls`` from flat dotted ``values`` (missing keys keep defaults).

    Unknown keys raise :class:`ParameterError` when ``strict``; a ``ValueError``
    from the dataclass's own validation is re-raised as ParameterError.
    """
    values = dict(values or {})
    for reserved in RESERVED_PARAMETERS:
        values.pop(reserved, None)
    hints = _hints(cls)
    kwargs: dict[str, Any] = {}
    consumed: set[str] = set()
    for f in dataclasses.fields(cls):
        if not f.init or f.name.startswith("_"):
            continue
        tp = hints[f.name]
        name = prefix + f.name
        if dataclasses.is_dataclass(tp):
            sub = {k: v for k, v in values.items() if k.startswith(name + ".")}
            consumed.update(sub)
            base = _field_default(f)
            if dataclasses.is_dataclass(base):
                # start from the parent's default instance, not the section class defaults
                sub = {**{f"{name}.{k}": v for k, v in config_to_dict(base).items()}, **sub}
            kwargs[f.name] = config_from_dict(tp, sub, name + ".", strict=strict)
            continue
        if name in values:
            kwargs[f.name] = _check_value(name, tp, values[name])
            consumed.add(name)
    if strict:
        unknown = sorted(set(values) - consumed)
        if unknown:
            known = ", ".join(n for n, _, _ in config_fields(cls, prefix))
            raise ParameterError(unknown[0], f"unknown parameter (known: {known})")
    try:
        return cls(**kwargs)
    except ParameterError:
        raise
    except (ValueError, TypeError) as exc:
        raise ParameterError(prefix.rstrip(".") or cls.__name__, str(exc)) from exc


def config_to_dict(cfg: Any, prefix: str = "") -> dict[str, Any]:
    """Flat ``{dotted_name: value}`` of a config instance (lists, not tuples)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        if not f.init or f.name.startswith("_"):
            continue
        value = getattr(cfg, f.name)
        name = prefix + f.name
        if dataclasses.is_dataclass(value):
            out.update(config_to_dict(value, name + "."))
        else:
            out[name] = list(value) if isinstance(value, tuple) else value
    return out


def flatten(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested YAML dict -> flat dotted keys (ROS 2 nests parameter names as maps)."""
    out: dict[str, Any] = {}
    for k, v in tree.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _unflatten(flat: dict[str, Any]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for key, value in flat.items():
        node = tree
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return tree


def load_params_dict(doc: dict[str, Any], node_name: str) -> dict[str, Any]:
    """Parameters for ``node_name`` from a parsed ROS 2 params document (``/**`` first,
    then the node's own section, which wins)."""
    if not isinstance(doc, dict):
        raise ParameterError("<file>", "a params file must be a mapping of node names")
    out: dict[str, Any] = {}
    bare = node_name.lstrip("/").split("/")[-1]
    for section in ("/**", bare, "/" + bare, node_name):
        body = doc.get(section)
        if body is None:
            continue
        if not isinstance(body, dict) or "ros__parameters" not in body:
            raise ParameterError(section, "section has no 'ros__parameters' mapping")
        params = body["ros__parameters"] or {}
        if not isinstance(params, dict):
            raise ParameterError(section, "'ros__parameters' must be a mapping")
        out.update(flatten(params))
    return out


def load_params_file(path: str | Path, node_name: str) -> dict[str, Any]:
    """Flat parameters for ``node_name`` from a ROS 2 parameter YAML file."""
    with open(path, encoding="utf-8") as fh:
        doc = yaml.safe_load(fh) or {}
    return load_params_dict(doc, node_name)


def load_params_sections(path: str | Path, node_name: str
                         ) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(shared, own)``: the ``/**`` section and the node's own sections, flat.

    As in ROS 2, a ``/**`` parameter that a node does not declare is ignored by that node;
    a parameter in the node's own section that it does not declare is an error.
    """
    with open(path, encoding="utf-8") as fh:
        doc = yaml.safe_load(fh) or {}
    if not isinstance(doc, dict):
        raise ParameterError("<file>", "a params file must be a mapping of node names")
    shared = load_params_dict({k: v for k, v in doc.items() if k == "/**"}, node_name)
    own = load_params_dict({k: v for k, v in doc.items() if k != "/**"}, node_name)
    return shared, own


def dump_yaml(configs: dict[str, Any], extra: dict[str, dict[str, Any]] | None = None) -> str:
    """ROS 2 params YAML for ``{node_name: config_instance}`` (nested sections as maps)."""
    doc = {}
    for node, cfg in configs.items():
        flat = config_to_dict(cfg)
        if extra and node in extra:
            flat.update(extra[node])
        doc[node] = {"ros__parameters": _unflatten(flat)}
    return yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)
