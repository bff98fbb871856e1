"""The error-state EKF: its linearisation, its one implementation (single, batch and sequence
agree; its Kalman step equals filterpy's), convergence where its model is true, covariance
consistency (NEES) and Q tuning on training data."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter
from filterpy.stats import NEES
from scipy.stats import chi2

from estimation.ekf import (
    DIM_X,
    H,
    EKFBatch,
    EKFEstimator,
    EKFParams,
    SequenceInputs,
    error_state,
    filter_sequences,
    initial_state,
    inject,
    innovation,
    kalman_update,
    load_params,
    predict,
    process_noise,
    roll_of,
    tune,
    update,
)
from estimation.base import Measurement
from estimation.registry import make_estimator
from estimation.training import measurements
from needle_mj.dataset import observations_to_columns
from needle_mj.experiments.pipeline.demo import run_open_loop
from needle_mj.geometry import quat_to_mat, rot_z, so3_exp, swing, twist_angle, unicycle_step
from needle_mj.simulator import Simulator
from tests.needle_mj.helpers import frictionless_setup, preset

from .helpers import NOISE_FREE

KAPPA = 5.0


def _random_rotation(rng, n=None):
    w = rng.normal(size=(3,) if n is None else (n, 3))
    return so3_exp(w)


def _frictionless_insertions(n, seed0, sensor=None, depth_m=0.05):
    """Insertions of a torsionally free needle (no channel or tissue friction, constant κ):
    the EKF's rigid unicycle is then the true model."""
    sim = Simulator(preset(coulomb=0.0, kappa=KAPPA), setup=frictionless_setup(), sensor=sensor)
    out = []
    for i in range(n):
        obs = run_open_loop(sim, seed0 + i, depth_m)
        out.append(observations_to_columns(i, obs, obs[-1].tip_position_m))
    return out


def _truth(insertions):
    Rt = np.stack([quat_to_mat(np.stack([c[f"tip_quat_{a}"] for a in "wxyz"], -1)) for c in insertions])
    pt = np.stack([np.stack([c[f"tip_pos_{a}"] for a in "xyz"], -1) for c in insertions])
    return Rt, pt, np.stack([c["roll"] for c in insertions])


# ----------------------------------------------------------------------------- the model
@pytest.mark.parametrize("u1,u2", [(5e-3, 2 * math.pi), (5e-3, -2 * math.pi), (0.0, 3.0), (5e-3, 0.0), (0.0, 0.0)])
def test_predict_moves_the_nominal_pose_by_the_exact_unicycle_step(u1, u2):
    rng = np.random.default_rng(1)
    R, p = _random_rotation(rng), rng.normal(size=3) * 0.01
    R1, p1, P1 = predict(R, p, np.eye(6) * 1e-6, u1, u2, 0.025, EKFParams(kappa_per_m=KAPPA))
    R2, p2 = unicycle_step(R, p, u1, u2, KAPPA, 0.025)
    np.testing.assert_allclose(R1, R2, atol=1e-14)
    np.testing.assert_allclose(p1, p2, atol=1e-16)
    np.testing.assert_allclose(P1, P1.T, atol=1e-20)


@pytest.mark.parametrize("u1,u2", [(5e-3, 2 * math.pi), (5e-3, -1.0), (0.02, 0.5)])
def test_state_jacobian_F_matches_finite_differences(u1, u2):
    """F maps a small error δ before the step to the error after it, in the filter's chart."""
    rng = np.random.default_rng(2)
    params = EKFParams(kappa_per_m=KAPPA, q_roll_rad2_per_rad=0, q_bend_rad2_per_m=0, q_pos_m2_per_m=0)
    R, p = _random_rotation(rng), rng.normal(size=3) * 0.01
    dt = 0.025
    Rn, pn, _ = predict(R, p, np.zeros((6, 6)), u1, u2, dt, params)
    eps = 1e-6
    for j in range(DIM_X):
        d = np.zeros(6)
        d[j] = eps
        Rp, pp = R @ so3_exp(d[3:]), p + d[:3]
        Rq, pq, _ = predict(Rp, pp, np.zeros((6, 6)), u1, u2, dt, params)
        fd = error_state(Rn, pn, Rq, pq) / eps  # column j of F
        P = np.zeros((6, 6))
        P[j, j] = 1.0
        _, _, Pn = predict(R, p, P, u1, u2, dt, params)
        # with P = e_j e_jᵀ and no Q, P' = F e_j e_jᵀ Fᵀ = f_j f_jᵀ, so column j of P' divided by
        # √P'_jj is ±f_j (F's diagonal is ≈ 1, so the sign is that of fd_j)
        col = Pn[:, j] / math.sqrt(Pn[j, j]) * np.sign(fd[j])
        np.testing.assert_allclose(col, fd, atol=1e-6)


