"""Benchmarks: ``python -m bench.NAME`` (or ``lidar-registration bench``); each writes
``bench/results/<name>.json`` and prints a table. Timing is never asserted in tests."""

import time as _time


def best_of(fn, repeat: int) -> tuple[float, float]:
    """(min wall ms, min process-CPU ms) of ``fn()`` over ``repeat`` runs: the machine is
    shared, the CPU figure is steadier."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = _time.perf_counter(), _time.process_time()
        fn()
        wall.append((_time.perf_counter() - t0) * 1e3)
        cpu.append((_time.process_time() - c0) * 1e3)
    return float(min(wall)), float(min(cpu))


def write_flat_results(name: str, result: dict) -> None:
    """Write ``bench/results/<name>.json`` and print the flat ``result`` as a table."""
    import json
    import pathlib

    out = pathlib.Path(__file__).resolve().parent / "results" / f"{name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    width = max(len(k) for k in result)
    for k, v in result.items():
        print(f"{k:<{width}}  {v}")
