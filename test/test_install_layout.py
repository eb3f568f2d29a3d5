"""A plain (non-editable) pip install gives the ROS 2 layout that `ros2 run` relies on.

Uses the ``installed_prefix`` fixture (``pip install --no-deps --prefix``), see conftest.py.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = "graph_slam_backend"
ROS_EXECUTABLES = ("optimize", "node", "replay", "play", "make_bag")
REPO_ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.install


def test_ament_index_marker_and_manifest(installed_prefix) -> None:
    share = installed_prefix.prefix / "share"
    assert (share / "ament_index" / "resource_index" / "packages" / PACKAGE).is_file()
    installed_manifest = share / PACKAGE / "package.xml"
    assert installed_manifest.read_text() == (REPO_ROOT / "package.xml").read_text()


def test_config_installed(installed_prefix) -> None:
    sources = sorted(p.name for p in (REPO_ROOT / "config").glob("*.yaml"))
    if not sources:
        pytest.skip("config/ has no *.yaml yet: nothing to install")
    config = installed_prefix.prefix / "share" / PACKAGE / "config"
    assert sorted(p.name for p in config.glob("*.yaml")) == sources
    assert "backend.yaml" in sources


@pytest.mark.parametrize("executable", ROS_EXECUTABLES)
def test_ros_executable_resolves(installed_prefix, executable: str) -> None:
    path = installed_prefix.ros2_run(executable)  # asserts: regular file, executable
    assert path.parent == installed_prefix.prefix / "lib" / PACKAGE


def test_lib_dir_holds_exactly_the_ros_executables(installed_prefix) -> None:
    """What ``ros2 pkg executables graph_slam_backend`` lists: the five tools, no scripts."""
    lib_dir = installed_prefix.prefix / "lib" / PACKAGE
    assert sorted(p.name for p in lib_dir.iterdir()) == sorted(ROS_EXECUTABLES)


def test_launch_file_installed(installed_prefix) -> None:
    """The launch file is installed and its default params_file is the installed config."""
    share = installed_prefix.prefix / "share" / PACKAGE
    launch_file = share / "launch" / "backend.launch.py"
    assert launch_file.read_text() == (REPO_ROOT / "launch" / "backend.launch.py").read_text()
    probe = "import runpy, sys; print(runpy.run_path(sys.argv[1])['default_params_file']())"
    found = subprocess.run(
        [sys.executable, "-c", probe, str(launch_file)], env=installed_prefix.env,
        capture_output=True, text=True, timeout=60,
    )
    assert found.returncode == 0, found.stderr
    assert Path(found.stdout.strip()) == share / "config" / "backend.yaml"
    assert (share / "config" / "backend.yaml").is_file()


def test_security_policy_installed(installed_prefix) -> None:
    """The SROS2 permissions policy goes to share/graph_slam_backend/security, unchanged."""
    sources = sorted((REPO_ROOT / "security").glob("*.policy.xml"))
    assert [p.name for p in sources] == ["graph_slam_backend.policy.xml"]
    security = installed_prefix.prefix / "share" / PACKAGE / "security"
    assert sorted(p.name for p in security.iterdir()) == [p.name for p in sources]
    for source in sources:
        assert (security / source.name).read_bytes() == source.read_bytes()


def test_foxglove_layout_installed(installed_prefix) -> None:
    """The Foxglove layout goes to share/graph_slam_backend/config beside the parameters."""
    source = REPO_ROOT / "config" / "foxglove_layout.json"
    installed = installed_prefix.prefix / "share" / PACKAGE / "config" / source.name
    assert installed.read_bytes() == source.read_bytes()


def test_no_generic_console_script_on_path(installed_prefix) -> None:
    bin_dir = installed_prefix.bin_dir
    installed = sorted(p.name for p in bin_dir.iterdir()) if bin_dir.is_dir() else []
    assert "node" not in installed, "a `node` in bin/ would shadow Node.js"
    assert all(name.startswith("graph_slam_") for name in installed), installed
    assert {f"graph_slam_{name}" for name in ROS_EXECUTABLES} <= set(installed)


def test_installed_package_is_imported(installed_prefix) -> None:
    """With the fixture's env, Python imports the installed copy, not the source tree."""
    probe = (
        "import graph_slam_backend as p, msg_adapters as m; "
        "print(list(p.__path__)[0], list(m.__path__)[0])"
    )
    found = subprocess.run(
        [sys.executable, "-c", probe], env=installed_prefix.env, cwd=installed_prefix.prefix,
        capture_output=True, text=True, timeout=60, check=True,
    ).stdout.split()
    assert len(found) == 2
    for package_dir in found:
        assert Path(package_dir).is_relative_to(installed_prefix.site_packages), package_dir


