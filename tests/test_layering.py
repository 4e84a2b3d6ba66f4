"""The package's layering, read from the import statements of every module (lazy ones included).

- The ROS-free core (every module outside ``nodes/`` and ``launcher/``) imports no ROS Python
  package (rclpy, the message and service packages): it runs and is tested without a ROS install.
- The core reaches the ROS side only from the entry points that start the graph (the CLI, the
  ``make run`` pipeline and replay), never from an algorithm module.
- Node modules share helpers through the helper modules of ``nodes/`` (common, inputs, managed, messages,
  simulation, measurement_bag), never through another node's module.
"""

from __future__ import annotations

import ast
from pathlib import Path

from sagtwin_ros.nodes import NODES

PACKAGE = Path(__file__).resolve().parents[1] / "sagtwin_ros"
ROS_SIDE = ("nodes", "launcher")
#: top-level names of the ROS Python packages the wheels install (and the project's interfaces)
ROS_PACKAGES = ("rclpy", "rosidl_runtime_py", "rosgraph_msgs", "builtin_interfaces", "rcl_interfaces")
ROS_SUFFIXES = ("_msgs", "_srvs")
#: core modules that start the graph: they may import the launcher (and the CLI the bag tool)
ENTRY_POINTS = ("cli.py", "pipeline.py", "replay.py")


def _imports(path: Path) -> list[tuple[int, str]]:
    """``(line, dotted module)`` of every import in ``path`` (top-level and inside functions)."""
    out: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
            if node.module == "sagtwin_ros":  # from sagtwin_ros import nodes
                out += [(node.lineno, f"sagtwin_ros.{a.name}") for a in node.names]
    return out


def _core_modules() -> list[Path]:
    return [p for p in sorted(PACKAGE.rglob("*.py")) if p.relative_to(PACKAGE).parts[0] not in ROS_SIDE]


def _is_ros(module: str) -> bool:
    top = module.split(".")[0]
    return top in ROS_PACKAGES or top.endswith(ROS_SUFFIXES)


def test_the_core_imports_no_ros_package():
    core = _core_modules()
    assert len(core) > 30, "the scan found too few modules: is PACKAGE right?"
    bad = [
        f"{p.relative_to(PACKAGE)}:{line} imports {mod}"
        for p in core
        for line, mod in _imports(p)
        if _is_ros(mod)
    ]
    assert not bad, "\n".join(bad)


def test_only_the_entry_points_reach_the_ros_side():
    bad = [
        f"{p.relative_to(PACKAGE)}:{line} imports {mod}"
        for p in _core_modules()
        if p.name not in ENTRY_POINTS or p.parent != PACKAGE
        for line, mod in _imports(p)
        if mod.split(".")[:2] in (["sagtwin_ros", "nodes"], ["sagtwin_ros", "launcher"])
    ]
    assert not bad, "\n".join(bad)


def test_no_node_imports_another_node():
    node_modules = {spec.split(":")[0] for spec in NODES.values()}
    assert len(node_modules) == len(NODES)
    bad = []
    for mod in sorted(node_modules):
        path = PACKAGE.parent / (mod.replace(".", "/") + ".py")
        bad += [
            f"{path.relative_to(PACKAGE)}:{line} imports {other}"
            for line, other in _imports(path)
            if other in node_modules and other != mod
        ]
    assert not bad, "\n".join(bad)


def test_the_scan_sees_lazy_imports():
    """The scanner must see an import inside a function, or the tests above prove nothing."""
    lazy = [mod for _, mod in _imports(PACKAGE / "nodes" / "simulation.py")]
    assert "sagtwin_ros.twin.model_dir" in lazy  # imported inside sim_setup
    assert _is_ros("rclpy.node") and _is_ros("sagtwin_msgs.msg") and not _is_ros("numpy")


#: A module longer than this holds several concepts unless its docstring says why it does not.
MAX_LINES = 850


def test_a_long_module_says_why_it_is_one_module():
    long = []
    for p in sorted(PACKAGE.rglob("*.py")):
        text = p.read_text()
        if text.count("\n") > MAX_LINES and "Why one module of this size" not in (
            ast.get_docstring(ast.parse(text)) or ""
        ):
            long.append(f"{p.relative_to(PACKAGE)}: {text.count(chr(10))} lines")
    assert not long, "split these or say at their top why not:\n" + "\n".join(long)


def test_every_import_of_the_package_resolves():
    """Lazy imports (inside functions) run only when their code does: a renamed module or name must
    still fail here, in the package, the tests and the benchmarks."""
    import importlib

    root = PACKAGE.parent
    files = [*PACKAGE.rglob("*.py"), *(root / "tests").glob("*.py"), *(root / "benchmarks").glob("*.py")]
    bad = []
    for p in sorted(files):
        for node in ast.walk(ast.parse(p.read_text(), str(p))):
            if not (isinstance(node, ast.ImportFrom) and node.level == 0 and node.module):
                continue
            if node.module.split(".")[0] != "sagtwin_ros":
                continue
            where = f"{p.relative_to(root)}:{node.lineno}"
            try:
                mod = importlib.import_module(node.module)
            except ImportError as exc:
                bad.append(f"{where}: {node.module}: {exc}")
                continue
            for alias in node.names:
                if hasattr(mod, alias.name):
                    continue
                try:
                    importlib.import_module(f"{node.module}.{alias.name}")
                except ImportError:
                    bad.append(f"{where}: {node.module} has no {alias.name}")
    assert not bad, "\n".join(bad)