def test_measurement_jacobian_H_matches_the_innovation_of_a_perturbed_state():
    rng = np.random.default_rng(3)
    R, p = _random_rotation(rng), rng.normal(size=3) * 0.01
    eps = 1e-7
    for j in range(DIM_X):
        d = np.zeros(6)
        d[j] = eps
        z_pos, z_axis = p + d[:3], (R @ so3_exp(d[3:]))[:, 2]  # the reading of the true state R·Exp(δφ), p + δp
        np.testing.assert_allclose(innovation(R, p, z_pos, z_axis) / eps, H[:, j], atol=1e-6)


def test_axis_residual_is_the_exact_log_map_for_large_tilts():
    R = np.eye(3)
    for ang in (0.1, 1.0, 2.5):
        axis = np.array([math.sin(ang), 0.0, math.cos(ang)])
        y = innovation(R, np.zeros(3), np.zeros(3), axis)
        np.testing.assert_allclose(y[3:], [ang, 0.0], atol=1e-12)


def test_roll_of_equals_the_swing_twist_angle():
    rng = np.random.default_rng(4)
    Rs = _random_rotation(rng, 200)
    Rs = Rs[Rs[:, 2, 2] > -0.95]
    np.testing.assert_allclose(np.cos(roll_of(Rs) - twist_angle(Rs)), 1.0, atol=1e-12)


def test_update_with_an_invalid_reading_changes_nothing():
    rng = np.random.default_rng(5)
    R, p, P = _random_rotation(rng, 3), rng.normal(size=(3, 3)), np.broadcast_to(np.eye(6) * 1e-4, (3, 6, 6)).copy()
    z_axis = R[:, :, 2] + 0.01
    z_axis /= np.linalg.norm(z_axis, axis=-1, keepdims=True)
    R1, p1, P1, *_ , ll = update(R, p, P, p + 1e-3, z_axis, EKFParams(), valid=np.array([True, False, True]))
    np.testing.assert_array_equal(R1[1], R[1])
    np.testing.assert_array_equal(p1[1], p[1])
    np.testing.assert_array_equal(P1[1], P[1])
    assert ll[1] == 0.0 and not np.allclose(p1[0], p[0])


