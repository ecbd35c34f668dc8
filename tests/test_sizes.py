"""No Python file over 800 lines and no function over 120 lines outside tests/: a module that grows past them is
doing more than one job."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_FILE_LINES = 800
MAX_FUNCTION_LINES = 120
# Not the project's code: the test suite, virtual environments, caches, build output.
SKIP = {"tests", "build", "dist", "node_modules", "__pycache__"}


def _sources(root: Path) -> list[Path]:
    return sorted(
        path
        for path in root.rglob("*.py")
        if not any(part in SKIP or part.startswith(".") for part in path.relative_to(root).parts[:-1])
    )


def _oversized(root: Path) -> list[str]:
    """Each file over MAX_FILE_LINES and each function (or method) over MAX_FUNCTION_LINES, with its length."""
    found = []
    for path in _sources(root):
        text = path.read_text()
        rel = path.relative_to(root)
        lines = len(text.splitlines())
        if lines > MAX_FILE_LINES:
            found.append(f"{rel}: {lines} lines (at most {MAX_FILE_LINES})")
        for node in ast.walk(ast.parse(text, filename=str(path))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    found.append(
                        f"{rel}:{node.lineno} {node.name}: {length} lines (at most {MAX_FUNCTION_LINES})"
                    )
    return found


def test_no_file_or_function_is_too_long() -> None:
    sources = _sources(ROOT)
    assert {"trainer", "service", "clients", "bench"} <= {p.relative_to(ROOT).parts[0] for p in sources}
    assert not any(p.relative_to(ROOT).parts[0] == "tests" for p in sources)
    found = _oversized(ROOT)
    assert not found, "too long:\n" + "\n".join(found)


def test_the_check_names_the_offender_and_its_length(tmp_path: Path) -> None:
    (tmp_path / "pkg").mkdir()
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    (tmp_path / "pkg" / "long.py").write_text(f"def short():\n    pass\n\n\ndef long():\n{body}\n")
    (tmp_path / "pkg" / "big.py").write_text("x = 1\n" * (MAX_FILE_LINES + 1))
    (tmp_path / "tests").mkdir()
    (tmp_path / "tests" / "test_big.py").write_text("x = 1\n" * (MAX_FILE_LINES + 1))
    assert _oversized(tmp_path) == [
        f"pkg/big.py: {MAX_FILE_LINES + 1} lines (at most {MAX_FILE_LINES})",
        f"pkg/long.py:5 long: {MAX_FUNCTION_LINES + 1} lines (at most {MAX_FUNCTION_LINES})",
    ]
