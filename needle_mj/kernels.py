"""The arithmetic of one control period, compiled over rows: one implementation for a single
insertion (a batch of one row) and for a batch of B rows.

Every kernel takes arrays whose first axis is the insertion (b rows, b ≥ 1) and loops over
it in compiled code (numba `@njit`), so a single `Simulator` and `BatchSimulator` run the
same machine code and agree bit for bit by construction. Random draws never happen here:
the numpy Generators draw outside, in the same order as before, and the kernels only apply
the draws (the noise streams keep their bits).

Floating-point order. The kernels repeat the operations of the numpy code they replace, in
its order (numba, without `fastmath`, does not reorder or fuse them):
- `np.interp`'s arithmetic, slope·(x − xp[j]) + fp[j] (`interp_row`), and numpy's
  `np.maximum`/`np.minimum` (b when equal, so the signs of zeros agree too);
- sin, cos, atan2, sqrt are libm's (as Python's `math`);
- 3×3 products: numpy sends them to OpenBLAS, which fuses multiply–adds. `mm3` (C = A·B:
  c_ij = fma(a_i2, b_2j, fma(a_i1, b_1j, a_i0·b_0j))) and `mv3` (y = A·x:
  y_i = fma(a_i2, x_2, fma(a_i0, x_0, a_i1·x_1))) use LLVM's fma in the order OpenBLAS's
  kernels use on the project's machine kind (AMD EPYC, December 2026), so the outputs there
  kept their bits (benchmarks/RESULTS.md, 2026-12-23); on a CPU where OpenBLAS picks other
  kernels, numpy's own results differ from these in the last bit, and the kernels give the
  same bits on every machine. Each is one correctly rounded fma chain: the error bound of
  tests/test_kernels.py holds everywhere.

Compiled with `cache=True` (`_njit`): numba writes its cache to `__pycache__` beside this
module, or where that is read-only to its user cache directory; where neither is writable numba
refuses `cache=True`, and `_njit` then compiles in memory in each process instead.
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic


def _njit(**options):
    """numba's `njit(cache=True, **options)`, or without the cache where numba finds no
    writable cache directory (it raises at decoration then)."""

    def wrap(f):
        try:
            return njit(cache=True, **options)(f)
        except RuntimeError:  # "cannot cache function ...: no locator available"
            return njit(cache=False, **options)(f)

    return wrap


_HALF_TURN_W = 1e-6
"""Quaternion w below which `twist_angle_rows` leaves a row to `geometry.twist_angle` (the
value of `geometry._HALF_TURN_W`; kept equal by tests/needle_mj/test_kernels.py)."""


@intrinsic
def fma(typingctx, a, b, c):
    """a·b + c with one rounding (LLVM's llvm.fma.f64; the hardware instruction on x86-64 with FMA)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        d = ir.DoubleType()
        f = builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d]))
        return builder.call(f, args)

    return sig, codegen


# ------------------------------------------------------------------------------ small algebra
@_njit(inline="always")
def mm3(A, B, C):
    """C = A·B for 3×3 arrays (C must not alias A or B); the fma order of the module docstring."""
    for i in range(3):
        a0, a1, a2 = A[i, 0], A[i, 1], A[i, 2]
        for j in range(3):
            C[i, j] = fma(a2, B[2, j], fma(a1, B[1, j], a0 * B[0, j]))


@_njit(inline="always")
def mv3(A, x0, x1, x2, y):
    """y = A·(x0, x1, x2) for a 3×3 A; the fma order of the module docstring."""
    for i in range(3):
        y[i] = fma(A[i, 2], x2, fma(A[i, 0], x0, A[i, 1] * x1))


@_njit(inline="always")
def _max(a, b):
    return a if a > b else b  # np.maximum: b when equal


@_njit(inline="always")
def _min(a, b):
    return a if a < b else b  # np.minimum: b when equal


