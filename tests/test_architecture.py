"""The layering rule (docs/design.md "Layers"), read from the source: dependencies follow the
data, there are no import cycles, and no module reaches into another's private names.

Layers, lowest first:
0. the simulation core: every `needle_mj` module not listed below;
1. `estimation` (the estimators) and `control` (the controller and targets), which may import
   the core only, and not each other;
2. the experiment layer: `needle_mj.experiments.*` and the experiment modules that still sit
   in older places (`EXPERIMENTS` below), which may import layers 0–1;
3. the CLI (`CLI` below), on top.

Every import counts, also those inside functions, except the PEP 562 lazy re-exports of a
package's module-level `__getattr__` (`control` exposes its runner that way, so importing the
controller does not load the experiment layer).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("needle_mj", "estimation", "control")

EXPERIMENTS = {
    # experiment modules outside needle_mj/experiments/ (moving them is open work of issue 11)
    "needle_mj.generate", "needle_mj.demo",
    "control.runner", "control.evaluate", "control.reproduce", "control.figures",
}
CLI = {"needle_mj.cli", "needle_mj.cli_generate", "estimation.cli", "control.cli"}

PRIVATE_ACCESS_ALLOWED = {
    # the batched simulator mirrors Simulator's internals to stay bit-identical; giving the
    # components public, vectorisable state is open work of issue 11
    "needle_mj/batch.py",
}
PRIVATE_ATTRIBUTES_OF_MODULES = {"os._exit", "sys._getframe"}  # the standard library's own API


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            name = ".".join(f.relative_to(ROOT).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = f
    return mods


MODULES = _modules()


def layer(name: str) -> int:
    if name in CLI or (name.startswith("needle_mj.experiments.cli")):
        return 3
    if name in EXPERIMENTS or name == "needle_mj.experiments" or name.startswith("needle_mj.experiments."):
        return 2
    if name.split(".")[0] in ("estimation", "control"):
        return 1
    return 0


def _lazy_getattr_nodes(tree: ast.Module) -> set[int]:
    return {id(n) for top in tree.body if isinstance(top, ast.FunctionDef) and top.name == "__getattr__"
            for n in ast.walk(top)}


def imports_of(name: str, path: Path) -> set[str]:
    """The project modules `name` imports (module level or inside functions)."""
    tree = ast.parse(path.read_text())
    lazy = _lazy_getattr_nodes(tree)
    is_pkg = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in lazy:
            continue
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            subs = [f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in MODULES]
            found.update(subs)
            if len(subs) < len(node.names):
                found.add(mod)
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            found.add(node.args[0].value)
    return {m for m in found if m in MODULES and m != name}


GRAPH = {name: imports_of(name, path) for name, path in MODULES.items()}


def test_the_graph_sees_the_packages():
    # guards the reader itself: a broken walk would make every rule below pass vacuously
    assert len(MODULES) > 40
    assert "needle_mj.simulator" in GRAPH["needle_mj.experiments.replay"]
    assert "estimation.base" in GRAPH["control.runner"]
    assert layer("needle_mj.simulator") == 0 and layer("estimation.ekf") == 1 and layer("control.sliding_mode") == 1
    assert layer("needle_mj.experiments.replay") == 2 and layer("needle_mj.experiments.cli_replay") == 3


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_upward_import(name):
    bad = sorted(m for m in GRAPH[name] if layer(m) > layer(name))
    assert not bad, f"{name} (layer {layer(name)}) imports {bad} from above it"


@pytest.mark.parametrize("name", sorted(m for m in MODULES if layer(m) == 1))
def test_estimation_and_control_do_not_import_each_other(name):
    other = "control" if name.startswith("estimation") else "estimation"
    bad = sorted(m for m in GRAPH[name] if m.split(".")[0] == other)
    assert not bad, f"{name} imports {bad}"


def test_importing_the_controller_loads_no_estimator():
    import subprocess
    import sys

    code = ("import sys, control; from control import SlidingModeController; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('estimation', 'control') and m != 'control'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT).stdout
    assert "estimation" not in out and "control.runner" not in out, out


def test_no_import_cycle():
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(GRAPH[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def _private_uses(path: Path) -> list[str]:
    """`obj._name` where obj is not self/cls and `_name` is not defined in this file, and
    `from project.module import _name`: reaching into another module's private names."""
    tree = ast.parse(path.read_text())
    defined: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            defined.add(node.name)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            defined.add(node.attr)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            defined.add(node.id)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            defined.add(node.target.id)
        elif (isinstance(node, ast.Call) and node.args[1:] and isinstance(node.args[1], ast.Constant)
              and (getattr(node.func, "id", None) == "setattr" or getattr(node.func, "attr", None) == "__setattr__")):
            defined.add(node.args[1].value)
    uses = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            base = node.value
            if isinstance(base, ast.Name) and base.id in ("self", "cls"):
                continue
            if isinstance(base, ast.Name) and f"{base.id}.{node.attr}" in PRIVATE_ATTRIBUTES_OF_MODULES:
                continue
            if node.attr not in defined:
                uses.append(f"line {node.lineno}: .{node.attr}")
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in PACKAGES:
            uses += [f"line {node.lineno}: from {node.module} import {a.name}" for a in node.names
                     if a.name.startswith("_") and not a.name.startswith("__")]
    return uses


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_cross_module_private_access(name):
    rel = str(MODULES[name].relative_to(ROOT))
    uses = _private_uses(MODULES[name])
    if rel in PRIVATE_ACCESS_ALLOWED:
        pytest.skip(f"{rel}: known, listed ({len(uses)} uses)")
    assert not uses, f"{rel} reads private names of other modules: {uses}"


def test_the_private_access_check_can_fail(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("from needle_mj.config import _one_line\nx = sim._mocap\nclass A:\n    def f(self):\n        return self._own\n")
    assert sorted(_private_uses(f)) == ["line 1: from needle_mj.config import _one_line", "line 2: ._mocap"]
