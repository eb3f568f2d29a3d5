"""The package layout keeps its promises: tiers import only downward, the core loads no ROS.

The dependency rule is stated in ``graph_slam_backend/__init__.py``; these tests read every
module's imports (lazy ones inside functions included) and import the ROS-free tiers in a
fresh interpreter.  The size limits are the ones the architecture issue set: a module over
500 lines, a class over 400 or a function over 100 is a sign that it holds two concepts.
"""

from __future__ import annotations

import ast
import io
import json
import re
import subprocess
import sys
import tokenize
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGE = REPO / "graph_slam_backend"

#: Tier of each folder; a module may import its own folder and folders of a lower rank.
#: Folders of equal rank (ros, bags) are independent of each other.
RANKS = {
    "geometry": 0,
    "validation": 1,
    "noise": 2,
    "graph": 3,
    "solver": 4,
    "io": 5,
    "eval": 6,
    "params": 7,  # the parameter table, below everything that is configured by it
    "backend": 8,
    "session": 9,  # the driver the node and replay share, above the back-end
    "msg_adapters": 9,
    "ros": 10,
    "bags": 10,
    "tools": 11,
    "entry": 12,  # the thin modules at the package root
}
ROS_FREE = ("geometry", "validation", "noise", "graph", "solver", "io", "eval", "params",
            "backend", "session")
ROS_MODULE_PREFIXES = ("rclpy", "rosbags", "rcl_interfaces", "std_srvs", "tf2_ros", "mcap_ros2")


def _tier(module: str) -> str | None:
    """Tier of a dotted module name of this project, ``None`` for anything else."""
    parts = module.split(".")
    if parts[0] == "msg_adapters":
        return "msg_adapters"
    if parts[0] != "graph_slam_backend":
        return None
    if len(parts) == 1:
        return "root"
    return parts[1] if parts[1] in RANKS else "entry"


def _modules() -> list[tuple[str, Path]]:
    out = []
    for path in sorted(PACKAGE.rglob("*.py")) + sorted((REPO / "msg_adapters").rglob("*.py")):
        rel = path.relative_to(REPO).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out.append((".".join(parts), path))
    return out


def _imports(module: str, path: Path, runtime: bool = False) -> set[str]:
    """Every module ``module`` imports, absolute, lazy imports included.

    ``runtime``: without the ``if TYPE_CHECKING:`` imports (annotations only, never run).
    """
    tree = ast.parse(path.read_text(encoding="utf-8"))
    typing_only = _type_checking_blocks(tree) if runtime else set()
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if not isinstance(node, ast.Import | ast.ImportFrom) or node.lineno in typing_only:
            continue
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        else:
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return found


def _type_checking_blocks(tree: ast.AST) -> set[int]:
    """Line numbers inside ``if TYPE_CHECKING:`` blocks (annotations only, never run)."""
    lines = set()
    for node in ast.walk(tree):
        if (isinstance(node, ast.If) and isinstance(node.test, ast.Name)
                and node.test.id == "TYPE_CHECKING"):
            for child in node.body:
                lines.update(range(child.lineno, child.end_lineno + 1))
    return lines


def _runtime_graph() -> dict[str, set[str]]:
    """``{module: the project modules it imports when run}``, lazy imports included."""
    modules = dict(_modules())
    return {module: {m for m in _imports(module, path, runtime=True)
                     if m in modules and m != module}
            for module, path in modules.items()}


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected groups of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                group = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    group.append(member)
                    if member == node:
                        break
                if len(group) > 1:
                    found.append(sorted(group))
    return found


def test_circles_are_found():
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _circles({"a": {"b"}, "b": set()}) == []


def test_no_import_circle_between_the_package_modules():
    """No module imports (even lazily) one that imports it back; ``TYPE_CHECKING`` aside."""
    circles = _circles(_runtime_graph())
    assert not circles, f"import circles: {circles}"


def test_tiers_import_only_downward():
    violations = []
    for module, path in _modules():
        source = _tier(module)
        if source == "root":
            continue
        for target_module in _imports(module, path):
            target = _tier(target_module)
            if target in (None, "root") or target == source:
                continue
            if RANKS[target] >= RANKS[source]:
                violations.append(f"{module} ({source}) imports {target_module} ({target})")
    assert not violations, "imports against the dependency rule:\n" + "\n".join(violations)


