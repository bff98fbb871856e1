"""Point-based registration: exact without noise, Fitzpatrick's TRE statistics with noise."""

import numpy as np
import pytest

from needle_mj.config import RegistrationParams
from needle_mj.geometry import so3_exp
from needle_mj.registration import (
    expected_tre_rms,
    fiducial_registration_error,
    register_points,
    simulate_registration,
)


@pytest.mark.parametrize("n", [3, 4, 8])
def test_noise_free_fiducials_give_exact_registration(n):
    rng = np.random.default_rng(n)
    R, t = so3_exp(rng.normal(size=3)), rng.normal(size=3)
    src = rng.normal(0, 0.05, (n, 3))
    R_est, t_est = register_points(src, src @ R.T + t)
    np.testing.assert_allclose(R_est, R, atol=1e-12)
    np.testing.assert_allclose(t_est, t, atol=1e-12)
    assert fiducial_registration_error(R_est, t_est, src, src @ R.T + t) < 1e-12


def test_zero_noise_simulated_registration_has_zero_fre_and_tre():
    reg = simulate_registration(RegistrationParams(n_fiducials=4, fiducial_noise_m=0.0), np.random.default_rng(0))
    assert reg.fre_m < 1e-12
    assert reg.tre_m(np.array([0.01, -0.02, 0.3])) < 1e-12


def test_reflection_is_never_returned():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(5, 3))
    R, _ = register_points(src, src * np.array([1, 1, -1]))  # a mirror image
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_collinear_fiducials_refused():
    src = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]])
    with pytest.raises(ValueError, match="collinear"):
        register_points(src, src)


@pytest.mark.parametrize("noise_m,n", [(0.5e-3, 4), (1e-3, 4), (1e-3, 8)])
def test_fre_and_tre_follow_fitzpatrick(noise_m, n):
    """⟨FRE²⟩ = (1 − 2/n)·FLE² and ⟨TRE²⟩ from Fitzpatrick et al. 1998, over Monte Carlo."""
    params = RegistrationParams(n_fiducials=n, fiducial_noise_m=noise_m, fiducial_spread_m=0.05)
    rng = np.random.default_rng(42)
    target_ct_offset = np.array([0.0, 0.0, 0.05])
    fre2, tre2, pred2 = [], [], []
    for _ in range(3000):
        reg = simulate_registration(params, rng)
        target_ct = reg.fiducials_ct.mean(0) + reg.R_true.T @ target_ct_offset
        fre2.append(reg.fre_m**2)
        tre2.append(reg.tre_m(target_ct) ** 2)
        pred2.append(expected_tre_rms(reg.fiducials_ct, target_ct, noise_m) ** 2)
    assert np.mean(fre2) == pytest.approx((1 - 2 / n) * noise_m**2, rel=0.08)
    assert np.mean(tre2) == pytest.approx(np.mean(pred2), rel=0.12)
    assert np.sqrt(np.mean(tre2)) > 0.2 * noise_m  # a real error, not zero
