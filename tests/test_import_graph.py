"""The package's import graph, read from the source (ast, nothing imported): no cycles, one-way layers.

- no import cycle among the package's modules (function-level imports count too);
- ``sim/`` never imports ``serve/`` (the serving side may use the simulator, not the other way round);
- the robot client (``serve/client.py``) does not reach the server's engine, directly or through others;
- the top-level Hub modules (also ``trust_remote_code`` files) import only each other, relatively.

The checker itself is tested on small synthetic packages written to a temporary folder, so each rule is
seen failing on a deliberate violation.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "spatialvla"
SKIP_DIRS = {"tests", "metaworld_policy", "build", "dist", "__pycache__"}


# ---------------------------------------------------------------------------------------------- checker
def package_modules(root: Path, package: str) -> dict[str, Path]:
    """Dotted module name -> file for every module of the package rooted at ``root`` (folders with an
    ``__init__.py`` below it; ``SKIP_DIRS`` and hidden folders are not part of the package)."""
    modules: dict[str, Path] = {}

    def visit(folder: Path, dotted: str) -> None:
        for path in sorted(folder.iterdir()):
            if path.is_dir():
                if (
                    path.name in SKIP_DIRS
                    or path.name.startswith(".")
                    or not (path / "__init__.py").is_file()
                ):
                    continue
                visit(path, f"{dotted}.{path.name}")
            elif path.suffix == ".py":
                name = dotted if path.stem == "__init__" else f"{dotted}.{path.stem}"
                modules[name] = path

    visit(root, package)
    return modules


def _resolve(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    """The absolute base module of ``from X import ...`` inside ``module``."""
    if node.level == 0:
        return node.module or ""
    parts = module.split(".")
    base = parts if is_package else parts[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(module: str, path: Path, known: set[str], package: str) -> set[str]:
    """The package modules that ``module`` imports anywhere in its file (its own package excluded)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_package = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(node, module, is_package)
            names = [f"{base}.{a.name}" for a in node.names]  # submodules, or names of ``base``
        else:
            continue
        for name in names:
            if not (name == package or name.startswith(package + ".")):
                continue
            while name not in known and "." in name:  # ``a.b.attr`` -> module ``a.b``
                name = name.rsplit(".", 1)[0]
            if name in known and name != module:
                found.add(name)
    return found


def import_graph(root: Path, package: str = PACKAGE) -> dict[str, set[str]]:
    """Module -> the package modules it imports."""
    modules = package_modules(root, package)
    known = set(modules)
    return {m: imports_of(m, p, known, package) for m, p in modules.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def strongconnect(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    return out


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    """Every module ``start`` imports, directly or through others."""
    seen: set[str] = set()
    todo = [start]
    while todo:
        for w in graph.get(todo.pop(), ()):
            if w not in seen:
                seen.add(w)
                todo.append(w)
    return seen


def layer_violations(graph: dict[str, set[str]], lower: str, upper: str) -> list[tuple[str, str]]:
    """(importer, imported) pairs where a module of package ``lower`` imports one of ``upper``."""

    def inside(m: str, pkg: str) -> bool:
        return m == pkg or m.startswith(pkg + ".")

    return sorted((m, w) for m, deps in graph.items() if inside(m, lower) for w in deps if inside(w, upper))


def non_relative_hub_imports(root: Path, hub_files: tuple[str, ...], package: str = PACKAGE) -> list[str]:
    """Imports in the top-level Hub files that are absolute package imports or reach outside the Hub set."""
    hub = {f"{package}.{Path(f).stem}" for f in hub_files}
    modules = package_modules(root, package)
    bad = []
    for f in hub_files:
        module = f"{package}.{Path(f).stem}"
        tree = ast.parse((root / f).read_text())
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.ImportFrom)
                and node.level == 0
                and (node.module or "").startswith(package)
            ):
                bad.append(f"{f}: absolute import of {node.module}")
            if isinstance(node, ast.Import) and any(a.name.startswith(package) for a in node.names):
                bad.append(f"{f}: absolute import of {[a.name for a in node.names]}")
        for dep in imports_of(module, root / f, set(modules), package):
            if dep not in hub:
                bad.append(f"{f}: imports {dep}, which is not a Hub module")
    return bad