def test_ros_free_tiers_load_no_ros_module():
    modules = [m for m, _ in _modules() if _tier(m) in ROS_FREE]
    code = (
        "import importlib, json, sys\n"
        f"for name in {modules!r}: importlib.import_module(name)\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True, cwd=REPO)
    loaded = json.loads(done.stdout)
    ros = [m for m in loaded if m.startswith(ROS_MODULE_PREFIXES) or m.endswith("_msgs")
           or "_msgs." in m]
    assert not ros, f"the ROS-free tiers loaded {ros[:10]}"
    assert "scipy" in loaded and "numpy" in loaded  # the check did import the core


#: Imports each module named on its command line after ``--`` in a forked child of a
#: process that has loaded the modules named before it (the ROS-free tiers: none of them
#: loads rclpy, which it checks) and prints, per module, whether the child's import loaded
#: rclpy: what ``python -c "import <module>"`` would say, without a new interpreter and
#: numpy per module.
_FORK_IMPORTS = """
import os, sys
split = sys.argv.index("--")
for module in sys.argv[1:split]:
    __import__(module)
assert "rclpy" not in sys.modules
for module in sys.argv[split + 1:]:
    pid = os.fork()
    if pid == 0:
        try:
            __import__(module)
        except BaseException:
            os._exit(2)
        os._exit(10 if "rclpy" in sys.modules else 0)
    _, status = os.waitpid(pid, 0)
    code = os.waitstatus_to_exitcode(status)
    assert code in (0, 10), f"importing {module} failed (exit {code})"
    print(module, code == 10)
"""


def _modules_loading_rclpy(modules: list[str], preload: list[str]) -> list[str]:
    done = subprocess.run([sys.executable, "-c", _FORK_IMPORTS, *preload, "--", *modules],
                          capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 0, done.stderr
    flags = dict(line.split() for line in done.stdout.splitlines())
    assert sorted(flags) == sorted(modules)
    return [m for m in modules if flags[m] == "True"]


def test_few_modules_load_rclpy_when_imported_alone():
    """The rclpy dependency stays in a handful of modules (at most 6)."""
    candidates = [m for m, _ in _modules() if _tier(m) not in ROS_FREE]
    ros_free = [m for m, _ in _modules() if _tier(m) in ROS_FREE]
    loading = _modules_loading_rclpy(candidates, ros_free)
    assert len(loading) <= 6, f"{len(loading)} modules load rclpy: {loading}"


#: Size caps, in lines of code: docstrings, comments and blank lines are not counted, so a
#: contract is never shortened to fit.
CODE_LIMITS = {"module": 450, "class": 350, "function": 80}


def code_lines(text: str) -> set[int]:
    """The numbers of the lines of ``text`` that hold code (not a docstring or a comment)."""
    docstrings = set()
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            first = node.body[0] if node.body else None
            if (isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant)
                    and isinstance(first.value.value, str)):
                docstrings.update(range(first.lineno, first.end_lineno + 1))
    code = set()
    for token in tokenize.generate_tokens(io.StringIO(text).readline):
        if token.type not in NOT_CODE:
            code.update(range(token.start[0], token.end[0] + 1))
    return code - docstrings


NOT_CODE = {tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT,
            tokenize.ENDMARKER}


def test_code_lines_leave_out_docstrings_comments_and_blank_lines():
    text = '''"""Module docstring,
two lines."""

# a comment
x = (1,
     2)  # trailing comment


def f():
    """Docstring."""
    return """a string
that is code"""
'''
    assert code_lines(text) == {5, 6, 9, 11, 12}


def _definitions(tree: ast.AST, code: set[int]) -> list[tuple[str, str, int]]:
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef):
            kind = "class"
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            kind = "function"
        else:
            continue
        out.append((kind, node.name, sum(node.lineno <= n <= node.end_lineno for n in code)))
    return out


@pytest.mark.parametrize("module,path", _modules(), ids=[m for m, _ in _modules()])
def test_module_size_limits(module, path):
    """At most ``CODE_LIMITS`` lines of code per module, class and function."""
    text = path.read_text(encoding="utf-8")
    code = code_lines(text)
    assert len(code) <= CODE_LIMITS["module"], f"{module}: {len(code)} lines of code"
    too_long = [f"{kind} {name}: {n} lines of code"
                for kind, name, n in _definitions(ast.parse(text), code)
                if n > CODE_LIMITS[kind]]
    assert not too_long, f"{module}: {too_long}"


