"""Target sampling: the workspace's geometry, uniformity in volume (checked against the
analytic marginals), and the reachability check with its reasons."""

import math

import numpy as np
import pytest
from scipy import integrate, stats

from control.sliding_mode import SlidingModeConfig, required_curvature_per_m
from control.targets import Workspace, needle_curvature_floor_per_m, reachable, reachable_mask
from needle_mj.config import load_tissue

from ..needle_mj.helpers import PRESETS

W = Workspace()
R = W.arc_radius_m
N_SAMPLE = 4000
ALPHA = 1e-3
"""Significance of each goodness-of-fit test on the seeded sample. The power checks beside
them show that the wrong distributions land far below it (p < 1e-6)."""


@pytest.fixture(scope="module")
def sample():
    return W.sample(np.random.default_rng(2024), N_SAMPLE)


# ------------------------------------------------------------------------------ geometry
def test_workspace_is_bounded_by_200mm_arcs_from_40_to_75mm():
    assert (R, W.depth_min_m, W.depth_max_m) == (0.2, 0.04, 0.075)
    assert W.max_radius_m(0.040) == pytest.approx(4.0408e-3, rel=1e-4)
    assert W.max_radius_m(0.075) == pytest.approx(14.5950e-3, rel=1e-4)
    z = np.linspace(0.0, R, 50)
    r = W.max_radius_m(z)  # the boundary is the arc of radius R tangent to +z at the origin
    np.testing.assert_allclose((r - R) ** 2 + z**2, R**2, rtol=1e-12)


def test_workspace_is_the_set_outside_the_torus_of_the_bounding_curvature():
    """Points inside W need at most κ = 1/R; points just beyond its lateral boundary need more."""
    z = np.linspace(W.depth_min_m, W.depth_max_m, 200)
    rm = W.max_radius_m(z)
    inside = np.stack([0.999 * rm, np.zeros_like(z), z], -1)
    beyond = np.stack([1.001 * rm, np.zeros_like(z), z], -1)
    assert np.all(required_curvature_per_m(inside) <= 1 / R)
    assert np.all(required_curvature_per_m(beyond) > 1 / R)
    assert W.contains(inside).all() and not W.contains(beyond).any()


def test_volume_and_depth_cdf_match_quadrature():
    area = lambda z: math.pi * W.max_radius_m(z) ** 2  # noqa: E731
    vol, _ = integrate.quad(area, W.depth_min_m, W.depth_max_m, epsabs=0, epsrel=1e-12)
    assert W.volume_m3 == pytest.approx(vol, rel=1e-9)
    for z in (0.045, 0.06, 0.07):
        part, _ = integrate.quad(area, W.depth_min_m, z, epsabs=0, epsrel=1e-12)
        assert W.depth_cdf(z) == pytest.approx(part / vol, rel=1e-9)
    assert W.depth_cdf(W.depth_min_m) == 0.0 and W.depth_cdf(W.depth_max_m) == pytest.approx(1.0)


@pytest.mark.parametrize(
    "kw", [dict(depth_min_m=0.08), dict(depth_max_m=0.3), dict(depth_min_m=0.0), dict(arc_radius_m=float("nan"))]
)
def test_bad_workspace_is_refused(kw):
    with pytest.raises(ValueError, match="workspace"):
        Workspace(**kw)


# ------------------------------------------------------------------------------ uniformity
def test_samples_lie_in_the_workspace(sample):
    assert sample.shape == (N_SAMPLE, 3)
    assert W.contains(sample).all()


def test_depth_follows_the_uniform_in_volume_marginal(sample):
    """Uniform in volume means depth density ∝ r_max(z)², not uniform depth."""
    p = stats.kstest(sample[:, 2], W.depth_cdf).pvalue
    assert p > ALPHA, p
    # the test has the power to see the difference: uniform depths are rejected
    uniform_depth = np.random.default_rng(5).uniform(W.depth_min_m, W.depth_max_m, N_SAMPLE)
    assert stats.kstest(uniform_depth, W.depth_cdf).pvalue < 1e-6


def test_radius_given_depth_and_azimuth_are_uniform_in_area(sample):
    """Given z, r/r_max(z) has CDF u², so (r/r_max)² is U(0, 1); the azimuth is U(0, 2π)."""
    r = np.hypot(sample[:, 0], sample[:, 1])
    u2 = (r / W.max_radius_m(sample[:, 2])) ** 2
    assert stats.kstest(u2, "uniform").pvalue > ALPHA
    phi = np.mod(np.arctan2(sample[:, 1], sample[:, 0]), 2 * np.pi) / (2 * np.pi)
    assert stats.kstest(phi, "uniform").pvalue > ALPHA
    # power: radii uniform in r (not in area) are rejected
    wrong = np.random.default_rng(6).uniform(0, 1, N_SAMPLE)
    assert stats.kstest(wrong**2, "uniform").pvalue < 1e-6


