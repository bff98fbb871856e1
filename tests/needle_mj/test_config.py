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
    # brain is lubricated and viscous, gelatin sticky: viscous against Coulomb torque
    ratio = {t.name: t.friction.viscous_nms_per_m / t.friction.coulomb_nm_per_m for t in (gel, brain)}
    assert ratio["brain"] > ratio["gelatin"]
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
    with pytest.raises(ConfigError, match="rate_hz cannot be set: it is the control rate, 40 Hz"):
        validated(SensorParams, "sensor", rate_hz=100.0)


def test_the_sensor_rate_is_the_control_rate_not_a_setting():
    assert "rate_hz" not in SensorParams.model_fields
    dump = SensorParams().model_dump(mode="json")
    assert next(iter(dump)) == "rate_hz" and dump["rate_hz"] == 40.0  # manifests keep the key, first
    assert SensorParams(**dump) == SensorParams() == validated(SensorParams, "sensor", rate_hz=40.0)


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
        (GOOD + "\n[sensor]\nrate_hz = 100.0\n", "rate_hz cannot be set"),  # the control rate is no setting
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


# ------------------------------------------------------------ issue 14: bounds, messages
import warnings  # noqa: E402

from needle_mj import constants as C  # noqa: E402
from needle_mj.config import (  # noqa: E402
    ChannelSegment,
    RecordingPriors,
    PlausibilityWarning,
    RegistrationParams,
    SetupParams,
    TissueCurvature,
    TissueFriction,
    check_plausible,
)

BOUNDED = [  # (model, field, bound, other required fields)
    (NeedleParams, "length_m", C.NEEDLE_LENGTH_BOUNDS, {}),
    (NeedleParams, "outer_diameter_m", C.NEEDLE_OUTER_DIAMETER_BOUNDS, {"inner_diameter_m": 0.0}),
    (NeedleParams, "shear_modulus_pa", C.SHEAR_MODULUS_BOUNDS, {}),
    (NeedleParams, "density_kg_per_m3", C.DENSITY_BOUNDS, {}),
    (TissueCurvature, "mean_per_m", C.CURVATURE_BOUNDS, {}),
    (ChannelSegment, "curvature_per_m", C.CURVATURE_BOUNDS, {"length_m": 0.1}),
    (TissueFriction, "coulomb_nm_per_m", C.COULOMB_FRICTION_BOUNDS, {}),
    (TissueFriction, "viscous_nms_per_m", C.VISCOUS_FRICTION_BOUNDS, {"coulomb_nm_per_m": 0.01}),
    (SetupParams, "coulomb_nm_per_m", C.COULOMB_FRICTION_BOUNDS, {}),
    (SetupParams, "viscous_nms_per_m", C.VISCOUS_FRICTION_BOUNDS, {}),
    # issue 24: spreads, noise levels, pre-wind
    (TissueCurvature, "spread_per_m", C.CURVATURE_SPREAD_BOUNDS, {"mean_per_m": 5.0}),
    (TissueCurvature, "depth_variation", C.DEPTH_VARIATION_BOUNDS, {"mean_per_m": 5.0}),
    (TissueCurvature, "correlation_length_m", C.CORRELATION_LENGTH_BOUNDS, {"mean_per_m": 5.0}),
    (TissueFriction, "coulomb_spread", C.LOG_SPREAD_BOUNDS, {"coulomb_nm_per_m": 0.01}),
    (TissueFriction, "depth_variation", C.DEPTH_VARIATION_BOUNDS, {"coulomb_nm_per_m": 0.01}),
    (TissueFriction, "correlation_length_m", C.CORRELATION_LENGTH_BOUNDS, {"coulomb_nm_per_m": 0.01}),
    (SetupParams, "coulomb_curvature_nm", C.CHANNEL_CURVATURE_FRICTION_BOUNDS, {}),
    (SetupParams, "prewind_rad", C.PREWIND_BOUNDS, {}),
    (SensorParams, "position_rms_5dof_m", C.TRACKER_POSITION_ERROR_BOUNDS, {}),
    (SensorParams, "position_rms_6dof_m", C.TRACKER_POSITION_ERROR_BOUNDS, {}),
    (SensorParams, "angle_rms_5dof_rad", C.TRACKER_ANGLE_ERROR_BOUNDS, {}),
    (SensorParams, "angle_rms_6dof_rad", C.TRACKER_ANGLE_ERROR_BOUNDS, {}),
    (SensorParams, "roll_rms_6dof_rad", C.TRACKER_ANGLE_ERROR_BOUNDS, {}),
    (SensorParams, "bias_spread_m", C.TRACKER_POSITION_ERROR_BOUNDS, {}),
    (SensorParams, "distortion_per_m", C.FIELD_DISTORTION_BOUNDS, {}),
    (RegistrationParams, "fiducial_noise_m", C.TRACKER_POSITION_ERROR_BOUNDS, {}),
]


