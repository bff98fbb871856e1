"""The closed loop: on a torsion-free needle the sliding mode reaches targets within Rucker
et al.'s bound; the runner works with any estimator, batches in lockstep without changing
results, and reports what happened."""

import math

import numpy as np
import pytest

from needle_mj.experiments.pipeline.runner import (
    STOP_ESTIMATE_NOT_FINITE,
    STOP_INSERTION_LIMIT,
    STOP_TARGET_PLANE,
    closest_approach_m,
    count_reversals,
    run_batch,
    run_insertion,
)
from control.sliding_mode import SlidingModeConfig, SlidingModeController, rucker_error_bound_m, required_curvature_per_m
from control.targets import Workspace, reachable_mask
from estimation.base import BatchEstimator, Estimator, OracleEstimator, RigidEstimator
from needle_mj import constants as C
from needle_mj.config import SensorParams
from needle_mj.seeding import child
from needle_mj.simulator import Simulator

from tests.needle_mj.helpers import PRESETS, frictionless_setup, preset

NOISELESS = SensorParams(position_rms_5dof_m=0.0, angle_rms_5dof_rad=0.0, position_rms_6dof_m=0.0, angle_rms_6dof_rad=0.0)
LAMBDA1, LAMBDA2, T = C.INSERTION_SPEED_M_PER_S, C.ROLL_SPEED_RAD_PER_S, C.CONTROL_PERIOD_S
LEAD = SlidingModeConfig().alignment_lead_m


def torsion_free_sim(kappa):
    """No friction anywhere, no sensor noise, constant curvature: θ = α, the rigid-needle
    setting of Rucker et al.'s analysis."""
    return Simulator(preset(coulomb=0.0, viscous=0.0, kappa=kappa), setup=frictionless_setup(), sensor=NOISELESS)


def hard_target(kappa, depth_m=0.06, azimuth_deg=150.0, margin=0.97):
    """A target at `margin` of the needle's reach (from the alignment lead), at an azimuth
    that needs a long initial roll."""
    zl = depth_m - LEAD
    # κ_req = 2r/(r² + zl²) = margin·κ  →  r = (1 − √(1 − (m κ zl)²))/(m κ)
    mk = margin * kappa
    r = (1 - math.sqrt(1 - (mk * zl) ** 2)) / mk
    a = math.radians(azimuth_deg)
    t = np.array([r * math.sin(a), -r * math.cos(a), depth_m])  # σ0 = azimuth from −y
    assert required_curvature_per_m(t - [0, 0, LEAD]) == pytest.approx(mk)
    return t


def targets_for(kappa, n=5, seed=0):
    rng = np.random.default_rng(seed)
    sampled = Workspace().sample(rng, n, accept=lambda p: reachable_mask(p, kappa, LEAD))
    return np.vstack([sampled, hard_target(kappa)])


# ------------------------------------------------------------------------------ the bound
@pytest.mark.parametrize("kappa", [3.0, 5.0, 8.0])
def test_torsion_free_needle_reaches_targets_within_the_rucker_bound(kappa):
    targets = targets_for(kappa, seed=int(kappa))
    sims = [torsion_free_sim(kappa) for _ in targets]
    bound = rucker_error_bound_m(kappa)
    records = run_batch(sims, OracleEstimator(), targets, list(range(len(targets))))
    for rec in records:
        s = rec.summary
        assert s.stop_reason == STOP_TARGET_PLANE
        assert s.targeting_error_m < bound, (kappa, rec.target_m, s.targeting_error_m, bound)
        assert s.closest_approach_m <= s.targeting_error_m + 1e-12


