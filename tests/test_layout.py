"""The package's architecture rule: stages import only downwards, no private names across
modules, no import cycles, no module over the size a reader can hold."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import tailorme

PACKAGE = Path(tailorme.__file__).resolve().parent
# errors and cache sit under everything; each stage may import only from those before it.
LAYERS = {"errors": 0, "cache": 0, "heap": 0, "threads": 0, "mesh": 1, "core": 2, "population": 3,
          "register": 3.5, "learn": 4, "shape": 5, "report": 5.5, "app": 6, "__main__": 7}
MAX_LINES = 650


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _resolve(module: str, is_pkg: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(module: str) -> list[tuple[str, str | None, int]]:
    """(imported module, imported name or None, line) for every tailorme import in ``module``."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(), str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, None, node.lineno) for a in node.names if a.name.startswith("tailorme")]
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, path.name == "__init__.py", node)
            if not target.startswith("tailorme"):
                continue
            for a in node.names:
                sub = f"{target}.{a.name}"
                if sub in MODULES:          # "from . import hierarchy": a module
                    out.append((sub, None, node.lineno))
                else:
                    out.append((target, a.name, node.lineno))
    return out


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS.get(parts[1]) if len(parts) > 1 else None


def test_every_module_is_in_a_stage():
    loose = [m for m in MODULES if m != "tailorme" and _layer(m) is None]
    assert not loose, f"modules outside the stage subpackages: {loose}"


def test_stages_import_only_downwards():
    bad = []
    for m in MODULES:
        lm = _layer(m)
        for target, _, line in _imports(m):
            lt = _layer(target)
            if lm is not None and lt is not None and lt > lm:
                bad.append(f"{m}:{line} imports {target}")
    assert not bad, "imports against the flow of data:\n" + "\n".join(bad)


def test_no_private_names_across_modules():
    bad = []
    for m in MODULES:
        for target, name, line in _imports(m):
            private_mod = any(p.startswith("_") and p != "__init__" for p in target.split("."))
            if target != m and (private_mod or (name and name.startswith("_"))):
                bad.append(f"{m}:{line} imports {target}.{name or ''}")
    assert not bad, "private names used across modules:\n" + "\n".join(bad)


def test_no_import_cycles():
    graph = {m: {t for t, _, _ in _imports(m) if t in MODULES and t != m and t != "tailorme"}
             for m in MODULES}
    # a package's __init__ importing its own modules is not a cycle through them
    for m in graph:
        graph[m] = {t for t in graph[m] if not m.startswith(t + ".")}
    state, stack, cycles = {}, [], []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycles.append(stack[stack.index(t):] + [t])
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_modules_stay_small(module):
    n = len(MODULES[module].read_text().splitlines())
    assert n <= MAX_LINES, f"{module} has {n} lines (keep modules under ~600)"


def test_front_door_is_lazy_and_complete():
    import subprocess
    import sys

    code = ("import sys, tailorme; heavy = [m for m in ('torch', 'scipy', 'numba', 'anny') "
            "if m in sys.modules]; print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"import tailorme pulled in {out.stdout.strip()}"
    for name in tailorme.__all__:
        assert getattr(tailorme, name) is not None