# ----------------------------------------------------------------------------- one implementation
def test_single_batch_and_sequence_filters_agree(gel_test):
    """EKFEstimator (a batch of one), EKFBatch (lockstep) and filter_sequences (padded whole
    insertions) run the same compiled step: the same θ̃, p̃, R̃ and P bit for bit, dropouts included."""
    from needle_mj.dataset import read_dataset

    ins = list(read_dataset(gel_test).insertions())[:3]
    for i, c in enumerate(ins):  # sensor dropouts at different samples in each insertion
        c["sensor_valid"] = np.ones(len(c["t"]), dtype=bool)
        c["sensor_valid"][[20 + 7 * i, 21 + 7 * i, 90]] = False
    params = EKFParams(q_roll_rad2_per_rad=0.1, q_bend_rad2_per_m=1e-4, q_pos_m2_per_m=1e-8)
    seq = filter_sequences(SequenceInputs.from_insertions(ins), params, keep_cov=True)
    mss = [[dataclasses.replace(m, valid=bool(v)) for m, v in zip(measurements(c), c["sensor_valid"])] for c in ins]
    T = min(len(m) for m in mss)
    batch = EKFBatch(params, len(ins))
    rows = [batch.reset([m[0] for m in mss])] + [batch.update([m[k] for m in mss]) for k in range(1, T)]
    for i in range(len(ins)):
        est = EKFEstimator(params)
        one = [est.reset(mss[i][0])] + [est.update(m) for m in mss[i][1:]]
        L = len(one)
        np.testing.assert_array_equal([e.theta_rad for e in one], seq["theta"][i, :L])
        np.testing.assert_array_equal([e.position_m for e in one], seq["position"][i, :L])
        np.testing.assert_array_equal([e.rotation for e in one], seq["rotation"][i, :L])
        np.testing.assert_array_equal(est.P, seq["cov"][i, L - 1])
        np.testing.assert_array_equal([r[i].theta_rad for r in rows], seq["theta"][i, :T])
        np.testing.assert_array_equal(batch.P[i], seq["cov"][i, T - 1])
    assert not np.allclose(seq["theta"][0, :T], seq["theta"][1, :T])  # three different insertions
    # and through the registry, `batch(n)` is the lockstep form of the same filter
    assert isinstance(make_estimator("ekf").batch(2), EKFBatch)


def _reference_step(R, p, P, u1, u2, dt, z_pos, z_axis, params):
    """One period of the filter written from the module docstring's equations with numpy,
    geometry and scipy (none of estimation.ekf's code): (R', p', P', log-likelihood)."""
    from scipy.stats import multivariate_normal

    from needle_mj.geometry import hat

    dR, dp = unicycle_step(np.eye(3), np.zeros(3), u1, u2, params.kappa_per_m, dt)
    F = np.block([[np.eye(3), -R @ hat(dp)], [np.zeros((3, 3)), dR.T]])
    ds, da = abs(u1) * dt, abs(u2) * dt
    q_pos, q_bend, q_roll = params.q_pos_m2_per_m * ds, params.q_bend_rad2_per_m * ds, params.q_roll_rad2_per_rad * da
    Q = np.diag([q_pos] * 3 + [q_bend] * 2 + [q_roll])
    R1, p1, P1 = R @ dR, p + R @ dp, F @ P @ F.T + Q
    v = R1.T @ z_axis  # the axis in the predicted tip frame, on the sphere's tangent plane at e_z
    psi = math.atan2(math.hypot(v[0], v[1]), v[2])
    y = np.concatenate([z_pos - p1, psi * v[:2] / math.hypot(v[0], v[1])])
    Rm = params.measurement_cov()
    S = H @ P1 @ H.T + Rm
    K = P1 @ H.T @ np.linalg.inv(S)
    delta = K @ y
    IKH = np.eye(6) - K @ H
    P2 = IKH @ P1 @ IKH.T + K @ Rm @ K.T
    G = np.eye(6)
    G[3:, 3:] -= 0.5 * hat(delta[3:])
    ll = multivariate_normal(np.zeros(5), S).logpdf(y)
    return R1 @ so3_exp(delta[3:]), p1 + delta[:3], G @ P2 @ G.T, ll


