"""``process``'s start: open3d is imported without plotly and dash (its draw_plotly viewer),
which still work when called."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                          text=True, timeout=120)


def test_open3d_imported_without_plotly_and_dash_which_still_work():
    pytest.importorskip("open3d")
    r = _run("""
        import sys
        from lidar_registration.offline import _import_open3d_lightly

        _import_open3d_lightly()
        import open3d as o3d
        import numpy as np

        assert "plotly" not in sys.modules and "dash" not in sys.modules, "imported"
        assert "open3d.visualization.draw_plotly" not in sys.modules  # no stand-in left
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.eye(3)))
        assert len(o3d.geometry.KDTreeFlann(pc).search_knn_vector_3d(pc.points[0], 2)[1]) == 2
        from importlib.util import find_spec

        if find_spec("plotly") is None or find_spec("dash") is None:
            print("no plotly")
            raise SystemExit(0)
        fig = o3d.visualization.get_plotly_fig([pc])  # the real function, imported now
        assert type(fig).__name__ == "Figure", type(fig)
        print("ok")
    """)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() in ("ok", "no plotly")


def test_open3d_imported_already_is_left_alone():
    pytest.importorskip("open3d")
    r = _run("""
        import sys
        import open3d
        from lidar_registration.offline import _import_open3d_lightly

        before = dict(sys.modules)
        _import_open3d_lightly()
        assert sys.modules == before
        assert sys.modules["open3d.visualization.draw_plotly"].__file__
        print("ok")
    """)
    assert r.returncode == 0, r.stderr


def test_filterpy_imported_without_scipy_stats_whose_functions_still_work():
    r = _run("""
        import sys
        from lidar_registration.offline import _import_filterpy_lightly

        _import_filterpy_lightly()
        import numpy as np
        from filterpy.kalman import KalmanFilter

        assert "scipy.stats" not in sys.modules, "imported"
        assert "filterpy.stats" not in sys.modules  # no stand-in left
        kf = KalmanFilter(dim_x=2, dim_z=1)
        kf.x = np.zeros((2, 1))
        kf.F = np.array([[1.0, 1.0], [0.0, 1.0]])
        kf.H = np.array([[1.0, 0.0]])
        kf.predict()
        kf.update(np.array([[1.0]]))
        # the likelihood calls filterpy.stats.logpdf: the real one, imported now
        from scipy.stats import multivariate_normal

        expected = multivariate_normal.logpdf(1.0, 0.0, float(kf.S[0, 0]))
        assert abs(kf.log_likelihood - expected) < 1e-12, (kf.log_likelihood, expected)
        import filterpy.stats

        assert filterpy.stats.logpdf.__module__ == "filterpy.stats.stats"
        print("ok")
    """)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"


def test_process_builds_every_node_without_scipy_stats():
    r = _run("""
        import sys
        from lidar_registration.offline import _import_filterpy_lightly, _import_open3d_lightly

        _import_open3d_lightly()
        _import_filterpy_lightly()
        from lidar_registration.nodes import NODE_MODULES, node_class

        for name in NODE_MODULES:
            node_class(name)
        import lidar_registration.report  # noqa: F401
        assert "scipy.stats" not in sys.modules, "a node imports scipy.stats"
        print("ok")
    """)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"


def test_keep_freed_memory_sets_mallopt_where_glibc_has_it():
    r = _run("""
        import ctypes.util
        import numpy as np
        from lidar_registration.offline import keep_freed_memory

        ok = keep_freed_memory()
        assert ok == (ctypes.util.find_library("c") is not None
                      and hasattr(ctypes.CDLL(ctypes.util.find_library("c")), "mallopt")), ok
        for _ in range(20):  # allocations work as before
            a = np.ones(3_000_000)
            assert a.sum() == 3_000_000
            del a
        print("ok" if ok else "no glibc")
    """)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() in ("ok", "no glibc")


def test_keep_freed_memory_halves_page_faults_of_a_cloud_loop():
    # the effect it is there for: a loop that allocates and frees three 5 MB arrays at a
    # time (glibc trims its heap once more than twice its mmap threshold is free at the
    # top) faults in fresh pages at every turn by default, and reuses them with it
    code = """
        import resource, sys
        import numpy as np
        from lidar_registration.offline import keep_freed_memory

        if sys.argv[1] == "on" and not keep_freed_memory():
            print("no glibc")
            raise SystemExit(0)
        a = np.ones(10)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(50):
            a, b, c = np.ones(650_000), np.ones(650_000), np.ones(650_000)
            del a, b, c
        print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    """
    faults = {}
    for mode in ("off", "on"):
        r = subprocess.run([sys.executable, "-c", textwrap.dedent(code), mode],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        faults[mode] = r.stdout.strip()
    if faults["on"] == "no glibc":
        pytest.skip("no glibc mallopt")
    assert int(faults["on"]) * 2 < int(faults["off"]), faults


def test_previous_outputs_are_set_aside_and_deleted_beside_the_run(tmp_path):
    from lidar_registration import offline

    (tmp_path / "output.mcap").write_bytes(b"old" * 1000)
    (tmp_path / "map.las").write_bytes(b"old")
    (tmp_path / "summary.json").write_text("{}")  # small: rewritten in place, kept
    stale = tmp_path / ".old-1"  # left by a killed run
    stale.mkdir()
    (stale / "output.mcap").write_bytes(b"older")
    folders = offline._set_aside_old_outputs(tmp_path)
    # renamed at once: a new run opens fresh files, nothing is truncated on its path
    assert not (tmp_path / "output.mcap").exists() and not (tmp_path / "map.las").exists()
    assert (tmp_path / "summary.json").exists()
    assert stale in folders and len(folders) == 2
    moved = next(f for f in folders if f != stale)
    assert sorted(p.name for p in moved.iterdir()) == ["map.las", "output.mcap"]
    thread = offline._delete_in_background(folders)
    thread.join(timeout=30)
    assert not any(f.exists() for f in folders)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]
    # nothing to move or delete: no thread
    assert offline._set_aside_old_outputs(tmp_path) == []
    assert offline._delete_in_background([]) is None


def test_a_bag_among_the_outputs_is_refused_before_anything_is_moved(tmp_path):
    from lidar_registration import offline

    run = tmp_path / "run"
    run.mkdir()
    (run / "output.mcap").write_bytes(b"a previous run's recording, now the input")
    for bag, out in ((run / "output.mcap", run), (run, run)):
        with pytest.raises(ValueError, match="choose another --out"):
            offline.process_bag(bag, out, progress=False, report=False)
    assert (run / "output.mcap").read_bytes().startswith(b"a previous run")
    offline._check_not_an_output(run / "output.mcap", tmp_path / "elsewhere")  # fine
