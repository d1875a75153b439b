"""The package's import graph has no cycles: neither between modules (function-level imports
included, since they only hide a cycle) nor between the subpackages (``algos``, ``data``,
``dgod``, ``envs``, ``running``, ...). Imports under ``if TYPE_CHECKING:`` are annotations only
and are left out."""

import ast
from pathlib import Path

import networkx as nx

SRC = Path(__file__).resolve().parents[1] / "src"


def _module_name(path: Path) -> str:
    parts = path.relative_to(SRC).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_module(name: str) -> bool:
    base = SRC / name.replace(".", "/")
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    skipped = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skipped |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
    return skipped


def import_graph() -> nx.DiGraph:
    """Edges ``module -> imported pbomac module`` (``from pbomac.x import y`` names ``pbomac.x.y``
    when ``y`` is a module)."""
    graph = nx.DiGraph()
    for path in sorted((SRC / "pbomac").rglob("*.py")):
        module = _module_name(path)
        graph.add_node(module)
        tree = ast.parse(path.read_text())
        skipped = _type_checking_nodes(tree)
        for node in ast.walk(tree):
            if id(node) in skipped:
                continue
            if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("pbomac"):
                for alias in node.names:
                    name = f"{node.module}.{alias.name}"
                    graph.add_edge(module, name if _is_module(name) else node.module)
            elif isinstance(node, ast.Import):
                graph.add_edges_from((module, a.name) for a in node.names if a.name.startswith("pbomac"))
    graph.remove_edges_from(nx.selfloop_edges(graph))
    return graph


def subpackage(module: str) -> str:
    return ".".join(module.split(".")[:2])


def test_the_graph_sees_the_package():
    graph = import_graph()
    assert graph.has_edge("pbomac.cli", "pbomac.running.train")
    assert graph.number_of_nodes() > 30


def test_no_import_cycle_between_modules():
    cycles = sorted(nx.simple_cycles(import_graph()), key=len)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c + c[:1]) for c in cycles[:5])


def test_no_import_cycle_between_subpackages():
    packages = nx.DiGraph()
    for a, b in import_graph().edges:
        if subpackage(a) != subpackage(b):
            packages.add_edge(subpackage(a), subpackage(b), via=f"{a} -> {b}")
    cycles = list(nx.simple_cycles(packages))
    detail = [
        " -> ".join(c + c[:1])
        + " ("
        + ", ".join(packages.edges[u, v]["via"] for u, v in zip(c, c[1:] + c[:1], strict=True))
        + ")"
        for c in cycles[:3]
    ]
    assert not cycles, "subpackage cycles: " + "; ".join(detail)