def test_the_compiled_step_equals_the_equations_written_out():
    """The compiled period (`EKFBatch.update`, and `predict` + `update`) on known states and
    readings against `_reference_step`: the same pose, covariance and likelihood to round-off."""
    rng = np.random.default_rng(11)
    params = EKFParams(kappa_per_m=KAPPA, q_roll_rad2_per_rad=0.3, q_bend_rad2_per_m=1e-4, q_pos_m2_per_m=1e-8)
    n = 5
    R, p = _random_rotation(rng, n), rng.normal(size=(n, 3)) * 0.01
    A = rng.normal(size=(n, 6, 6)) * 3e-3
    P = A @ A.mT + np.eye(6) * 1e-8
    u1, u2, dt = np.array([5e-3, 0.0, 2e-3, 8e-3, 5e-3]), np.array([2 * math.pi, 3.0, -6.0, 0.0, 0.5]), np.full(n, 0.025)
    z_pos = p + rng.normal(size=(n, 3)) * 1e-3
    z_axis = R[:, :, 2] + rng.normal(size=(n, 3)) * 0.05
    z_axis /= np.linalg.norm(z_axis, axis=-1, keepdims=True)
    batch = EKFBatch(params, n)
    batch.reset([Measurement(position_m=p[i], axis=R[i, :, 2], alpha_rad=0.0) for i in range(n)])
    batch.R[...], batch.p[...], batch.P[...] = R, p, P  # the state under test (public attributes)
    batch.update([Measurement(position_m=z_pos[i], axis=z_axis[i], alpha_rad=0.0, u_insert_m_per_s=u1[i],
                              u_roll_rad_per_s=u2[i], dt_s=dt[i]) for i in range(n)])
    R1, p1, P1 = predict(R, p, P, u1, u2, dt, params)
    R2, p2, P2, _, _, ll = update(R1, p1, P1, z_pos, z_axis, params)
    for i in range(n):
        Rr, pr, Pr, llr = _reference_step(R[i], p[i], P[i], u1[i], u2[i], dt[i], z_pos[i], z_axis[i], params)
        assert np.abs(Rr - R[i]).max() > 1e-3 and np.abs(Pr - P[i]).max() > 1e-6  # the step moved it
        for got_R, got_p, got_P in ((batch.R[i], batch.p[i], batch.P[i]), (R2[i], p2[i], P2[i])):
            np.testing.assert_allclose(got_R, Rr, rtol=0, atol=1e-13)
            np.testing.assert_allclose(got_p, pr, rtol=0, atol=1e-15)
            np.testing.assert_allclose(got_P, Pr, rtol=0, atol=1e-12 * np.abs(Pr).max())
        assert ll[i] == pytest.approx(llr, rel=1e-12)
        assert batch.theta_rad[i] == pytest.approx(float(twist_angle(Rr[None])[0]), abs=1e-12)


def test_update_before_reset_is_refused():
    with pytest.raises(RuntimeError, match="reset"):
        EKFEstimator().update(None)


def test_per_filter_process_noise_equals_the_params_path():
    """`tune` passes Q per filter (q); the filters without it read the params: the same bits."""
    rng = np.random.default_rng(6)
    params = EKFParams(q_roll_rad2_per_rad=0.3, q_bend_rad2_per_m=1e-5, q_pos_m2_per_m=1e-9)
    R, p = _random_rotation(rng, 4), rng.normal(size=(4, 3)) * 0.01
    A = rng.normal(size=(4, 6, 6)) * 1e-3
    P = A @ A.mT
    u1, u2, dt = np.array([5e-3, 0.0, 2e-3, 5e-3]), np.array([2.0, 0.0, -6.0, 0.0]), np.full(4, 0.025)
    q = tuple(np.full(4, v) for v in (params.q_roll_rad2_per_rad, params.q_bend_rad2_per_m, params.q_pos_m2_per_m))
    a = predict(R, p, P, u1, u2, dt, params)
    b = predict(R, p, P, u1, u2, dt, params, q=q)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    # and P' − F P Fᵀ is Q: predict with P = 0 returns diag(process_noise) (a needle at rest: 0)
    _, _, Q = predict(R, p, np.zeros((4, 6, 6)), u1, u2, dt, params)
    np.testing.assert_array_equal(Q, process_noise(u1, u2, dt, params)[..., None] * np.eye(6))
    assert np.all(Q[1] == 0) and Q[3, 5, 5] == 0 and Q[2, 5, 5] == pytest.approx(0.3 * 6.0 * 0.025, rel=1e-15)


def _random_spd(rng, n, dim, scale):
    A = rng.normal(size=(n, dim, dim)) * scale
    return A @ A.mT + np.eye(dim) * scale**2 * 0.1


