"""Estimator plugins through the `needle_mj.estimators` entry-point group.

Each test "installs" a real distribution into tmp_path: a module, and a
`*.dist-info/` with METADATA and entry_points.txt, exactly what pip writes, then puts
tmp_path on sys.path (in process) or on PYTHONPATH (for the CLI subprocess).

The plugin is a known case: θ̃ = α + offset. On the synthetic dataset whose true roll is
α + 0.3 rad (orientation exactly S(η)·Rz(roll), sensed axis = true axis), offset 0.3
must score RMSE 0, and offset 0 must score exactly what the built-in `rigid` does.
"""

from __future__ import annotations

import json
import math
import os
import sys

import numpy as np
import pytest

from estimation import registry
from estimation.base import Estimator, Measurement
from estimation.registry import ENTRY_POINT_GROUP, PluginError, available, make_estimator
from estimation.training import load, score_estimator
from tests.cli import assert_refused, run

from .helpers import synthetic_dataset

PLUGIN_MODULE = '''
import numpy as np
from estimation.base import Estimate, Estimator
from needle_mj.geometry import from_swing_twist_scalar


class Offset(Estimator):
    """θ̃ = α + offset (rad)."""

    name = "offset"

    def __init__(self, offset_rad=0.0):
        self.offset_rad = float(offset_rad)

    def reset(self, m):
        return self.update(m)

    def update(self, m):
        th = m.alpha_rad + self.offset_rad
        return Estimate(th, np.asarray(m.position_m, dtype=float), from_swing_twist_scalar(m.axis, th))


def factory(model_dir=None, offset_rad=0.3, **_):
    return Offset(offset_rad)
'''


