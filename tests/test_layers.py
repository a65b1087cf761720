"""The import contract: layers import downwards only, only the app knows viser, no import
cycles, the app and the CLI commands apart, and the benches on public APIs only.

Every import statement of the project's packages is read with ``ast`` (imports inside
functions too, since lazy imports are still dependencies), resolved to a module, mapped to its
layer and checked against the layers that layer may use. The same imports, less those under
``if TYPE_CHECKING:`` (never run), make the module graph, which must have no cycle, within a
layer too. The tests print the layer graph and a summary of the module graph they checked.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path
from typing import Iterable, NamedTuple

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("annotator", "calibration", "sam_adapter", "web_assets")

# (layer, module prefixes), bottom first.
LAYERS = [
    ("assets", ("web_assets",)),
    ("core", ("annotator.core",)),
    ("pure", ("calibration", "sam_adapter", "annotator.io", "annotator.backprojection", "annotator.regions",
              "annotator.propagation", "annotator.instances", "annotator.strays")),
    ("prepared", ("annotator.prepared", "annotator.scan_geometry")),
    ("segmenter+session", ("annotator.segmenter", "annotator.candidates", "annotator.ranking", "annotator.session",
                           "annotator._journal", "annotator._recovery", "annotator.history", "annotator.evaluation",
                           "annotator.demo", "annotator.proposals", "annotator.prelabel", "annotator.odometry",
                           "annotator.assist", "annotator.suggest")),
    ("workspace", ("annotator.workspace", "annotator.batch", "annotator.export", "annotator.learning")),
    ("top", ("annotator.app", "annotator.commands", "annotator.cli", "annotator.__main__", "annotator._stop")),
]
# What each layer may import besides itself and the layers below it: nothing extra, except
# that the pure layer's members do not see each other (calibration and sam_adapter see only
# the core; io and back-projection see the core).
PURE_MAY_USE = {"calibration": set(), "sam_adapter": set(), "annotator.io": set(), "annotator.backprojection": set(),
                "annotator.regions": set(), "annotator.propagation": set(), "annotator.instances": set(),
                "annotator.strays": set()}
UI_ONLY = ("viser", "playwright")  # third-party modules only the app layer imports
APART = ("annotator.app", "annotator.commands")  # neither imports the other; annotator.cli joins them
# Private names benches may still import, each with its reason; an entry that no longer
# occurs fails the test, so the list only shrinks.
BENCH_PRIVATE_ALLOWED = {
    ("bench/app_latency.py", "annotator.app._browser"):
        "it measures older trees too (--repo), which have no public name for the browser helpers",
    ("bench/app_latency.py", "annotator.app._picking"):
        "its stroke measure runs on older trees too (--repo), whose ray picking has no public name",
    ("bench/prepare.py", "annotator.app._colors"):
        "its _old() runs the serve path of commit c01d506, whose app has no public name for its colours",
}


class Import(NamedTuple):
    target: str  # the module imported (``from pkg import sub``: pkg.sub when that is a module)
    line: int
    lazy: bool  # inside a function: runs when the function does
    type_only: bool  # under ``if TYPE_CHECKING:``: never runs
    names: tuple[str, ...] = ()  # the names a ``from`` import takes (not submodules)


def _module_name(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _layer(module: str) -> tuple[int, str] | None:
    best = None
    for rank, (name, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if module == prefix or module.startswith(prefix + "."):
                if best is None or len(prefix) > len(best[2]):
                    best = (rank, name, prefix)
    return (best[0], best[2]) if best else None


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _statements(node: ast.AST, lazy: bool = False, type_only: bool = False):
    """(import statement, lazy, type_only) of every import under ``node``."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, (ast.Import, ast.ImportFrom)):
            yield child, lazy, type_only
        elif isinstance(child, ast.If) and _is_type_checking(child.test):
            for stmt in child.body:
                yield from _statements(ast.Module([stmt], []), lazy, True)
            for stmt in child.orelse:
                yield from _statements(ast.Module([stmt], []), lazy, type_only)
        else:
            inner = lazy or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            yield from _statements(child, inner, type_only)