def test_kalman_update_equals_filterpy_on_the_same_linearisation():
    """The batched Kalman step against filterpy's ExtendedKalmanFilter.update, one filter at a
    time, with H, R and the innovation of this chart (x = δ = 0, h(δ) = H·δ)."""
    rng = np.random.default_rng(7)
    n = 16
    params = EKFParams()
    Rm = params.measurement_cov()
    P = _random_spd(rng, n, DIM_X, 1e-3)
    y = rng.normal(size=(n, 5)) * np.sqrt(Rm.diagonal()) * 3.0
    valid = np.ones(n, dtype=bool)
    valid[[3, 11]] = False
    delta, P_post, S, ll = kalman_update(P, y, Rm, valid)
    for i in range(n):
        if not valid[i]:  # a dropout: filterpy is not called, nothing moves
            assert np.all(delta[i] == 0) and np.array_equal(P_post[i], P[i]) and ll[i] == 0
            continue
        kf = ExtendedKalmanFilter(dim_x=DIM_X, dim_z=5)
        kf.x, kf.P, kf.R = np.zeros(DIM_X), P[i].copy(), Rm
        kf.update(y[i], lambda x: H, lambda x: H @ x)
        np.testing.assert_allclose(S[i], kf.S, rtol=1e-12, atol=0)
        np.testing.assert_allclose(delta[i], kf.x, rtol=0, atol=1e-12 * np.abs(kf.x).max())
        np.testing.assert_allclose(P_post[i], kf.P, rtol=0, atol=1e-12 * np.abs(kf.P).max())
        assert ll[i] == pytest.approx(kf.log_likelihood, rel=1e-12)
    # unbatched shapes are the batch of one
    d1, P1, _, l1 = kalman_update(P[0], y[0], Rm)
    np.testing.assert_allclose(d1, delta[0], rtol=0, atol=1e-15 * np.abs(delta[0]).max())
    np.testing.assert_allclose(P1, P_post[0], rtol=1e-13, atol=0)


def test_filter_equals_a_filterpy_driven_filter_over_an_insertion(gel_test):
    """End to end: the same propagation and re-centring, but filterpy doing every Kalman step
    (the former EKFEstimator's arrangement), gives the same θ̃ over a whole insertion."""
    from needle_mj.dataset import read_dataset

    c = next(iter(read_dataset(gel_test).insertions()))
    ms = measurements(c)
    params = EKFParams(q_roll_rad2_per_rad=0.3)
    est = EKFEstimator(params)
    theta = [est.reset(ms[0]).theta_rad] + [est.update(m).theta_rad for m in ms[1:]]
    R, p, P = initial_state(ms[0].position_m, ms[0].axis, ms[0].alpha_rad, params)
    ref = [roll_of(R)]
    kf = ExtendedKalmanFilter(dim_x=DIM_X, dim_z=5)
    kf.R = params.measurement_cov()
    for m in ms[1:]:
        R, p, P = predict(R, p, P, m.u_insert_m_per_s, m.u_roll_rad_per_s, m.dt_s, params)
        kf.x, kf.P = np.zeros(DIM_X), P
        kf.update(innovation(R, p, m.position_m, m.axis), lambda x: H, lambda x: H @ x)
        R, p, P = inject(R, p, kf.P, kf.x)
        ref.append(ref[-1] + (roll_of(R) - ref[-1] + math.pi) % (2 * math.pi) - math.pi)
    assert np.ptp(theta) > 1.0  # the roll turns
    np.testing.assert_allclose(theta, ref, rtol=0, atol=1e-10)


# ----------------------------------------------------------------------------- where the model is true
@pytest.mark.parametrize("roll_offset_rad", [0.0, 0.3, -0.8, 1.5])
def test_noise_free_frictionless_roll_error_converges_to_zero(roll_offset_rad):
    """No torsion, no noise, the true κ: the rigid unicycle is exact, so an initial roll
    error is observed through the heading's evolution and removed."""
    ins = _frictionless_insertions(3, 10, sensor=NOISE_FREE)
    inp = SequenceInputs.from_insertions(ins)
    params = EKFParams.from_sensor(0.0, 0.0, kappa_per_m=KAPPA, q_roll_rad2_per_rad=0.0, q_bend_rad2_per_m=0.0,
                                   q_pos_m2_per_m=0.0, init_roll_std_rad=max(abs(roll_offset_rad), 0.05))
    R0, p0, P0 = initial_state(inp.position_m[:, 0], inp.axis[:, 0], inp.alpha_rad[:, 0], params)
    R0 = R0 @ rot_z(np.full(len(ins), roll_offset_rad))
    out = filter_sequences(inp, params, initial=(R0, p0, P0))
    _, _, roll = _truth(ins)
    err = np.abs(out["theta"] - roll)  # unwrapped on both sides: no 2π slips allowed either
    assert np.all(np.abs(err[:, 0] - abs(roll_offset_rad)) < 1e-6)
    assert np.all(err[:, 80:] < math.radians(0.5))   # after 2 s of steering
    assert np.all(err[:, -40:] < math.radians(0.05))  # and near zero at the end


