"""The layers import one way (docs/architecture.md): sim, then learn, then app, then worker.

An AST walk over every module, lazy imports inside functions included: a test that reads the
source, so it needs no database and fails on the line that breaks the rule. Inside app/, the domain
packages import one way too, with no import hidden in a function, and no code outside an
algorithm's own package branches on the algorithm's name.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from learn import registry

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


def violations(package: str, allowed: set[str], folder: Path | None = None) -> list[str]:
    ours = set(LAYERS) | {"cogrl", "bench", "tests", "examples"}
    return [
        f"{path.relative_to(ROOT)}:{line} imports {top}"
        for path in sorted((folder or ROOT / package).rglob("*.py"))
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
    assert violations("cogrl", {"cogrl"}, ROOT / "client" / "cogrl") == []


def test_the_example_builds_on_sim_alone() -> None:
    assert violations("examples", {"sim", "examples"}) == []


@pytest.mark.parametrize("module", TORCH_FREE)
def test_hyperparameter_models_import_no_torch(module: str) -> None:
    assert "torch" not in {top for _, top in imports(ROOT / module)}


def test_the_walk_sees_lazy_imports(tmp_path: Path) -> None:
    """The check itself: an import inside a function counts as much as one at the top."""
    source = tmp_path / "m.py"
    source.write_text("import sim\n\ndef f():\n    from worker.runner import run_training\n")
    assert imports(source) == [(1, "sim"), (4, "worker")]


def app_units(path: Path) -> tuple[str, list[tuple[int, str, bool]]]:
    """The unit of app/ a file belongs to (a domain package, or a module beside them) and the
    units it imports: (line, unit, inside a function)."""
    rel = path.relative_to(ROOT / "app").with_suffix("").parts
    own = rel[0]
    found: list[tuple[int, str, bool]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef))
            names: list[str] = []
            if isinstance(child, ast.ImportFrom) and child.level == 0 and child.module:
                names = (
                    [f"app.{a.name}" for a in child.names]
                    if child.module == "app"
                    else [child.module]
                )
            elif isinstance(child, ast.Import):
                names = [a.name for a in child.names]
            for name in names:
                parts = name.split(".")
                if parts[0] == "app" and len(parts) > 1:
                    found.append((child.lineno, parts[1], inner))
                elif parts[0] in LAYERS and inner:
                    found.append((child.lineno, f"<{parts[0]}>", inner))
            visit(child, inner)

    visit(ast.parse(path.read_text(), str(path)), False)
    return own, found


def test_app_domains_import_without_a_cycle() -> None:
    """app/'s domain packages and the modules beside them form a DAG: a domain never imports one
    that imports it back, however indirectly (docs/architecture.md has the order)."""
    edges: dict[str, set[str]] = {}
    for path in sorted((ROOT / "app").rglob("*.py")):
        own, found = app_units(path)
        edges.setdefault(own, set()).update(u for _, u, _ in found if u != own and u[0] != "<")
    state: dict[str, int] = {}  # 1 on the path, 2 done

    def cycle_from(unit: str, path: list[str]) -> list[str] | None:
        state[unit] = 1
        for nxt in sorted(edges.get(unit, ())):
            if state.get(nxt) == 1:
                return [*path, unit, nxt]
            if nxt not in state and (found := cycle_from(nxt, [*path, unit])):
                return found
        state[unit] = 2
        return None

    for unit in sorted(edges):
        if unit not in state:
            assert cycle_from(unit, []) is None


def test_app_hides_no_import_in_a_function() -> None:
    """An import of our own code inside a function hides a cycle from the check above; app/ has
    none (third-party ones, kept lazy for start-up time, are allowed)."""
    lazy = [
        f"{path.relative_to(ROOT)}:{line} imports {unit}"
        for path in sorted((ROOT / "app").rglob("*.py"))
        for line, unit, inner in app_units(path)[1]
        if inner
    ]
    assert lazy == []


def algorithm_branches(path: Path, names: set[str], root: Path = ROOT) -> list[str]:
    """Comparisons with an algorithm's name, and dictionaries keyed by them: code that branches
    on which algorithm it has instead of asking the algorithm's object."""

    def named(node: ast.AST) -> bool:
        if isinstance(node, ast.Constant):
            return node.value in names
        if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
            return any(named(e) for e in node.elts)
        return False

    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Compare) and any(named(n) for n in (node.left, *node.comparators)):
            found.append(f"{path.relative_to(root)}:{node.lineno} compares with a name")
        elif isinstance(node, ast.Dict) and sum(named(k) for k in node.keys if k) > 1:
            found.append(f"{path.relative_to(root)}:{node.lineno} keys a dict by name")
    return found


def test_nothing_outside_an_algorithms_package_branches_on_its_name() -> None:
    names = set(registry.ALGORITHMS)
    own = {ROOT / "learn" / name for name in names}
    found = [
        hit
        for package in ("app", "worker", "learn")
        for path in sorted((ROOT / package).rglob("*.py"))
        if not any(parent in own for parent in path.parents)
        for hit in algorithm_branches(path, names)
    ]
    assert found == []


def test_the_branch_check_sees_a_branch(tmp_path: Path) -> None:
    source = tmp_path / "m.py"
    source.write_text('if a == "maddpg":\n    pass\nX = {"maddpg": 1, "transfer": 2}\n')
    hits = algorithm_branches(source, {"maddpg", "transfer"}, root=tmp_path)
    assert len(hits) == 2
