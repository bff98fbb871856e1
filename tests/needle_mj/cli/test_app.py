"""The app (`needle_mj.cli.app`): its own commands, imported directly, in a fixed order;
another installed package's commands, found through entry points (group
"needle_mj.commands"), after them; a broken plugin is one clear line and a non-zero exit,
not a traceback."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from needle_mj.cli import app as cli

ROOT = Path(__file__).resolve().parents[3]
HELP_ORDER = ["tissues", "demo", "view", "generate", "train", "score", "confidence", "evaluate", "reproduce", "import", "subset",
              "replay", "calibrate", "export", "benchmark", "learning-curve"]


def _commands_in_help(text: str) -> list[str]:
    body = text.split("Commands", 1)[1]
    return re.findall(r"^│ ([a-z][a-z-]*) ", body, flags=re.M)


def _run(args, extra_path: Path | None = None):
    env = dict(os.environ)
    if extra_path is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(extra_path), *filter(None, [env.get("PYTHONPATH")])])
    return subprocess.run([sys.executable, "-m", "needle_mj.cli", *args], capture_output=True, text=True, env=env,
                          timeout=120)


def _fake_distribution(where: Path, entry_points: dict[str, str], module: str | None = None) -> Path:
    """An installed-looking distribution in `where` (a dist-info with these command entry
    points) and, optionally, the source of module `needle_fake_plugin`."""
    info = where / "needle_fake_plugin-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: needle-fake-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[needle_mj.commands]\n" + "".join(f"{k} = {v}\n" for k, v in entry_points.items()))
    if module is not None:
        (where / "needle_fake_plugin.py").write_text(module)
    return where


PLUGIN = '''
import typer

def register(app):
    @app.command()
    def hello(name: str = "world") -> None:
        """A third-party command."""
        typer.echo(f"hello {name}")
'''


def test_help_lists_every_command_in_the_declared_order():
    res = _run(["--help"])
    assert res.returncode == 0, res.stderr
    assert _commands_in_help(res.stdout) == HELP_ORDER


def test_the_projects_commands_need_no_entry_points():
    """needle-mj's own commands come from its modules, so a stale installed metadata cannot
    lose them; pyproject declares no entry point of the plugin group."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert cli.ENTRY_POINT_GROUP not in project.get("entry-points", {})
    assert [ep.name for ep in cli.command_entry_points()] == []
    assert cli.LOAD_PROBLEMS == []
    app = typer.Typer()
    assert cli.register_commands(app, own=()) == [] and not app.registered_commands
    assert cli.register_commands(app) == []
    assert [c.name or c.callback.__name__.replace("_", "-") for c in app.registered_commands][:3] == ["tissues", "demo", "view"]


def test_a_plugin_command_appears_after_the_projects_and_runs(tmp_path):
    _fake_distribution(tmp_path, {"fake": "needle_fake_plugin:register"}, PLUGIN)
    res = _run(["--help"], tmp_path)
    assert res.returncode == 0, res.stderr
    assert _commands_in_help(res.stdout) == HELP_ORDER + ["hello"]
    res = _run(["hello", "--name", "needle"], tmp_path)
    assert res.returncode == 0 and res.stdout.strip() == "hello needle", res.stderr


@pytest.mark.parametrize("value,kind", [
    ("needle_no_such_module:register", "ModuleNotFoundError"),
    ("needle_fake_plugin:no_such_function", "AttributeError"),
    ("needle_fake_plugin:broken", "RuntimeError: the plugin's own error"),
])
def test_a_broken_plugin_is_one_clear_line(tmp_path, value, kind):
    module = PLUGIN + "\ndef broken(app):\n    raise RuntimeError(\"the plugin's own error\\nsecond line\")\n"
    _fake_distribution(tmp_path, {"broken": value}, module)
    res = _run(["tissues"], tmp_path)
    assert res.returncode == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert lines[0].startswith("error: the command plugin 'broken'") and value in lines[0] and kind in lines[0], lines[0]


def _fake_entry_points(monkeypatch, extra: list[EntryPoint]) -> None:
    import importlib.metadata as md

    real = md.entry_points

    def fake(**kw):
        assert kw == {"group": cli.ENTRY_POINT_GROUP}
        return [*real(**kw), *extra]

    monkeypatch.setattr(md, "entry_points", fake)