def test_noise_free_frictionless_reading_reset_tracks_alpha_through_turns():
    """Started from the reading (θ0 = α0, exact here), the tuned-style EKF stays on the truth
    while α turns through several revolutions back and forth."""
    ins = _frictionless_insertions(2, 20, sensor=NOISE_FREE, depth_m=0.06)
    est = make_estimator("ekf", kappa_per_m=KAPPA)
    for c in ins:
        ms = measurements(c)
        th = [est.reset(ms[0]).theta_rad] + [est.update(m).theta_rad for m in ms[1:]]
        assert np.ptp(c["alpha"]) > 2.0
        np.testing.assert_allclose(th, c["roll"], atol=math.radians(0.5))


# ----------------------------------------------------------------------------- consistency
def white_aurora_sensor():
    """The Aurora 5-DOF noise of the sensor model as white noise. The simulator's default
    error is mostly a slow Gauss–Markov process (`SensorParams.jitter_fraction`,
    `error_correlation_time_s`); a filter with white R is consistent only against white
    errors, which is what NEES tests."""
    from needle_mj.config import SensorParams

    white = {"jitter_fraction": 1.0} if "jitter_fraction" in SensorParams.model_fields else {}
    return SensorParams(**white)


@pytest.fixture(scope="module")
def noisy_frictionless():
    return _frictionless_insertions(24, 1000, sensor=white_aurora_sensor(), depth_m=0.05)


def _nees(ins, params, rng):
    inp = SequenceInputs.from_insertions(ins)
    M = len(ins)
    R0, p0, P0 = initial_state(inp.position_m[:, 0], inp.axis[:, 0], inp.alpha_rad[:, 0], params)
    # Monte-Carlo consistency needs the initial error drawn from P0: the reading-based reset
    # already carries the sensor's position and heading errors; the roll part is drawn here.
    R0 = R0 @ rot_z(rng.normal(size=M) * params.init_roll_std_rad)
    out = filter_sequences(inp, params, keep_cov=True, initial=(R0, p0, P0))
    Rt, pt, _ = _truth(ins)
    err = error_state(out["rotation"], out["position"], Rt, pt)
    return np.array([NEES(err[i], np.zeros_like(err[i]), out["cov"][i]) for i in range(M)])  # (M, T)


@pytest.mark.parametrize("noise_scale,consistent", [(1.0, True), (0.3, False)])
def test_nees_is_within_chi_square_bounds_when_R_matches_the_sensor(noisy_frictionless, noise_scale, consistent):
    """Average NEES over M Monte-Carlo runs ~ χ²(6M)/M. With R from the sensor model it stays in
    the two-sided 95 % band at almost every step; with R understated ×0.3 in σ it does not —
    the test can tell a consistent filter from an overconfident one."""
    ins = noisy_frictionless
    M = len(ins)
    base = EKFParams.from_sensor(kappa_per_m=KAPPA, q_roll_rad2_per_rad=1e-6, q_bend_rad2_per_m=0.0, q_pos_m2_per_m=0.0)
    params = base.model_copy(update={"position_std_m": base.position_std_m * noise_scale,
                                     "axis_std_rad": base.axis_std_rad * noise_scale})
    nees = _nees(ins, params, np.random.default_rng(0))
    avg = nees.mean(0)
    lo, hi = chi2.ppf([0.025, 0.975], DIM_X * M) / M
    inside = np.mean((avg > lo) & (avg < hi))
    if consistent:
        assert inside > 0.9, f"only {inside:.0%} of steps inside [{lo:.2f}, {hi:.2f}]; mean NEES {avg.mean():.2f}"
        assert abs(avg.mean() - DIM_X) < 0.15 * DIM_X
    else:
        assert inside < 0.2 and avg.mean() > hi