@pytest.mark.parametrize("kappa", [3.0, 8.0])
def test_without_the_terminal_step_the_closest_approach_meets_the_bound(kappa):
    """Stopping at the first sample with e_z ≤ 0 overshoots the target plane by < λ1·T; the
    closest approach along the path (what the bound is about) still meets the bound."""
    ctl = SlidingModeController(SlidingModeConfig(terminal_step=False))
    targets = targets_for(kappa, n=3, seed=10 + int(kappa))
    records = run_batch([torsion_free_sim(kappa) for _ in targets], OracleEstimator(), targets, [0] * len(targets), ctl)
    bound = rucker_error_bound_m(kappa)
    for rec in records:
        assert rec.summary.closest_approach_m < bound
        assert rec.summary.targeting_error_m < bound + LAMBDA1 * T
        assert np.all([o.u_insert_m_per_s in (0.0, LAMBDA1) for o in rec.observations])


# ------------------------------------------------------------------------------ signs in the loop
def test_controller_rolls_the_simulated_tip_toward_a_target_on_plus_x():
    sim = torsion_free_sim(5.0)
    target = np.array([0.003, 0.0, 0.06])  # σ0 = +π/2
    rec = run_insertion(sim, OracleEstimator(), target, seed=0)
    obs, sigma = rec.observations, rec.sigma_rad
    assert sigma[0] == pytest.approx(math.pi / 2)
    assert obs[1].u_roll_rad_per_s == pytest.approx(LAMBDA2)
    assert obs[1].roll_rad == pytest.approx(LAMBDA2 * T, abs=2e-3)  # the tip rolled positive
    k = int(np.argmax(np.abs(sigma) < LAMBDA2 * T))
    assert k > 0 and np.all(np.diff(sigma[: k + 1]) < 0)  # σ fell monotonically to the surface
    # dσ/dt = −u2, up to the needle's own bending meanwhile (κλ1 = λ2/250 tilts the tip by
    # 0.6 mrad a period, which moves a target 60 mm ahead and 3 mm aside by up to 0.01 rad)
    np.testing.assert_allclose(np.diff(sigma[:k]), -np.diff([o.roll_rad for o in obs[:k]]), atol=0.015)
    np.testing.assert_allclose(np.diff([o.roll_rad for o in obs[:k]]), LAMBDA2 * T, atol=2e-3)
    assert rec.summary.targeting_error_m < rucker_error_bound_m(5.0)


# ------------------------------------------------------------------------------ any estimator
class RecordingRigid(Estimator):
    """θ̃ = α, and it keeps every measurement it is given."""

    name = "recording-rigid"

    def __init__(self):
        self.seen = []
        self.inner = RigidEstimator()

    def reset(self, m):
        self.seen = [("reset", m)]
        return self.inner.reset(m)

    def update(self, m):
        self.seen.append(("update", m))
        return self.inner.update(m)


def test_runner_feeds_any_estimator_the_5dof_measurement_and_the_commands():
    est = RecordingRigid()
    sim = torsion_free_sim(5.0)
    rec = run_insertion(sim, est, np.array([0.001, 0.002, 0.05]), seed=1)
    kinds = [k for k, _ in est.seen]
    assert kinds[0] == "reset" and kinds.count("reset") == 1
    assert len(est.seen) == len(rec.observations) == len(rec.estimates)
    for k, ((_, m), o) in enumerate(zip(est.seen, rec.observations)):
        if k == 0:  # the reset carries the tracker's starting pose (an EKF in the lab's frame reads it)
            np.testing.assert_array_equal(m.rotation6, o.sensor6.rotation)
        else:
            assert m.rotation6 is None and m.position6_m is None  # no 6-DOF for a 5-DOF estimator
        np.testing.assert_array_equal(m.position_m, o.sensor5.position_m)
        assert (m.alpha_rad, m.u_insert_m_per_s, m.u_roll_rad_per_s) == (o.alpha_rad, o.u_insert_m_per_s, o.u_roll_rad_per_s)
    assert est.seen[0][1].u_insert_m_per_s == 0.0
    # θ = α on this needle, so the rigid estimate steers as well as the oracle
    assert rec.summary.targeting_error_m < rucker_error_bound_m(5.0)