@_njit()
def interp_row(x, xp, fp, off):
    """np.interp(x, xp, fp[off : off + len(xp)]) at one point, with numpy's arithmetic:
    slope·(x − xp[j]) + fp[j] for xp[j] < x < xp[j+1], slope = (fp[j+1] − fp[j])/(xp[j+1] −
    xp[j]); fp[j] where x equals xp[j]; the end values outside. (numpy's retry of a NaN
    result with the other end is not reproduced: the tables here are finite.)"""
    G = len(xp)
    if x > xp[G - 1]:
        return fp[off + G - 1]
    if x < xp[0]:
        return fp[off]
    j = np.searchsorted(xp, x, side="right") - 1
    if j >= G - 1:
        return fp[off + G - 1]
    x0 = xp[j]
    if x == x0:
        return fp[off + j]
    f0 = fp[off + j]
    return (fp[off + j + 1] - f0) / (xp[j + 1] - x0) * (x - x0) + f0


# ------------------------------------------------------------------------------ 1. friction
@_njit()
def link_friction_rows(bounds_s, length_m, tip_sigma, ch_bounds, ch_cum, visc_setup, visc_tissue, grid, tissue_cum, row0, out):
    """Every link's friction from where its material is (the arithmetic of
    `tissue.friction_from_tables`, and the tissue's part of the viscous coefficient, which
    the elastic grip moves onto the collars), per row.

    bounds_s (N+1,): material coordinates of the link boundaries, base to tip (m);
    length_m: the needle; tip_sigma (b,): σ of each row's tip (m); ch_bounds, ch_cum (K+1,):
    the channel's segment bounds and cumulative Coulomb table (shared); visc_setup,
    visc_tissue: viscous densities (N·m·s/m); grid (G,), tissue_cum (B·G,) raveled per-row
    tables, row0 (b,): each row's table start. Writes out (4, b, N): coulomb_nm, tissue_nm,
    viscous_nms, tissue_viscous_nms. (Outputs are passed in: numba's boxing of a returned
    array costs about a microsecond each.)"""
    b, n1 = len(tip_sigma), len(bounds_s)
    coul, tis, visc, tvisc = out[0], out[1], out[2], out[3]
    c0 = ch_bounds[0]
    for r in range(b):
        tip = tip_sigma[r]
        lag = length_m - tip
        prev_ch = prev_t = prev_in_t = prev_in_ch = 0.0
        for k in range(n1):
            s = bounds_s[k] - lag
            cum_ch = interp_row(s, ch_bounds, ch_cum, 0)
            in_t = _min(_max(s, 0.0), tip)
            cum_t = interp_row(in_t, grid, tissue_cum, row0[r])
            in_ch = _min(_max(s, c0), 0.0)
            if k:
                t = cum_t - prev_t
                tis[r, k - 1] = t
                coul[r, k - 1] = (cum_ch - prev_ch) + t
                tv = visc_tissue * (in_t - prev_in_t)
                visc[r, k - 1] = visc_setup * (in_ch - prev_in_ch) + tv
                tvisc[r, k - 1] = tv
            prev_ch, prev_t, prev_in_t, prev_in_ch = cum_ch, cum_t, in_t, in_ch


# ------------------------------------------------------------------------------ 3. the tip
@_njit()
def unicycle_increment(u1, u2, kappa, dt, dR, dp):
    """The body-frame increment of one exact unicycle step (`geometry.unicycle_step`, written
    out for ω = (κ·u1, 0, u2)·dt, v = (0, 0, u1·dt)) into dR (3, 3), dp (3,)."""
    wx, wz, vz = kappa * u1 * dt, u2 * dt, u1 * dt
    th2 = wx * wx + wz * wz
    if th2 < 1e-12:
        a, b, c = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        th = math.sqrt(th2)
        sn, cs = math.sin(th), math.cos(th)
        a, b, c = sn / th, (1.0 - cs) / th2, (th - sn) / (th2 * th)
    # K = [[0,-wz,0],[wz,0,-wx],[0,wx,0]];  K² = [[-wz²,0,wx·wz],[0,-th²,0],[wx·wz,0,-wx²]]
    dR[0, 0] = 1.0 - b * wz * wz
    dR[0, 1] = -a * wz
    dR[0, 2] = b * wx * wz
    dR[1, 0] = a * wz
    dR[1, 1] = 1.0 - b * th2
    dR[1, 2] = -a * wx
    dR[2, 0] = b * wx * wz
    dR[2, 1] = a * wx
    dR[2, 2] = 1.0 - b * wx * wx
    dp[0] = vz * c * wx * wz
    dp[1] = -vz * b * wx
    dp[2] = vz * (1.0 - c * wx * wx)


