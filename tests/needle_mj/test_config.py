"""Presets load, validate and refuse bad values with one clear message."""

import math

import pytest

from needle_mj.config import ConfigError, NeedleParams, NumericsParams, SensorParams, load_tissue, preset_names, validated

from .helpers import PRESETS


def test_shipped_presets():
    assert preset_names() == sorted(PRESETS)


@pytest.mark.parametrize("name", PRESETS)
def test_preset_is_complete_and_cited(name):
    t = load_tissue(name)
    assert t.name == name
    assert len(t.sources) >= 2
    assert t.curvature.mean_per_m > 0 and t.friction.coulomb_nm_per_m > 0
    t.sensor_params()  # the sensor section is valid
    assert t.setup_params().channel_length_m < NeedleParams().length_m


def test_presets_differ_where_the_tissues_do():
    gel, brain, lung = (load_tissue(n) for n in ("gelatin", "brain", "lung"))
    assert gel.friction.coulomb_nm_per_m > brain.friction.coulomb_nm_per_m > lung.friction.coulomb_nm_per_m
    assert brain.friction.viscous_nms_per_m > gel.friction.viscous_nms_per_m
    assert lung.friction.depth_variation > brain.friction.depth_variation > gel.friction.depth_variation
    assert lung.obstacles is not None and lung.registration is not None and lung.route is not None
    assert gel.obstacles is None and brain.registration is None
    assert lung.sensor_params().distortion_per_m > 0 == gel.sensor_params().distortion_per_m


def test_needle_defaults_are_the_papers():
    n = NeedleParams()
    assert (n.outer_diameter_m, n.inner_diameter_m, n.length_m) == (1.24e-3, 1.0e-3, 1.3)
    assert n.torsional_rigidity_nm2 == pytest.approx(20e9 * math.pi * (1.24e-3**4 - 1e-3**4) / 32)


@pytest.mark.parametrize(
    "kw,needle_msg",
    [
        ({"inner_diameter_m": 1.3e-3}, "smaller than outer_diameter_m"),
        ({"inner_diameter_m": 1.24e-3}, "smaller than outer_diameter_m"),
        ({"n_links": 0}, "n_links"),
        ({"n_links": 1}, "n_links"),
        ({"length_m": -1.0}, "length_m"),
        ({"shear_modulus_pa": math.nan}, "shear_modulus_pa"),
        ({"outer_diameter_m": math.inf}, "outer_diameter_m"),
    ],
)
def test_bad_needle_refused(kw, needle_msg):
    with pytest.raises(ConfigError) as err:
        validated(NeedleParams, "needle", **kw)
    assert needle_msg in str(err.value) and "\n" not in str(err.value)


def test_bad_numerics_and_sensor_refused():
    with pytest.raises(ConfigError, match="whole number of substeps"):
        validated(NumericsParams, "numerics", timestep_s=0.007)
    with pytest.raises(ConfigError, match="dropout_probability"):
        validated(SensorParams, "sensor", dropout_probability=1.5)
    with pytest.raises(ConfigError, match="rate_hz"):
        validated(SensorParams, "sensor", rate_hz=100.0)


def test_unknown_tissue_lists_the_choices():
    with pytest.raises(ConfigError, match="unknown tissue 'liver'.*brain, gelatin, lung"):
        load_tissue("liver")


GOOD = '''
schema = "needle-mj/tissue/1"
name = "liver"
sources = ["test"]
[curvature]
mean_per_m = 4.0
[friction]
coulomb_nm_per_m = 0.004
'''


def test_user_preset_from_file(tmp_path):
    p = tmp_path / "liver.toml"
    p.write_text(GOOD)
    t = load_tissue(p)
    assert t.name == "liver" and t.friction.stick_slip_ratio == 1.0


@pytest.mark.parametrize(
    "text,msg",
    [
        ("not toml [", "malformed"),
        (GOOD.replace("0.004", "-0.004"), "coulomb_nm_per_m"),
        (GOOD.replace("0.004", "nan"), "coulomb_nm_per_m"),
        (GOOD.replace("mean_per_m = 4.0", ""), "mean_per_m"),
        (GOOD + "\nbogus = 1\n", "bogus"),
        (GOOD.replace("needle-mj/tissue/1", "v0"), "schema"),
        (GOOD + "\n[sensor]\ndropout_probability = 2.0\n", "dropout_probability"),
    ],
)
def test_malformed_user_preset_refused(tmp_path, text, msg):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_tissue(p)
    assert msg in str(err.value) and "\n" not in str(err.value)


def test_missing_preset_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_tissue(tmp_path / "nope.toml")
