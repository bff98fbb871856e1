"""The EM tracker's noise, bias, distortion, latency and dropouts against their definitions."""

import math

import numpy as np
import pytest

from needle_mj.config import SensorParams
from needle_mj.geometry import so3_exp
from needle_mj.sensors import EMTracker, TrackerRows

ROW0 = np.zeros(1, dtype=np.int64)


class Reader:
    """One tracker read one pose at a time through the path every reading takes: its state in
    a `TrackerRows` row of one, `TrackerRows.read` (the compiled `kernels.tracker_read_row` the
    period kernel calls on its coil pose)."""

    def __init__(self, t: EMTracker):
        self.tracker, self.rows = t, TrackerRows(t.params, 1)
        self.rows.load(0, t)

    def measure(self, p, R):
        r5, r6 = self.rows.read(ROW0, p[None], R[None])
        return r5[0], r6[0]

    def handed_back(self) -> EMTracker:
        """The tracker with the row's state stored back into it (`TrackerRows.store`)."""
        self.rows.store(0)
        return self.tracker


def emtracker(seed=0, **kw):
    t = EMTracker(SensorParams(**kw))
    rngs = [np.random.default_rng([seed, k]) for k in range(3)]
    t.reset(*rngs)
    return t


def tracker(seed=0, **kw):
    return Reader(emtracker(seed, **kw))


def poses(n, seed=1):
    rng = np.random.default_rng(seed)
    return [(rng.normal(0, 0.02, 3), so3_exp(rng.normal(0, 0.5, 3))) for _ in range(n)]


@pytest.mark.parametrize("pos_rms,ang_rms", [(0.7e-3, math.radians(0.2)), (0.9e-3, math.radians(0.3))])
@pytest.mark.parametrize("jitter_fraction", [0.29, 1.0])
def test_noise_rms_matches_datasheet_figures(pos_rms, ang_rms, jitter_fraction):
    """Ensemble RMS over many insertions equals the configured total RMS."""
    kw = dict(position_rms_5dof_m=pos_rms, angle_rms_5dof_rad=ang_rms, position_rms_6dof_m=pos_rms,
              angle_rms_6dof_rad=ang_rms, jitter_fraction=jitter_fraction)
    e5p, e5a, e6p, e6a = [], [], [], []
    ps = poses(20)
    for seed in range(300):
        t = tracker(seed, **kw)
        for p, R in ps:
            r5, r6 = t.measure(p, R)
            e5p.append(np.linalg.norm(r5.position_m - p))
            e5a.append(math.acos(np.clip(r5.axis @ R[:, 2], -1, 1)))
            e6p.append(np.linalg.norm(r6.position_m - p))
            e6a.append(math.acos(np.clip((np.trace(R.T @ r6.rotation) - 1) / 2, -1, 1)))
            assert np.linalg.norm(r5.axis) == pytest.approx(1.0, abs=1e-12)
    for e, target in [(e5p, pos_rms), (e5a, ang_rms), (e6p, pos_rms), (e6a, ang_rms)]:
        assert np.sqrt(np.mean(np.square(e))) == pytest.approx(target, rel=0.05)


@pytest.mark.parametrize("tau", [0.5, 2.0, 8.0])
def test_error_splits_into_jitter_and_gauss_markov_drift(tau):
    """Sample-to-sample differences have variance 2σ²(f² + (1−f²)(1−a)), a = e^(−T/τ), and
    the slow part's lag-k autocorrelation is a^k."""
    sig, f = 1e-3, 0.3
    t = tracker(3, position_rms_5dof_m=sig * math.sqrt(3), angle_rms_5dof_rad=0, position_rms_6dof_m=0,
                angle_rms_6dof_rad=0, jitter_fraction=f, error_correlation_time_s=tau)
    p, R = np.zeros(3), np.eye(3)
    x = np.array([t.measure(p, R)[0].position_m[0] for _ in range(40000)])
    a = math.exp(-0.025 / tau)
    assert np.var(np.diff(x)) == pytest.approx(2 * sig**2 * (f**2 + (1 - f**2) * (1 - a)), rel=0.05)
    k = 40
    rho = np.corrcoef(x[:-k], x[k:])[0, 1]
    assert rho == pytest.approx((1 - f**2) * a**k, abs=0.06)


def test_noise_free_reading_is_exact_plus_bias():
    bias = (1e-3, -2e-3, 0.5e-3)
    t = tracker(position_rms_5dof_m=0, angle_rms_5dof_rad=0, position_rms_6dof_m=0, angle_rms_6dof_rad=0, bias_m=bias)
    for p, R in poses(20):
        r5, r6 = t.measure(p, R)
        np.testing.assert_allclose(r5.position_m, p + bias, atol=1e-15)
        np.testing.assert_allclose(r5.axis, R[:, 2], atol=1e-15)
        np.testing.assert_allclose(r6.rotation, R, atol=1e-15)