def install_plugin(root, dist: str, module: str, entry_points: dict[str, str], source: str = PLUGIN_MODULE):
    """Write distribution `dist` with `module.py` and the given entry points into `root`."""
    (root / f"{module}.py").write_text(source)
    info = root / f"{dist}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n")
    lines = "".join(f"{name} = {target}\n" for name, target in entry_points.items())
    (info / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\n{lines}")
    (info / "RECORD").write_text("")
    return root


@pytest.fixture
def plugin_dir(tmp_path, monkeypatch):
    """A plugin distribution with one good and two broken entry points, on sys.path."""
    root = tmp_path / "site"
    root.mkdir()
    install_plugin(root, "needle_offset_plugin", "needle_offset_plugin_mod", {
        "offset": "needle_offset_plugin_mod:factory",
        "offset_class": "needle_offset_plugin_mod:Offset",
        "broken": "needle_missing_module_xyz:factory",
        "rigid": "needle_offset_plugin_mod:factory",  # may not shadow the built-in
    })
    monkeypatch.syspath_prepend(str(root))
    yield root
    sys.modules.pop("needle_offset_plugin_mod", None)


@pytest.fixture(scope="module")
def offset_data(tmp_path_factory):
    return synthetic_dataset(tmp_path_factory.mktemp("syn_offset"), n_insertions=3, n_steps=120, roll_offset_rad=0.3)


def test_no_plugin_no_names():
    assert {"oracle", "rigid", "ekf", "lstm"} <= set(available())
    assert "offset" not in available()
    with pytest.raises(ValueError, match="unknown estimator 'offset'"):
        make_estimator("offset")


def test_plugin_is_discovered_lazily_and_scores_its_known_answer(plugin_dir, offset_data):
    names = available()
    assert {"offset", "offset_class", "broken", "rigid"} <= set(names)
    assert names.count("rigid") == 1
    assert "needle_offset_plugin_mod" not in sys.modules  # listing imports nothing
    assert "needle_offset_plugin 0.1" in registry.plugins()["offset"]

    est = make_estimator("offset", model_dir=None, kappa_per_m=5.0)  # unused options are dropped
    assert isinstance(est, Estimator) and type(est).__module__ == "needle_offset_plugin_mod"
    _, ins = load(offset_data)
    exact = score_estimator(est, ins)
    assert exact.rmse < 1e-9 and exact.mean_angular_error_rad < 1e-6
    # offset 0 is the rigid estimator: the same figures as the built-in, bit for bit
    zero = score_estimator(make_estimator("offset_class"), ins)
    rigid = score_estimator(make_estimator("rigid"), ins)
    assert zero.rmse == rigid.rmse and zero.per_insertion == rigid.per_insertion
    # and for a 0.3 rad offset: the (sin, cos) error is a chord 2·sin(0.15), so the RMSE over
    # both components is √2·sin(0.15), and Ω is the offset itself
    assert math.isclose(rigid.rmse, math.sqrt(2) * math.sin(0.15), rel_tol=1e-9)
    assert math.isclose(rigid.mean_angular_error_rad, 0.3, rel_tol=1e-9)
    # the built-in wins over a plugin of the same name
    assert type(make_estimator("rigid")).__module__ == "estimation.base"


def test_broken_plugin_is_one_line_and_leaves_builtins_alone(plugin_dir):
    with pytest.raises(PluginError) as err:
        make_estimator("broken")
    msg = str(err.value)
    assert "\n" not in msg and "'broken'" in msg and "needle_missing_module_xyz:factory" in msg
    assert "needle_offset_plugin 0.1" in msg and "ModuleNotFoundError" in msg
    assert isinstance(make_estimator("rigid").reset(
        Measurement(position_m=np.zeros(3), axis=np.array([0.0, 0.0, 1.0]), alpha_rad=0.2)).theta_rad, float)
    assert "offset" in available()


def test_plugin_that_returns_no_estimator(tmp_path, monkeypatch):
    root = tmp_path / "site2"
    root.mkdir()
    install_plugin(root, "needle_bad_plugin", "needle_bad_plugin_mod", {"notone": "needle_bad_plugin_mod:factory"},
                   source="def factory(model_dir=None):\n    return 42\n")
    monkeypatch.syspath_prepend(str(root))
    try:
        with pytest.raises(PluginError, match="returned int, not an estimation.Estimator"):
            make_estimator("notone")
    finally:
        sys.modules.pop("needle_bad_plugin_mod", None)


def _env(plugin_root):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(plugin_root), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def test_cli_score_uses_the_plugin(plugin_dir, offset_data, monkeypatch):
    for k, v in _env(plugin_dir).items():
        monkeypatch.setenv(k, v)
    res = run("score", "offset", str(offset_data), "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["n_insertions"] == 3 and out["rmse"] < 1e-9
    assert_refused(run("score", "broken", str(offset_data)), "estimator plugin 'broken'")
    # without the plugin on the path the name is unknown again
    monkeypatch.setenv("PYTHONPATH", os.environ.get("PYTHONPATH", "").replace(str(plugin_dir), ""))
    assert_refused(run("score", "offset", str(offset_data)), "neither a model directory nor an estimator name")


def test_evaluate_spec_accepts_a_plugin_name(plugin_dir):
    from needle_mj.experiments.pipeline.evaluate import EvaluateSpec, build_estimators

    spec = EvaluateSpec.create("gelatin", seed=0, n_trials=1, estimators=("offset", "rigid"), recordings=False, figures=False)
    ests = build_estimators(spec)
    assert type(ests["offset"]).__name__ == "Offset"


# ------------------------------------------------------------------------------ what an estimator is told
def test_estimator_options_tell_the_papers_ekf_the_gelatin_kappa_and_the_informed_one_the_tissues():
    """One world, two EKFs: `ekf` assumes the lab's gelatin-calibrated κ in brain, `ekf-informed`
    brain's own; both read the tissue's 5-DOF noise as R (docs/closed-loop.md)."""
    from needle_mj.config import load_tissue
    from needle_mj.world import World

    brain, gel = load_tissue("brain"), load_tissue("gelatin")
    world = World(tissue=brain, sensor=brain.sensor_params(), kappa_calibrated_per_m=registry.calibrated_kappa_per_m(None))
    assert registry.calibrated_kappa_per_m(None) == gel.curvature.mean_per_m
    paper = make_estimator("ekf", **registry.estimator_options("ekf", world))
    informed = make_estimator("ekf-informed", **registry.estimator_options("ekf-informed", world))
    assert paper.params.kappa_per_m == gel.curvature.mean_per_m
    assert informed.params.kappa_per_m == brain.curvature.mean_per_m != gel.curvature.mean_per_m
    from estimation.training import ekf_params

    r = ekf_params(None, position_rms_m=brain.sensor_params().position_rms_5dof_m).position_std_m
    assert paper.params.position_std_m == informed.params.position_std_m == r != ekf_params(None).position_std_m


def test_estimator_options_give_the_torsion_filter_what_it_cannot_read():
    """On a recording the torsion filter gets the recording's coil frame, latency and the
    set-up's expected pre-wind; in a trial pre-wound by a draw only the expected pre-wind; in
    a plain trial nothing beyond the world. No other estimator is given any of it."""
    from estimation.torsion_aware import expected_prewind_rad, recording_options
    from needle_mj.config import load_tissue
    from needle_mj.world import World

    gel = load_tissue("gelatin")
    rec = World(tissue=gel, recording=True)
    assert registry.estimator_options("torsion", rec).items() >= recording_options(gel).items()
    drawn = registry.estimator_options("torsion", World(tissue=gel, prewind_unknown=True))
    assert drawn["prewind_rad"] == expected_prewind_rad(gel) and "coil_roll_offset_rad" not in drawn
    assert "prewind_rad" not in registry.estimator_options("torsion", World(tissue=gel))
    for name in ("ekf", "lstm", "rigid"):
        assert not {"prewind_rad", "coil_roll_offset_rad"} & registry.estimator_options(name, rec).keys()


def test_a_manifest_world_is_a_recording_unless_generate_wrote_it(tmp_path):
    from needle_mj.world import World

    ds = load(synthetic_dataset(tmp_path / "d", n_insertions=1))[0]
    assert World.from_manifest(ds.manifest).recording
    assert World.from_manifest({}).tissue is None


def test_check_names_refuses_empty_and_unknown_names_as_the_callers_error():
    class Refused(ValueError):
        pass

    registry.check_names(["rigid", "ekf"], Refused, "give one")
    for names, match in (([], "give one"), (["rigid", ""], "give one"), (["rigid", "nope"], "unknown estimator 'nope': choose from")):
        with pytest.raises(Refused, match=match):
            registry.check_names(names, Refused, "give one")
