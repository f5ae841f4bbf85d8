"""The package's shape, read from its source: layers that only import downwards, private pymunk
handles in one adapter, no global random state in library code, thread counts set in one place and
no private torch APIs."""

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


def is_unn(module: str) -> bool:
    return module == "unn" or module.startswith("unn.")


def unn_imports(path: Path, module: str) -> set[str]:
    """Every ``unn`` module that ``path`` (the module ``module``) imports, at the top or inside a
    function, relative imports resolved."""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:  # from . import x / from ..policy import y
                base = package[: len(package) - node.level + 1]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            if is_unn(target):
                found.add(target)
        elif isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names if is_unn(alias.name)}
    return found


SOURCES = sorted(SRC.rglob("*.py"))


def upward_imports(modules: dict[str, Path]) -> list[str]:
    """The imports of ``modules`` (name -> source) that go to their own layer's other parts or up."""
    upward = []
    for module, path in modules.items():
        here = part_of(module)
        if here == "unn":  # the package's __init__ registers the envs; it sits above everything
            continue
        for target in unn_imports(path, module):
            there = part_of(target)
            if there != here and (there == "unn" or LEVEL[there] >= LEVEL[here]):
                upward.append(f"{module} ({here}, layer {LEVEL[here]}) imports {target}")
    return upward


def test_every_part_of_the_package_has_a_layer():
    parts = {part_of(module_name(path)) for path in SOURCES} - {"unn"}
    assert parts == set(LEVEL), f"give these a layer: {sorted(parts - set(LEVEL))}; gone: {sorted(set(LEVEL) - parts)}"


def test_imports_only_point_down():
    assert upward_imports({module_name(path): path for path in SOURCES}) == []


@pytest.mark.parametrize(
    "source",
    ["def f():\n    from unn.policy.notice import Notice\n", "from ..policy import notice\n", "import unn.policy\n"],
    ids=["inside-a-function", "relative", "import"],
)
def test_the_layer_check_sees_an_upward_import(tmp_path, source):
    # A bases module importing from policy (the arrow this layering removed), however it is spelt;
    # a third-party package whose name starts with "unn" is no part of unn.
    module = tmp_path / "learned.py"
    module.write_text(source + "import unnamed\n")
    (target,) = unn_imports(module, "unn.bases.learned")  # unnamed is not found
    assert part_of(target) == "policy"
    assert upward_imports({"unn.bases.learned": module}) == [f"unn.bases.learned (bases, layer 4) imports {target}"]


def dotted(node: ast.expr) -> str:
    """``np.random.seed`` for that attribute chain; ``*`` stands for anything but a name."""
    if isinstance(node, ast.Attribute):
        return f"{dotted(node.value)}.{node.attr}"
    return node.id if isinstance(node, ast.Name) else "*"


def where(path: Path) -> Path:
    """``path`` as the checks name it: relative to the package (a probe elsewhere: its file name)."""
    return path.relative_to(SRC) if path.is_relative_to(SRC) else Path(path.name)


def _uses(path: Path, names: set[str]) -> list[str]:
    """Where ``path`` uses an attribute chain of ``names`` (``torch.manual_seed``; ``*._body``: any
    object's ``_body``), or imports from a module of ``names`` (``pymunk._chipmunk``)."""
    hits = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Attribute):
            chain = dotted(node)
            if chain in names or f"*.{node.attr}" in names:
                hits.append(f"{where(path)}:{node.lineno} {chain}")
        elif isinstance(node, ast.ImportFrom) and node.module in names:
            hits.append(f"{where(path)}:{node.lineno} from {node.module}")
    return hits


def test_private_pymunk_handles_only_in_the_physics_adapter():
    private = {"*._body", "*._constraint", "*._shape", "*._space", "pymunk._chipmunk", "pymunk._chipmunk_cffi"}
    hits = [hit for path in SOURCES if path != SRC / "envs" / "physics.py" for hit in _uses(path, private)]
    assert hits == []


GLOBAL_RANDOM = {
    "torch.manual_seed",
    "torch.seed",
    "torch.set_rng_state",
    "torch.get_rng_state",
    "random.seed",
    "random.random",
    "random.choice",
    "random.shuffle",
    "random.randint",
    "np.random.seed",
    "np.random.rand",
    "np.random.randn",
    "np.random.uniform",
    "np.random.normal",
    "np.random.choice",
    "np.random.permutation",
    "np.random.shuffle",
    "np.random.randint",
    "np.random.random",
}
"""Functions that draw from, seed or read a global random state."""
TORCH_DRAWS = {
    "torch.rand",
    "torch.randn",
    "torch.randint",
    "torch.randperm",
    "torch.normal",
    "torch.bernoulli",
    "torch.multinomial",
    "torch.rand_like",
    "torch.randn_like",
    "torch.randint_like",
}
"""torch draws that use the global generator unless given ``generator=``."""


def _global_draws(path: Path) -> list[str]:
    """Calls in ``path`` of torch's draws without a generator, and unseeded ``np.random.default_rng()``."""
    hits = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call):
            name, keywords = dotted(node.func), {k.arg for k in node.keywords}
            if (name in TORCH_DRAWS and "generator" not in keywords) or (
                name == "np.random.default_rng" and not node.args and not node.keywords
            ):
                hits.append(f"{where(path)}:{node.lineno} {name}")
    return hits


def test_library_code_keeps_no_global_random_state():
    # Randomness goes through explicit torch.Generator / np.random.Generator objects.
    hits = [hit for path in SOURCES for hit in _uses(path, GLOBAL_RANDOM) + _global_draws(path)]
    assert hits == []


def test_the_random_state_check_sees_a_global_draw(tmp_path):
    module = tmp_path / "probe.py"
    module.write_text(
        "import numpy as np, torch\n"
        "a = torch.randn(3)\nb = torch.randn(3, generator=g)\nc = np.random.default_rng()\n"
        "d = np.random.default_rng(0)\ne = np.random.choice(4)\n"
    )
    assert _global_draws(module) + _uses(module, GLOBAL_RANDOM) == [
        "probe.py:2 torch.randn",
        "probe.py:4 np.random.default_rng",
        "probe.py:6 np.random.choice",
    ]


def test_thread_counts_and_private_torch_apis_have_one_place():
    # Threads are set by process entry points (`unn.experiments.processes`, which the CLI calls), and
    # the arithmetic uses torch's public API (no private foreach kernels or tensor versions).
    threads = [
        hit
        for path in SOURCES
        if path != SRC / "experiments" / "processes.py"
        for hit in _uses(path, {"torch.set_num_threads"})
    ]
    private = {"*._version", "*._foreach_add_", "*._foreach_mul_", "*._foreach_addcmul_", "*._foreach_lerp_"}
    assert threads == [] and [hit for path in SOURCES for hit in _uses(path, private)] == []