@pytest.mark.parametrize("latency", [0, 3])
def test_the_record_keeps_the_commands_and_the_drive_executes_them_latency_periods_late(latency):
    """The runner records what the controller commanded for each period, hands it to the
    estimator beside the executed rate, and (without the drive's skipped reversals) the drive
    executes exactly the command of `latency` periods earlier (0 before the first one)."""
    est = RecordingRigid()
    sim = Simulator(preset(kappa=5.0), setup=frictionless_setup().model_copy(update={"actuator_latency_steps": latency}),
                    sensor=NOISELESS)
    rec = run_insertion(sim, est, np.array([0.004, -0.006, 0.05]), seed=2)
    cmd = rec.u_roll_command_rad_per_s
    executed = np.array([o.u_roll_rad_per_s for o in rec.observations])
    assert cmd.shape == executed.shape and cmd[0] == 0.0 and np.count_nonzero(np.diff(np.sign(cmd[1:]))) > 2
    shifted = np.concatenate([np.zeros(latency), cmd[1:len(cmd) - latency]]) if latency else cmd[1:]
    np.testing.assert_array_equal(executed[1:], shifted)
    assert [m.u_roll_command_rad_per_s for _, m in est.seen] == [None, *cmd[1:].tolist()]
    if latency:
        assert not np.array_equal(executed, cmd)


def test_lockstep_batch_equals_insertions_run_one_by_one():
    targets = np.array([[0.002, -0.001, 0.05], [-0.004, 0.003, 0.07], [0.0, 0.001, 0.045]])
    seeds = [child(7, i) for i in range(3)]
    batch = run_batch([Simulator("gelatin") for _ in range(3)], OracleEstimator(), targets, seeds)
    for k in range(3):
        one = run_insertion(Simulator("gelatin"), OracleEstimator(), targets[k], seeds[k])
        assert len(one.observations) == len(batch[k].observations)
        for a, b in zip(one.observations, batch[k].observations):
            assert a.alpha_rad == b.alpha_rad and a.roll_rad == b.roll_rad and a.u_roll_rad_per_s == b.u_roll_rad_per_s
            np.testing.assert_array_equal(a.tip_position_m, b.tip_position_m)
            np.testing.assert_array_equal(a.sensor6.position_m, b.sensor6.position_m)
    assert len({len(r.observations) for r in batch}) > 1  # they finished at different times


class OracleBatch(BatchEstimator):
    """A batch that insists on n measurements at every call, like a vectorised estimator."""

    needs_6dof = True

    def __init__(self, n):
        self.members = [OracleEstimator() for _ in range(n)]
        self.calls = 0

    def reset(self, ms):
        assert len(ms) == len(self.members)
        return [e.reset(m) for e, m in zip(self.members, ms)]

    def update(self, ms):
        assert len(ms) == len(self.members)
        self.calls += 1
        return [e.update(m) for e, m in zip(self.members, ms)]


def test_a_batch_estimator_is_always_updated_with_every_member():
    targets = np.array([[0.002, -0.001, 0.045], [-0.003, 0.003, 0.06]])
    seeds = [child(8, i) for i in range(2)]
    b = OracleBatch(2)
    via_batch = run_batch([Simulator("gelatin") for _ in range(2)], b, targets, seeds)
    via_list = run_batch([Simulator("gelatin") for _ in range(2)], [OracleEstimator(), OracleEstimator()], targets, seeds)
    assert b.calls == max(r.summary.steps for r in via_batch)
    for x, y in zip(via_batch, via_list):
        assert x.summary.targeting_error_m == y.summary.targeting_error_m
        assert [e.theta_rad for e in x.estimates] == [e.theta_rad for e in y.estimates]


