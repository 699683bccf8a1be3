"""The console script's entry: batch commands end with their exit status, outputs flushed."""

from __future__ import annotations

import subprocess
import sys


def _entry(*args: str) -> subprocess.CompletedProcess:
    code = "from lidar_registration.cli import entry; entry()"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True,
                          text=True, timeout=120)


def test_batch_command_exit_status_and_stderr_survive_the_fast_exit(tmp_path):
    r = _entry("process", str(tmp_path / "no_such_bag"), "--out", str(tmp_path / "run"))
    assert r.returncode == 2
    assert "lidar-registration process:" in r.stderr


def test_batch_command_output_is_flushed_before_the_fast_exit(tmp_path):
    out = tmp_path / "drive"
    r = _entry("simulate", "--scenario", "urban", "--sensor", "vlp16", "--duration", "0.5",
               "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip(), "stdout lost"
    assert (out / "drive.mcap").stat().st_size > 0


def test_other_commands_exit_normally():
    r = _entry("config")
    assert r.returncode == 0 and "ros__parameters" in r.stdout


def test_a_profiler_still_gets_its_data_written(tmp_path):
    prof = tmp_path / "p.prof"
    code = ("import cProfile, sys; sys.argv = ['lidar-registration', 'process', 'nope']; "
            "from lidar_registration.cli import entry; "
            f"cProfile.run('entry()', {str(prof)!r})")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120)
    assert "no bag at nope" in r.stderr  # the command ran (cProfile.run swallows the exit)
    assert prof.exists() and prof.stat().st_size > 0
