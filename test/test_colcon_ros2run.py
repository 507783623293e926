"""`ros2 run rolls_ros occupancy_node` finds the executable (ros2cli itself is not available
as a wheel, so resolve it the way ros2run does: ament index -> <prefix>/lib/<pkg>/<exe>)."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory):
    colcon = Path(sys.executable).with_name("colcon")
    if not colcon.exists():
        pytest.fail(f"colcon is not installed next to {sys.executable}; run make setup")
    base = tmp_path_factory.mktemp("colcon")
    src = base / "src" / "rolls_ros"
    # Copy the package sources only (not .venv) so colcon sees one clean package.
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".venv", ".git", "__pycache__", "*.egg-info",
                                                             "build", "install", "log", "test"))
    proc = subprocess.run(
        [str(colcon), "--log-base", str(base / "log"), "build", "--base-paths", str(base / "src"),
         "--build-base", str(base / "build"), "--install-base", str(base / "install")],
        cwd=base, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return base / "install"


def test_ament_index_resolves_executable(colcon_install, monkeypatch):
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    prefix_root = colcon_install / "rolls_ros"
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix_root))
    prefix = Path(get_package_prefix("rolls_ros"))
    assert prefix == prefix_root
    assert (Path(get_package_share_directory("rolls_ros")) / "package.xml").is_file()
    for exe in ("occupancy_node", "rolls"):
        path = prefix / "lib" / "rolls_ros" / exe
        assert path.is_file(), f"{path} missing"
        assert os.access(path, os.X_OK), f"{path} not executable"


def test_installed_executable_runs(colcon_install):
    exe = colcon_install / "rolls_ros" / "lib" / "rolls_ros" / "rolls"
    env = dict(os.environ)
    site = colcon_install / "rolls_ros" / "lib" / "python3.11" / "site-packages"
    env["PYTHONPATH"] = str(site) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([sys.executable, str(exe), "--help"], capture_output=True, text=True, env=env, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "simulate" in proc.stdout
    # The executable resolved by ros2run must be the installed copy, not the source tree.
    node = colcon_install / "rolls_ros" / "lib" / "rolls_ros" / "occupancy_node"
    proc = subprocess.run([sys.executable, str(node), "--help"], capture_output=True, text=True, env=env,
                          timeout=120, cwd=colcon_install)
    assert "Traceback" not in proc.stderr, proc.stderr