KERNELS_PROBE = (
    "import json; from graph_slam_backend.solver import kernel_dispatch, loops; "
    "print(json.dumps([kernel_dispatch.kernel_status(), loops.__file__]))"
)


def test_first_process_of_the_install_uses_the_compiled_loops(installed_prefix) -> None:
    """pip built the compiled loops into the install: its first process runs them.

    No warm-up, no cache, nothing compiled at run time (the test interpreter's own checkout
    must have them, else this machine cannot build them and the test is skipped).
    """
    from graph_slam_backend.solver.kernel_dispatch import ENV_VARIABLE, load_compiled

    if load_compiled()[0] is None:
        pytest.skip("the compiled loops are not built here either (no Cython or no compiler)")
    env = {k: v for k, v in installed_prefix.env.items() if k != ENV_VARIABLE}
    found = subprocess.run(
        [sys.executable, "-c", KERNELS_PROBE], env=env, cwd=installed_prefix.prefix,
        capture_output=True, text=True, timeout=60,
    )
    assert found.returncode == 0, found.stderr
    status, module_file = json.loads(found.stdout)
    assert status["active"] == "compiled", status
    assert Path(module_file).is_relative_to(installed_prefix.site_packages), module_file


def test_optimize_json_on_small_graph(installed_prefix, small_g2o_2d: Path) -> None:
    optimize = installed_prefix.ros2_run("optimize")
    out = subprocess.run(
        [str(optimize), str(small_g2o_2d), "--json"],
        env=installed_prefix.env, capture_output=True, text=True, timeout=120,
    )
    assert out.returncode == 0, f"stdout:\n{out.stdout}\nstderr:\n{out.stderr}"
    report = json.loads(out.stdout)
    expected = {"vertices", "edges", "iterations", "chi2_initial", "chi2_final", "time_s", "status"}
    assert expected <= report.keys()
    assert (report["vertices"], report["edges"]) == (4, 4)
    assert report["status"] == "converged"
    assert report["chi2_initial"] > 0.0
    assert math.isfinite(report["chi2_final"]) and report["chi2_final"] < 1e-6


BLOCK_CYTHON = (
    "import sys; sys.modules['Cython'] = None; sys.argv = ['setup.py', *sys.argv[1:]]; "
    "exec(compile(open('setup.py').read(), 'setup.py', 'exec'))"
)


@pytest.mark.parametrize("missing", ["Cython", "compiler"])
def test_the_build_succeeds_without_cython_or_a_compiler(missing, tmp_path, copy_package):
    """No Cython, or no C compiler: the build says so and succeeds, without the extension."""
    import os

    source = copy_package(tmp_path / "src")
    build = tmp_path / "build"
    if missing == "Cython":
        command = [sys.executable, "-c", BLOCK_CYTHON, "build", "--build-base", str(build)]
        env = dict(os.environ)
    else:
        command = [sys.executable, "setup.py", "build", "--build-base", str(build)]
        env = dict(os.environ, CC="false", LDSHARED="false")
    done = subprocess.run(command, cwd=source, env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, f"stdout:\n{done.stdout}\nstderr:\n{done.stderr}"
    said = "Cython is not installed" if missing == "Cython" else "building extension"
    assert said in done.stdout + done.stderr, done.stderr
    assert not list(build.rglob("*.so"))
    assert list(build.rglob("kernel_dispatch.py"))  # the package itself is built
