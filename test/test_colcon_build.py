"""The package builds with `colcon build` (also `--symlink-install`) as an ament_python package:
after `source install/setup.bash` the `ros2 run graph_slam_backend optimize` executable works,
`lib/graph_slam_backend` holds exactly the five ROS executables (what `ros2 pkg executables`
lists), the launch file is installed, and `colcon test` runs the package's pytest suite and
`colcon test-result` reports it.

Uses the colcon and Python of the test interpreter's environment (requirements/dev.txt).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

PACKAGE = "graph_slam_backend"
ROS_EXECUTABLES = ("optimize", "node", "replay", "play", "make_bag")
# A fast, ROS-free test file for `colcon test` (never the whole suite from inside the suite).
COLCON_TEST_FILE = "test/test_residuals.py"

pytestmark = pytest.mark.colcon

# Resolve the executable the way `ros2 run` does, inside the sourced workspace.
RESOLVE = (
    "from ament_index_python.packages import get_package_prefix; "
    f"print(get_package_prefix('{PACKAGE}'))"
)
PROBE = f"import {PACKAGE} as p; print(list(p.__path__)[0])"
# Which kernels the first process of the workspace runs, and where the compiled loops live.
KERNELS = (
    "import json; from graph_slam_backend.solver import kernel_dispatch, loops; "
    "print(json.dumps([kernel_dispatch.kernel_status(), loops.__file__]))"
)
# What the launch file's default params_file resolves to, inside the sourced workspace.
LAUNCH_DEFAULT = (
    "import runpy, sys; "
    "print(runpy.run_path(sys.argv[1])['default_params_file']())"
)


@dataclass(frozen=True)
class Workspace:
    root: Path
    env: dict[str, str]

    @property
    def install_dir(self) -> Path:
        return self.root / "install" / PACKAGE

    def colcon(self, *args: str, timeout: float = 180) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [_colcon(), *args], cwd=self.root, env=self.env, capture_output=True, text=True,
            timeout=timeout,
        )

    def sourced(self, script: str, **variables: str) -> subprocess.CompletedProcess[str]:
        """Run a bash ``script`` after ``source install/setup.bash``."""
        prologue = (
            "set -eo pipefail  # no -u: setup.bash scripts are not written for nounset\n"
            "source install/setup.bash\n"
        )
        return subprocess.run(
            ["bash", "-c", prologue + script], cwd=self.root,
            env={**self.env, "PYTHON": sys.executable, **variables},
            capture_output=True, text=True, timeout=120,
        )


def _colcon() -> str:
    found = shutil.which("colcon", path=str(Path(sys.executable).parent)) or shutil.which(
        "colcon"
    )
    if found is None:
        pytest.fail("colcon not found: install requirements/dev.txt (make test does)")
    return found


def _built_workspace(root: Path, copy_package: Callable[[Path], Path], *options: str) -> Workspace:
    copy_package(root / "src" / PACKAGE)
    env = dict(os.environ)
    env["COLCON_HOME"] = str(root / "colcon_home")  # no user defaults / mixins
    for var in ("AMENT_PREFIX_PATH", "COLCON_PREFIX_PATH"):  # no foreign overlays
        env.pop(var, None)
    # The compiled loops at -O0: these tests check how colcon builds and installs them, not
    # their speed, and gcc compiles them 4-5x faster so (about 4 s instead of 17 s a build).
    env["CFLAGS"] = f"{env.get('CFLAGS', '')} -O0".strip()
    workspace = Workspace(root, env)
    build = workspace.colcon(
        "build", "--base-paths", "src", "--event-handlers", "console_direct+", *options
    )
    assert build.returncode == 0, f"colcon build failed:\n{build.stdout}\n{build.stderr}"
    return workspace


@pytest.fixture(scope="module")
def workspace(
    tmp_path_factory: pytest.TempPathFactory, copy_package: Callable[[Path], Path]
) -> Workspace:
    """``colcon build`` of a clean copy of the package in a temp workspace."""
    return _built_workspace(tmp_path_factory.mktemp("ws"), copy_package)


@pytest.fixture(scope="module")
def symlink_workspace(
    tmp_path_factory: pytest.TempPathFactory, copy_package: Callable[[Path], Path]
) -> Workspace:
    """``colcon build --symlink-install`` of a clean copy of the package."""
    return _built_workspace(tmp_path_factory.mktemp("ws_symlink"), copy_package,
                            "--symlink-install")


def _assert_ros_layout(install_dir: Path) -> None:
    """lib/<pkg> holds exactly the ROS executables; console scripts in bin; launch, config,
    the security policy."""
    lib_dir = install_dir / "lib" / PACKAGE
    assert sorted(p.name for p in lib_dir.iterdir()) == sorted(ROS_EXECUTABLES)
    for path in lib_dir.iterdir():
        assert path.is_file() and os.access(path, os.X_OK), f"{path} is not executable"
    scripts = sorted(p.name for p in (install_dir / "bin").iterdir())
    assert scripts == sorted(f"graph_slam_{name}" for name in ROS_EXECUTABLES)
    share = install_dir / "share" / PACKAGE
    assert (share / "launch" / "backend.launch.py").is_file()
    assert (share / "config" / "backend.yaml").is_file()
    assert (share / "security" / "graph_slam_backend.policy.xml").is_file()


def _assert_ros2_run_optimize(workspace: Workspace, graph: Path) -> None:
    """Source the workspace, resolve `optimize` as `ros2 run` does, run it on ``graph``."""
    script = f"""
