"""No import cycle in ``rsadapt/`` or ``plugins/``, and no module importing upward: data flows one way
(docs/internals.md).

The layers (:data:`LAYERS`, bottom first) order the packages: a module may import its own layer and the
ones below, never one above (``predict`` → ``evaluate``, ``predict`` → ``train``, ``data`` → ``api`` were
such imports). Every module must sit in a layer, so a new one is placed deliberately.

The graph is static (read from the source with ``ast``, nothing imported): every ``import`` statement
counts, also those inside functions, since a lazy import only hides a cycle from the interpreter, not
from the reader. ``from pkg import name`` is an edge to ``pkg.name`` when that is a module, else to
``pkg`` (its ``__init__``). Imports under ``if TYPE_CHECKING:`` are annotations only and are skipped.
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [(ROOT, "rsadapt")] + [(ROOT / "plugins", p.name) for p in sorted((ROOT / "plugins").glob("rsadapt_*"))]


def module_files() -> dict[str, Path]:
    found: dict[str, Path] = {}
    for base, top in SOURCES:
        for path in sorted((base / top).rglob("*.py")):
            rel = path.relative_to(base).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(parts)] = path
    return found


def _is_package(name: str, files: dict[str, Path]) -> bool:
    return name in files and files[name].name == "__init__.py"


def _type_checking_only(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> bool:
    while node in parents:
        node = parents[node]
        if isinstance(node, ast.If):
            test = node.test
            if (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
                    (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"):
                return True
    return False


def imports_of(name: str, files: dict[str, Path]) -> set[str]:
    tree = ast.parse(files[name].read_text(), str(files[name]))
    parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
    package = name if _is_package(name, files) else name.rpartition(".")[0]
    targets: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            if _type_checking_only(node, parents):
                continue
            for alias in node.names:
                targets.add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if _type_checking_only(node, parents):
                continue
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            for alias in node.names:
                sub = f"{module}.{alias.name}"
                targets.add(sub if sub in files else module)
    edges = set()
    for target in targets:
        while target and target not in files:  # `import a.b.c` of a non-module name: its nearest module
            target = target.rpartition(".")[0]
        if target and target != name:
            edges.add(target)
    return edges


def import_graph(exclude=lambda name: False) -> dict[str, set[str]]:
    files = module_files()
    graph = {n: {t for t in imports_of(n, files) if not exclude(t)} for n in files if not exclude(n)}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in graph:
                    continue
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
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
                component = []
                while True:
                    top = stack.pop()
                    on_stack.discard(top)
                    component.append(top)
                    if top == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def shortest_cycle(graph: dict[str, set[str]], component: list[str]) -> list[str]:
    """One concrete loop inside a component, for the failure message."""
    from collections import deque

    members = set(component)
    start = component[0]
    prev: dict[str, str] = {}
    queue = deque([start])
    while queue:
        node = queue.popleft()
        for child in sorted(graph[node] & members):
            if child == start:
                path = [node]
                while path[-1] != start:
                    path.append(prev[path[-1]])
                return list(reversed(path)) + [start]
            if child not in prev:
                prev[child] = node
                queue.append(child)
    return component


# Bottom first; a module is in the layer of its longest matching entry: a dotted entry holds its submodules
# (``rsadapt.predict`` holds ``rsadapt.predict.arrays``), ``rsadapt`` is the package's ``__init__`` only,
# and an entry ending in ``_`` is a name prefix.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("foundations", ("rsadapt.errors", "rsadapt.types", "rsadapt.jsonfile", "rsadapt.utils", "rsadapt.checks",
                     "rsadapt.registry", "rsadapt.hookspecs", "rsadapt.metrics", "rsadapt.classic",
                     "rsadapt.zoo_sources", "rsadapt.model_name", "rsadapt.parallel")),
    ("toolkit", ("rsadapt.plugins", "rsadapt.nn", "rsadapt.io", "rsadapt.losses")),
    ("data and networks", ("rsadapt.card", "rsadapt.data", "rsadapt.build", "rsadapt.adapter", "rsadapt.tta")),
    ("zoo", ("rsadapt.zoo",)),
    ("model resolver", ("rsadapt.resolver",)),
    ("public entry points", ("rsadapt.api",)),
    ("inference", ("rsadapt.predict", "rsadapt.teacher", "rsadapt.convert", "rsadapt.export")),
    ("evaluation and training", ("rsadapt.evaluate", "rsadapt.train")),
    ("workflows", ("rsadapt.recommend", "rsadapt.study", "rsadapt.adaptation", "rsadapt.zoo_publish",
                   "rsadapt.zoo_import", "rsadapt.demo")),
    ("command line and package", ("rsadapt.cli", "rsadapt.__main__", "rsadapt")),
    ("plugins", ("rsadapt_",)),  # plugins/rsadapt_*: they import rsadapt, never the reverse
]


def layer_of(name: str, layers=LAYERS) -> int | None:
    best, where = -1, None
    for i, (_, prefixes) in enumerate(layers):
        for p in prefixes:
            if name == p or ("." in p and name.startswith(p + ".")) or (p.endswith("_") and name.startswith(p)):
                if len(p) > best:
                    best, where = len(p), i
    return where


def upward_imports(graph: dict[str, set[str]], layers=LAYERS) -> list[tuple[str, str]]:
    """Every edge from a module to a module of a higher layer."""
    return sorted((a, b) for a, targets in graph.items() for b in targets
                  if layer_of(a, layers) is not None and layer_of(b, layers) is not None
                  and layer_of(b, layers) > layer_of(a, layers))


def test_cycle_finder_sees_a_lazy_import_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]
    assert shortest_cycle(graph, ["a", "b", "c"]) == ["a", "b", "c", "a"]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_graph_holds_function_level_imports():
    graph = import_graph()
    # api.create_model imports the zoo inside the function: the edge must be in the graph
    assert "rsadapt.zoo" in graph["rsadapt.api"]
    assert "rsadapt" in graph["rsadapt_hmsmnet"]


def test_no_import_cycles():
    graph = import_graph()
    found = cycles(graph)
    loops = [" → ".join(shortest_cycle(graph, c)) for c in found]
    assert not found, "import cycles: " + " | ".join(loops)


def test_layer_checker_sees_an_upward_import():
    layers = [("low", ("p.data",)), ("mid", ("p.api",)), ("high", ("p", "q_"))]
    graph = {"p.data.inspect": {"p.api"}, "p.api": {"p.data"}, "p": {"p.api"}, "q_x": {"p"}}
    assert [layer_of(n, layers) for n in ("p.data.inspect", "p.api.x", "p", "q_x", "p.other")] == [0, 1, 2, 2, None]
    assert upward_imports(graph, layers) == [("p.data.inspect", "p.api")]


def test_the_layers_rank_the_issue_edges_upward():
    """The three imports the layering was written against would fail it."""
    for importer, imported in (("rsadapt.predict.arrays", "rsadapt.evaluate.core"),
                               ("rsadapt.predict.distributed", "rsadapt.train.loop"),
                               ("rsadapt.data.inspect", "rsadapt.api")):
        assert layer_of(imported) > layer_of(importer), (importer, imported)


def test_every_module_has_a_layer():
    unplaced = sorted(n for n in module_files() if layer_of(n) is None)
    assert not unplaced, f"modules in no layer (add them to LAYERS in {Path(__file__).name}): {', '.join(unplaced)}"


def test_no_module_imports_upward():
    found = [f"{a} → {b} ({LAYERS[layer_of(a)][0]} imports {LAYERS[layer_of(b)][0]})"
             for a, b in upward_imports(import_graph())]
    assert not found, "upward imports: " + " | ".join(found)
