"""The command line as a user meets it: exit codes, one-line errors, outputs (run in-process by
`tests.cli.invoke`: the same `main()`, without an interpreter start per call)."""

import re

import pytest

from tests.cli import assert_refused, invoke


def test_tissues_lists_presets():
    res = invoke("tissues")
    assert res.returncode == 0, res.stderr
    for name in ("gelatin", "brain", "lung"):
        assert name in res.stdout


def test_demo_prints_lag_and_writes_recording(tmp_path):
    res = invoke("demo", "--insertions", "1", "--depth-mm", "15", "--out", str(tmp_path))
    assert res.returncode == 0, res.stderr
    assert "mean (deg)" in res.stdout and "MuJoCo warnings: none" in res.stdout
    rrd = tmp_path / "demo_gelatin_seed0.rrd"
    assert rrd.is_file() and rrd.read_bytes()[:4] == b"RRF2"
    # no temp files left; the ownership record lists the recording (needle_mj.io.owned_file)
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == [".needle-mj-owned.json"]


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
    assert_refused(invoke(*args), fragment)


def test_malformed_preset_and_needle_files_refused(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("schema = 'needle-mj/tissue/1'\nname = 'x'\n[curvature]\nmean_per_m = -3\n")
    assert_refused(invoke("demo", "--tissue", str(bad)), "mean_per_m")
    needle = tmp_path / "needle.toml"
    needle.write_text("[needle]\nouter_diameter_m = 1.0e-3\ninner_diameter_m = 1.0e-3\n")
    assert_refused(invoke("demo", "--needle", str(needle), "--out", str(tmp_path)), "inner_diameter_m")
    needle.write_text("[needle]\nshear_modulus_pa = nan\n")
    assert_refused(invoke("demo", "--needle", str(needle)), "shear_modulus_pa")


def test_view_refuses_non_recordings(tmp_path):
    f = tmp_path / "x.rrd"
    f.write_text("hello")
    assert_refused(invoke("view", str(f)), "not a rerun recording")
    assert_refused(invoke("view", str(tmp_path / "missing.rrd")), "not found")


# ------------------------------------------------------------ issue 14: regressions
@pytest.mark.parametrize(
    "text,fragment",
    [
        ("needle = 3\n", "'needle' must be a TOML table"),  # case 9: was a traceback
        ("length_m = 1000.0\n", "length_m: 1000 m cannot be physical"),  # case 10
        ("shear_modulus_pa = 1e-30\n", "shear_modulus_pa: 1e-30 Pa cannot be physical"),
        ("[needle]\nbogus = 1\n", "bogus"),
    ],
)
def test_bad_needle_files_name_the_file_in_one_line(tmp_path, text, fragment):
    f = tmp_path / "needle.toml"
    f.write_text(text)
    res = invoke("demo", "--needle", str(f), "--out", str(tmp_path / "out"))
    assert_refused(res, fragment)
    assert str(f) in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "out").exists()


def test_non_utf8_needle_file_and_directory_are_named(tmp_path):
    f = tmp_path / "needle.toml"
    f.write_bytes(b"length_m = 1.0 # \xff\n")
    assert_refused(invoke("demo", "--needle", str(f)), f"malformed needle file {f}: not UTF-8")
    assert_refused(invoke("demo", "--needle", str(tmp_path)), "is a directory")


def test_absurd_preset_values_are_refused_from_the_command_line(tmp_path):
    """Issue 14 case 10: friction 1e6 N·m/m and curvature 1e6 /m were listed as if fine."""
    from needle_mj.config import resources

    text = resources.files("needle_mj.presets").joinpath("gelatin.toml").read_text()
    for table, key, new, fragment in [
        ("friction", "coulomb_nm_per_m", "1e6", "friction.coulomb_nm_per_m: 1e+06 N·m/m cannot be physical"),
        ("curvature", "mean_per_m", "1e6", "curvature.mean_per_m: 1e+06 1/m cannot be physical"),
    ]:
        # replace the value of `key` inside [table] of the shipped preset, whatever it is now
        head, _, rest = text.partition(f"[{table}]")
        body, sep, tail = rest.partition("\n[")
        body, n = re.subn(rf"(?m)^{key} = .*$", f"{key} = {new}", body)
        assert n == 1
        p = tmp_path / "absurd.toml"
        p.write_text(head + f"[{table}]" + body + sep + tail)
        assert_refused(invoke("tissues", str(p)), fragment)


def test_impossible_spreads_and_noise_levels_are_refused_before_generate_writes(tmp_path):
    """Issue 24 (15): a spread of 1e9 1/m generated (37 mm mean targeting error) and a 5-DOF RMS
    of 1 km passed. Each is refused in one line naming the table and field; nothing is written."""
    from needle_mj.config import resources

    text = resources.files("needle_mj.presets").joinpath("gelatin.toml").read_text()
    for key, new, fragment in [
        ("spread_per_m", "1e9", "curvature.spread_per_m: 1e+09 1/m cannot be physical"),
        ("position_rms_5dof_m", "1e3", "sensor.position_rms_5dof_m: 1000 m cannot be physical"),
    ]:
        body, n = re.subn(rf"(?m)^{key} = .*$", f"{key} = {new}", text)
        assert n == 1
        p = tmp_path / "absurd.toml"
        p.write_text(body)
        out = tmp_path / "never"
        assert_refused(invoke("generate", "--tissue", str(p), "--insertions", "1", "--seed", "0", "--out", str(out)), fragment)
        assert not out.exists()


def test_an_unusual_value_runs_with_one_warning_line(tmp_path):
    f = tmp_path / "needle.toml"
    f.write_text("[needle]\nlength_m = 4.0\nn_links = 4\n")
    res = invoke("demo", "--needle", str(f), "--insertions", "1", "--depth-mm", "3", "--out", str(tmp_path / "o"))
    assert res.returncode == 0, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("warning: needle length_m = 4 m is unusual"), res.stderr


def test_view_of_a_directory_says_so(tmp_path):
    """Issue 14 case 11: `view DIR` said 'not found'."""
    assert_refused(invoke("view", str(tmp_path)), "is a directory, not a rerun recording")