def test_latency_delays_by_whole_periods():
    t = tracker(position_rms_5dof_m=0, angle_rms_5dof_rad=0, position_rms_6dof_m=0, angle_rms_6dof_rad=0, latency_steps=3)
    ps = poses(12)
    out = [t.measure(p, R)[0].position_m for p, R in ps]
    for k in range(3, 12):
        np.testing.assert_allclose(out[k], ps[k - 3][0])
    np.testing.assert_allclose(out[0], ps[0][0])  # before any history, the first sample


def test_dropouts_hold_the_last_reading_at_the_set_rate():
    t = tracker(dropout_probability=0.2)
    valid, held = [], 0
    last = None
    for p, R in poses(5000):
        r5, _ = t.measure(p, R)
        valid.append(r5.valid)
        if not r5.valid:
            np.testing.assert_array_equal(r5.position_m, last.position_m)
            held += 1
        else:
            last = r5
    assert 1 - np.mean(valid) == pytest.approx(0.2, abs=0.02)


def test_distortion_is_a_per_insertion_linear_map():
    t = tracker(position_rms_5dof_m=0, angle_rms_5dof_rad=0, position_rms_6dof_m=0, angle_rms_6dof_rad=0, distortion_per_m=0.01)
    D = t.tracker.distortion
    assert not np.allclose(D, np.eye(3))
    for p, R in poses(10):
        np.testing.assert_allclose(t.measure(p, R)[0].position_m, D @ p, atol=1e-15)


def test_same_streams_same_readings():
    a = [tracker(5).measure(p, R)[0].position_m for p, R in poses(5)]
    b = [tracker(5).measure(p, R)[0].position_m for p, R in poses(5)]
    assert np.array_equal(a, b)


def test_roll_offset_rotates_only_the_6dof_frame_about_the_axis():
    """A coil mounted at roll δ: the noise-free 6-DOF reading is R·Rz(δ), so its swing–twist
    roll is θ + δ; position and the 5-DOF axis are those of the bevel frame; δ = 0 is the
    default and leaves every reading as it was."""
    from needle_mj.geometry import from_swing_twist, rot_z, twist_angle

    quiet = dict(position_rms_5dof_m=0, angle_rms_5dof_rad=0, position_rms_6dof_m=0, angle_rms_6dof_rad=0)
    delta = 0.7
    t = tracker(**quiet, roll_offset_rad=delta)
    t0 = tracker(**quiet)
    for p, _ in poses(5):
        R = from_swing_twist(np.array([0.1, -0.2, 1.0]) / math.sqrt(1.05), 0.4)
        r5, r6 = t.measure(p, R)
        q5, q6 = t0.measure(p, R)
        np.testing.assert_allclose(r6.rotation, R @ rot_z(delta), atol=1e-15)
        assert twist_angle(r6.rotation) == pytest.approx(0.4 + delta, abs=1e-12)
        np.testing.assert_array_equal(r5.axis, q5.axis)
        np.testing.assert_array_equal(r6.position_m, q6.position_m)
        np.testing.assert_array_equal(q6.rotation, R)
    assert SensorParams().roll_offset_rad == 0.0
    assert "roll_offset_rad" not in SensorParams().model_dump()  # manifests written before it still match
    assert SensorParams(roll_offset_rad=delta).model_dump()["roll_offset_rad"] == delta