# ----------------------------------------------------------------------------- tuning
def test_tune_picks_the_grid_minimum_and_beats_the_untuned_filter_on_its_training_data(tmp_path):
    from needle_mj.config import load_tissue
    from needle_mj.dataset import read_dataset

    from .helpers import open_loop_dataset

    # a coaxial coil at the bevel with no tracker latency: the world the EKF's kinematics describe,
    # where tuning must make it beat θ = α (with the calibrated gelatin's coil mount, rolled and
    # tilted off the bevel, it cannot: the paper's finding, measured in the closing note, not
    # asserted here)
    sensor = load_tissue("gelatin").sensor_params().model_copy(
        update={"coil_setback_m": 0.0, "latency_steps": 0, "roll_offset_rad": 0.0, "axis_tilt_rad": (0.0, 0.0)})
    ins = list(read_dataset(open_loop_dataset(tmp_path / "d", 8, seed=0, sensor=sensor)).insertions())
    inp = SequenceInputs.from_insertions(ins)
    roll = np.zeros(inp.alpha_rad.shape)
    for i, c in enumerate(ins):
        roll[i, : len(c["roll"])] = c["roll"]
    grid = {"q_roll_rad2_per_rad": [0.0, 0.01, 1.0], "q_bend_rad2_per_m": [1e-6, 1e-3], "q_pos_m2_per_m": [1e-9]}
    best, rec = tune(inp, roll, EKFParams(kappa_per_m=KAPPA), grid, max_filters=20)  # forces several chunks
    rmses = [r["rmse"] for r in rec["results"]]
    assert len(rmses) == 6 and rec["best_rmse"] == min(rmses)
    assert best.q_roll_rad2_per_rad == rec["params"]["q_roll_rad2_per_rad"]
    # a grid point scored in the chunked search equals a stand-alone run
    one = filter_sequences(inp, best, keep_rotation=False)["theta"]
    mask = np.arange(roll.shape[1])[None] < inp.lengths[:, None]
    rmse = math.sqrt(np.mean(2 * np.sin(0.5 * (one - roll))[mask] ** 2))
    assert rmse == pytest.approx(rec["best_rmse"], rel=1e-9)
    rigid = math.sqrt(np.mean(2 * np.sin(0.5 * (inp.alpha_rad - roll))[mask] ** 2))
    assert rec["best_rmse"] < rigid  # tuned, the EKF beats the rigid guess on its training data
    # the same search ranked by the innovations alone: its optimum is the grid's least NLL,
    # and load_params gives each optimum by name
    nlls = [r["nll_per_sample"] for r in rec["results"]]
    ml = rec["results"][int(np.argmin(nlls))]
    assert rec["likelihood_nll_per_sample"] == min(nlls) and rec["likelihood_rmse"] == ml["rmse"]
    (tmp_path / "ekf.json").write_text(json.dumps(rec))
    by_ml, _ = load_params(tmp_path / "ekf.json", objective="likelihood")
    by_rmse, _ = load_params(tmp_path / "ekf.json", objective="rmse")
    assert (by_ml.q_roll_rad2_per_rad, by_ml.q_bend_rad2_per_m) == (ml["q_roll_rad2_per_rad"], ml["q_bend_rad2_per_m"])
    assert by_rmse == best
    with pytest.raises(ValueError, match="unknown EKF tuning objective"):
        load_params(tmp_path / "ekf.json", objective="luck")


