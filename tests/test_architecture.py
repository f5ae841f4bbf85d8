"""The package's shape, read from its source: layers that only import downwards, private pymunk
handles in one adapter, no global random state in library code."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import unn

SRC = Path(unn.__file__).parent

LAYERS: list[set[str]] = [
    {"files", "config", "ui"},
    {"robots"},
    {"envs"},
    {"nets", "evaluation", "integrations"},
    {"bases"},
    {"control", "policy"},
    {"algorithm"},
    {"experiments"},
    {"export"},
    {"cli"},
]
"""Every top-level part of `unn` (a subpackage or a module), lowest first. A part may import from its
own package and from lower layers only; parts of one layer do not import each other."""
LEVEL = {part: level for level, parts in enumerate(LAYERS) for part in parts}


def part_of(module: str) -> str:
    """``unn.bases.learned`` -> ``bases``; ``unn`` (the package's ``__init__``) -> ``unn``."""
    names = module.split(".")
    return names[1] if len(names) > 1 else "unn"


def module_name(path: Path) -> str:
    names = ("unn", *path.relative_to(SRC).with_suffix("").parts)
    return ".".join(names[:-1] if names[-1] == "__init__" else names)


def unn_imports(path: Path) -> set[str]:
    """Every ``unn`` module that ``path`` imports, at the top or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("unn"):
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names if alias.name.startswith("unn")}
    return found


SOURCES = sorted(SRC.rglob("*.py"))


def test_every_part_of_the_package_has_a_layer():
    parts = {part_of(module_name(path)) for path in SOURCES} - {"unn"}
    assert parts == set(LEVEL), f"give these a layer: {sorted(parts - set(LEVEL))}; gone: {sorted(set(LEVEL) - parts)}"


def test_imports_only_point_down():
    upward = []
    for path in SOURCES:
        here = part_of(module_name(path))
        if here == "unn":  # the package's __init__ registers the envs; it sits above everything
            continue
        for target in unn_imports(path):
            there = part_of(target)
            if there != here and (there == "unn" or LEVEL[there] >= LEVEL[here]):
                upward.append(f"{module_name(path)} ({here}, layer {LEVEL[here]}) imports {target}")
    assert upward == []


def test_the_layer_check_sees_an_upward_import(tmp_path):
    # The check above must fail on a bases module importing from policy (the arrow this layering removed).
    module = tmp_path / "learned.py"
    module.write_text("def f():\n    from unn.policy.notice import Notice\n")
    assert [part_of(m) for m in unn_imports(module)] == ["policy"]
    assert LEVEL["policy"] > LEVEL["bases"]


def dotted(node: ast.expr) -> str:
    """``np.random.seed`` for that attribute chain; ``*`` stands for anything but a name."""
    if isinstance(node, ast.Attribute):
        return f"{dotted(node.value)}.{node.attr}"
    return node.id if isinstance(node, ast.Name) else "*"


def _uses(path: Path, names: set[str]) -> list[str]:
    """Where ``path`` uses an attribute chain of ``names`` (``torch.manual_seed``; ``*._body``: any
    object's ``_body``), or imports from a module of ``names`` (``pymunk._chipmunk``)."""
    hits = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Attribute):
            chain = dotted(node)
            if chain in names or f"*.{node.attr}" in names:
                hits.append(f"{path.relative_to(SRC)}:{node.lineno} {chain}")
        elif isinstance(node, ast.ImportFrom) and node.module in names:
            hits.append(f"{path.relative_to(SRC)}:{node.lineno} from {node.module}")
    return hits


def test_private_pymunk_handles_only_in_the_physics_adapter():
    private = {"*._body", "*._constraint", "*._shape", "*._space", "pymunk._chipmunk", "pymunk._chipmunk_cffi"}
    hits = [hit for path in SOURCES if path != SRC / "envs" / "physics.py" for hit in _uses(path, private)]
    assert hits == []


@pytest.mark.parametrize(
    "names",
    [
        {"torch.manual_seed", "torch.seed", "torch.set_rng_state", "torch.get_rng_state"},
        {"random.seed", "np.random.seed", "np.random.rand", "np.random.randn", "np.random.uniform", "np.random.normal"},
    ],
    ids=["torch", "numpy"],
)
def test_library_code_keeps_no_global_random_state(names):
    # Randomness goes through explicit torch.Generator / np.random.Generator objects.
    assert [hit for path in SOURCES for hit in _uses(path, names)] == []
