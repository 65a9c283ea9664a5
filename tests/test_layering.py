"""Imports run one way: protocol <- tessellator <- {services, operator_client} <- mmt.

Every module of the five packages is parsed with :mod:`ast` (never imported), and
every import is collected: module-level, function-level, under ``if`` or ``try``,
``from . import x`` resolved against the importing module, and
``importlib.import_module("literal")``. (A module name computed at run time, like
``mmt.cli``'s ``COMMAND_MODULES`` loop, is not seen; ``mmt`` is the top layer, so
what it loads that way cannot break the layering.) Two rules are checked:

* **layers** - a module may import its own package or a lower layer only;
  ``services`` and ``operator_client`` share a layer and never import each other;
* **no cycles** - the graph of module -> imported module (function-level imports
  included) has no cycle, so a late import cannot hide one.

Run ``python tests/test_layering.py`` to print the package graph.
"""

from __future__ import annotations

import ast
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: Layer of each top-level package; a module may import only its own package or a lower layer.
LAYERS = {"protocol": 0, "tessellator": 1, "services": 2, "operator_client": 2, "mmt": 3}

RULE = (
    "layering: protocol <- tessellator <- {services, operator_client} <- mmt; "
    "services and operator_client never import each other"
)


@dataclass(frozen=True)
class Import:
    """One import statement's target, where it is, and whether it runs at import time."""

    source: str  # importing module, dotted
    target: str  # imported module, dotted (the deepest module the statement names)
    path: Path
    line: int
    late: bool  # inside a function or method


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def package_modules(root: Path = ROOT) -> dict[str, Path]:
    """Dotted name -> file of every module of the layered packages."""
    found = {}
    for package in LAYERS:
        for path in sorted((root / package).rglob("*.py")):
            found[module_name(path, root)] = path
    return found


class _Collector(ast.NodeVisitor):
    def __init__(self, source: str, path: Path, is_package: bool, known: set[str]) -> None:
        self.source, self.path, self.is_package, self.known = source, path, is_package, known
        self.depth = 0
        self.found: list[Import] = []

    def _add(self, target: str, node: ast.AST) -> None:
        found = Import(self.source, target, self.path, node.lineno, self.depth > 0)
        if found not in self.found:
            self.found.append(found)

    def _function(self, node: ast.AST) -> None:
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _function

    def visit_Call(self, node: ast.Call) -> None:
        # importlib.import_module("pkg.mod") and __import__("pkg.mod") with a literal name
        func = node.func
        name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
        if name in ("import_module", "__import__") and node.args:
            first = node.args[0]
            if isinstance(first, ast.Constant) and isinstance(first.value, str):
                self._add(first.value, node)
        self.generic_visit(node)

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(alias.name, node)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:
            # the package a relative import counts from: the module's own package
            # (for __init__ that is the module itself), then one level up per extra dot
            parts = self.source.split(".")
            if not self.is_package:
                parts = parts[:-1]
            if node.level > 1:
                parts = parts[: len(parts) - (node.level - 1)]
            base = ".".join(parts + ([node.module] if node.module else []))
        else:
            base = node.module or ""
        for alias in node.names:
            # `from pkg import sub` imports the module pkg.sub when there is one
            candidate = f"{base}.{alias.name}"
            self._add(candidate if candidate in self.known else base, node)


def collect_imports(root: Path = ROOT) -> list[Import]:
    """Every import statement of every module under the layered packages."""
    modules = package_modules(root)
    known = set(modules)
    imports: list[Import] = []
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        collector = _Collector(name, path, path.name == "__init__.py", known)
        collector.visit(tree)
        imports.extend(collector.found)
    return imports


def top(name: str) -> str:
    return name.split(".", 1)[0]


def layering_violations(imports: list[Import], root: Path = ROOT) -> list[str]:
    """One message per import against :data:`LAYERS` (module, file:line, rule)."""
    out = []
    for imp in imports:
        src, dst = top(imp.source), top(imp.target)
        if dst not in LAYERS or dst == src:
            continue
        if LAYERS[dst] < LAYERS[src]:
            continue
        how = "function-level import" if imp.late else "import"
        where = f"{imp.path.relative_to(root)}:{imp.line}"
        if LAYERS[dst] == LAYERS[src]:
            why = f"{src} and {dst} are peers and never import each other"
        else:
            why = f"{src} (layer {LAYERS[src]}) may not import {dst} (layer {LAYERS[dst]})"
        out.append(f"{where}: {imp.source}: {how} of {imp.target}: {why} ({RULE})")
    return out


