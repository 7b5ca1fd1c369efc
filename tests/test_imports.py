"""The package's import graph, drawn with ``ast`` from every import statement (module-level and
inside functions): no cycle, and an import inside a function only where it keeps a heavy library
(torch, matplotlib, ...) out of a light importer, or says in a comment why it is there."""
from __future__ import annotations

import ast
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "softennet"
# importing any of these at module level makes a module heavy: a function-level import of it is what
# keeps the CLI's start-up (and `softennet predict`, which must not import torch) light
HEAVY = ("torch", "torchvision", "kornia", "matplotlib", "onnx", "onnxruntime", "scipy", "statsmodels", "pandas",
         "rich")
# the CLI builds its parser from every command module at start-up: their imports are lazy by design
# (softennet/commands/__init__.py)
LAZY_BY_DESIGN = ("softennet.cli", "softennet.commands")


@dataclass(frozen=True)
class Import:
    source: str  # the importing module
    target: str  # a softennet module, or a third-party top-level name
    line: int
    in_function: bool
    commented: bool  # a comment on the statement's lines or right above it


def module_files(package: Path = PACKAGE) -> dict[str, Path]:
    out = {}
    for path in package.rglob("*.py"):
        parts = path.relative_to(package.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _targets(node: ast.stmt, module: str, is_package: bool, modules) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name if a.name in modules else a.name.split(".")[0] for a in node.names]
    if node.level:  # relative: from the module's package, `level` steps up
        base = module.split(".") if is_package else module.split(".")[:-1]
        name = ".".join(base[:len(base) - node.level + 1] + ([node.module] if node.module else []))
    else:
        name = node.module
    if name not in modules:
        return [name.split(".")[0]]
    # `from pkg import sub` imports the submodule pkg.sub; `from mod import name` the module itself
    subs = [f"{name}.{a.name}" for a in node.names if f"{name}.{a.name}" in modules]
    return subs + ([name] if len(subs) < len(node.names) else [])


def _commented(lines: list[str], node: ast.stmt) -> bool:
    own = range(node.lineno, (node.end_lineno or node.lineno) + 1)
    return any("#" in lines[i - 1] for i in own) or lines[node.lineno - 2].strip().startswith("#")


def package_imports(package: Path = PACKAGE) -> list[Import]:
    modules = module_files(package)
    found = []
    for module, path in modules.items():
        text = path.read_text()
        lines = text.splitlines()

        def visit(node: ast.AST, in_function: bool) -> None:
            for child in ast.iter_child_nodes(node):
                if isinstance(child, (ast.Import, ast.ImportFrom)):
                    for target in _targets(child, module, path.name == "__init__.py", modules):
                        if target != module:
                            found.append(Import(module, target, child.lineno, in_function, _commented(lines, child)))
                visit(child, in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

        visit(ast.parse(text), False)
    return found


def find_cycle(edges: dict[str, set[str]]) -> list[str]:
    """One cycle of the directed graph as [a, b, ..., a], or [] (iterative depth-first search)."""
    state: dict[str, int] = {}  # 1 on the current path, 2 finished
    for start in sorted(edges):
        if state.get(start):
            continue
        path, stack = [start], [iter(sorted(edges[start]))]
        state[start] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            elif not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(edges.get(nxt, ()))))
    return []


def test_find_cycle_finds_one_and_only_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set(), "d": {"a", "c"}}) == []


def test_the_import_graph_has_no_cycle_counting_function_level_imports():
    imports = package_imports()
    edges: dict[str, set[str]] = defaultdict(set)
    where = {}
    for imp in imports:
        if imp.target.startswith("softennet"):
            edges[imp.source].add(imp.target)
            where.setdefault((imp.source, imp.target), imp)
    assert len(edges) > 50  # the graph was drawn
    cycle = find_cycle(dict(edges))
    steps = [f"{a} -> {b} (line {where[a, b].line}{', in a function' if where[a, b].in_function else ''})"
             for a, b in zip(cycle, cycle[1:])]
    assert not cycle, "import cycle:\n  " + "\n  ".join(steps)


def heavy_modules(imports: list[Import]) -> set[str]:
    """The softennet modules whose module-level imports reach a :data:`HEAVY` library."""
    edges: dict[str, set[str]] = defaultdict(set)
    for imp in imports:
        if not imp.in_function:
            edges[imp.source].add(imp.target)
    heavy = set(HEAVY)
    changed = True
    while changed:
        changed = False
        for module, targets in edges.items():
            if module not in heavy and targets & heavy:
                heavy.add(module)
                changed = True
    return {m for m in heavy if m.startswith("softennet")}


def test_function_level_imports_only_keep_heavy_libraries_lazy_or_say_why():
    imports = package_imports()
    heavy = heavy_modules(imports)
    assert {"softennet.training.train", "softennet.evaluation.metrics", "softennet.report.figures"} <= heavy
    assert not {"softennet.config", "softennet.registry", "softennet.deployment.predict"} & heavy
    unexplained = [f"{imp.source} line {imp.line}: {imp.target}" for imp in imports
                   if imp.in_function and imp.target.startswith("softennet") and imp.target not in heavy
                   and not imp.commented and not imp.source.startswith(LAZY_BY_DESIGN)]
    assert not unexplained, ("function-level imports of light modules (make them module-level, or say in a "
                             "comment why they are lazy):\n  " + "\n  ".join(unexplained))


def documented_layers() -> list[list[str]]:
    """The layers of docs/INTERFACES.md's "Dependency order" line, first to last."""
    text = (PACKAGE.parent / "docs" / "INTERFACES.md").read_text()
    start = text.index("checks this line):\n", text.index("Dependency order")) + len("checks this line):\n")
    line = text[start:text.index(".\n", start)].replace("\n", " ")
    return [[part.strip() for part in layer.split(",")] for layer in line.split("<-")]


def test_the_documented_dependency_order_is_the_import_graph():
    layers = documented_layers()
    layer_of = {part: i for i, layer in enumerate(layers) for part in layer}
    parts = {module.split(".")[1] for module in module_files() if "." in module}
    assert layers[0][0] == "errors" and layers[-1] == ["commands", "cli"]
    assert parts <= set(layer_of), f"parts missing from the line: {sorted(parts - set(layer_of))}"
    assert set(layer_of) <= parts, f"the line names parts the package lacks: {sorted(set(layer_of) - parts)}"
    backwards = []
    for imp in package_imports():
        if not imp.target.startswith("softennet.") or "." not in imp.source:
            continue
        a, b = imp.source.split(".")[1], imp.target.split(".")[1]
        if a != b and a != "cli" and layer_of[b] >= layer_of[a]:
            backwards.append(f"{imp.source} line {imp.line} imports {imp.target} ({b} is not in a layer before {a}'s)")
    assert not backwards, "docs/INTERFACES.md's dependency order is wrong:\n  " + "\n  ".join(backwards)
