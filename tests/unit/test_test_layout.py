"""The test suite's own layout: every test file in a room, no test module importing another
(shared code lives in tests/helpers or a conftest.py fixture), and no benchmark reaching into
tests/. Read from the files with ast, nothing imported."""

from __future__ import annotations

import ast
from pathlib import Path

TESTS = Path(__file__).resolve().parents[1]
REPO = TESTS.parent
ROOMS = ("unit", "integration", "compiled")


def _is_test_file(path: Path) -> bool:
    return path.suffix == ".py" and (path.name.startswith("test_") or path.stem.endswith("_test"))


def _test_modules() -> dict[str, Path]:
    """Dotted name (tests.unit.test_x) -> file, for every test module under tests/."""
    return {".".join(p.relative_to(REPO).with_suffix("").parts): p for p in TESTS.rglob("*.py") if _is_test_file(p)}


def _imported_modules(path: Path) -> list[tuple[int, str]]:
    """Every module an import statement of ``path`` may name (absolute, dotted), with its line:
    ``from a.b import c`` names both a.b and a.b.c; relative imports are resolved."""
    package = ".".join(path.relative_to(REPO).parent.parts)
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            found.append((node.lineno, base))
            found += [(node.lineno, f"{base}.{alias.name}") for alias in node.names]
    return found


def test_no_test_module_imports_another():
    modules = _test_modules()
    stems = {p.stem for p in modules.values()}  # `import test_x`, as the flat layout allowed
    offences = []
    for path in sorted(TESTS.rglob("*.py")):
        for line, name in _imported_modules(path):
            if name in modules or name in stems:
                offences.append(f"{path.relative_to(REPO)}:{line} imports {name}")
    assert not offences, "shared code goes to tests/helpers or a conftest.py fixture:\n" + "\n".join(offences)


def test_every_test_file_is_in_a_room():
    loose = sorted(p.name for p in TESTS.glob("*.py") if p.name not in ("conftest.py", "__init__.py"))
    assert not loose, f"in tests/ itself (move each into tests/{'|'.join(ROOMS)}): {loose}"
    elsewhere = sorted(str(p.relative_to(TESTS)) for p in TESTS.rglob("*.py")
                       if _is_test_file(p) and p.relative_to(TESTS).parts[0] not in ROOMS)
    assert not elsewhere, f"test files outside the rooms {ROOMS}: {elsewhere}"
    for room in ROOMS:  # each room a package: two rooms may hold files of the same name
        assert (TESTS / room / "__init__.py").is_file(), room


def test_benchmarks_do_not_reach_into_tests():
    offences = []
    for path in sorted((REPO / "benchmarks").glob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for line, name in _imported_modules(path):
            if name == "tests" or name.startswith("tests."):
                offences.append(f"{path.name}:{line} imports {name}")
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and "sys.path" in ast.unparse(node.func) and "tests" in ast.unparse(node):
                offences.append(f"{path.name}:{node.lineno} puts tests/ on sys.path")
    assert not offences, "a benchmark keeps its own helpers (benchmarks/_*.py):\n" + "\n".join(offences)
