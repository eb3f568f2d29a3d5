"""The package builds with `colcon build` as an ament_python package, and after
`source install/setup.bash` the `ros2 run graph_slam_backend optimize` executable works.

Uses the colcon and Python of the test interpreter's environment (requirements/dev.txt).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

PACKAGE = "graph_slam_backend"

pytestmark = pytest.mark.colcon

# Resolve the executable the way `ros2 run` does, inside the sourced workspace.
RESOLVE = (
    "from ament_index_python.packages import get_package_prefix; "
    f"print(get_package_prefix('{PACKAGE}'))"
)
PROBE = f"import {PACKAGE} as p; print(list(p.__path__)[0])"


def _colcon() -> str:
    found = shutil.which("colcon", path=str(Path(sys.executable).parent)) or shutil.which(
        "colcon"
    )
    if found is None:
        pytest.fail("colcon not found: install requirements/dev.txt (make test does)")
    return found


def test_colcon_build_and_ros2_run(
    tmp_path: Path, copy_package: Callable[[Path], Path], small_g2o_2d: Path
) -> None:
    workspace = tmp_path / "ws"
    copy_package(workspace / "src" / PACKAGE)
    env = dict(os.environ)
    env["COLCON_HOME"] = str(tmp_path / "colcon_home")  # no user defaults / mixins
    for var in ("AMENT_PREFIX_PATH", "COLCON_PREFIX_PATH"):  # no foreign overlays
        env.pop(var, None)

    build = subprocess.run(
        [_colcon(), "build", "--base-paths", "src", "--event-handlers", "console_direct+"],
        cwd=workspace, env=env, capture_output=True, text=True, timeout=180,
    )
    assert build.returncode == 0, f"colcon build failed:\n{build.stdout}\n{build.stderr}"

    lib_dir = workspace / "install" / PACKAGE / "lib" / PACKAGE
    assert (lib_dir / "graph_slam_optimize").is_file(), "console scripts belong in lib/<pkg>"

    script = f"""
set -eo pipefail  # no -u: setup.bash scripts are not written for nounset
source install/setup.bash
echo "module_dir=$("$PYTHON" -c "{PROBE}")" >&2
prefix=$("$PYTHON" -c "{RESOLVE}")
exe="$prefix/lib/{PACKAGE}/optimize"
test -x "$exe"
"$exe" "$GRAPH" --json
"""
    env.update(PYTHON=sys.executable, GRAPH=str(small_g2o_2d))
    run = subprocess.run(
        ["bash", "-c", script], cwd=workspace, env=env, capture_output=True, text=True,
        timeout=120,
    )
    assert run.returncode == 0, f"stdout:\n{run.stdout}\nstderr:\n{run.stderr}"
    install_dir = workspace / "install" / PACKAGE
    assert f"module_dir={install_dir}/" in run.stderr, "imported a copy outside the workspace"
    report = json.loads(run.stdout)
    assert (report["vertices"], report["edges"]) == (4, 4)
    assert report["status"] == "converged"
    assert report["chi2_final"] <= report["chi2_initial"]
