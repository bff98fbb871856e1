"""Property tests (hypothesis) of the --needle file loader (`needle_mj.cli.support.load_needle`) on
generated and damaged files: a NeedleParams, or one clean line (UserError or ConfigError)
naming the file; no other exception escapes."""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from needle_mj.cli.support import UserError, load_needle
from needle_mj.config import ConfigError, NeedleParams, PlausibilityWarning
from tests.mutations import json_values, mutated_bytes, mutated_tree, to_toml

SETTINGS = settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FIELDS = list(NeedleParams.model_fields)
GOOD = {"needle": {"outer_diameter_m": 1.24e-3, "inner_diameter_m": 1.0e-3, "length_m": 1.3,
                   "shear_modulus_pa": 20e9, "n_links": 8}}


def _load(data: bytes, n_links=None):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "needle.toml"
        p.write_bytes(data)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PlausibilityWarning)
            try:
                return load_needle(p, n_links)
            except (UserError, ConfigError) as err:
                msg = str(err)
                assert msg and "\n" not in msg and str(p) in msg, msg
                return err


def test_a_good_file_loads_with_or_without_its_table():
    assert _load(to_toml(GOOD).encode()) == NeedleParams(**GOOD["needle"])
    assert _load(to_toml(GOOD["needle"]).encode()) == NeedleParams(**GOOD["needle"])
    assert _load(to_toml(GOOD).encode(), n_links=4).n_links == 4


@SETTINGS
@given(st.dictionaries(st.sampled_from(FIELDS + ["bogus"]), json_values, max_size=4)
       | st.dictionaries(st.just("needle"), json_values, min_size=1))
def test_generated_needle_files_load_or_give_one_line(tree):
    got = _load(to_toml(tree).encode("utf-8", "surrogatepass"))
    if isinstance(got, NeedleParams):
        assert got.inner_diameter_m < got.outer_diameter_m and got.torsional_rigidity_nm2 > 0


@SETTINGS
@given(mutated_tree(GOOD))
def test_mutated_needle_tables_load_or_give_one_line(tree):
    _load(to_toml(tree).encode("utf-8", "surrogatepass"))


@SETTINGS
@given(mutated_bytes(to_toml(GOOD).encode()))
def test_damaged_needle_files_load_or_give_one_line(data):
    _load(data)