def import_cycles(imports: list[Import], root: Path = ROOT) -> list[str]:
    """One message per cycle of the module graph (function-level imports included)."""
    graph: dict[str, dict[str, Import]] = defaultdict(dict)
    for imp in imports:
        if imp.target != imp.source and top(imp.target) in LAYERS:
            graph[imp.source].setdefault(imp.target, imp)
    # Tarjan's strongly connected components
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in graph.get(node, {}):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for node in sorted(graph):
        if node not in index:
            visit(node)
    out = []
    for component in components:
        members = set(component)
        edges = [
            f"{imp.path.relative_to(root)}:{imp.line} {src} -> {dst}"
            + (" (function-level)" if imp.late else "")
            for src in component
            for dst, imp in graph[src].items()
            if dst in members
        ]
        out.append(
            f"import cycle between {', '.join(component)}: {'; '.join(edges)} "
            "(no import, function-level or not, may close a cycle)"
        )
    return out


def package_graph(imports: list[Import]) -> dict[str, dict[str, set[str]]]:
    """``{importer: {imported: {"module", "function"}}}`` between top-level packages."""
    graph: dict[str, dict[str, set[str]]] = defaultdict(lambda: defaultdict(set))
    for imp in imports:
        src, dst = top(imp.source), top(imp.target)
        if dst in LAYERS and dst != src:
            graph[src][dst].add("function" if imp.late else "module")
    return graph


# -- the tests -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def imports() -> list[Import]:
    return collect_imports()


def test_the_collector_sees_every_package_and_late_imports(imports):
    # guards the test itself: an empty or module-level-only scan would pass everything
    assert {top(i.source) for i in imports} == set(LAYERS)
    assert any(i.late for i in imports)
    assert any(i.target == "tessellator.api" for i in imports)


def test_imports_follow_the_layers(imports):
    problems = layering_violations(imports)
    assert not problems, "\n".join(problems)


def test_no_import_cycles(imports):
    problems = import_cycles(imports)
    assert not problems, "\n".join(problems)


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    for package in LAYERS:
        (tmp_path / package).mkdir(exist_ok=True)
        (tmp_path / package / "__init__.py").touch()
    return tmp_path


def test_a_late_upward_import_is_reported_with_module_line_and_rule(tmp_path):
    root = _tree(
        tmp_path,
        {
            "protocol/scene.py": "import math\n\n\ndef f():\n    from tessellator.api import X\n",
            "tessellator/api.py": "X = 1\n",
        },
    )
    (problem,) = layering_violations(collect_imports(root), root)
    assert problem.startswith("protocol/scene.py:5: protocol.scene: function-level import")
    assert "tessellator.api" in problem and "layer 0" in problem and RULE in problem


def test_peers_and_relative_imports_are_resolved(tmp_path):
    root = _tree(
        tmp_path,
        {
            "services/a.py": "from ..operator_client import world\n",
            "operator_client/world.py": "",
            "operator_client/b.py": "from . import world\nfrom .world import x\n",
        },
    )
    problems = layering_violations(collect_imports(root), root)
    assert len(problems) == 1
    assert "services/a.py:1" in problems[0] and "peers" in problems[0]


def test_a_cycle_closed_by_a_function_level_import_is_reported(tmp_path):
    root = _tree(
        tmp_path,
        {
            "tessellator/a.py": "from tessellator import b\n",
            "tessellator/b.py": "def f():\n    import tessellator.a\n",
        },
    )
    imports = collect_imports(root)
    assert not layering_violations(imports, root)
    (problem,) = import_cycles(imports, root)
    assert "tessellator.a, tessellator.b" in problem and "(function-level)" in problem