#: What the compiled loops (``.pyx`` and the ``.pxi`` files it includes) may import or
#: cimport: numpy, scipy's LAPACK / BLAS declarations, the C library and Cython's own modules.
PYX_IMPORTS = {"numpy", "scipy", "libc", "cpython", "cython"}


def _pyx_modules() -> list[Path]:
    return sorted(PACKAGE.rglob("*.pyx")) + sorted(PACKAGE.rglob("*.pxi"))


@pytest.mark.parametrize("path", _pyx_modules(), ids=[p.name for p in _pyx_modules()])
def test_compiled_modules_keep_the_same_limits(path):
    """``.pyx`` / ``.pxi``: at most 500 lines, only numpy, scipy and C imports, in the solver."""
    text = path.read_text(encoding="utf-8")
    assert text.count("\n") <= 500, f"{path.name}: {text.count(chr(10))} lines"
    assert path.parent == PACKAGE / "solver", f"{path}: compiled loops belong to the solver"
    imported = re.findall(r"^(?:from|cimport|import)\s+([\w.]+)", text, re.M)
    outside = sorted({name for name in imported if name.split(".")[0] not in PYX_IMPORTS})
    assert not outside, f"{path.name} imports {outside}"


def test_the_node_module_is_thin_and_the_root_small():
    node = PACKAGE / "ros" / "node.py"
    assert node.read_text(encoding="utf-8").count("\n") <= 350
    root_modules = sorted(p.name for p in PACKAGE.glob("*.py"))
    assert len(root_modules) <= 8, root_modules


#: Modules a folder may hold at its own level (``__init__`` aside): a room that grows past it
#: holds more than one concern and gets rooms of its own.
FOLDER_MODULE_CAPS = {"backend": 12, "bags": 12}
#: Every sub-folder of these holds at most this many modules.
SUBFOLDER_MODULE_CAP = {"backend": 8}


def _folder_modules(folder: Path) -> list[str]:
    return sorted(p.stem for p in folder.glob("*.py") if p.stem != "__init__")


@pytest.mark.parametrize("folder", sorted(FOLDER_MODULE_CAPS))
def test_folders_hold_few_modules_at_their_own_level(folder):
    modules = _folder_modules(PACKAGE / folder)
    assert len(modules) <= FOLDER_MODULE_CAPS[folder], f"{folder}/: {len(modules)} {modules}"
    for room in sorted(p for p in (PACKAGE / folder).iterdir() if p.is_dir()
                       and p.name != "__pycache__"):
        assert (room / "__init__.py").is_file(), f"{room}: no __init__.py (find_packages)"
        inside = _folder_modules(room)
        cap = SUBFOLDER_MODULE_CAP.get(folder)
        assert cap is None or len(inside) <= cap, f"{folder}/{room.name}/: {len(inside)} {inside}"


def test_every_package_folder_is_a_package():
    """``find_packages`` installs only folders with an ``__init__.py``: none is left out."""
    missing = [str(d.relative_to(REPO)) for d in PACKAGE.rglob("*")
               if d.is_dir() and d.name != "__pycache__" and any(d.glob("*.py"))
               and not (d / "__init__.py").is_file()]
    assert not missing, f"folders with modules but no __init__.py: {missing}"


#: Third-party packages each ROS-free tier may import. The solver's optional accelerators
#: (imported inside ``try``, never required) are named here one by one: cvxopt (CHOLMOD) and
#: threadpoolctl (BLAS pools). Its compiled loops are its own extension modules
#: (``solver/*.pyx``, checked below).
THIRD_PARTY = {
    "geometry": {"numpy"}, "validation": {"numpy"}, "noise": {"numpy"}, "graph": {"numpy"},
    "solver": {"numpy", "scipy", "cvxopt", "threadpoolctl"},
    "io": {"numpy"}, "eval": {"numpy", "scipy", "matplotlib"}, "params": {"numpy", "yaml"},
    "backend": {"numpy"}, "session": {"numpy"},
}


def test_ros_free_tiers_import_only_their_third_party_packages():
    stdlib = set(sys.stdlib_module_names) | {"__future__", ""}
    extra = []
    for module, path in _modules():
        tier = _tier(module)
        if tier not in THIRD_PARTY:
            continue
        for target in _imports(module, path):
            top = target.split(".")[0]
            if _tier(target) is None and top not in stdlib and top not in THIRD_PARTY[tier]:
                extra.append(f"{module} ({tier}) imports {target}")
    assert not extra, "third-party imports outside the tier's list:\n" + "\n".join(extra)
