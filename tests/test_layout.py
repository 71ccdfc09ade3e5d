"""The layout holds (docs/design.md, "The map"): every package imports only the packages below
it, the plant and the controller never import each other, and no function outside the compiled
kernels grows past 60 lines or 8 parameters."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "mr_hil"
# What each package may import (besides itself); docs/design.md explains each line.
MAY_IMPORT = {
    "jit": set(),
    "settings": set(),
    "canbus": {"settings"},
    "dbc": {"canbus"},
    "node": {"canbus", "dbc"},
    "recording": {"dbc", "node"},
    "plant": {"jit", "settings", "canbus", "dbc", "node", "recording"},
    "xcp": set(),
    "diag": set(),
    "controller": {"jit", "settings", "canbus", "dbc", "node", "recording", "xcp", "diag"},
    "offline": {"jit", "dbc", "plant", "controller"},
    "fmi": {"jit", "settings", "dbc", "plant"},
    "campaign": {"jit", "settings", "canbus", "dbc", "node", "plant", "controller", "offline", "recording", "diag"},
    "sweep": {"jit", "settings", "dbc", "plant", "controller", "offline"},
    "paper": {"jit", "settings", "dbc", "plant", "controller", "offline", "sweep"},
    "cli": {"jit", "settings", "canbus", "dbc", "node", "recording", "plant", "controller", "offline", "campaign",
            "sweep", "paper", "fmi", "xcp", "diag"},
}
LIMIT_LINES, LIMIT_PARAMETERS = 60, 8


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        yield path, ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


def _package(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else ""


def _imported_packages(path: Path, tree) -> set[str]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:  # relative: inside the package, or to a sibling package
                base = path.parent.relative_to(PACKAGE).parts[: len(path.parent.relative_to(PACKAGE).parts) - node.level + 1]
                names = list(base) + (node.module.split(".") if node.module else [a.name for a in node.names][:1])
            else:
                names = node.module.split(".")
                if names[0] != "mr_hil":
                    continue
                names = names[1:] or [a.name for a in node.names][:1]
            if (PACKAGE / names[0]).is_dir():  # not the root's own names (mr_hil.__version__)
                out.add(names[0])
        elif isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] == "mr_hil" and len(parts) > 1:
                    out.add(parts[1])
    return out


def test_every_package_imports_only_what_lies_below_it():
    wrong = []
    for path, tree in _modules():
        pkg = _package(path)
        if not pkg:
            continue
        for other in _imported_packages(path, tree) - {pkg}:
            if other not in MAY_IMPORT[pkg]:
                wrong.append(f"{path.relative_to(ROOT)} imports mr_hil.{other}")
    assert not wrong, "imports against the map (docs/design.md):\n" + "\n".join(wrong)


def test_the_map_names_every_package():
    assert {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").exists()} == set(MAY_IMPORT)


def _is_kernel(fn) -> bool:
    for deco in fn.decorator_list:
        target = deco.func if isinstance(deco, ast.Call) else deco
        if (target.attr if isinstance(target, ast.Attribute) else getattr(target, "id", "")) == "kernel":
            return True
    return False


@pytest.mark.parametrize("root", [PACKAGE, ROOT / "bench"], ids=["mr_hil", "bench"])
def test_no_function_is_too_long_or_takes_too_many_parameters(root):
    big = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and not _is_kernel(node):
                lines = node.end_lineno - node.lineno + 1
                a = node.args
                params = len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs)
                params -= bool(a.args) and a.args[0].arg in ("self", "cls")
                if lines > LIMIT_LINES or params > LIMIT_PARAMETERS:
                    big.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {lines} lines, {params} parameters")
    assert not big, f"over {LIMIT_LINES} lines or {LIMIT_PARAMETERS} parameters:\n" + "\n".join(big)


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _imported_modules(path: Path, tree, known: set[str]) -> set[str]:
    """The mr_hil modules a file imports (a name imported from a package counts as its module
    when it is one, else as the package)."""
    here = _module_name(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            base = (package[: len(package) - node.level + 1] if node.level else []) + \
                (node.module.split(".") if node.module else [])
            mod = ".".join(base)
            for alias in node.names:
                sub = f"{mod}.{alias.name}"
                out.add(sub if sub in known else mod)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return {m for m in out if m in known and m != ".".join(here)}


def test_no_import_circles_between_files():
    trees = dict(_modules())
    known = {_module_name(p) for p in trees}
    graph = {_module_name(p): _imported_modules(p, t, known) for p, t in trees.items()}
    graph = {m: {d for d in deps if not m.startswith(d + ".")} for m, deps in graph.items()}  # a package's own init
    state, stack, circles = {}, [], []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                circles.append(" -> ".join(stack[stack.index(d):] + [d]))
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert not circles, "import circles:\n" + "\n".join(circles)


def test_imports_stand_at_the_top_unless_a_comment_says_why():
    """docs/design.md §11: an import inside a function is a measured start-up cost kept lazy, and a
    comment in that function, on the import or above it, says so (`# lazy: ...`)."""
    unexplained = []
    for path in sorted([*PACKAGE.rglob("*.py"), *(ROOT / "bench").rglob("*.py")]):
        lines = path.read_text(encoding="utf-8").splitlines()
        for fn in ast.walk(ast.parse("\n".join(lines))):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for node in ast.walk(fn):
                    if isinstance(node, (ast.Import, ast.ImportFrom)) and \
                            not any("# lazy" in line for line in lines[fn.lineno - 1: node.end_lineno]):
                        unexplained.append(f"{path.relative_to(ROOT)}:{node.lineno} in {fn.name}")
    assert not unexplained, "imports inside functions without a `# lazy: why` comment:\n" + "\n".join(unexplained)
