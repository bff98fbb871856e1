"""The period's compiled kernels (needle_mj/kernels.py) against their references: exact
arithmetic for the 3×3 products, numpy's interpolation and friction tables bit for bit, the
unicycle's closed form, and the tracker's noise model."""

import math
from fractions import Fraction

import numpy as np
from numba import njit

from needle_mj import geometry as g
from needle_mj import kernels as K
from needle_mj.config import SensorParams
from needle_mj.sensors import NoiseModel, TrackerRows, coil_mount
from needle_mj.simulator import Simulator
from needle_mj.tissue import friction_from_tables

EPS = np.finfo(float).eps


@njit
def _mm_all(A, B):
    out = np.empty_like(A)
    for i in range(len(A)):
        K.mm3(A[i], B[i], out[i])
    return out


@njit
def _mv_all(A, v):
    out = np.empty_like(v)
    for i in range(len(A)):
        K.mv3(A[i], v[i, 0], v[i, 1], v[i, 2], out[i])
    return out


def _exact_dot(a, b):
    return sum((Fraction(float(x)) * Fraction(float(y)) for x, y in zip(a, b)), Fraction(0))


def test_small_products_are_within_two_roundings_of_the_exact_sum():
    """mm3 and mv3 are fma chains of three products: two roundings, so the error is at most
    γ₂·Σ|a_k·b_k| (u = eps/2, γ₂ = 2u/(1 − 2u)) of the exact sum, whatever CPU runs them."""
    rng = np.random.default_rng(3)
    n = 300
    A = rng.normal(size=(n, 3, 3)) * 10.0 ** rng.integers(-3, 3, (n, 1, 1))
    B = rng.normal(size=(n, 3, 3))
    v = rng.normal(size=(n, 3))
    C, y = _mm_all(A, B), _mv_all(A, v)
    gamma2 = 2 * (EPS / 2) / (1 - EPS)
    for k in range(n):
        for i in range(3):
            ex = float(_exact_dot(A[k, i], v[k]))
            assert abs(y[k, i] - ex) <= gamma2 * float(np.abs(A[k, i]) @ np.abs(v[k])) + 1e-300
            for j in range(3):
                ex = float(_exact_dot(A[k, i], B[k, :, j]))
                assert abs(C[k, i, j] - ex) <= gamma2 * float(np.abs(A[k, i]) @ np.abs(B[k, :, j])) + 1e-300
    # and they are products: the identity leaves a matrix unchanged, bit for bit
    np.testing.assert_array_equal(_mm_all(A, np.broadcast_to(np.eye(3), A.shape).copy()), A)


def test_link_friction_is_the_numpy_reference_bit_for_bit():
    """`link_friction_rows` = `tissue.friction_from_tables` with np.interp (and the tissue's
    viscous part), signed zeros included, at the entry point, at grid nodes and in between."""
    rng = np.random.default_rng(5)
    for preset in ("gelatin", "lung"):
        sim = Simulator(preset)
        sim.reset(3)
        t, L, bs = sim.tissue, sim.needle.length_m, sim.link_bounds_m
        tips = np.concatenate([[0.0, 1e-4, 0.1, 0.25], rng.uniform(0, 0.12, 60)])
        B = len(tips)
        out = np.empty((4, B, len(bs) - 1))
        K.link_friction_rows(bs, L, tips, t.channel.bounds_m, t.channel_cum_nm, t.setup.viscous_nms_per_m,
                             t.preset.friction.viscous_nms_per_m, t.grid_m, np.tile(t.tissue_cum_nm, B),
                             np.arange(B) * len(t.grid_m), out)
        for r, tip in enumerate(tips):
            sig = bs - (L - tip)
            want = friction_from_tables(sig, tip, t.channel.bounds_m, t.channel_cum_nm, t.setup.viscous_nms_per_m,
                                        t.preset.friction.viscous_nms_per_m, np.interp, t.grid_m, t.tissue_cum_nm)
            in_t = np.minimum(np.maximum(sig, 0.0), tip)
            tv = t.preset.friction.viscous_nms_per_m * (in_t[1:] - in_t[:-1])
            for got, ref in zip(out[:, r], (*want, tv)):
                assert got.tobytes() == ref.tobytes(), (preset, tip)


NO_SLIP = np.zeros(2)


