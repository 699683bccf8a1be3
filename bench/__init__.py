"""Benchmarks: ``python -m bench.NAME`` (or ``lidar-registration bench``); each writes
``bench/results/<name>.json`` and prints a table. Timing is never asserted in tests."""
