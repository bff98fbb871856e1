"""Property tests (hypothesis) of the tissue-preset loader on generated and damaged presets:
every input either loads (a valid, frozen TissuePreset) or is refused with one
ConfigError line; no other exception escapes."""

from __future__ import annotations

import tempfile
import tomllib
import warnings
from importlib import resources
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from needle_mj.config import ConfigError, PlausibilityWarning, TissuePreset, load_tissue
from tests.mutations import mutated_bytes, mutated_tree, to_toml

SETTINGS = settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SHIPPED = {n: resources.files("needle_mj.presets").joinpath(f"{n}.toml").read_text() for n in ("gelatin", "brain", "lung")}
TREES = {n: tomllib.loads(t) for n, t in SHIPPED.items()}


def _load(text: bytes | str) -> TissuePreset | ConfigError:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "user.toml"
        p.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8", "surrogatepass"))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PlausibilityWarning)  # unusual values may warn; that is allowed
            try:
                return load_tissue(p)
            except ConfigError as err:
                msg = str(err)
                assert msg and "\n" not in msg and "Traceback" not in msg, msg
                assert str(p) in msg, msg  # a user file is always named
                return err


def test_the_shipped_presets_round_trip_through_the_generator():
    for name, tree in TREES.items():
        got = _load(to_toml(tree))
        assert isinstance(got, TissuePreset) and got == load_tissue(name)


@SETTINGS
@given(st.sampled_from(sorted(TREES)).flatmap(lambda n: mutated_tree(TREES[n])))
def test_mutated_preset_tables_load_or_give_one_line(tree):
    got = _load(to_toml(tree))
    if isinstance(got, TissuePreset):  # what loads is valid: the checks ran, nothing was skipped
        assert got.curvature.mean_per_m > 0 and got.friction.coulomb_nm_per_m >= 0
        got.sensor_params()


@SETTINGS
@given(st.sampled_from(sorted(SHIPPED)).flatmap(lambda n: mutated_bytes(SHIPPED[n].encode())))
def test_damaged_preset_files_load_or_give_one_line(data):
    _load(data)


@SETTINGS
@given(st.dictionaries(st.sampled_from(["schema", "name", "curvature", "friction", "sensor", "route", "obstacles",
                                        "registration", "sources"]),
                       st.from_type(int) | st.text(max_size=5) | st.lists(st.floats(), max_size=2), max_size=6))
def test_generated_nonsense_gives_one_line(tree):
    got = _load(to_toml(tree))
    assert isinstance(got, ConfigError)  # no curvature/friction table can be valid here
