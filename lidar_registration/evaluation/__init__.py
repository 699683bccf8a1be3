"""Metrics of a processed run against the simulator's independent ground truth.

Each module in :data:`METRIC_MODULES` has ``compute(run_dir, truth) -> dict`` of
dotted metric names; it reads only the run's outputs (``output.mcap`` and the
product files) and the truth (``evaluation.truth.load_truth``).
"""

from __future__ import annotations

import importlib
import logging
import traceback
from pathlib import Path
from typing import Any

__all__ = ["METRIC_MODULES", "evaluate_run"]

log = logging.getLogger(__name__)

METRIC_MODULES = [
    "lidar_registration.evaluation.georef",
    "lidar_registration.evaluation.deskew",
    "lidar_registration.evaluation.obstacles",
    "lidar_registration.evaluation.mapping",
    "lidar_registration.evaluation.planes",
]


def evaluate_run(run_dir: str | Path, truth_dir: str | Path,
                 modules: list[str] | None = None) -> tuple[dict[str, Any], dict[str, str]]:
    """``(metrics, errors)``: every metric module's figures, and why any module gave none."""
    from lidar_registration.evaluation.truth import load_truth

    run_dir = Path(run_dir)
    truth = load_truth(truth_dir)
    metrics: dict[str, Any] = {}
    errors: dict[str, str] = {}
    for name in modules or METRIC_MODULES:
        short = name.rsplit(".", 1)[-1]
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                errors[short] = "metric module not available"
                continue
            raise
        try:
            metrics.update(module.compute(run_dir, truth))
        except Exception as exc:  # one group's failure must not hide the others
            errors[short] = f"{type(exc).__name__}: {exc}"
            log.error("metrics %s failed: %s\n%s", short, exc, traceback.format_exc())
    return metrics, errors
