"""The control core stays pure: public numpy only, no generated code, no I/O, no clock.

See docs/arsc.md §10 (Numerics).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CONTROL = sorted((ROOT / "arsc_rt" / "control").glob("*.py"))

# Everything the core may import; anything else (os, time, logging, io, socket, …) is I/O or a clock.
ALLOWED = {
    "__future__",
    "collections.abc",
    "dataclasses",
    "itertools",
    "math",
    "numpy",
    "operator",
    "threading",
    "typing",
}
FORBIDDEN_CALLS = {"open", "print", "exec", "eval", "compile", "input", "__import__"}


def _python_files() -> list[Path]:
    return sorted(p for sub in ("arsc_rt", "hal") for p in (ROOT / sub).rglob("*.py"))


def test_no_private_numpy_and_no_exec_anywhere() -> None:
    """What ``grep -rn "_umath_linalg\\|exec(" arsc_rt hal`` checks, as a test."""
    hits = [
        f"{path.relative_to(ROOT)}:{n}"
        for path in _python_files()
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
        if "_umath_linalg" in line or "exec(" in line
    ]
    assert not hits


@pytest.mark.parametrize("path", CONTROL, ids=[p.name for p in CONTROL])
def test_control_module_imports_nothing_with_io_or_a_clock(path: Path) -> None:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    imported = set()
    calls = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            imported.add(node.module or "")
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            calls.add(node.func.id)
    assert imported <= ALLOWED, imported - ALLOWED
    assert not calls & FORBIDDEN_CALLS, calls & FORBIDDEN_CALLS


def test_no_module_level_mutable_caches_in_control() -> None:
    # No lru_cache / functools, no module-level dict or thread-local used as a cache.
    for path in CONTROL:
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in tree.body:
            if isinstance(node, (ast.Assign, ast.AnnAssign)):
                value = node.value
                assert not isinstance(value, (ast.Dict, ast.DictComp)), f"{path.name}:{node.lineno} module dict"
                if isinstance(value, ast.Call) and isinstance(value.func, ast.Attribute):
                    assert value.func.attr != "local", f"{path.name}:{node.lineno} thread-local"
            for deco in getattr(node, "decorator_list", []):
                name = deco.func if isinstance(deco, ast.Call) else deco
                assert getattr(name, "id", getattr(name, "attr", "")) not in {"lru_cache", "cache"}, path.name