@_njit()
def twist_angle_fast(R):
    """θ = 2·atan2(q_z, q_w) of R's quaternion (`geometry.twist_angle_scalar`), or NaN where
    w ≤ `_HALF_TURN_W` (near a half turn the ratio is rounding noise; the caller then takes
    `geometry.twist_angle`)."""
    w = math.sqrt(_max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    if not w > _HALF_TURN_W:
        return np.nan
    return 2.0 * math.atan2(R[1, 0] - R[0, 1], 4.0 * w * w)


@_njit()
def advance_tip_rows(R, p, tip_sigma, u1, q0, q1, grid, kappa_flat, row0, dt, slip, ins_raw, F):
    """The tip's step with the simulated tip roll rate, per row: κ at mid-period depth from
    each row's table, the unicycle increment with u2 = (q1 − q0)/dt, p ← p + R·dp, R ← R·dR,
    the insertion length, the path frame F = R·Rz(−q1) under the tip, and the raw roll
    (`twist_angle_fast`).

    R (b, 3, 3), p (b, 3): the tip poses, updated in place; tip_sigma, u1 (m/s), q0, q1 (rad)
    (b,); grid (G,), kappa_flat (B·G,), row0 (b,): the curvature tables (1/m); slip (2,): the
    sideslip (β_x, β_y) (rad, `TissueCurvature.sideslip_rad`): the tip's displacement runs
    along (β_x, β_y, 1)/‖·‖ in its own frame instead of its axis, the lateral part in the frame
    at the period's middle (turned by half the period's roll), to first order in the period's
    turn. Writes ins_raw (2, b): insert_len_m and raw_roll_rad, and F (b, 3, 3): the
    path frames."""
    b = len(tip_sigma)
    ins, raw = ins_raw[0], ins_raw[1]
    dR, dp, Rn, dpw, Z = np.empty((3, 3)), np.empty(3), np.empty((3, 3)), np.empty(3), np.zeros((3, 3))
    Z[2, 2] = 1.0
    bx, by = slip[0], slip[1]
    slipping = bx != 0.0 or by != 0.0  # a tip on its axis keeps the unicycle's bits
    unit = 1.0 / math.sqrt(1.0 + bx * bx + by * by)
    for r in range(b):
        tip, v = tip_sigma[r], u1[r]
        kappa = interp_row(tip + 0.5 * v * dt, grid, kappa_flat, row0[r])
        unicycle_increment(v, (q1[r] - q0[r]) / dt, kappa, dt, dR, dp)
        if slipping:  # v·dt along the slipped direction (the inserted length), which turns with
            # the roll: taken at the period's middle, Rz(Δq/2)·β
            h = 0.5 * (q1[r] - q0[r])
            ch, sh = math.cos(h), math.sin(h)
            dp[0] = (dp[0] + (ch * bx - sh * by) * v * dt) * unit
            dp[1] = (dp[1] + (sh * bx + ch * by) * v * dt) * unit
            dp[2] = dp[2] * unit
        Rr = R[r]
        mv3(Rr, dp[0], dp[1], dp[2], dpw)
        for i in range(3):
            p[r, i] = p[r, i] + dpw[i]
        mm3(Rr, dR, Rn)
        Rr[:, :] = Rn
        ins[r] = tip + v * dt
        c, s = math.cos(-q1[r]), math.sin(-q1[r])
        Z[0, 0], Z[0, 1], Z[1, 0], Z[1, 1] = c, -s, s, c
        mm3(Rn, Z, F[r])
        raw[r] = twist_angle_fast(Rn)


# ------------------------------------------------------------------------------ 4. sensors
@_njit()
def _so3_exp(wx, wy, wz, S):
    """exp([w]×) by Rodrigues' formula into S (3, 3) (`geometry.so3_exp_scalar`)."""
    th2 = wx * wx + wy * wy + wz * wz
    if th2 < 1e-16:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    S[0, 0] = 1.0 - b * (wy * wy + wz * wz)
    S[0, 1] = b * wx * wy - a * wz
    S[0, 2] = b * wx * wz + a * wy
    S[1, 0] = b * wx * wy + a * wz
    S[1, 1] = 1.0 - b * (wx * wx + wz * wz)
    S[1, 2] = b * wy * wz - a * wx
    S[2, 0] = b * wx * wz - a * wy
    S[2, 1] = b * wy * wz + a * wx
    S[2, 2] = 1.0 - b * (wx * wx + wy * wy)


@_njit()
def tracker_rows(pos, R, distortion, bias, mount, g5, g6, w5, w6, a, bw, slow, jitter, sigma5, sigma6, out):
    """The EM tracker's arithmetic for one reading per row (`sensors.EMTracker.measure` and
    `sensors.NoiseModel`): the distorted, biased position, the Gauss–Markov errors, the 5-DOF
    axis rotated by its noise about the coil's x/y, the 6-DOF frame rotated by its noise.

    pos (b, 3) m, R (b, 3, 3): the (delayed) true coil poses; distortion (b, 3, 3), bias
    (b, 3) m; mount (3, 3) (`sensors.coil_mount`) or a (0, 0) array for none; g5 (b, 5), g6
    (b, 6): the slow errors, updated in place; w5 (b, 10), w6 (b, 12): this period's white
    draws; a, bw, slow, jitter, sigma5 (5,), sigma6 (6,): `NoiseModel`'s constants. Writes
    out (b, 18): per row p5 (m), axis5 (unit), p6 (m) and R6 row-major (`split_readings`)."""
    b = len(pos)
    Rc, S, seen, ax, R6 = np.empty((3, 3)), np.empty((3, 3)), np.empty(3), np.empty(3), np.empty((3, 3))
    e5, e6 = np.empty(5), np.empty(6)
    mounted = mount.shape[0] == 3
    for r in range(b):
        mv3(distortion[r], pos[r, 0], pos[r, 1], pos[r, 2], seen)
        for i in range(3):
            seen[i] = seen[i] + bias[r, i]
        for i in range(5):
            g = a * g5[r, i] + bw * w5[r, i]
            g5[r, i] = g
            e5[i] = sigma5[i] * (slow * g + jitter * w5[r, 5 + i])
        for i in range(6):
            g = a * g6[r, i] + bw * w6[r, i]
            g6[r, i] = g
            e6[i] = sigma6[i] * (slow * g + jitter * w6[r, 6 + i])
        if mounted:
            mm3(R[r], mount, Rc)
        else:
            Rc[:, :] = R[r]
        # axis noise: a rotation about an axis perpendicular to η (coil x/y): w = Rc[:, 0]·n_x + Rc[:, 1]·n_y
        nx, ny = e5[3], e5[4]
        _so3_exp(Rc[0, 0] * nx + Rc[0, 1] * ny, Rc[1, 0] * nx + Rc[1, 1] * ny, Rc[2, 0] * nx + Rc[2, 1] * ny, S)
        mv3(S, Rc[0, 2], Rc[1, 2], Rc[2, 2], ax)
        norm = math.sqrt(ax[0] * ax[0] + ax[1] * ax[1] + ax[2] * ax[2])
        for i in range(3):
            out[r, i] = seen[i] + e5[i]
            out[r, 3 + i] = ax[i] / norm
            out[r, 6 + i] = seen[i] + e6[i]
        _so3_exp(e6[3], e6[4], e6[5], S)
        mm3(Rc, S, R6)
        for i in range(3):
            for j in range(3):
                out[r, 9 + 3 * i + j] = R6[i, j]


def split_readings(out):
    """`tracker_rows`'s out (b, 18) as views: p5 (b, 3), axis5 (b, 3), p6 (b, 3), R6 (b, 3, 3)."""
    return out[:, 0:3], out[:, 3:6], out[:, 6:9], out[:, 9:18].reshape(len(out), 3, 3)
