"""The import contract: layers import downwards only, and only the app knows viser.

Every import statement of the project's packages is read with ``ast`` (imports inside
functions too, since lazy imports are still dependencies), resolved to a module, mapped to its
layer and checked against the layers that layer may use. The test prints the graph it checked.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("annotator", "calibration", "sam_adapter", "web_assets")

# (layer, module prefixes), bottom first.
LAYERS = [
    ("assets", ("web_assets",)),
    ("core", ("annotator.core",)),
    ("pure", ("calibration", "sam_adapter", "annotator.io", "annotator.backprojection", "annotator.regions",
              "annotator.propagation")),
    ("prepared", ("annotator.prepared", "annotator.scan_geometry")),
    ("segmenter+session", ("annotator.segmenter", "annotator.candidates", "annotator.ranking", "annotator.session", "annotator._journal",
                           "annotator.evaluation", "annotator.demo", "annotator.proposals", "annotator.prelabel",
                           "annotator.odometry", "annotator.assist")),
    ("workspace", ("annotator.workspace", "annotator.batch", "annotator.export", "annotator.learning")),
    ("top", ("annotator.app", "annotator.commands", "annotator.cli", "annotator.__main__")),
]
# What each layer may import besides itself and the layers below it: nothing extra, except
# that the pure layer's members do not see each other (calibration and sam_adapter see only
# the core; io and back-projection see the core).
PURE_MAY_USE = {"calibration": set(), "sam_adapter": set(), "annotator.io": set(), "annotator.backprojection": set(),
                "annotator.regions": set(), "annotator.propagation": set()}
UI_ONLY = ("viser", "playwright")  # third-party modules only the app layer imports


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


def _imports(path: Path, module: str) -> list[tuple[str, int]]:
    """(imported module, line) of every import in a file, relative imports resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            # `from pkg import sub` may name a submodule: check it as pkg.sub when that file exists
            for a in node.names:
                sub = f"{target}.{a.name}"
                as_path = REPO.joinpath(*sub.split("."))
                out.append((sub if as_path.with_suffix(".py").exists() or as_path.is_dir() else target, node.lineno))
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
        for target, line in _imports(path, module):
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


def test_the_contract_catches_an_upward_import(tmp_path):
    """The checker itself: an upward import in a scratch module is reported."""
    bad = REPO / "calibration" / "_layer_probe_tmp.py"
    bad.write_text("from annotator.session import Session\n")
    try:
        found = [t for t, _ in _imports(bad, "calibration._layer_probe_tmp")]
        assert "annotator.session" in found
        assert _layer("annotator.session")[0] > _layer("calibration._layer_probe_tmp")[0]
    finally:
        bad.unlink()
