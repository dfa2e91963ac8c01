"""The layering rule that nothing imports the CLI: every module under g3dlf_data/, pipelines/ and model/ is parsed
(ast, not imported) and no import statement may name `cli` or a module under it."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIBRARY_PACKAGES = ("g3dlf_data", "pipelines", "model")


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import in the file, at any depth (function-level imports included)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module" \
                and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
            found.append((node.lineno, node.args[0].value))
    return found


def test_the_scan_sees_every_kind_of_import(tmp_path):
    sample = tmp_path / "sample.py"
    sample.write_text("import cli.data\nfrom cli import options\ndef f():\n    import importlib\n"
                      "    importlib.import_module('cli.model')\n    from clinic import x\n")
    assert sorted(m for _, m in imported_modules(sample)) == ["cli", "cli.data", "cli.model", "clinic", "importlib"]


def test_no_library_module_imports_the_cli():
    files = [path for package in LIBRARY_PACKAGES for path in sorted((ROOT / package).rglob("*.py"))]
    assert len(files) > 50  # the scan really walks the packages
    offenders = [f"{path.relative_to(ROOT)}:{line} imports {module}" for path in files for line, module in imported_modules(path)
                 if module == "cli" or module.startswith("cli.")]
    assert offenders == []