def _non_negative(model, field) -> bool:
    """The field's own `ge=0`: a bound's negative side (kept for signed entries) never reaches it."""
    return any(getattr(m, "ge", None) == 0 for m in model.model_fields[field].metadata)


@pytest.mark.parametrize("model,field,bound,other", BOUNDED, ids=lambda v: getattr(v, "__name__", None))
def test_each_bound_refuses_beyond_and_warns_between(model, field, bound, other):
    """Issue 14 case 10: absurd values ran and printed nonsense. Just inside a refuse limit
    warns; beyond it is refused naming the field; inside the warn band is silent."""
    assert bound.reason and bound.reason_below and "\n" not in bound.reason + bound.reason_below
    sides = [(bound.refuse_above, bound.warn_above, 1.01), (bound.refuse_below, bound.warn_below, 0.99)]
    for refuse, warn, nudge in sides:
        if refuse is not None and refuse < 0 and _non_negative(model, field):
            continue
        if refuse is not None:
            with pytest.raises(ConfigError) as err:
                validated(model, "x", **other, **{field: refuse * nudge})
            assert f"{field}: " in str(err.value) and "cannot be physical" in str(err.value)
            assert (bound.reason if nudge > 1 else bound.reason_below) in str(err.value)  # the side's reason
            assert "\n" not in str(err.value)
        if warn is not None:
            inside = refuse / nudge if refuse is not None else warn * nudge
            with pytest.warns(PlausibilityWarning, match=field):
                model(**other, **{field: inside})
    typical = {
        "length_m": 1.3, "outer_diameter_m": 1.24e-3, "shear_modulus_pa": 20e9, "density_kg_per_m3": 6450.0,
        "mean_per_m": 5.0, "curvature_per_m": 8.0, "coulomb_nm_per_m": 0.0107, "viscous_nms_per_m": 2.5e-4,
        "spread_per_m": 0.835, "depth_variation": 0.15, "correlation_length_m": 0.01, "coulomb_spread": 0.3,
        "coulomb_curvature_nm": 3.02e-4, "prewind_rad": 2.0, "position_rms_5dof_m": 9e-4, "position_rms_6dof_m": 4.8e-4,
        "angle_rms_5dof_rad": 0.0035, "angle_rms_6dof_rad": 0.005, "roll_rms_6dof_rad": 0.0318, "bias_spread_m": 1e-3,
        "distortion_per_m": 0.01, "fiducial_noise_m": 1e-3,
    }[field]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model(**other, **{field: typical})


def test_the_issue_examples_are_refused():
    for model, kw in [
        (TissueFriction, {"coulomb_nm_per_m": 1e6}),
        (TissueCurvature, {"mean_per_m": 1e6}),
        (NeedleParams, {"length_m": 1000.0}),
        (NeedleParams, {"shear_modulus_pa": 1e-30}),
    ]:
        with pytest.raises(ConfigError, match="cannot be physical"):
            validated(model, "x", **kw)
    with pytest.raises(ValueError, match="cannot be physical"):
        check_plausible(1e6, C.LEARNING_RATE_BOUNDS, "learning rate")


def test_the_issue_24_examples_are_refused():
    """Issue 24 (15): a spread of 1e9 1/m ran (37 mm mean targeting error), a 5-DOF RMS of 1 km
    and a bias of 1 km passed; a timestep that makes 10^5 MuJoCo steps a period spun."""
    for model, kw, fragment in [
        (TissueCurvature, {"mean_per_m": 5.0, "spread_per_m": 1e9}, "spread_per_m: "),
        (SensorParams, {"position_rms_5dof_m": 1e3}, "position_rms_5dof_m: "),
        (SensorParams, {"bias_m": (0.0, -1e3, 0.0)}, "bias_m.1: "),
        (NumericsParams, {"timestep_s": C.CONTROL_PERIOD_S / 100_000}, "timestep_s: "),
    ]:
        with pytest.raises(ConfigError, match="cannot be physical") as err:
            validated(model, "x", **kw)
        assert fragment in str(err.value)
    with pytest.warns(PlausibilityWarning, match="bias_m = -0.01 m is unusual"):
        SensorParams(bias_m=(0.0, -0.01, 0.0))
    with pytest.warns(PlausibilityWarning, match="timestep_s"):
        NumericsParams(timestep_s=C.CONTROL_PERIOD_S / 100)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        NumericsParams(timestep_s=C.CONTROL_PERIOD_S / 6)  # the convergence study's halved step


def test_shipped_presets_and_defaults_are_inside_every_warn_band():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name in PRESETS:
            t = load_tissue(name)
            t.setup_params()
        NeedleParams(), SetupParams(), SensorParams(), NumericsParams()
        for name in PRESETS:
            load_tissue(name).sensor_params()


