"""The import graph keeps warpgs's layers: no module imports from a layer above its own, and the
torch twins of the kernels (kernels/reference.py) are imported by tests only.

Imports are read with ``ast`` from the source files (nothing is imported), including those inside
functions, so a lazy import cannot cross a layer unseen either.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Lowest first. A module may import from its own layer and from those below it. Names are modules
# or packages under ``warpgs`` (kernels/ is installed as ``warpgs.kernels``); "" is the package's
# public face, ``warpgs/__init__.py``.
LAYERS = {
    "utils": ["utils"],
    "formats": ["formats"],
    "kernels": ["kernels"],  # reference.py, the torch twins, too: nothing but tests may import it (below)
    "core": ["core"],
    "model": ["model"],
    "data": ["data"],
    "baselines": ["baselines"],
    # The applications, each a folder whose __main__ is its command; train evaluates, the study trains.
    "prepare": ["prepare"],
    "eval": ["eval"],
    "train": ["train"],
    "study": ["study"],
    "export": ["export"],
    "view": ["view"],
    "public API": [""],
}

# Upward imports that need a larger restructuring than a move, each with why it is still here.
EXCEPTIONS: dict[tuple[str, str], str] = {}

TWIN = "warpgs.kernels.reference"
# Files outside tests/ that may import the twins, each with why.
TWIN_USERS = {
    "benchmarks/points.py": "times the twin's gather + einsum aggregate as the dense pattern other codebases use",
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[0] == "kernels":
        parts.insert(0, "warpgs")
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _package_modules() -> dict[str, Path]:
    files = [*(ROOT / "warpgs").rglob("*.py"), *(ROOT / "kernels").glob("*.py")]
    return {_module_name(p): p for p in files if "frontend" not in p.parts}


def _imports(path: Path, module: str, modules: dict[str, Path]) -> set[str]:
    """The warpgs modules ``path`` (module ``module``, "" outside the package) imports."""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.split(".")[0] == "warpgs")
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            target = ".".join(base + ([node.module] if node.module else []))
            if target.split(".")[0] != "warpgs":
                continue
            # ``from pkg import name`` imports the submodule pkg.name where there is one, else from pkg itself.
            names = {f"{target}.{a.name}" for a in node.names}
            out.update(names & modules.keys())
            if names - modules.keys():
                out.add(target)
    return out


def _layer(module: str) -> int:
    name = module.removeprefix("warpgs").removeprefix(".")
    best = max((entry for entries in LAYERS.values() for entry in entries
                if name == entry or entry and name.startswith(entry + ".")), key=len, default=None)
    assert best is not None, f"{module} is in no layer: add it to LAYERS in tests/test_layers.py"
    return next(i for i, entries in enumerate(LAYERS.values()) if best in entries)


def test_every_module_has_a_layer():
    for module in _package_modules():
        _layer(module)


def test_no_module_imports_from_a_layer_above():
    modules = _package_modules()
    names = list(LAYERS)
    upward = set()
    for module, path in modules.items():
        for target in _imports(path, module, modules):
            if _layer(target) > _layer(module):
                upward.add((module, target))
    unexpected = {f"{m} ({names[_layer(m)]}) imports {t} ({names[_layer(t)]})"
                  for m, t in upward - EXCEPTIONS.keys()}
    assert not unexpected, "\n".join(sorted(unexpected))
    assert EXCEPTIONS.keys() <= upward, f"stale exceptions: {sorted(EXCEPTIONS.keys() - upward)}"


def test_twins_are_imported_by_tests_only():
    modules = _package_modules()
    users = set()
    for path in [*modules.values(), *(ROOT / "examples").rglob("*.py"), *(ROOT / "benchmarks").rglob("*.py")]:
        module = _module_name(path) if path in modules.values() else ""
        if any(t == TWIN or t.startswith(TWIN + ".") for t in _imports(path, module, modules)):
            users.add(path.relative_to(ROOT).as_posix())
    assert users <= TWIN_USERS.keys(), f"import {TWIN} outside tests: {sorted(users - TWIN_USERS.keys())}"
    assert TWIN_USERS.keys() <= users, f"stale twin users: {sorted(TWIN_USERS.keys() - users)}"


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` (module -> modules it imports), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    path: list[str] = []

    def visit(module: str) -> list[str] | None:
        state[module] = 1
        path.append(module)
        for target in sorted(graph.get(module, ())):
            if state.get(target) == 1:
                return path[path.index(target):] + [target]
            if target not in state and (found := visit(target)):
                return found
        path.pop()
        state[module] = 2
        return None

    for module in sorted(graph):
        if module not in state and (found := visit(module)):
            return found
    return None


def test_no_import_cycles():
    """Not even through a lazy import inside a function: a cycle makes import order matter."""
    modules = _package_modules()
    graph = {module: _imports(path, module, modules) - {module} for module, path in modules.items()}
    cycle = _cycle(graph)
    assert cycle is None, " -> ".join(cycle)


def test_the_cycle_finder_finds_one():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None
