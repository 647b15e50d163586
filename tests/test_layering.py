"""The package's layering, read from its imports: no module imports a higher layer, no
two modules import each other (directly or around a cycle), and imports sit at the top
of files unless a comment gives the reason for a lazy one."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "shapegen_jax"

# Lowest first. A module may import its own layer and the layers below it.
LAYERS = (
    ("errors", "utils"),
    ("geometry", "visualization"),
    ("shapes",),
    ("models",),
    ("training",),
    ("library",),
    ("correspondence", "demo", "ingest"),
    ("world",),
    ("generation",),
    ("policy",),
    ("evaluation",),
    ("browser",),
    ("runs",),
)
LAYER_OF = {name: i for i, names in enumerate(LAYERS) for name in names}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imported_modules(tree: ast.AST, top_level_only: bool = False) -> list[tuple[str, ast.AST]]:
    """(module, node) of every shapegen_jax module a file imports; `from pkg import name`
    counts as module pkg.name when that is a module, else as pkg."""
    nodes = tree.body if top_level_only else ast.walk(tree)
    out = []
    for node in nodes:
        if isinstance(node, ast.Import):
            out += [(a.name, node) for a in node.names if a.name.startswith("shapegen_jax")]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("shapegen_jax"):
            for alias in node.names:
                candidate = f"{node.module}.{alias.name}"
                out.append((candidate if candidate in MODULES else node.module, node))
    return out


def layer(module: str) -> int:
    parts = module.split(".")
    return LAYER_OF.get(parts[1], -1) if len(parts) > 1 else len(LAYERS)


def test_every_package_has_a_layer():
    packages = {name.split(".")[1] for name in MODULES if name.count(".") >= 1}
    assert packages <= set(LAYER_OF), sorted(packages - set(LAYER_OF))


def test_no_upward_imports():
    upward = []
    for name, path in MODULES.items():
        for target, node in imported_modules(ast.parse(path.read_text())):
            if target != "shapegen_jax" and layer(target) > layer(name):
                upward.append(f"{name}:{node.lineno} imports {target}")
    assert not upward, "\n".join(upward)


def test_no_import_cycles():
    graph = {name: {t for t, _ in imported_modules(ast.parse(path.read_text()))
                    if t in MODULES and t != name and not name.startswith(t + ".")}
             for name, path in MODULES.items()}
    # A package's __init__ importing its own submodules is how re-exports work, and a
    # submodule importing a sibling goes through the package: not a cycle of modules.
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        stack.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state:
            cycle = visit(start)
            assert cycle is None, " -> ".join(cycle)


def test_function_level_imports_give_a_reason():
    unexplained = []
    for name, path in MODULES.items():
        lines = path.read_text().splitlines()
        tree = ast.parse("\n".join(lines))
        functions = [n for n in ast.walk(tree)
                     if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]
        for node in (n for f in functions for n in ast.walk(f)):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                here = lines[node.lineno - 1]
                above = lines[node.lineno - 2] if node.lineno > 1 else ""
                if "#" not in here and not above.strip().startswith("#"):
                    unexplained.append(f"{name}:{node.lineno}: {here.strip()}")
    assert not unexplained, "\n".join(unexplained)


def test_the_checker_sees_an_upward_import():
    """The layering test is not vacuous: a world module importing runs is caught."""
    tree = ast.parse("from shapegen_jax.runs import generate\n")
    (target, _), = imported_modules(tree)
    assert target == "shapegen_jax.runs.generate"
    assert layer(target) > layer("shapegen_jax.world.replay")