def test_the_tip_step_is_the_unicycle_exactly():
    """With no roll, one period moves the tip along a circle of radius 1/κ toward −y
    (docs/conventions.md): p = R·(0, −(1 − cos κs)/κ, sin κs / κ), R·Rx(κs); with roll too it
    equals `geometry.unicycle_step` (the SE(3) exponential) to rounding; the path frame is
    R·Rz(−q1) and the raw roll the swing–twist angle."""
    rng = np.random.default_rng(11)
    n, dt = 64, 0.025
    grid = np.arange(0.0, 0.3 + 5e-5, 1e-4)
    kap = rng.uniform(0.5, 8.0, n)
    tables = np.repeat(kap[:, None], len(grid), 1).ravel()
    R0 = g.so3_exp(rng.normal(size=(n, 3)))
    p0 = rng.normal(size=(n, 3)) * 0.01
    tip = rng.uniform(0, 0.1, n)
    u1 = rng.uniform(0, 0.01, n)
    q0 = rng.normal(size=n)
    for roll in (False, True):
        q1 = q0 + (rng.normal(0, 0.3, n) if roll else 0.0)
        R, p = R0.copy(), p0.copy()
        ins_raw, F = np.empty((2, n)), np.empty((n, 3, 3))
        K.advance_tip_rows(R, p, tip, u1, q0, q1, grid, tables, np.arange(n) * len(grid), dt, NO_SLIP, ins_raw, F)
        np.testing.assert_array_equal(ins_raw[0], tip + u1 * dt)
        if not roll:
            s = u1 * dt
            local = np.stack([np.zeros(n), -(1 - np.cos(kap * s)) / kap, np.sin(kap * s) / kap], 1)
            np.testing.assert_allclose(p, p0 + np.einsum("nij,nj->ni", R0, local), rtol=0, atol=1e-15)
            c, sn = np.cos(kap * s), np.sin(kap * s)
            Rx = np.zeros((n, 3, 3))
            Rx[:, 0, 0], Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = 1, c, -sn, sn, c
            np.testing.assert_allclose(R, R0 @ Rx, rtol=0, atol=1e-14)
        Rr, pr = g.unicycle_step(R0, p0, u1, (q1 - q0) / dt, kap, dt)
        np.testing.assert_allclose(R, Rr, rtol=0, atol=1e-14)
        np.testing.assert_allclose(p, pr, rtol=0, atol=1e-15)
        np.testing.assert_allclose(F, R @ g.rot_z(-q1), rtol=0, atol=1e-14)
        np.testing.assert_allclose(ins_raw[1], g.twist_angle(R), rtol=0, atol=1e-10)


def test_a_slipping_tip_travels_off_its_axis_by_the_sideslip():
    """Closed form with κ = 0 and no roll: the tip runs straight, at the angle atan|β| off its
    axis, toward R·(β_x, β_y, 0), one inserted length per period (the track keeps the
    inserted length); its frame does not turn. With κ > 0 and no roll, the track in the tip's
    frame is the unicycle's chord turned by the same sideslip: dp = (c + v·dt·(β, 0))/‖(β, 1)‖;
    rolling, the lateral part turns by half the period's roll."""
    rng = np.random.default_rng(5)
    n, dt = 16, 0.025
    grid = np.arange(0.0, 0.3 + 5e-5, 1e-4)
    R0 = g.so3_exp(rng.normal(size=(n, 3)))
    p0 = rng.normal(size=(n, 3)) * 0.01
    tip, u1, q = rng.uniform(0, 0.1, n), rng.uniform(1e-3, 0.01, n), rng.normal(size=n)
    beta = np.array([0.004, -0.085])
    for kappa in (0.0, 7.0):
        tables = np.full(n * len(grid), kappa)
        R, p = R0.copy(), p0.copy()
        ins_raw, F = np.empty((2, n)), np.empty((n, 3, 3))
        K.advance_tip_rows(R, p, tip, u1, q, q, grid, tables, np.arange(n) * len(grid), dt, beta, ins_raw, F)
        body = np.einsum("nji,nj->ni", R0, p - p0)  # the displacement in the start frame
        s = u1 * dt
        if kappa == 0.0:
            np.testing.assert_allclose(np.linalg.norm(p - p0, axis=1), s, rtol=1e-12)
            np.testing.assert_allclose(body[:, :2] / body[:, 2:], np.broadcast_to(beta, (n, 2)), rtol=0, atol=1e-10)
            np.testing.assert_allclose(R, R0, rtol=0, atol=1e-15)
        else:
            chord = np.stack([np.zeros(n), -(1 - np.cos(kappa * s)) / kappa, np.sin(kappa * s) / kappa], 1)
            want = (chord + s[:, None] * np.array([*beta, 0.0])) / math.sqrt(1 + beta @ beta)
            np.testing.assert_allclose(body, want, rtol=0, atol=1e-15)
    # rolling: the frame is the unicycle's, the displacement its chord plus the slip turned by
    # half the period's roll (the slipped direction turns with the tip)
    tables = np.full(n * len(grid), 7.0)
    q1 = q + rng.normal(0, 0.3, n)
    R, p = R0.copy(), p0.copy()
    ins_raw, F = np.empty((2, n)), np.empty((n, 3, 3))
    K.advance_tip_rows(R, p, tip, u1, q, q1, grid, tables, np.arange(n) * len(grid), dt, beta, ins_raw, F)
    Rr, pr = g.unicycle_step(R0, p0, u1, (q1 - q) / dt, np.full(n, 7.0), dt)
    np.testing.assert_allclose(R, Rr, rtol=0, atol=1e-14)
    h = 0.5 * (q1 - q)
    lat = np.stack([np.cos(h) * beta[0] - np.sin(h) * beta[1], np.sin(h) * beta[0] + np.cos(h) * beta[1], 0 * h], 1)
    chord = np.einsum("nji,nj->ni", R0, pr - p0)
    want = (chord + (u1 * dt)[:, None] * lat) / math.sqrt(1 + beta @ beta)
    np.testing.assert_allclose(np.einsum("nji,nj->ni", R0, p - p0), want, rtol=0, atol=1e-14)