def test_joint_cells_have_the_counts_their_volumes_predict(sample):
    """Chi-square over 5 depth bins × 4 radial bins (equal-probability radial bins, so each
    cell's expected count is its depth bin's probability / 4)."""
    zq = np.linspace(0, 1, 6)
    depth_edges = np.interp(zq, W.depth_cdf(np.linspace(W.depth_min_m, W.depth_max_m, 4001)), np.linspace(W.depth_min_m, W.depth_max_m, 4001))
    zb = np.clip(np.searchsorted(depth_edges, sample[:, 2]) - 1, 0, 4)
    u2 = (np.hypot(sample[:, 0], sample[:, 1]) / W.max_radius_m(sample[:, 2])) ** 2
    rb = np.minimum((u2 * 4).astype(int), 3)
    counts = np.zeros((5, 4))
    np.add.at(counts, (zb, rb), 1)
    assert stats.chisquare(counts.ravel()).pvalue > ALPHA


def test_sampling_is_deterministic_per_generator_state():
    a = W.sample(np.random.default_rng(9), 50)
    b = W.sample(np.random.default_rng(9), 50)
    c = W.sample(np.random.default_rng(10), 50)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_accept_predicate_keeps_uniformity_within_the_accepted_part():
    kappa, lead = 4.7, SlidingModeConfig().alignment_lead_m
    pts = W.sample(np.random.default_rng(11), 3000, accept=lambda p: reachable_mask(p, kappa, lead))
    assert reachable_mask(pts, kappa, lead).all()
    # compare with plain samples filtered afterwards: same distribution (two-sample KS)
    plain = W.sample(np.random.default_rng(12), 6000)
    plain = plain[reachable_mask(plain, kappa, lead)]
    assert stats.ks_2samp(pts[:, 2], plain[:, 2]).pvalue > ALPHA
    r1, r2 = np.hypot(pts[:, 0], pts[:, 1]), np.hypot(plain[:, 0], plain[:, 1])
    assert stats.ks_2samp(r1, r2).pvalue > ALPHA


def test_an_accept_predicate_that_rejects_everything_is_reported():
    with pytest.raises(ValueError, match="accepted"):
        W.sample(np.random.default_rng(0), 1, accept=lambda p: np.zeros(len(p), bool))


# ------------------------------------------------------------------------------ reachability
def test_reachable_target_passes():
    res = reachable(np.array([0.001, 0.0, 0.06]), 5.0)
    assert res.ok and bool(res) and res.reason == "reachable"


def test_target_inside_the_torus_is_rejected_with_its_curvatures():
    t = np.array([0.0, 0.0148, 0.075])  # just beyond r_max(75 mm) = 14.60 mm
    res = reachable(t, 5.0)
    assert not res.ok and res.required_curvature_per_m > 5.0
    assert "inside the unreachable torus" in res.reason and "5.00 1/m" in res.reason and "\n" not in res.reason


def test_target_behind_the_tip_is_rejected():
    res = reachable(np.array([0.0, 0.0, -0.01]), 5.0)
    assert not res.ok and "not ahead" in res.reason
    res = reachable(np.array([0.0, 0.0, 0.002]), 5.0, lead_m=0.0025)
    assert not res.ok and "alignment lead" in res.reason


def test_alignment_lead_rejects_targets_only_a_perfectly_aligned_needle_reaches():
    lead = SlidingModeConfig().alignment_lead_m
    z = 0.05
    t = np.array([0.98 * W.max_radius_m(z), 0.0, z])
    assert reachable(t, 1 / R).ok
    assert not reachable(t, 1 / R, lead_m=lead).ok


def test_non_finite_target_is_rejected():
    res = reachable(np.array([np.nan, 0.0, 0.05]), 5.0)
    assert not res.ok and "not finite" in res.reason
    assert not reachable_mask(np.array([[np.inf, 0.0, 0.05]]), 5.0)[0]


def test_reachable_mask_agrees_with_reachable():
    pts = np.random.default_rng(13).uniform([-0.02, -0.02, -0.01], [0.02, 0.02, 0.08], (500, 3))
    mask = reachable_mask(pts, 5.0, 0.0025)
    np.testing.assert_array_equal(mask, [reachable(p, 5.0, 0.0025).ok for p in pts])
    assert mask.any() and (~mask).any()


@pytest.mark.parametrize("tissue", PRESETS)
def test_curvature_floor_is_mean_minus_two_spreads(tissue):
    c = load_tissue(tissue).curvature
    floor = needle_curvature_floor_per_m(load_tissue(tissue))
    assert floor == pytest.approx(max(c.mean_per_m - 2 * c.spread_per_m, 0.25 * c.mean_per_m))
    assert 0 < floor <= c.mean_per_m
    assert needle_curvature_floor_per_m(load_tissue(tissue), 0.0) == c.mean_per_m


@pytest.mark.parametrize("tissue", ["gelatin", "brain"])
def test_presets_whose_targets_fill_the_paper_workspace_can_reach_its_rim(tissue):
    """Emerson et al. drew the gelatin and brain targets from the cone bounded by 200 mm arcs
    and reached them: the preset's curvature floor (mean − 2 spreads, which `RunSpec.target`
    draws against) must bend at least that hard, and a point on the cone's rim at the deepest
    target depth must then be reachable (models/README.md "Brain's curvature")."""
    preset = load_tissue(tissue)
    floor = needle_curvature_floor_per_m(preset)
    assert floor >= 1.0 / R - 1e-12
    z = W.depth_max_m
    assert reachable(np.array([W.max_radius_m(z) * (1 - 1e-9), 0.0, z]), floor).ok
    # softer tissue bends less: brain's mean stays below the calibrated gel's
    assert preset.curvature.mean_per_m <= load_tissue("gelatin").curvature.mean_per_m