def _imports(path: Path, module: str, root: Path = REPO) -> list[Import]:
    """Every import in a file, relative imports resolved (``root``: where modules are files)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = []
    for node, lazy, type_only in _statements(tree):
        if isinstance(node, ast.Import):
            out += [Import(a.name, node.lineno, lazy, type_only) for a in node.names]
            continue
        if node.level:
            base = package.split(".")
            base = base[: len(base) - node.level + 1]
            target = ".".join(base + ([node.module] if node.module else []))
        else:
            target = node.module or ""
        # `from pkg import sub` may name a submodule: check it as pkg.sub when that file exists
        for a in node.names:
            as_path = root.joinpath(*f"{target}.{a.name}".split("."))
            if as_path.with_suffix(".py").exists() or as_path.is_dir():
                out.append(Import(f"{target}.{a.name}", node.lineno, lazy, type_only))
            else:
                out.append(Import(target, node.lineno, lazy, type_only, (a.name,)))
    return out


def _files():
    for pkg in PACKAGES:
        yield from sorted((REPO / pkg).rglob("*.py"))


def test_layers_import_downwards_only(capsys):
    problems, graph = [], defaultdict(set)
    for path in _files():
        module = _module_name(path)
        here = _layer(module)
        if here is None:
            if module != "annotator":
                problems.append(f"{module}: in no layer (add it to LAYERS)")
            continue
        for target, line, *_ in _imports(path, module):
            top = target.split(".")[0]
            where = f"{path.relative_to(REPO)}:{line}"
            if top in UI_ONLY and not module.startswith("annotator.app"):
                problems.append(f"{where}: {module} imports {target}; only annotator.app may")
            if top not in PACKAGES:
                continue
            if target == "annotator":
                problems.append(f"{where}: imports the annotator package itself; import a module")
                continue
            there = _layer(target)
            if there is None:
                problems.append(f"{where}: {target} is in no layer")
                continue
            if there[1] != here[1]:
                graph[here[1]].add(there[1])
            if there[0] > here[0]:
                problems.append(f"{where}: {module} ({LAYERS[here[0]][0]}) imports {target} "
                                f"({LAYERS[there[0]][0]}), a layer above it")
            elif there[0] == here[0] and there[1] != here[1] and LAYERS[here[0]][0] == "pure":
                if there[1] not in PURE_MAY_USE[here[1]]:
                    problems.append(f"{where}: {module} imports {target}: the pure packages see only the core")
    with capsys.disabled():
        print("\nlayer graph checked (module group -> groups it imports):")
        for rank, (name, prefixes) in enumerate(LAYERS):
            for prefix in prefixes:
                print(f"  [{rank} {name}] {prefix} -> {', '.join(sorted(graph[prefix])) or '-'}")
    assert not problems, "\n".join(problems)


# -- the module graph and its cycles ------------------------------------------------------
def module_graph(files: Iterable[tuple[Path, str]], root: Path = REPO) -> dict[str, dict[str, Import]]:
    """module -> {module it imports: the first such import}, between the given modules only;
    imports under ``if TYPE_CHECKING:`` are left out (they never run)."""
    files = list(files)
    known = {module for _, module in files}
    graph: dict[str, dict[str, Import]] = {module: {} for module in known}
    for path, module in files:
        for imp in _imports(path, module, root):
            target = imp.target
            while target and target not in known:  # a name inside a module: that module
                target = target.rpartition(".")[0]
            if target and not imp.type_only and target != module:
                graph[module].setdefault(target, imp)
    return graph


def find_cycles(graph: dict[str, dict[str, Import]]) -> list[list[str]]:
    """One cycle (a, b, ..., a) for each strongly connected group of modules (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(group)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return [_cycle_in(graph, set(group)) for group in groups]


def _cycle_in(graph: dict[str, dict[str, Import]], group: set[str]) -> list[str]:
    """A shortest cycle through the first module of a strongly connected ``group``."""
    start = min(group)
    paths = {start: [start]}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v]):
                if w == start:
                    return paths[v] + [start]
                if w in group and w not in paths:
                    paths[w] = paths[v] + [w]
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"no cycle through {start} in its own group")


def _describe(graph: dict[str, dict[str, Import]], cycle: list[str]) -> str:
    steps = []
    for a, b in zip(cycle, cycle[1:]):
        imp = graph[a][b]
        steps.append(f"{a} -> {b} (line {imp.line}{', in a function' if imp.lazy else ''})")
    return "import cycle: " + "; ".join(steps)


def _longest_chain(graph: dict[str, dict[str, Import]]) -> list[str]:
    """The longest import path of an acyclic module graph."""
    best: dict[str, list[str]] = {}

    def chain(v: str) -> list[str]:
        if v not in best:
            best[v] = [v] + max((chain(w) for w in graph[v]), key=len, default=[])
        return best[v]

    return max((chain(v) for v in sorted(graph)), key=len, default=[])


def _product_modules() -> list[tuple[Path, str]]:
    return [(path, _module_name(path)) for path in _files()]


