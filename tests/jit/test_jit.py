"""The compiled-kernel set-up (jit/): the cache key covers every compiled function's source.

numba's own cache checks only the file a function is defined in; jit/ keys the whole cache folder
by the source of KERNEL_MODULES and KEYED_MODULES. That is only safe if no other module compiles
anything, and if kernels read constants from no other module (numba freezes globals at compile time).
"""

import ast
import shutil
from pathlib import Path

from mr_hil import jit

ROOT = Path(jit.__file__).resolve().parent.parent  # the mr_hil package
BENCH = ROOT.parent / "bench"


def _compiles(path: Path) -> bool:
    """Does this module decorate a function with @kernel, or call numba's compilers itself?"""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for deco in node.decorator_list:
                target = deco.func if isinstance(deco, ast.Call) else deco
                name = target.attr if isinstance(target, ast.Attribute) else getattr(target, "id", "")
                if name in ("kernel", "njit", "jit", "vectorize", "guvectorize", "cfunc", "jitclass"):
                    return True
        if isinstance(node, ast.Attribute) and node.attr in ("njit", "vectorize", "guvectorize", "cfunc") \
                and path.parent.name != "jit":
            return True
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("numba") \
                and path.parent.name != "jit":
            return True
    return False


def test_only_the_listed_kernel_modules_compile_anything():
    compiling = {str(p.relative_to(ROOT)) for p in ROOT.rglob("*.py") if _compiles(p)}
    assert not [p for p in BENCH.rglob("*.py") if _compiles(p)], "the benchmarks compile nothing of their own"
    assert compiling == set(jit.KERNEL_MODULES), (
        "a module that compiles code must be listed in jit.KERNEL_MODULES (the cache key), and only those: "
        f"unlisted {sorted(compiling - set(jit.KERNEL_MODULES))}, listed but compiling nothing "
        f"{sorted(set(jit.KERNEL_MODULES) - compiling)}")


def _source_file(module: str) -> str:
    """The file of a module of the package (mr_hil.dbc -> dbc/__init__.py)."""
    path = module.removeprefix("mr_hil.").replace(".", "/")
    return path + ".py" if (ROOT / (path + ".py")).is_file() else path + "/__init__.py"


def test_kernel_modules_read_constants_only_from_keyed_modules():
    """Every mr_hil module a kernel module imports is in the cache key (or is jit itself)."""
    keyed = set(jit.KERNEL_MODULES) | set(jit.KEYED_MODULES) | {"jit/__init__.py"}
    for name in jit.KERNEL_MODULES:
        imported = set()
        for node in ast.walk(ast.parse((ROOT / name).read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                imported |= {_source_file(a.name) for a in node.names if a.name.startswith("mr_hil.")}
            elif isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith("mr_hil")):
                assert node.level == 0, f"{name}: a relative import (this test reads absolute ones)"
                for a in node.names:  # `from pkg import module` or a name of pkg
                    sub = _source_file(f"{node.module}.{a.name}")
                    imported.add(sub if (ROOT / sub).is_file() else _source_file(node.module))
        assert imported <= keyed, f"{name} imports {sorted(imported - keyed)}, not in the cache key"
    assert "dbc/__init__.py" in jit.KEYED_MODULES  # loop_kernel's quantization layout, law_kernel's INPUTS


def test_an_edit_of_any_kernel_or_keyed_module_changes_the_cache_folder(tmp_path, monkeypatch):
    keyed = jit.KERNEL_MODULES + jit.KEYED_MODULES
    for name in keyed:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / name, tmp_path / name)
    monkeypatch.setattr(jit, "ROOT", tmp_path)
    key = jit._source_key()
    assert key in str(jit.CACHE_DIR)  # the copy is the running source: same key
    seen = {key}
    for name in keyed:
        path = tmp_path / name
        original = path.read_bytes()
        path.write_bytes(original.replace(b"\n", b"\n ", 1) if b"\n" in original else original + b" ")
        seen.add(jit._source_key())
        path.write_bytes(original)
    assert len(seen) == 1 + len(keyed)
    assert jit._source_key() == key


def test_the_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("MR_HIL_CACHE_DIR", str(tmp_path / "mine"))
    assert jit.cache_root() == tmp_path / "mine"
    monkeypatch.delenv("MR_HIL_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert jit.cache_root() == tmp_path / "xdg" / "mr-suspension-hil"