def test_a_clean_tree_passes(tmp_path):
    root = _tree(
        tmp_path,
        {
            "tessellator/a.py": "from protocol import codec\n",
            "mmt/c.py": "def f():\n    import services\n    import operator_client\n",
        },
    )
    imports = collect_imports(root)
    assert not layering_violations(imports, root) and not import_cycles(imports, root)


# -- what the bottom layer holds as plain data agrees with the layers above ------------
def test_the_tessellator_implements_exactly_the_wire_method_names():
    import inspect

    from protocol.scene import SceneObject
    from protocol.tessellation import DEFAULT_METHOD, METHOD_NAMES, TessellateRequest
    from tessellator import METHODS, tessellate

    assert METHODS == METHOD_NAMES == ("adaptive", "global", "paper")
    assert inspect.signature(tessellate).parameters["method"].default == DEFAULT_METHOD
    assert TessellateRequest.model_fields["method"].default == DEFAULT_METHOD
    assert SceneObject.model_fields["method"].default == DEFAULT_METHOD


def test_one_method_validator_gives_one_message_everywhere():
    from protocol.codec import ProtocolError
    from protocol.scene import parse_scene
    from protocol.tessellation import check_method, parse_tessellate_request
    from tessellator import TessellationError, sphere, tessellate

    expected = "unknown method 'fast'; choose from adaptive, global, paper"
    for name in ("adaptive", "global", "paper"):
        assert check_method(name) == name
    with pytest.raises(ValueError, match=expected):
        check_method("fast")
    with pytest.raises(TessellationError, match=f"^method: {expected}$"):
        tessellate(sphere(), 0.1, method="fast")
    with pytest.raises(ProtocolError, match=f"^method: {expected}$"):
        parse_tessellate_request({"surface": sphere().to_dict(), "eps": 0.1, "method": "fast"})
    scene = (
        "objects:\n  - {name: a, shape: sphere, eps: 0.1, method: fast, material: {stiffness: 1}}"
    )
    with pytest.raises(ProtocolError, match=f"^scene: objects\\[0\\].method: {expected}$"):
        parse_scene(scene)


def test_the_study_shapes_are_exactly_the_scene_shape_names():
    from protocol.scene import SHAPE_NAMES
    from tessellator.shapes import STUDY_SHAPES

    assert tuple(STUDY_SHAPES) == SHAPE_NAMES


def test_the_version_is_the_one_in_pyproject():
    import tomllib

    import mmt
    from protocol.version import __version__

    literal = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert __version__ == mmt.__version__ == literal


def test_the_source_tree_fallback_reads_pyproject_or_says_unknown(tmp_path):
    from protocol.version import UNKNOWN_VERSION, source_tree_version

    ours = tmp_path / "ours.toml"
    ours.write_text('[project]\nname = "mmt-testbed"\nversion = "9.8.7"\n')
    other = tmp_path / "other.toml"
    other.write_text('[project]\nname = "something-else"\nversion = "1.0"\n')
    broken = tmp_path / "broken.toml"
    broken.write_text("[project\n")
    assert source_tree_version(ours) == "9.8.7"
    assert source_tree_version(other) == UNKNOWN_VERSION
    assert source_tree_version(broken) == UNKNOWN_VERSION
    assert source_tree_version(tmp_path / "missing.toml") == UNKNOWN_VERSION


def test_every_layers_user_error_is_caught_as_one():
    from protocol.codec import ProtocolError
    from protocol.errors import USER_ERRORS, UsageError
    from tessellator import TessellationError, TriangleBudgetError

    for error in (UsageError("x"), ProtocolError("x"), TessellationError("x")):
        assert isinstance(error, USER_ERRORS)
    assert isinstance(TriangleBudgetError(10, 5, 0.1, 0.2), USER_ERRORS)
    assert not isinstance(RuntimeError("x"), USER_ERRORS)


if __name__ == "__main__":
    found = collect_imports()
    for src, targets in sorted(package_graph(found).items(), key=lambda kv: LAYERS[kv[0]]):
        for dst, kinds in sorted(targets.items()):
            print(f"{src} -> {dst} ({' and '.join(sorted(kinds))}-level)")
    for problem in layering_violations(found) + import_cycles(found):
        print(problem)