# ---------------------------------------------------------------------------------------------- the package
@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return import_graph(ROOT)


def test_the_graph_sees_the_package(graph):
    for name in (
        "spatialvla.executor",
        "spatialvla.policy",
        "spatialvla.sim.policies",
        "spatialvla.serve.client",
    ):
        assert name in graph
    assert "spatialvla.executor" in graph["spatialvla.policy"]
    assert "spatialvla.executor" in graph["spatialvla.sim.policies"]
    assert "spatialvla.serve.protocol" in graph["spatialvla.serve.client"]


def test_no_import_cycles(graph):
    assert cycles(graph) == []


def test_sim_never_imports_serve(graph):
    assert layer_violations(graph, "spatialvla.sim", "spatialvla.serve") == []


def test_client_does_not_reach_the_engine(graph):
    reached = reachable(graph, "spatialvla.serve.client")
    assert "spatialvla.serve.engine" not in reached and "spatialvla.serve.server" not in reached
    for side in ("spatialvla.serve.server", "spatialvla.serve.engine"):
        assert "spatialvla.serve.protocol" in reachable(graph, side)  # both sides share the wire names


def test_hub_modules_import_only_each_other_relatively():
    from spatialvla.hub import HUB_FILES

    assert non_relative_hub_imports(ROOT, HUB_FILES) == []


# ---------------------------------------------------------------------------------------------- the checker
def _write(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def test_checker_finds_a_cycle_a_layer_violation_and_a_reach(tmp_path):
    root = _write(
        tmp_path / "pkg",
        {
            "__init__.py": "",
            "a.py": "from .b import thing\n",
            "b.py": "def f():\n    from . import a  # a function-level import counts\n",
            "c.py": "import pkg.a\n",
            "d.py": "from . import c\n",  # the submodule, not the package
            "sim/__init__.py": "",
            "sim/run.py": "from ..serve.client import Client\n",
            "serve/__init__.py": "",
            "serve/client.py": "from .proto import KEYS\n",
            "serve/proto.py": "from .engine import Engine\n",
            "serve/engine.py": "import numpy\n",
            "tests/test_x.py": "from pkg import c\n",  # not part of the package
        },
    )
    g = import_graph(root, "pkg")
    assert "pkg.tests.test_x" not in g
    assert g["pkg.a"] == {"pkg.b"} and g["pkg.b"] == {"pkg.a"}
    assert g["pkg.c"] == {"pkg.a"} and g["pkg.d"] == {"pkg.c"}
    assert cycles(g) == [["pkg.a", "pkg.b"]]
    assert layer_violations(g, "pkg.sim", "pkg.serve") == [("pkg.sim.run", "pkg.serve.client")]
    assert "pkg.serve.engine" in reachable(g, "pkg.serve.client")  # through the protocol module
    # the fixed layout passes every check
    (root / "b.py").write_text("def f():\n    return 1\n")
    (root / "sim/run.py").write_text("import numpy\n")
    (root / "serve/proto.py").write_text("KEYS = ()\n")
    g = import_graph(root, "pkg")
    assert cycles(g) == [] and layer_violations(g, "pkg.sim", "pkg.serve") == []
    assert "pkg.serve.engine" not in reachable(g, "pkg.serve.client")


def test_checker_finds_hub_files_importing_outside_the_hub_set(tmp_path):
    root = _write(
        tmp_path / "pkg",
        {
            "__init__.py": "",
            "model.py": "from .config import C\nfrom .train.tools import helper\n",
            "config.py": "import pkg.model\n",
            "train/__init__.py": "",
            "train/tools.py": "",
        },
    )
    bad = non_relative_hub_imports(root, ("model.py", "config.py"), "pkg")
    assert bad == [
        "model.py: imports pkg.train.tools, which is not a Hub module",
        "config.py: absolute import of ['pkg.model']",
    ]
