"""The whole library imports with ``rclpy`` and ``cyclonedds`` blocked.

Only the backend modules ``runtime.dds`` and ``runtime.rclpy_backend`` may need them
(and even they import lazily). Runs in a subprocess so the block cannot leak.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

ALLOWED = ("lidar_registration.runtime.dds", "lidar_registration.runtime.rclpy_backend")

SCRIPT = textwrap.dedent(r"""
    import importlib, json, pkgutil, sys, traceback

    BLOCKED = ("rclpy", "cyclonedds", "rosidl_runtime_py", "rclpy_message_converter")
    ALLOWED = %(allowed)r
    attempts = []
    current = [None]

    class Block:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                attempts.append((current[0], name))
                raise ImportError(f"{name} is blocked in this test")
            return None

    sys.meta_path.insert(0, Block())
    for mod in list(sys.modules):
        if mod.split(".")[0] in BLOCKED:
            del sys.modules[mod]

    import lidar_registration
    names = ["lidar_registration"]
    names += [m.name for m in pkgutil.walk_packages(lidar_registration.__path__,
                                                    "lidar_registration.",
                                                    onerror=lambda n: None)]
    try:
        import lidar_registration.nodes as nodes_pkg
        names += ["lidar_registration.nodes"] + [
            m.name for m in pkgutil.walk_packages(nodes_pkg.__path__,
                                                  "lidar_registration.nodes.")]
    except ImportError:
        pass
    names = sorted(set(names))
    failures = {}
    for name in names:
        current[0] = name
        try:
            importlib.import_module(name)
        except BaseException as exc:
            failures[name] = "".join(traceback.format_exception_only(type(exc), exc)).strip()
    current[0] = None
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
    print(json.dumps({"names": names, "failures": failures, "attempts": attempts,
                      "loaded": loaded}))
""")


def test_library_imports_without_rclpy_or_cyclonedds():
    proc = subprocess.run([sys.executable, "-c", SCRIPT % {"allowed": ALLOWED}],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    names = out["names"]
    # the walk really found the package (not a vacuous pass)
    for must in ("lidar_registration.msgs.pointcloud2", "lidar_registration.io.bags",
                 "lidar_registration.runtime.replay", "lidar_registration.params",
                 "lidar_registration.cli"):
        assert must in names
    offenders = sorted({mod for mod, _ in out["attempts"]
                        if mod is not None and mod not in ALLOWED})
    assert not offenders, f"modules importing middleware at import time: {out['attempts']}"
    failed = {k: v for k, v in out["failures"].items() if k not in ALLOWED}
    assert not failed, f"modules that fail to import: {json.dumps(failed, indent=1)}"
    assert out["loaded"] == []