def test_unknown_key_in_the_sensor_table_names_the_table(tmp_path):
    """Issue 14 case 11: '[sensor] bogus = 1' said 'bogus: …' without 'sensor.'."""
    p = tmp_path / "s.toml"
    p.write_text(GOOD + "\n[sensor]\nbogus = 1\n")
    with pytest.raises(ConfigError, match=r"invalid tissue preset .*s.toml: sensor\.bogus: Extra inputs"):
        load_tissue(p)
    p.write_text(GOOD + "\n[friction.x]\ny = 1\n")
    with pytest.raises(ConfigError, match=r"friction\.x: "):
        load_tissue(p)


def test_a_key_with_a_newline_stays_on_one_line(tmp_path):
    """Found by the preset property test: a quoted TOML key holding a newline split the message."""
    p = tmp_path / "nl.toml"
    p.write_text(GOOD.replace("[friction]", '[friction]\n"bad\\nkey" = 1'))
    with pytest.raises(ConfigError) as err:
        load_tissue(p)
    assert "\n" not in str(err.value) and "friction.'bad\\nkey': Extra inputs" in str(err.value)


def test_non_utf8_preset_names_the_file(tmp_path):
    """Issue 14 case 11: a non-UTF-8 preset gave the codec's message and no file name."""
    p = tmp_path / "latin1.toml"
    p.write_bytes(GOOD.replace('"liver"', '"f\xf6ie"').encode("latin-1"))
    with pytest.raises(ConfigError) as err:
        load_tissue(p)
    assert str(p) in str(err.value) and "not UTF-8" in str(err.value)


def test_a_directory_given_as_preset_is_named_as_such(tmp_path):
    d = tmp_path / "dir.toml"
    d.mkdir()
    with pytest.raises(ConfigError, match="is a directory"):
        load_tissue(d)


def test_gelatin_randomize_ranges_bracket_its_calibrated_values():
    t = load_tissue("gelatin")
    r = t.randomize
    assert r is not None and r.friction_scale[0] < 1 < r.friction_scale[1] and r.sensor_noise_scale[0] < 1 < r.sensor_noise_scale[1]
    assert r.coil_setback_m[0] < t.sensor_params().coil_setback_m < r.coil_setback_m[1]
    lo, hi = r.actuator_latency_steps
    assert lo < t.setup_params().actuator_latency_steps < hi
    assert "randomize" not in t.model_dump()  # a generation option: no part of the tissue's identity in manifests
    # brain and lung inherit what belongs to the needle, the coil and the drive (evaluate's
    # trials start as real insertions do in every tissue)
    for n in ("brain", "lung"):
        o = load_tissue(n).randomize
        assert (o.coil_setback_m, o.roll_offset_rad, o.actuator_latency_steps, o.prewind_rad) == (
            r.coil_setback_m, r.roll_offset_rad, r.actuator_latency_steps, r.prewind_rad)


@pytest.mark.parametrize("table,msg", [
    ("friction_scale = [1.3, 0.9]", "low end must not exceed"),
    ("sensor_noise_scale = [0.1, 1.0]", "not a plausible spread"),
    ("coil_setback_m = [-0.001, 0.002]", "coil_setback_m"),
    ("actuator_latency_steps = [1.5, 3]", "actuator_latency_steps"),
    ("friction_scale = [0.9]", "friction_scale"),
])
def test_malformed_randomize_table_refused(tmp_path, table, msg):
    p = tmp_path / "bad.toml"
    p.write_text(GOOD + "\n[randomize]\n" + table + "\n")
    with pytest.raises(ConfigError) as err:
        load_tissue(p)
    assert msg in str(err.value) and "randomize" in str(err.value) and "\n" not in str(err.value)


def test_a_recordings_expected_prewind_takes_either_sign_within_the_elastic_twist():
    """`[recording] prewind_rad` (a twist either way): refused past the tube's elastic twist on
    both sides, a warning past two turns, silent for the shipped value; left out of the dump."""
    lim = C.PREWIND_BOUNDS.refuse_above
    for v in (1.01 * lim, -1.01 * lim):
        with pytest.raises(ConfigError, match="recording prewind_rad|prewind_rad: .* cannot be physical"):
            validated(RecordingPriors, "x", prewind_rad=v)
    for v in (0.99 * lim, -0.99 * lim):
        with pytest.warns(PlausibilityWarning, match="recording prewind_rad"):
            RecordingPriors(prewind_rad=v)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert RecordingPriors(prewind_rad=-0.45).prewind_rad == -0.45
    gel = load_tissue("gelatin")
    assert gel.recording is not None and "recording" not in gel.model_dump(by_alias=True)