def test_twist_angle_leaves_half_turns_to_the_reference():
    R = g.rot_z(np.array([math.pi, 0.5]))
    assert math.isnan(K.twist_angle_fast(R[0]))
    assert g.twist_angle_scalar(R[0]) == g.twist_angle(R[:1])[0]  # the reference split answers
    assert K.twist_angle_fast(R[1]) == g.twist_angle_scalar(R[1])


def test_the_tracker_kernel_applies_the_noise_model():
    """`tracker_read_rows` (what every reading runs, `TrackerRows.read` and the period): the
    slow errors and the position errors are `NoiseModel.step`'s (bit for bit through an
    identity distortion and zero bias); the axis is the coil axis rotated about a perpendicular
    by the angle noise (unit, tilted by |e|); the 6-DOF frame is Rc·exp([e]×); with no latency
    the pose read is this period's."""
    params = SensorParams(jitter_fraction=0.3, error_correlation_time_s=2.0, roll_offset_rad=0.4,
                          axis_tilt_rad=(0.02, -0.01))
    nm = NoiseModel.from_params(params)
    M = coil_mount(params)
    rng = np.random.default_rng(2)
    b = 20
    pos = rng.normal(size=(b, 3)) * 0.05
    R = g.so3_exp(rng.normal(size=(b, 3)))
    g5, g6 = rng.normal(size=(b, 5)), rng.normal(size=(b, 6))
    w5, w6 = rng.normal(size=(b, 10)), rng.normal(size=(b, 12))
    want = nm.step(g5, g6, w5, w6)
    rows = TrackerRows(params, b)  # its state set by hand: distortion I, bias 0, the slow errors, one period of noise
    rows.trk[:, 3:12] = np.eye(3).ravel()
    rows.trk[:, 12:17], rows.trk[:, 17:23] = g5, g6
    rows.noise[:, 0, 0:10], rows.noise[:, 0, 10:22], rows.noise[:, 0, 22] = w5, w6, 1.0
    rows.counts[:, 1] = 0
    out = np.empty((b, 19))
    flags = K.tracker_read_rows(np.arange(b), pos.copy(), R.copy(), rows.kernel_mount, rows.trk, rows.line, rows.noise,
                                rows.counts, rows.latency_line, nm.a, nm.b, nm.slow, nm.jitter, nm.sigma5, nm.sigma6,
                                params.dropout_probability, out)
    assert flags == 0 and not out[:, 18].any() and (rows.counts == 1).all()
    p5, ax5, p6, R6 = out[:, 0:3], out[:, 3:6], out[:, 6:9], out[:, 9:18].reshape(b, 3, 3)
    np.testing.assert_array_equal(rows.trk[:, 12:17], want[0])
    np.testing.assert_array_equal(rows.trk[:, 17:23], want[1])
    np.testing.assert_allclose(p5 - pos, want[2][:, :3], rtol=0, atol=1e-16)  # (pos + e) − pos: one rounding of pos
    np.testing.assert_allclose(p6 - pos, want[3][:, :3], rtol=0, atol=1e-16)
    Rc = R @ M
    np.testing.assert_allclose(np.linalg.norm(ax5, axis=1), 1.0, rtol=0, atol=1e-15)
    tilt = np.arccos(np.clip(np.einsum("ni,ni->n", ax5, Rc[:, :, 2]), -1, 1))
    np.testing.assert_allclose(tilt, np.hypot(want[2][:, 3], want[2][:, 4]), rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(R6, Rc @ g.so3_exp(want[3][:, 3:]), rtol=0, atol=1e-14)


def test_kernels_compile_where_no_cache_directory_is_writable(monkeypatch):
    """A read-only install: numba then finds no cache locator and refuses cache=True; `njit_cached`
    compiles in memory instead."""
    from numba.core import caching

    monkeypatch.setattr(caching.CacheImpl, "_locator_classes", [])

    def twice(x):
        return 2.0 * x

    f = K.njit_cached()(twice)
    assert f(1.5) == 3.0
    assert not f._cache.__class__.__name__.endswith("FunctionCache")  # (the in-memory NullCache)