@pytest.mark.parametrize("tilt,delta", [((-0.0242, 0.0316), 0.0), ((0.05, -0.02), 0.584), ((0.0, 0.1), -1.2)])
def test_a_tilted_coil_axis_precesses_on_a_cone_about_the_tangent(tilt, delta):
    """A coil whose axis is set ε = (ε_x, ε_y) off the needle's tangent (and rolled by δ): the
    noise-free 5-DOF axis is the 6-DOF frame's z (one coil) and makes the angle |ε| with the
    tangent exactly, whatever the roll; as the needle rolls by Δθ about the tangent the axis
    turns by Δθ on that cone (it precesses); in the coil frame the tangent reads
    e_z − (ε_x, ε_y, 0) to first order; the position does not move."""
    from needle_mj.geometry import from_swing_twist, rot_z
    from needle_mj.sensors import coil_mount

    quiet = dict(position_rms_5dof_m=0, angle_rms_5dof_rad=0, position_rms_6dof_m=0, angle_rms_6dof_rad=0)
    t = tracker(**quiet, axis_tilt_rad=tilt, roll_offset_rad=delta)
    eps = math.hypot(*tilt)
    tangent = np.array([0.1, -0.2, 1.0]) / math.sqrt(1.05)
    p = np.array([0.01, -0.02, 0.05])
    thetas = np.linspace(-math.pi, math.pi, 13)
    axes = []
    for th in thetas:
        R = from_swing_twist(tangent, th)
        r5, r6 = t.measure(p, R)
        np.testing.assert_allclose(r5.axis, r6.rotation[:, 2], atol=1e-15)
        assert math.acos(min(1.0, float(r5.axis @ tangent))) == pytest.approx(eps, abs=1e-9)
        t_coil = r6.rotation.T @ tangent
        np.testing.assert_allclose(t_coil[:2], -np.asarray(tilt), atol=eps**2)
        np.testing.assert_array_equal(r5.position_m, p)
        np.testing.assert_array_equal(r6.position_m, p)
        axes.append(r5.axis)
    # the axis's component across the tangent turns with the roll: (axis_k ⟂) = Rot(tangent, θ_k − θ_0)·(axis_0 ⟂)
    perp = [a - (a @ tangent) * tangent for a in axes]
    R0 = from_swing_twist(tangent, thetas[0])
    for th, q in zip(thetas, perp):
        turn = from_swing_twist(tangent, th) @ R0.T  # the roll about the tangent by θ − θ_0
        np.testing.assert_allclose(q, turn @ perp[0], atol=1e-12)
    # the mount is Rz(δ)·exp([−ε_y, ε_x, 0]×): the coil's roll offset is still δ about its own axis
    M = coil_mount(SensorParams(axis_tilt_rad=tilt, roll_offset_rad=delta))
    np.testing.assert_allclose(M @ M.T, np.eye(3), atol=1e-15)
    from needle_mj.sensors import coil_mount_angle_rad
    # Rz(δ)·exp(a) with a ⟂ e_z: cos(angle/2) = cos(δ/2)·cos(|ε|/2) (quaternion product, w part)
    assert coil_mount_angle_rad(SensorParams(axis_tilt_rad=tilt, roll_offset_rad=delta)) == pytest.approx(
        2 * math.acos(math.cos(delta / 2) * math.cos(eps / 2)), abs=1e-12)
    np.testing.assert_allclose((rot_z(-delta) @ M)[:, 2], [tilt[0], tilt[1], math.sqrt(1 - eps**2)], atol=eps**3)


def test_a_coaxial_coil_is_the_default_and_keeps_the_bits():
    assert SensorParams().axis_tilt_rad == (0.0, 0.0)
    assert "axis_tilt_rad" not in SensorParams().model_dump()  # manifests written before it still match
    assert SensorParams(axis_tilt_rad=(0.01, 0.0)).model_dump()["axis_tilt_rad"] == (0.01, 0.0)
    from needle_mj.sensors import coil_mount
    assert coil_mount(SensorParams()) is None
    # coaxial, the noise-free readings are the tip frame's own columns, bit for bit (no product taken)
    quiet = dict(position_rms_5dof_m=0, angle_rms_5dof_rad=0, position_rms_6dof_m=0, angle_rms_6dof_rad=0)
    a = tracker(3, axis_tilt_rad=(0.0, 0.0), **quiet)
    for p, R in poses(5):
        x5, x6 = a.measure(p, R)
        np.testing.assert_array_equal(x5.axis, R[:, 2] / math.sqrt(R[:, 2] @ R[:, 2]))
        np.testing.assert_array_equal(x6.rotation, R @ np.eye(3))
    with pytest.raises(ValueError):
        SensorParams(axis_tilt_rad=(0.3, 0.0))  # a coil cannot sit 17° askew in a needle's bore


def test_6dof_roll_noise_is_set_apart_from_the_tilt():
    """With roll_rms_6dof_rad the 6-DOF error about the coil axis has that RMS, the tilt keeps
    angle_rms_6dof_rad/√3 per component, and the 5-DOF reading does not change."""
    roll, ang = math.radians(2.4), math.radians(0.3)
    kw = dict(angle_rms_6dof_rad=ang, jitter_fraction=1.0)
    R = so3_exp(np.array([0.3, -0.2, 1.0]))
    twist, tilt = [], []
    for seed in range(40):
        t, t0 = tracker(seed, roll_rms_6dof_rad=roll, **kw), tracker(seed, **kw)
        for _ in range(100):
            (r5, r6), (q5, _) = t.measure(np.zeros(3), R), t0.measure(np.zeros(3), R)
            np.testing.assert_array_equal(r5.position_m, q5.position_m)
            np.testing.assert_array_equal(r5.axis, q5.axis)
            E = R.T @ r6.rotation  # body-frame error
            twist.append(math.atan2(E[1, 0], E[0, 0]))
            tilt.append(E[0, 2])
    assert np.sqrt(np.mean(np.square(twist))) == pytest.approx(roll, rel=0.06)
    assert np.sqrt(np.mean(np.square(tilt))) == pytest.approx(ang / math.sqrt(3), rel=0.06)
    assert "roll_rms_6dof_rad" not in SensorParams().model_dump()  # manifests written before it still match


