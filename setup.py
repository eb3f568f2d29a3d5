"""Packaging for graph_slam_backend (ROS 2 ament_python package, also pip-installable).

Executables
-----------
``ros2 run graph_slam_backend X`` runs ``<prefix>/lib/graph_slam_backend/X``, and
``ros2 pkg executables graph_slam_backend`` lists every executable file in that directory.
The usual ament_python recipe makes X a console script and sends all console scripts there
through ``setup.cfg`` (``[install] install_scripts``). That only holds for ``setup.py
install`` (what colcon runs): pip builds a wheel and always writes console scripts to
``<prefix>/bin``, so a console script called ``node`` would shadow Node.js on PATH. So we
split the two roles:

* The console scripts all carry a ``graph_slam_`` prefix (``graph_slam_optimize``,
  ``graph_slam_node``, ...). The installer (pip or setuptools) writes each one with the
  shebang of the interpreter that installed the package, into ``<prefix>/bin``: pip always,
  colcon because ``setup.cfg`` says so (``[install] install_scripts`` for ``colcon build``,
  ``[develop] script_dir`` for ``colcon build --symlink-install``).
* The ROS executables (``optimize``, ``node``, ``replay``, ``play``, ``make_bag``) are
  small POSIX-shell launchers from ``launchers/``, installed as data files into
  ``lib/graph_slam_backend/`` (files keep their executable bit in the wheel; colcon's
  symlink install links them). Each one execs ``graph_slam_<name>`` from ``../../bin``
  (the scheme's scripts dir is ``<data dir>/bin`` for colcon, venvs, ``--prefix``,
  ``--user`` and system installs alike).

The result is the same tree for colcon, colcon ``--symlink-install`` and a non-editable pip
install: ``lib/graph_slam_backend`` holds exactly the five ROS executables, and nothing
generic lands on PATH. ``pip install -e`` installs no data files (development only).

Tests and launch file
---------------------
``extras_require["test"]`` names pytest, which is how ``colcon test`` (colcon-core's pytest
step) recognises the package's tests; ``package.xml`` declares it as a ``test_depend`` for
rosdep. ``launch/*.launch.py`` is installed to ``share/graph_slam_backend/launch``, the SROS2
permissions policy ``security/*.policy.xml`` to ``share/graph_slam_backend/security``, the
parameters file and the Foxglove layout (``config/*.yaml``, ``config/*.json``) to
``share/graph_slam_backend/config``.

Compiled solver loops
---------------------
``graph_slam_backend/solver/loops.pyx`` (errors and Jacobians edge by edge, the fill of
``H`` and ``b``, the Bayes tree's elimination with scipy's LAPACK and its back-substitution;
one ``.pxi`` each) is
compiled here, by Cython, whenever the package is built: ``pip install``, ``colcon build``
and ``make venv`` all run this file, so nothing is compiled at run time. It is an optional
extension: without Cython or without a C compiler the build says so in one line and goes on,
and the package runs its numpy reference kernels
(``graph_slam_backend.solver.kernel_dispatch`` logs which ones run and why). Build
requirements: ``pyproject.toml`` (pip), ``package.xml`` (rosdep: cython3, python3-dev),
``requirements/dev.txt`` (the venv).
"""

import sys
from glob import glob

from setuptools import Extension, find_packages, setup

PACKAGE = "graph_slam_backend"
ROS_EXECUTABLES = ("optimize", "node", "replay", "play", "make_bag")
COMPILED = ("loops",)
"""The extension modules of ``graph_slam_backend/solver`` (one ``.pyx`` each; ``loops.pyx``
includes ``edge_loops.pxi``, ``fill_loops.pxi``, ``tree_loops.pxi`` and
``solve_loops.pxi``)."""


def compiled_extensions() -> list[Extension]:
    """Return the solver's Cython extension, or none (with one line saying why)."""
    try:
        from Cython.Build import cythonize
    except ImportError:
        print(f"{PACKAGE}: Cython is not installed: building without the compiled solver "
              "loops (the numpy kernels will run)", file=sys.stderr)
        return []
    # -g0: no debug information (a third of the compile time, and of the files' size).
    flags = [] if sys.platform == "win32" else ["-g0"]
    extensions = [Extension(f"{PACKAGE}.solver.{name}", [f"{PACKAGE}/solver/{name}.pyx"],
                            extra_compile_args=flags, optional=True) for name in COMPILED]
    try:
        extensions = cythonize(extensions, language_level=3, quiet=True)
    except Exception as exc:  # noqa: BLE001 - a Cython too old for the sources: numpy runs
        print(f"{PACKAGE}: Cython could not translate the solver loops ({exc}): building "
              "without them (the numpy kernels will run)", file=sys.stderr)
        return []
    for extension in extensions:  # cythonize's copies drop the flag
        extension.optional = True  # no compiler: setuptools warns and goes on
    return extensions


setup(
    name=PACKAGE,
    version="0.1.0",
    description="Pose-graph optimization back-end for graph SLAM (ROS 2 Jazzy, ament_python)",
    license="Apache-2.0",
    python_requires=">=3.11",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*", "msg_adapters", "msg_adapters.*"]),
    # rclpy and the message packages are declared in package.xml (rosdep / the ROS install);
    # requirements/ros.txt pins their PyPI builds for a venv.
    install_requires=["numpy>=1.26", "scipy>=1.11", "PyYAML"],
    # `colcon test` runs pytest only for packages that declare it as a test dependency.
    extras_require={"test": ["pytest"]},
    zip_safe=False,
    ext_modules=compiled_extensions(),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml") + glob("config/*.json"))),
        (f"share/{PACKAGE}/launch", sorted(glob("launch/*.launch.py"))),
        (f"share/{PACKAGE}/security", sorted(glob("security/*.policy.xml"))),
        (f"lib/{PACKAGE}", [f"launchers/{name}" for name in ROS_EXECUTABLES]),
    ],
    entry_points={
        "console_scripts": [
            f"graph_slam_{name} = {PACKAGE}.{name}:main" for name in ROS_EXECUTABLES
        ],
    },
)