def test_no_import_cycles(capsys):
    graph = module_graph(_product_modules())
    cycles = find_cycles(graph)
    edges = [imp for targets in graph.values() for imp in targets.values()]
    with capsys.disabled():
        fan_in = defaultdict(int)
        for targets in graph.values():
            for target in targets:
                fan_in[target] += 1
        print(f"\nmodule graph checked: {len(graph)} modules, {len(edges)} imports between them "
              f"({sum(e.lazy for e in edges)} inside functions; TYPE_CHECKING-only imports left out): "
              f"{len(cycles)} cycle(s)")
        if not cycles:
            chain = _longest_chain(graph)
            print(f"  longest import chain ({len(chain)} modules): {' -> '.join(chain)}")
        print("  imported most: " + ", ".join(f"{m} ({n})" for m, n in
                                             sorted(fan_in.items(), key=lambda kv: (-kv[1], kv[0]))[:6]))
        print("  importing most: " + ", ".join(f"{m} ({len(t)})" for m, t in
                                              sorted(graph.items(), key=lambda kv: (-len(kv[1]), kv[0]))[:6]))
    assert not cycles, "\n".join(_describe(graph, c) for c in cycles)


def test_the_cycle_check_catches_a_cycle(tmp_path):
    """The checker itself: a scratch pair of modules that import each other (one lazily, inside a
    function) is a cycle; a TYPE_CHECKING-only import back is not."""
    pkg = tmp_path / "probe"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n    from probe.c import C\n\n"
                              "def f():\n    from probe import b\n    return b\n")
    (pkg / "b.py").write_text("import probe.a\n")
    (pkg / "c.py").write_text("from probe.a import f\n")
    files = [(pkg / f"{name}.py", f"probe.{name}") for name in ("a", "b", "c")]
    graph = module_graph(files, root=tmp_path)
    assert graph["probe.a"]["probe.b"].lazy and "probe.c" not in graph["probe.a"]
    cycles = find_cycles(graph)
    assert cycles == [["probe.a", "probe.b", "probe.a"]], cycles
    assert "probe.a -> probe.b (line 7, in a function)" in _describe(graph, cycles[0])
    # the project's own graph with the scratch pair in it fails too
    assert find_cycles({**module_graph(_product_modules()), **graph})


def test_the_contract_catches_an_upward_import(tmp_path):
    """The checker itself: an upward import in a scratch module is reported."""
    bad = REPO / "calibration" / "_layer_probe_tmp.py"
    bad.write_text("from annotator.session import Session\n")
    try:
        found = [imp.target for imp in _imports(bad, "calibration._layer_probe_tmp")]
        assert "annotator.session" in found
        assert _layer("annotator.session")[0] > _layer("calibration._layer_probe_tmp")[0]
    finally:
        bad.unlink()


# -- the app and the commands; the benches --------------------------------------------------
def test_app_and_commands_do_not_import_each_other():
    """The app (viser) and the CLI commands are two front ends over the core: ``annotator.cli``
    joins them (``serve`` is the app's own command), neither imports the other."""
    problems = []
    for path, module in _product_modules():
        mine = next((side for side in APART if module == side or module.startswith(side + ".")), None)
        if mine is None:
            continue
        for imp in _imports(path, module):
            for other in APART:
                if other != mine and (imp.target == other or imp.target.startswith(other + ".")):
                    problems.append(f"{path.relative_to(REPO)}:{imp.line}: {module} imports {imp.target}")
    assert not problems, "\n".join(problems)


def _private_part(imp: Import) -> str | None:
    """The first ``_private`` module or name an import of a product package reaches, or None."""
    if imp.target.split(".")[0] not in PACKAGES:
        return None
    parts = imp.target.split(".")
    for k, part in enumerate(parts):
        if part.startswith("_") and not part.startswith("__"):
            return ".".join(parts[: k + 1])
    for name in imp.names:
        if name.startswith("_") and not name.startswith("__"):
            return f"{imp.target}.{name}"
    return None


def test_benches_use_public_apis_only():
    """A bench measures what users call: no ``_private`` module or name of the product packages
    (``BENCH_PRIVATE_ALLOWED`` names the few left, with their reasons)."""
    problems, seen = [], set()
    for path in sorted((REPO / "bench").glob("*.py")):
        rel = str(path.relative_to(REPO))
        for imp in _imports(path, f"bench.{path.stem}"):
            private = _private_part(imp)
            if private is None:
                continue
            key = (rel, private)
            if key in BENCH_PRIVATE_ALLOWED:
                seen.add(key)
            else:
                problems.append(f"{rel}:{imp.line}: imports {private}; re-export what it needs publicly")
    stale = set(BENCH_PRIVATE_ALLOWED) - seen
    problems += [f"{rel}: no longer imports {private}; drop it from BENCH_PRIVATE_ALLOWED" for rel, private in stale]
    assert not problems, "\n".join(problems)