def test_second_difference_jitter_has_its_closed_form():
    """The jitter a recording shows (σ from second differences, var(Δ²e) = 6σ_eq²) is
    σ_eq² = σ²(f² + (1−f²)(1−a)(3−a)/3) per component (Δ² of an AR(1) g: 2(1−a)(3−a)): what the gelatin preset is set to."""
    sig, f, tau = 0.2e-3, 0.29, 2.0
    t = tracker(5, position_rms_6dof_m=sig * math.sqrt(3), jitter_fraction=f, error_correlation_time_s=tau)
    x = np.array([t.measure(np.zeros(3), np.eye(3))[1].position_m[1] for _ in range(40000)])
    a = math.exp(-0.025 / tau)
    assert np.var(np.diff(x, 2)) / 6 == pytest.approx(sig**2 * (f**2 + (1 - f**2) * (1 - a) * (3 - a) / 3), rel=0.05)


def test_the_noise_block_size_changes_no_reading(monkeypatch):
    """Noise is drawn NOISE_BLOCK periods at a time; a block of one (a draw per period, as the
    tracker once did) gives the same readings, dropouts and latency included."""
    import needle_mj.sensors as S

    kw = dict(latency_steps=2, dropout_probability=0.3, bias_spread_m=1e-3, distortion_per_m=0.02)
    ps = poses(S.NOISE_BLOCK * 2 + 7)

    def readings():
        t = tracker(5, **kw)
        return [t.measure(p, R) for p, R in ps]

    a = readings()
    monkeypatch.setattr(S, "NOISE_BLOCK", 1)
    b = readings()
    for (a5, a6), (b5, b6) in zip(a, b):
        assert a5.valid == b5.valid and a6.valid == b6.valid
        np.testing.assert_array_equal(a5.position_m, b5.position_m)
        np.testing.assert_array_equal(a5.axis, b5.axis)
        np.testing.assert_array_equal(a6.rotation, b6.rotation)
    assert not all(r5.valid for r5, _ in a)


def test_a_state_handed_over_reads_on_the_same():
    """`EMTracker.state` is all a tracker's next readings depend on besides its Generators:
    a second tracker given the first one's state (stored back from its row) and Generators
    reads, loaded into another row, what the first would."""
    kw = dict(latency_steps=3, dropout_probability=0.2)
    ps = poses(150)
    ref = tracker(9, **kw)
    want = [ref.measure(p, R) for p, R in ps]
    a = tracker(9, **kw)
    for p, R in ps[:70]:  # mid noise block, with the latency line full
        a.measure(p, R)
    first = a.handed_back()
    b = emtracker(0, **kw)  # another insertion, then made the first one's
    for g, h in zip(b.generators, first.generators):
        g.bit_generator.state = h.bit_generator.state
    b.bias_m, b.distortion = first.bias_m, first.distortion
    b.state = first.state
    again = Reader(b)
    got = [again.measure(p, R) for p, R in ps[70:]]
    for (g5, g6), (w5, w6) in zip(got, want[70:]):
        np.testing.assert_array_equal(g5.position_m, w5.position_m)
        np.testing.assert_array_equal(g6.rotation, w6.rotation)
        assert g5.valid == w5.valid


def test_the_noise_kernel_broadcasts_over_a_batch():
    from needle_mj.sensors import NoiseModel

    nm = NoiseModel.from_params(SensorParams(jitter_fraction=0.3, error_correlation_time_s=2.0))
    assert nm.a == math.exp(-0.025 / 2.0) and nm.b == math.sqrt(1 - nm.a**2) and nm.jitter == 0.3
    rng = np.random.default_rng(0)
    g5, g6, w5, w6 = rng.normal(size=(7, 5)), rng.normal(size=(7, 6)), rng.normal(size=(7, 10)), rng.normal(size=(7, 12))
    out = nm.step(g5, g6, w5, w6)
    for i in range(7):
        for x, y in zip(nm.step(g5[i], g6[i], w5[i], w6[i]), out):
            np.testing.assert_array_equal(x, y[i])
