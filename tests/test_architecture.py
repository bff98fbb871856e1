"""The layering rule (docs/design.md "Layers"), read from the source: dependencies follow the
data, there are no import cycles, no module reaches into another's private names, and the
folders are the layers.

Layers, lowest first, each a folder:
0. the simulation core: the modules directly in `needle_mj/`;
1. `estimation/` (the estimators) and `control/` (the controller and targets), which may import
   the core only, and not each other, and hold no command line;
2. the experiment layer, `needle_mj/experiments/`, split by job into subpackages (`pipeline`,
   `realdata`, `rl`) and the benchmark, which may import layers 0–1;
3. the CLI, `needle_mj/cli/`: the app `needle_mj.cli.app`, which imports its command modules
   directly, and those modules, which take their helpers from `needle_mj.cli.support`;
   nothing imports the app.

Every import counts, also those inside functions and `importlib.import_module("...")` calls.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("needle_mj", "estimation", "control")

APP = "needle_mj.cli.app"
EXPERIMENT_JOBS = {"pipeline", "realdata", "rl"}
"""The experiment layer's subpackages; `needle_mj.experiments.benchmark` is the one module
beside them (one job, one file)."""
MOVED = {
    # where experiments and commands sat before issues 11 and 21; they must not come back
    "needle_mj.generate", "needle_mj.demo", "needle_mj.cli_generate",
    "control.runner", "control.evaluate", "control.reproduce", "control.figures", "control.cli",
    "estimation" + ".cli", "needle_mj.experiments" + ".cli_support", "needle_mj.experiments" + ".runner",
    "needle_mj.experiments" + ".replay", "needle_mj.experiments" + ".env",
}

PRIVATE_ACCESS_ALLOWED: set[str] = set()  # no module is excused
PRIVATE_ATTRIBUTES_OF_MODULES = {"os._exit", "sys._getframe"}  # the standard library's own API
THIRD_PARTY_ATTRIBUTES = {"_address"}
"""Other libraries' API that is spelt with an underscore: MuJoCo's bindings' `MjModel._address`
and `MjData._address`, the C struct's address (mujoco/bindings_test.py tests it), which the
period kernel steps through (`needle_mj.period.MjRows`)."""


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            name = ".".join(f.relative_to(ROOT).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = f
    return mods


MODULES = _modules()


def layer(name: str) -> int:
    """The layer of a module, from its folder alone."""
    if name == "needle_mj.cli" or name.startswith("needle_mj.cli."):
        return 3
    if name == "needle_mj.experiments" or name.startswith("needle_mj.experiments."):
        return 2
    if name.split(".")[0] in ("estimation", "control"):
        return 1
    return 0


def imports_of(name: str, path: Path) -> set[str]:
    """The project modules `name` imports (module level or inside functions)."""
    tree = ast.parse(path.read_text())
    is_pkg = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(tree):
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
    assert "needle_mj.batch" in GRAPH["needle_mj.experiments.realdata.replay"]  # (inside a function)
    assert "needle_mj.simulator" in GRAPH["needle_mj.world"]  # (inside a function, and under TYPE_CHECKING)
    assert "estimation.base" in GRAPH["needle_mj.experiments.pipeline.runner"]
    assert "needle_mj.cli.support" in GRAPH["needle_mj.cli.estimators"]
    assert "needle_mj.cli.replay" in GRAPH[APP]
    assert layer("needle_mj.simulator") == 0 and layer("estimation.ekf") == 1 and layer("control.sliding_mode") == 1
    assert layer("needle_mj.experiments.realdata.replay") == 2 and layer("needle_mj.cli.replay") == 3
    assert layer("needle_mj.experiments.pipeline.generate") == 2 and layer("needle_mj.experiments.rl.env") == 2
    assert layer(APP) == 3 and layer("needle_mj.cli.estimators") == 3 and layer("needle_mj.cli.support") == 3


def test_the_folders_are_the_layers():
    """A newcomer's `ls`: the core is the modules directly in needle_mj/ (and nothing else is
    there), the experiments are split by job, and every command lives in needle_mj/cli/."""
    assert not MOVED & set(MODULES), sorted(MOVED & set(MODULES))
    assert {m for m in MODULES if m.split(".")[0] == "control"} == {"control", "control.sliding_mode", "control.targets"}
    subpackages = {m.split(".")[1] for m in MODULES if m.startswith("needle_mj.") and m.count(".") >= 2}
    assert subpackages == {"experiments", "cli"}, subpackages
    experiments = {m.removeprefix("needle_mj.experiments.") for m in MODULES if m.startswith("needle_mj.experiments.")}
    assert {m.split(".")[0] for m in experiments} == EXPERIMENT_JOBS | {"benchmark"}, experiments
    for job in EXPERIMENT_JOBS:  # each job a package with modules of its own
        assert f"needle_mj.experiments.{job}" in MODULES and any(m.startswith(f"{job}.") for m in experiments), job


def _imports_typer(path: Path) -> bool:
    tree = ast.parse(path.read_text())
    return any((isinstance(n, ast.Import) and any(a.name.split(".")[0] in ("typer", "click") for a in n.names))
               or (isinstance(n, ast.ImportFrom) and (n.module or "").split(".")[0] in ("typer", "click"))
               for n in ast.walk(tree))


def test_only_the_cli_package_holds_command_line_code():
    holders = sorted(m for m, p in MODULES.items() if _imports_typer(p))
    assert holders and all(layer(m) == 3 for m in holders), holders
    assert _imports_typer(MODULES["needle_mj.cli.estimators"])  # the reader sees a command module


def test_nothing_imports_the_app():
    # command modules take their helpers from needle_mj.cli.support; the app imports them
    # the package's `main` and `python -m needle_mj.cli` only forward to it (inside a function)
    importers = sorted(m for m, deps in GRAPH.items() if APP in deps and m not in ("needle_mj.cli", "needle_mj.cli.__main__"))
    assert not importers, f"{importers} import {APP}: a cycle through the app"


def test_the_app_imports_every_command_module_and_lists_none_as_an_entry_point():
    import tomllib

    commands = {m for m in MODULES if layer(m) == 3} - {"needle_mj.cli", "needle_mj.cli.__main__", APP, "needle_mj.cli.support"}
    assert len(commands) >= 8 and commands <= GRAPH[APP], sorted(commands - GRAPH[APP])
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert "needle_mj.commands" not in project.get("entry-points", {})  # entry points are for other packages
    assert project["scripts"]["needle-mj"] == f"{APP}:main"


COMMAND_LINES_MAX = 60
"""docs/conventions.md: a command function is at most 60 lines, its options included."""


def _long_functions(tree: ast.Module, limit: int) -> list[str]:
    return sorted(f"{n.name} ({n.end_lineno - n.lineno + 1} lines)" for n in ast.walk(tree)
                  if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > limit)


def test_command_functions_are_short_and_at_module_level():
    cli = sorted(m for m in MODULES if layer(m) == 3)
    long = {m: got for m in cli if (got := _long_functions(ast.parse(MODULES[m].read_text()), COMMAND_LINES_MAX))}
    assert not long, long
    # each module's register(app) only adds its module-level commands: nothing defined inside it
    for m in cli:
        for n in ast.parse(MODULES[m].read_text()).body:
            if isinstance(n, ast.FunctionDef) and n.name == "register":
                nested = [s.name for s in ast.walk(n) if isinstance(s, ast.FunctionDef) and s is not n]
                assert not nested, f"{m}.register defines {nested}"


def test_the_length_check_can_fail():
    tree = ast.parse("def f():\n" + "    x = 1\n" * COMMAND_LINES_MAX)
    assert _long_functions(tree, COMMAND_LINES_MAX) == [f"f ({COMMAND_LINES_MAX + 1} lines)"]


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
    assert "estimation" not in out and "experiments" not in out, out


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def test_no_import_cycle():
    cycles = import_cycles(GRAPH)
    assert not cycles, f"import cycles: {cycles}"


def test_the_import_checks_can_fail(tmp_path):
    # a cycle, and an upward import (core -> experiment layer) read from a source file
    assert import_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    f = tmp_path / "fake.py"
    f.write_text("def f():\n    from needle_mj.experiments.pipeline.runner import run_batch\n"
                 "import importlib\nimportlib.import_module('needle_mj.cli.app')\n")
    found = imports_of("needle_mj.fake", f)
    assert found == {"needle_mj.experiments.pipeline.runner", APP}
    assert all(layer(m) > layer("needle_mj.fake") for m in found)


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
            if node.attr in THIRD_PARTY_ATTRIBUTES:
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