# ------------------------------------------------------------------------------ tissues
@pytest.mark.parametrize("tissue", PRESETS)
def test_with_perfect_sensing_the_oracle_steers_a_torsional_needle_to_its_targets(tissue):
    """Windup and dead band are on (the preset's friction); the oracle sees the true roll, so
    the loop still reaches the target, to well under the paper's 1 mm."""
    sim = Simulator(tissue, sensor=NOISELESS)
    targets = [np.array([0.002, -0.003, 0.055]), np.array([-0.004, 0.002, 0.07])]
    for k, t in enumerate(targets):
        rec = run_insertion(sim, OracleEstimator(), t, child(11, k))
        s = rec.summary
        assert s.stop_reason == STOP_TARGET_PLANE
        assert s.targeting_error_m < 0.2e-3, (tissue, s.targeting_error_m)
        assert s.max_abs_lag_rad > math.radians(5)  # there really was torsional lag
        assert s.mean_angular_error_rad < 1e-6 and s.reversals > 0  # arccos resolves ~1e-8 near 0
    assert sim.mujoco_warnings() == {}


def test_insertion_limit_ends_the_loop_at_the_limit():
    ctl = SlidingModeController(SlidingModeConfig(max_insertion_m=0.02))
    rec = run_insertion(torsion_free_sim(5.0), OracleEstimator(), np.array([0.0, -0.001, 0.06]), 0, ctl)
    assert rec.summary.stop_reason == STOP_INSERTION_LIMIT
    assert rec.summary.insert_len_m == pytest.approx(0.02, abs=1e-12)
    assert rec.summary.targeting_error_m == pytest.approx(0.04, abs=1e-3)


class DivergingRigid(RecordingRigid):
    """Goes non-finite after 20 updates, like a diverged filter."""

    def update(self, m):
        est = super().update(m)
        if len(self.seen) > 20:
            return type(est)(math.nan, est.position_m * math.nan, est.rotation)
        return est


def test_a_diverged_estimate_stops_only_its_own_insertion():
    sims = [torsion_free_sim(5.0), torsion_free_sim(5.0)]
    targets = np.array([[0.001, 0.0, 0.05], [0.001, 0.0, 0.05]])
    recs = run_batch(sims, [DivergingRigid(), RecordingRigid()], targets, [0, 0])
    assert recs[0].summary.stop_reason == STOP_ESTIMATE_NOT_FINITE and recs[0].summary.steps == 20
    assert recs[1].summary.stop_reason == STOP_TARGET_PLANE
    assert recs[1].summary.targeting_error_m < rucker_error_bound_m(5.0)


# ------------------------------------------------------------------------------ helpers and errors
def test_count_reversals_ignores_pauses():
    assert count_reversals([1, 1, 0, 1, -1, -1, 0, -1, 1, 0]) == 2
    assert count_reversals([]) == 0 and count_reversals([0, 0]) == 0
    assert count_reversals([0.3, -0.2, 0.1]) == 2  # boundary-layer commands count by sign


def test_closest_approach_is_the_distance_to_the_polyline():
    path = np.array([[0, 0, 0], [0, 0, 1.0], [1.0, 0, 1.0]])
    assert closest_approach_m(path, np.array([0.3, 0, 0.5])) == pytest.approx(0.3)
    assert closest_approach_m(path, np.array([0.5, 0.2, 1.0])) == pytest.approx(0.2)
    assert closest_approach_m(path[:1], np.array([0, 0, 2.0])) == pytest.approx(2.0)


def test_runner_refuses_mismatched_batches():
    sims = [torsion_free_sim(5.0), torsion_free_sim(5.0)]
    t = np.array([[0, 0, 0.05], [0, 0, 0.05]])
    with pytest.raises(ValueError, match="seed"):
        run_batch(sims, OracleEstimator(), t, [0])
    shared = OracleEstimator()
    with pytest.raises(ValueError, match="own Estimator"):
        run_batch(sims, [shared, shared], t, [0, 1])
    with pytest.raises(ValueError, match="own Simulator"):
        run_batch([sims[0], sims[0]], OracleEstimator(), t, [0, 1])
