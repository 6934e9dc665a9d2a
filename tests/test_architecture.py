"""Import-direction rules of the three packages, checked on the source with ``ast`` (nothing is imported).

The repo installs three import packages: ``sv`` (folder sv/, the reusable library), ``sv_bench``
(folder bench/, the benchmark harness) and ``sv_kernels`` (folder kernels/, Warp kernels only).
Imports go one way only: the harness depends on the library, never the reverse. So

* nothing under ``sv`` or ``sv_kernels`` imports ``sv_bench`` (the library must stay usable, and
  testable, without the harness);
* ``sv_kernels`` imports only ``warp`` and ``numpy`` (and itself): kernels are Warp code, nothing else;
* there is no import cycle among project modules (a cycle makes import order matter and usually means
  two layers have grown into one);
* the perf scripts in bench/perf/ do not touch ``sys.path``: they run as ``python -m sv_bench.perf.<name>``.

Every import statement counts, wherever it is (function-local ones included), relative imports are
resolved to absolute names, and ``from pkg import name`` where ``pkg.name`` is a project module counts as
an import of that module. A submodule gets no implicit edge to its parent packages (the ``__init__``
files are empty or trivial), but whatever an ``__init__`` file does import is an edge like any other.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# folder in the repo -> installed import package (pyproject.toml [tool.setuptools.package-dir])
PACKAGES = {"sv": "sv", "bench": "sv_bench", "kernels": "sv_kernels"}
LIBRARY = ("sv", "sv_kernels")
HARNESS = "sv_bench"
KERNEL_IMPORTS = {"warp", "numpy", "sv_kernels", "__future__"}


def top(name: str) -> str:
    return name.partition(".")[0]


def module_files(root: Path) -> dict[str, Path]:
    """Module name -> source file, for every .py file under root's sv/, bench/ and kernels/."""
    modules = {}
    for folder, package in PACKAGES.items():
        base = root / folder
        if not base.is_dir():
            continue
        for path in sorted(base.rglob("*.py")):
            rel = path.relative_to(base)
            if "__pycache__" in rel.parts:
                continue
            parts = [package, *rel.parts[:-1]]
            if path.stem != "__init__":
                parts.append(path.stem)
            modules[".".join(parts)] = path
    return modules


def resolve_relative(module: str, is_package: bool, level: int, name: str | None) -> str:
    """Absolute name of ``from <level dots><name> import ...`` written in ``module``."""
    package = module.split(".") if is_package else module.split(".")[:-1]
    if level - 1 > len(package) - 1:
        raise ValueError(f"{module}: relative import beyond the top-level package (level {level})")
    base = package[: len(package) - (level - 1)]
    return ".".join([*base, name] if name else base)


def imports_in(path: Path, module: str, modules: set[str]) -> list[tuple[int, str]]:
    """(line, absolute imported name) for every import statement in the file, function-local ones too.

    ``from pkg import a, b`` yields ``pkg.a`` for each name that is a project module, and ``pkg`` itself
    once if any name is not (an attribute of pkg, or ``*``).
    """
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_package = path.name == "__init__.py"
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            pkg = resolve_relative(module, is_package, node.level, node.module) if node.level else node.module
            whole_package = False
            for alias in node.names:
                sub = f"{pkg}.{alias.name}"
                if alias.name != "*" and sub in modules:
                    found.append((node.lineno, sub))
                else:
                    whole_package = True
            if whole_package:
                found.append((node.lineno, pkg))
    return sorted(found)


def project_imports(root: Path) -> dict[str, list[tuple[int, str]]]:
    """Module -> its (line, imported name) list, for every project module under root."""
    files = module_files(root)
    names = set(files)
    return {module: imports_in(path, module, names) for module, path in files.items()}


def project_target(name: str, modules: set[str] | dict) -> str | None:
    """The project module an imported name loads: its longest prefix that is a project module."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in modules:
            return candidate
    return None


def import_graph(imports: dict[str, list[tuple[int, str]]]) -> dict[str, dict[str, int]]:
    """Module -> {imported project module: first line}; externals and self-imports are dropped."""
    graph: dict[str, dict[str, int]] = {module: {} for module in imports}
    for module, found in imports.items():
        for line, name in found:
            target = project_target(name, imports)
            if target is not None and target != module:
                graph[module].setdefault(target, line)
    return graph


def strongly_connected(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """Tarjan's strongly connected components (iterative, so deep graphs cannot overflow the stack)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            for child in children:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, {})))))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    components.append(sorted(component))
    return components


def cycle_through(graph: dict[str, dict[str, int]], component: list[str]) -> list[str]:
    """One concrete cycle inside a strongly connected component: a shortest path from its first member back."""
    members = set(component)
    start = component[0]
    previous: dict[str, str] = {}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for child in sorted(graph[node]):
                if child not in members:
                    continue
                if child == start:
                    path = [start]
                    while node != start:
                        path.append(node)
                        node = previous[node]
                    return [start, *reversed(path[1:]), start]
                if child not in previous:
                    previous[child] = node
                    following.append(child)
        frontier = following
    raise AssertionError(f"no cycle in component {component}")  # cannot happen for a real SCC