def test_the_tracker_start_takes_the_first_6dof_roll_and_falls_back_to_alpha():
    """start_roll="tracker": θ̃0 is the swing–twist roll of the first 6-DOF reading (the lab's
    frame), whatever α0 is; without a 6-DOF reading it is α0; later updates never read it."""
    axis = so3_exp(np.array([0.1, -0.05, 0.0])) @ np.array([0.0, 0.0, 1.0])
    R6 = swing(axis) @ rot_z(0.7)
    m0 = Measurement(position_m=np.zeros(3), axis=axis, alpha_rad=0.2, insert_len_m=0.0, rotation6=R6,
                     position6_m=np.zeros(3))
    tracker = EKFEstimator(EKFParams(start_roll="tracker"))
    est = tracker.reset(m0)
    assert est.theta_rad == pytest.approx(0.7, abs=1e-12)
    np.testing.assert_allclose(est.rotation, R6, atol=1e-12)
    assert EKFEstimator(EKFParams(start_roll="tracker")).reset(dataclasses.replace(m0, rotation6=None)).theta_rad == pytest.approx(0.2)
    assert EKFEstimator().reset(m0).theta_rad == pytest.approx(0.2)
    # an update with a different 6-DOF roll is the same as one without it
    m1 = dataclasses.replace(m0, u_insert_m_per_s=0.005, dt_s=0.025, rotation6=swing(axis) @ rot_z(2.0))
    a = tracker.clone().update(m1)
    b = tracker.clone().update(dataclasses.replace(m1, rotation6=None))
    assert a.theta_rad == b.theta_rad


def test_a_commanded_input_filter_integrates_the_command_and_an_executed_one_the_drive():
    """`roll_input`: given one measurement whose executed and commanded roll rates differ, the
    "commanded" filter predicts exactly as the "executed" one does when that one is given the
    command as its executed rate; without a command ("a real recording") both read the
    executed rate."""
    m0 = Measurement(position_m=np.zeros(3), axis=np.array([0.0, 0.0, 1.0]), alpha_rad=0.0)
    reading = dict(position_m=np.array([0.0, 0.0, 1.25e-4]), axis=np.array([0.0, 0.0, 1.0]), alpha_rad=0.0,
                   u_insert_m_per_s=0.005, insert_len_m=1.25e-4)
    cmd = EKFEstimator(EKFParams(roll_input="commanded"))
    exe = EKFEstimator(EKFParams(roll_input="executed"))
    cmd.reset(m0), exe.reset(m0)
    a = cmd.update(Measurement(**reading, u_roll_rad_per_s=0.0, u_roll_command_rad_per_s=2 * math.pi))
    b = exe.update(Measurement(**reading, u_roll_rad_per_s=2 * math.pi, u_roll_command_rad_per_s=0.0))
    assert a.theta_rad == b.theta_rad and np.array_equal(a.rotation, b.rotation) and np.array_equal(cmd.P, exe.P)
    assert abs(a.theta_rad) > 0.1  # the command turned it (2π rad/s over 25 ms ≈ 0.157 rad, less the correction)
    cmd.reset(m0), exe.reset(m0)
    c = cmd.update(Measurement(**reading, u_roll_rad_per_s=1.0))
    d = exe.update(Measurement(**reading, u_roll_rad_per_s=1.0))
    assert c.theta_rad == d.theta_rad


def test_sequence_inputs_take_the_commanded_column_only_when_asked_and_present():
    cols = {"t": np.array([0.0, 0.025]), "alpha": np.zeros(2), "u_insert": np.zeros(2), "u_roll": np.array([0.0, 1.0]),
            **{f"sensor_pos_{a}": np.zeros(2) for a in "xyz"}, "sensor_axis_x": np.zeros(2), "sensor_axis_y": np.zeros(2),
            "sensor_axis_z": np.ones(2)}
    with_cmd = {**cols, "u_roll_command": np.array([0.0, -2.0])}
    assert SequenceInputs.from_insertions([with_cmd]).u_roll_rad_per_s.tolist() == [[0.0, 1.0]]
    assert SequenceInputs.from_insertions([with_cmd], "commanded").u_roll_rad_per_s.tolist() == [[0.0, -2.0]]
    assert SequenceInputs.from_insertions([cols], "commanded").u_roll_rad_per_s.tolist() == [[0.0, 1.0]]
