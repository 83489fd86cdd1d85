"""The layers import one way (docs/architecture.md): sim, then learn, then app, then worker.

An AST walk over every module, lazy imports inside functions included: a test that reads the
source, so it needs no database and fails on the line that breaks the rule.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LAYERS = {"sim": 0, "learn": 1, "app": 2, "worker": 3}
# What the API reads without torch: the registry and every hyperparameter model.
TORCH_FREE = [
    "learn/__init__.py",
    "learn/params.py",
    "learn/registry.py",
    *sorted(
        str(p.relative_to(ROOT))
        for p in ROOT.glob("learn/*/*.py")
        if p.name in ("params.py", "__init__.py")
    ),
]


def imports(path: Path) -> list[tuple[int, str]]:
    """(line, top-level package) of every absolute import in the file."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name.split(".")[0]) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module.split(".")[0]))
    return found


def violations(package: str, allowed: set[str]) -> list[str]:
    ours = set(LAYERS) | {"cogrl", "bench", "tests"}
    return [
        f"{path.relative_to(ROOT)}:{line} imports {top}"
        for path in sorted((ROOT / package).rglob("*.py"))
        for line, top in imports(path)
        if top in ours and top not in allowed
    ]


@pytest.mark.parametrize("package", sorted(LAYERS))
def test_each_layer_imports_only_the_layers_below(package: str) -> None:
    below = {name for name, rank in LAYERS.items() if rank <= LAYERS[package]}
    # The command line is the worker layer's, and it talks to the API through the Python client.
    allowed = below | ({"cogrl"} if package == "worker" else set())
    assert violations(package, allowed) == []


def test_the_client_imports_nothing_of_the_service() -> None:
    assert violations("cogrl", {"cogrl"}) == []


@pytest.mark.parametrize("module", TORCH_FREE)
def test_hyperparameter_models_import_no_torch(module: str) -> None:
    assert "torch" not in {top for _, top in imports(ROOT / module)}


def test_the_walk_sees_lazy_imports(tmp_path: Path) -> None:
    """The check itself: an import inside a function counts as much as one at the top."""
    source = tmp_path / "m.py"
    source.write_text("import sim\n\ndef f():\n    from worker.runner import run_training\n")
    assert imports(source) == [(1, "sim"), (4, "worker")]