def find_cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """One cycle path per strongly connected component of more than one module."""
    return [cycle_through(graph, c) for c in strongly_connected(graph) if len(c) > 1]


def describe_cycle(graph: dict[str, dict[str, int]], cycle: list[str]) -> str:
    steps = ", ".join(f"{a}:{graph[a][b]} imports {b}" for a, b in zip(cycle, cycle[1:]))
    return f"{' -> '.join(cycle)}   ({steps})"


def harness_imports_in_library(imports: dict[str, list[tuple[int, str]]]) -> list[tuple[str, int, str]]:
    return [
        (module, line, name)
        for module, found in sorted(imports.items())
        if top(module) in LIBRARY
        for line, name in found
        if top(name) == HARNESS
    ]


def foreign_imports_in_kernels(imports: dict[str, list[tuple[int, str]]]) -> list[tuple[str, int, str]]:
    return [
        (module, line, name)
        for module, found in sorted(imports.items())
        if top(module) == "sv_kernels"
        for line, name in found
        if top(name) not in KERNEL_IMPORTS
    ]


def listing(rows: list[tuple[str, int, str]]) -> str:
    return "\n".join(f"  {module}:{line} imports {name}" for module, line, name in rows)


# --- the rules, on the real tree ---


@pytest.fixture(scope="module")
def real_imports():
    return project_imports(ROOT)


def test_library_never_imports_the_harness(real_imports):
    bad = harness_imports_in_library(real_imports)
    assert not bad, "the library (sv, sv_kernels) must not import the harness (sv_bench):\n" + listing(bad)


def test_kernels_import_only_warp_and_numpy(real_imports):
    bad = foreign_imports_in_kernels(real_imports)
    assert not bad, "sv_kernels may import only warp and numpy:\n" + listing(bad)


def test_no_import_cycles(real_imports):
    graph = import_graph(real_imports)
    assert len(graph) > 10  # the walker found the tree
    cycles = find_cycles(graph)
    assert not cycles, "import cycles among project modules:\n" + "\n".join(
        "  " + describe_cycle(graph, c) for c in cycles
    )


def test_perf_scripts_do_not_edit_sys_path():
    perf = ROOT / "bench" / "perf"
    scripts = sorted(perf.glob("*.py"))
    assert scripts
    bad = [
        f"  {path.relative_to(ROOT)}:{n}: {text.strip()}"
        for path in scripts
        for n, text in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1)
        if "sys.path" in text
    ]
    assert not bad, "perf scripts run as `python -m sv_bench.perf.<name>`; no sys.path edits:\n" + "\n".join(bad)


# --- the checker itself, on scratch trees ---


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")


def test_checker_finds_a_cycle_in_a_scratch_tree(tmp_path):
    _write(
        tmp_path,
        {
            "sv/__init__.py": "",
            "sv/a.py": "def f():\n    import sv.b\n",
            "sv/b.py": "from . import a\n",
            "sv/c.py": "from sv import __version__\n\ndef g():\n    from sv_bench.grids import get\n",
            "sv/__pycache__/a.py": "import sv_bench\n",  # skipped
            "bench/__init__.py": "",
            "bench/run.py": "from . import selection\n",
            "bench/selection.py": "from .run import x\nfrom sv.c import g\n",
            "bench/executors/__init__.py": "",
            "bench/executors/local.py": "from ..run import x\n",
            "kernels/__init__.py": "",
            "kernels/fk.py": "import warp as wp\nimport numpy as np\nfrom sv import errors\n",
        },
    )
    files = module_files(tmp_path)
    assert set(files) == {
        "sv", "sv.a", "sv.b", "sv.c", "sv_bench", "sv_bench.run", "sv_bench.selection",
        "sv_bench.executors", "sv_bench.executors.local", "sv_kernels", "sv_kernels.fk",
    }  # fmt: skip
    imports = project_imports(tmp_path)
    assert imports["sv_bench.run"] == [(1, "sv_bench.selection")]
    assert imports["sv_bench.executors.local"] == [(1, "sv_bench.run")]
    assert imports["sv.c"] == [(1, "sv"), (4, "sv_bench.grids")]

    graph = import_graph(imports)
    cycles = find_cycles(graph)
    assert sorted(cycles) == [["sv.a", "sv.b", "sv.a"], ["sv_bench.run", "sv_bench.selection", "sv_bench.run"]]
    assert describe_cycle(graph, cycles[0]).startswith("sv.a -> sv.b -> sv.a")

    assert harness_imports_in_library(imports) == [("sv.c", 4, "sv_bench.grids")]
    assert foreign_imports_in_kernels(imports) == [("sv_kernels.fk", 3, "sv")]


def test_cycle_finder_reports_each_component_once_with_a_real_path():
    graph = {"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1, "d": 1}, "d": {"e": 1}, "e": {"d": 1}, "f": {"a": 1}}
    cycles = sorted(find_cycles(graph))
    assert cycles == [["a", "b", "c", "a"], ["d", "e", "d"]]
    for cycle in cycles:
        assert all(b in graph[a] for a, b in zip(cycle, cycle[1:]))
    assert find_cycles({"a": {"b": 1}, "b": {}}) == []