echo "module_dir=$("$PYTHON" -c "{PROBE}")" >&2
prefix=$("$PYTHON" -c "{RESOLVE}")
exe="$prefix/lib/{PACKAGE}/optimize"
test -x "$exe"
"$exe" "$GRAPH" --json
"""
    run = workspace.sourced(script, GRAPH=str(graph))
    assert run.returncode == 0, f"stdout:\n{run.stdout}\nstderr:\n{run.stderr}"
    assert f"module_dir={workspace.install_dir}/" in run.stderr or (
        f"module_dir={workspace.root}/build/{PACKAGE}/" in run.stderr  # --symlink-install
    ), f"imported a copy outside the workspace:\n{run.stderr}"
    report = json.loads(run.stdout)
    assert (report["vertices"], report["edges"]) == (4, 4)
    assert report["status"] == "converged"
    assert report["chi2_final"] <= report["chi2_initial"]


def _assert_compiled_loops_in_use(workspace: Workspace) -> None:
    """colcon built the compiled loops: the workspace's first process runs them."""
    from graph_slam_backend.solver.kernel_dispatch import ENV_VARIABLE, load_compiled

    if load_compiled()[0] is None:
        pytest.skip("the compiled loops are not built here either (no Cython or no compiler)")
    run = workspace.sourced(f'"$PYTHON" -c "{KERNELS}"', **{ENV_VARIABLE: "auto"})
    assert run.returncode == 0, f"stdout:\n{run.stdout}\nstderr:\n{run.stderr}"
    status, module_file = json.loads(run.stdout)
    assert status["active"] == "compiled", status
    assert Path(module_file).resolve().is_relative_to(workspace.root.resolve()), module_file


def _assert_launch_default_installed(workspace: Workspace) -> None:
    """The launch file's default params_file is the installed config/backend.yaml."""
    launch_file = workspace.install_dir / "share" / PACKAGE / "launch" / "backend.launch.py"
    run = workspace.sourced(f'"$PYTHON" -c "{LAUNCH_DEFAULT}" "$LAUNCH_FILE"',
                            LAUNCH_FILE=str(launch_file))
    assert run.returncode == 0, f"stdout:\n{run.stdout}\nstderr:\n{run.stderr}"
    default = Path(run.stdout.strip())
    assert default == workspace.install_dir / "share" / PACKAGE / "config" / "backend.yaml"
    assert default.is_file()


def test_colcon_build_and_ros2_run(workspace: Workspace, small_g2o_2d: Path) -> None:
    _assert_ros_layout(workspace.install_dir)
    _assert_ros2_run_optimize(workspace, small_g2o_2d)
    _assert_launch_default_installed(workspace)
    _assert_compiled_loops_in_use(workspace)


def test_symlink_install_and_ros2_run(symlink_workspace: Workspace, small_g2o_2d: Path) -> None:
    _assert_ros_layout(symlink_workspace.install_dir)
    launchers = symlink_workspace.install_dir / "lib" / PACKAGE
    assert all((launchers / name).is_symlink() for name in ROS_EXECUTABLES)
    _assert_ros2_run_optimize(symlink_workspace, small_g2o_2d)
    _assert_launch_default_installed(symlink_workspace)
    _assert_compiled_loops_in_use(symlink_workspace)


def test_colcon_test_runs_pytest_and_reports_results(workspace: Workspace) -> None:
    test = workspace.colcon(
        "test", "--base-paths", "src", "--event-handlers", "console_direct+",
        "--pytest-args", COLCON_TEST_FILE,
    )
    assert test.returncode == 0, f"colcon test failed:\n{test.stdout}\n{test.stderr}"

    result_xml = workspace.root / "build" / PACKAGE / "pytest.xml"
    cases = ET.parse(result_xml).getroot().findall(".//testcase")
    module = f"{PACKAGE}.{COLCON_TEST_FILE.removesuffix('.py').replace('/', '.')}"
    assert cases, f"no test cases in {result_xml}"
    assert {case.get("classname") for case in cases} == {module}
    assert all(len(case) == 0 for case in cases), "a test failed, errored or was skipped"

    result = workspace.colcon("test-result", "--all", "--verbose", timeout=60)
    assert result.returncode == 0, f"colcon test-result:\n{result.stdout}\n{result.stderr}"
    counts = f"{len(cases)} tests, 0 errors, 0 failures, 0 skipped"
    assert re.search(rf"build/{PACKAGE}/pytest\.xml: {counts}$", result.stdout, re.M), (
        result.stdout
    )
    assert re.search(rf"^Summary: {counts}$", result.stdout, re.M), result.stdout