def test_register_commands_reports_what_it_could_not_load(monkeypatch, tmp_path):
    (tmp_path / "needle_fake_plugin.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    _fake_entry_points(monkeypatch, [
        EntryPoint(name="a-fake", value="needle_fake_plugin:register", group=cli.ENTRY_POINT_GROUP),
        EntryPoint(name="b-broken", value="needle_no_such_module:register", group=cli.ENTRY_POINT_GROUP),
    ])
    app = typer.Typer()
    problems = cli.register_commands(app)
    assert len(problems) == 1 and "'b-broken'" in problems[0] and "No module named 'needle_no_such_module'" in problems[0]
    res = CliRunner().invoke(app, ["hello"])  # the good plugin is registered beside the project's commands
    assert res.exit_code == 0 and res.output.strip() == "hello world"
    assert [ep.name for ep in cli.command_entry_points()] == ["a-fake", "b-broken"]


def test_main_refuses_to_run_with_a_broken_plugin(monkeypatch, capsys):
    monkeypatch.setattr(cli, "LOAD_PROBLEMS", ["the command plugin 'x' (m:register) cannot be loaded: ImportError",
                                               "another"])
    monkeypatch.setattr(sys, "argv", ["needle-mj", "tissues"])
    with pytest.raises(SystemExit) as ex:
        cli.main()
    assert ex.value.code == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert err == ["error: the command plugin 'x' (m:register) cannot be loaded: ImportError (and 1 more)"]


# ------------------------------------------------------------------------------ issue 22: start-up
HEAVY = ("torch", "mujoco", "numba", "pyarrow", "pydantic", "scipy", "filterpy", "dm_control", "rerun", "onnxruntime",
         "matplotlib", "ray", "safetensors", "gymnasium")
"""Dependencies that only some commands use and that each cost a measurable start-up (torch
about 2.4 s, the others tens to hundreds of ms: benchmarks/RESULTS.md, 2026-12-22 sessions 2
and 3; gymnasium: only `gymnasium.make` needs it, needle_mj registers its id when it loads)."""


def _heavy_loaded_by(code: str) -> list[str]:
    """The HEAVY modules a fresh interpreter holds after running `code` (a new process: this
    one has imported most of them already)."""
    probe = (f"{code}\nimport sys\n"
             f"print('LOADED:', *sorted(m for m in {HEAVY!r} if m in sys.modules), file=sys.stderr)\n")
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    (line,) = [ln for ln in res.stderr.splitlines() if ln.startswith("LOADED:")]
    return line.split()[1:]


def test_the_app_and_its_help_load_no_heavy_dependency():
    """`needle-mj --help`, a typo and a refused option answer at once: the commands import what
    they use when they run (docs/conventions.md "Code layout")."""
    assert _heavy_loaded_by("import needle_mj.cli.app") == []
    assert _heavy_loaded_by("import sys\nfrom needle_mj.cli.app import main\nsys.argv = ['needle-mj', '--help']\n"
                            "try:\n    main()\nexcept SystemExit as e:\n    assert not e.code, e.code") == []
    # the probe sees what it looks for: the public API still loads the simulator on first use
    loaded = _heavy_loaded_by("import needle_mj\nassert callable(needle_mj.Simulator)")
    assert {"mujoco", "numba", "pydantic"} <= set(loaded) and "torch" not in loaded, loaded


def test_the_public_api_is_the_same_names_loaded_on_first_use():
    import needle_mj
    from needle_mj.batch import BatchSimulator
    from needle_mj.dataset import read_dataset
    from needle_mj.simulator import Simulator

    assert (needle_mj.Simulator, needle_mj.BatchSimulator, needle_mj.read_dataset) == (Simulator, BatchSimulator, read_dataset)
    assert set(needle_mj.__all__) <= set(dir(needle_mj))
    namespace: dict = {}
    exec("from needle_mj import *", namespace)
    assert set(needle_mj.__all__) <= set(namespace)
    with pytest.raises(AttributeError, match="no attribute 'Simulater'"):
        needle_mj.Simulater  # noqa: B018
