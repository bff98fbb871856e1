"""The command line as a user meets it: exit codes, one-line errors, outputs."""


import pytest

from tests.cli import assert_refused, run


def test_tissues_lists_presets():
    res = run("tissues")
    assert res.returncode == 0, res.stderr
    for name in ("gelatin", "brain", "lung"):
        assert name in res.stdout


def test_demo_prints_lag_and_writes_recording(tmp_path):
    res = run("demo", "--insertions", "1", "--depth-mm", "15", "--out", str(tmp_path))
    assert res.returncode == 0, res.stderr
    assert "mean (deg)" in res.stdout and "MuJoCo warnings: none" in res.stdout
    rrd = tmp_path / "demo_gelatin_seed0.rrd"
    assert rrd.is_file() and rrd.read_bytes()[:4] == b"RRF2"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp files left


@pytest.mark.parametrize(
    "args,fragment",
    [
        (["demo", "--tissue", "liver"], "unknown tissue 'liver'"),
        (["demo", "--links", "0"], "n_links"),
        (["demo", "--depth-mm", "-5"], "--depth-mm"),
        (["demo", "--depth-mm", "nan"], "--depth-mm"),
        (["tissues", "/nonexistent/preset.toml"], "not found"),
        (["demo", "--seed", "-1"], "--seed"),
        (["demo", "--bogus"], "No such option"),
        (["no-such-command"], "No such command"),
    ],
)
def test_bad_input_refused_with_one_line(args, fragment):
    assert_refused(run(*args), fragment)


def test_malformed_preset_and_needle_files_refused(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("schema = 'needle-mj/tissue/1'\nname = 'x'\n[curvature]\nmean_per_m = -3\n")
    assert_refused(run("demo", "--tissue", str(bad)), "mean_per_m")
    needle = tmp_path / "needle.toml"
    needle.write_text("[needle]\nouter_diameter_m = 1.0e-3\ninner_diameter_m = 1.0e-3\n")
    assert_refused(run("demo", "--needle", str(needle), "--out", str(tmp_path)), "inner_diameter_m")
    needle.write_text("[needle]\nshear_modulus_pa = nan\n")
    assert_refused(run("demo", "--needle", str(needle)), "shear_modulus_pa")


def test_view_refuses_non_recordings(tmp_path):
    f = tmp_path / "x.rrd"
    f.write_text("hello")
    assert_refused(run("view", str(f)), "not a rerun recording")
    assert_refused(run("view", str(tmp_path / "missing.rrd")), "not found")
