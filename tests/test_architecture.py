"""The import graph: every layer imports only from the layers below it, and nothing private across modules."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("models", "solvers", "service", "clients", "tests")

# (module prefix, rank), low to high. A module belongs to its longest matching prefix; it may import its own
# group and groups of a lower rank only (two groups of one rank may not import each other).
LAYERS = (
    ("service", 2), ("clients", 10),  # the packages' own (empty) __init__ modules
    ("models", 0),
    ("solvers", 1),
    ("service.codegen", 2), ("service.stability", 2), ("service.recording", 2), ("service.cooperation", 2),
    ("service.wire", 3),
    ("service.coordination", 4),
    ("service.network", 5),
    ("clients.plant", 10),
    ("clients.robot", 11),
    ("clients.builders", 12),
    ("clients.plant.node", 13), ("clients.robot.node", 13), ("clients.runs", 13),
    ("clients.checks", 14), ("clients.bench", 14),
    ("clients.cli", 15),
    ("tests", 99),
)


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def group(module: str) -> tuple[str, int]:
    matches = [(p, r) for p, r in LAYERS if module == p or module.startswith(p + ".")]
    if not matches:
        raise LookupError(f"{module} is in no layer: add it to LAYERS")
    return max(matches, key=lambda m: len(m[0]))


def project_imports(tree: ast.AST, importer: str):
    """(line, imported module, imported names) for every import of a project module, nested ones included."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] in PACKAGES:
                    yield node.lineno, alias.name, ()
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module.split(".")[0] in PACKAGES:
                yield node.lineno, node.module, tuple(a.name for a in node.names)


def sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def test_every_module_is_in_a_layer():
    for path in sources():
        group(module_name(path))


def import_problems(importer: str, source: str) -> list[str]:
    """Every import in `source` (the text of module `importer`) that goes up or sideways, or takes a private name."""
    own, rank = group(importer)
    problems = []
    for line, module, names in sorted(project_imports(ast.parse(source), importer)):
        target, target_rank = group(module)
        if target != own and target_rank >= rank and not (own == target == "tests"):
            problems.append(f"line {line}: {module} ({target}, rank {target_rank}) is not below {own} ({rank})")
        private = [n for n in names if n.startswith("_") and not n.startswith("__")]
        if private:
            problems.append(f"line {line}: private {', '.join(private)} from {module}")
    return problems


@pytest.mark.parametrize("path", sources(), ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_go_down_and_take_nothing_private(path: Path):
    importer = module_name(path)
    problems = import_problems(importer, path.read_text())
    assert not problems, f"{importer}:\n" + "\n".join(problems)


def test_the_layer_check_refuses_up_sideways_and_private():
    source = ("def f():\n    from clients.runs.in_process import InProcessCell\n"
              "from service.network.transport import Inbox\n"
              "from service.stability import omega_max\n"
              "from models.so3 import _rotation_rows\n"
              "from models.so3 import cross\n")
    problems = import_problems("service.cooperation.supervisor", source)
    assert [p.split(":")[0] for p in problems] == ["line 2", "line 3", "line 4", "line 5"]
    assert "private _rotation_rows" in problems[-1]
