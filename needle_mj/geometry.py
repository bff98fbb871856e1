"""Rotations, the swing–twist roll of docs/conventions.md, and the exact SE(3) step of the bevel-tip
unicycle (Webster et al. 2006).

Conventions: rotation matrices act on column vectors and map tip-frame coordinates to the
insertion (world) frame. Quaternions are MuJoCo's (w, x, y, z).

Naming, one rule for every function here (docs/conventions.md "Scalar, batched and compiled"):
- `f`: numpy, over any leading batch axes (one value is the batch of none). The reference.
- `f_scalar`: one value in Python floats and `math`, only where an estimator's per-sample hot
  path needs it and numpy's per-call overhead would dominate (the measurement is in
  docs/conventions.md); `twist_angle_scalar` is the compiled kernel's.
- The control period's own arithmetic is not here: `needle_mj.kernels` compiles it over rows.
tests/needle_mj/test_geometry.py checks each `_scalar` against its `f`.
"""

from __future__ import annotations

import math

import numpy as np

from needle_mj.kernels import twist_angle_fast

E_Z = np.array([0.0, 0.0, 1.0])


def hat(w: np.ndarray) -> np.ndarray:
    """Skew matrix [w]× of a 3-vector (or a batch (..., 3) → (..., 3, 3))."""
    w = np.asarray(w, dtype=float)
    z = np.zeros(w.shape[:-1])
    return np.stack(
        [
            np.stack([z, -w[..., 2], w[..., 1]], -1),
            np.stack([w[..., 2], z, -w[..., 0]], -1),
            np.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def rot_z(theta: np.ndarray | float) -> np.ndarray:
    """Rz(θ), batched over θ."""
    c, s = np.cos(theta), np.sin(theta)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def so3_exp(w: np.ndarray) -> np.ndarray:
    """exp([w]×) by Rodrigues' formula, batched over (..., 3)."""
    w = np.asarray(w, dtype=float)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = hat(w)
    small = th < 1e-8
    th_s = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(th_s) / th_s)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(th_s)) / th_s**2)
    return np.eye(3) + a * K + b * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of R (inverse of `so3_exp`), batched; valid away from angle π."""
    R = np.asarray(R, dtype=float)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(cos)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    small = th < 1e-8
    f = np.where(small, 0.5 + th**2 / 12.0, th / (2.0 * np.sin(np.where(small, 1.0, th))))
    return f[..., None] * v


def se3_exp(v: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """exp of the body twist (v, w) held for unit time: returns (R, p) with p = V·v.

    Batched over (..., 3). The closed form avoids a generic matrix exponential.
    """
    v = np.asarray(v, dtype=float)
    w = np.asarray(w, dtype=float)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = hat(w)
    K2 = K @ K
    small = th < 1e-6
    th_s = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(th_s) / th_s)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(th_s)) / th_s**2)
    c = np.where(small, 1.0 / 6.0 - th**2 / 120.0, (th_s - np.sin(th_s)) / th_s**3)
    R = np.eye(3) + a * K + b * K2
    V = np.eye(3) + b * K + c * K2
    return R, (V @ v[..., None])[..., 0]


def unicycle_step(
    R: np.ndarray, p: np.ndarray, u1: np.ndarray | float, u2: np.ndarray | float,
    kappa: np.ndarray | float, dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """One exact step of the bevel-tip unicycle g_{k+1} = g_k·exp(ξ̂·dt).

    Body twist ξ: v = (0, 0, u1), ω = (κ·u1, 0, u2). With u2 = 0 the tip moves on a circle of
    radius 1/κ whose centre is at (0, −1/κ, 0) in the tip frame: it curves toward −y.

    Shapes: R (..., 3, 3), p (..., 3); u1 [m/s], u2 [rad/s], κ [1/m] broadcast over the batch.
    """
    u1 = np.asarray(u1, dtype=float)
    u2 = np.asarray(u2, dtype=float)
    kappa = np.asarray(kappa, dtype=float)
    z = np.zeros(np.broadcast(u1, u2, kappa).shape)
    v = np.stack([z, z, z + u1 * dt], -1)
    w = np.stack([z + kappa * u1 * dt, z, z + u2 * dt], -1)
    dR, dp = se3_exp(v, w)
    return R @ dR, p + (R @ dp[..., None])[..., 0]


def twist_angle_scalar(R: np.ndarray) -> float:
    """Scalar `twist_angle`: θ = 2·atan2(q_z, q_w) of R's quaternion (`kernels.twist_angle_fast`,
    the period's own). For R = S(η)·Rz(θ) the swing quaternion has no z part, so the product's
    z/w ratio is tan(θ/2). Near a half turn (w ≤ `kernels.HALF_TURN_W`) the ratio is rounding noise
    (errors up to 2 rad were seen at θ = π exactly), and `twist_angle` answers."""
    raw = twist_angle_fast(R)
    return raw if raw == raw else float(twist_angle(R[None])[0])


def unwrap_next(prev: np.ndarray, raw: np.ndarray) -> np.ndarray:
    """The unwrapped angle nearest to `prev` that equals `raw` modulo 2π, elementwise; the bits
    of `unwrap_next_scalar` (floor is exact, the rest elementwise IEEE arithmetic)."""
    d = np.asarray(raw, dtype=float) - prev
    return prev + (d - 2.0 * math.pi * np.floor((d + math.pi) / (2.0 * math.pi)))


def swing(eta: np.ndarray) -> np.ndarray:
    """S(η): the minimal rotation taking e_z to the unit vector η (batched (..., 3))."""
    eta = np.asarray(eta, dtype=float)
    eta = eta / np.linalg.norm(eta, axis=-1, keepdims=True)
    axis = np.cross(E_Z, eta)
    s = np.linalg.norm(axis, axis=-1)
    c = eta[..., 2]
    ang = np.arctan2(s, c)
    unit = axis / np.where(s > 1e-12, s, 1.0)[..., None]
    # η = −e_z: every half turn about an axis in the x–y plane is minimal, and the cross
    # product gives none (it gave the identity, whose heading is +e_z); take e_x, as
    # `frame_with_z` does (diag(1, −1, −1))
    unit = np.where(((s <= 1e-12) & (c < 0))[..., None], np.array([1.0, 0.0, 0.0]), unit)
    return so3_exp(unit * ang[..., None])


def frame_with_z(z: np.ndarray) -> np.ndarray:
    """A rotation whose third column is the unit vector z (any completion): S(z), batched over
    (..., 3); a half turn about e_x, diag(1, −1, −1), within 1e-6 of z = −e_z."""
    z = np.asarray(z, dtype=float)
    flat = z.reshape(-1, 3)
    out = swing(flat)
    out[flat[:, 2] <= -0.999999] = np.diag([1.0, -1.0, -1.0])
    return out.reshape(z.shape[:-1] + (3, 3))


def heading(R: np.ndarray) -> np.ndarray:
    """η = R·e_z, the sensor axis (batched)."""
    return np.asarray(R)[..., :, 2]


def twist_angle(R: np.ndarray) -> np.ndarray:
    """θ of the swing–twist decomposition R = S(η)·Rz(θ), wrapped to (−π, π].

    With S(η)ᵀR = Rz(θ): θ = atan2(M[1,0], M[0,0]) for M = S(η)ᵀR. Singular only at
    η = −e_z (a needle pointing straight back), which never happens in an insertion.
    """
    R = np.asarray(R, dtype=float)
    M = np.swapaxes(swing(heading(R)), -1, -2) @ R
    th = np.arctan2(M[..., 1, 0], M[..., 0, 0])
    return th + 2.0 * np.pi * (th <= -np.pi)  # atan2(−0, −1) = −π: keep the documented (−π, π]


def relative_roll(quat_wxyz: np.ndarray) -> np.ndarray:
    """The roll a 6-DOF tracker reports over one insertion: θ_k = twist_angle(R_0ᵀ·R_k) of the
    readings (T, 4) (w, x, y, z) relative to the first one, unwrapped along k, so θ_0 = 0.

    This is how a real recording's `roll` column is made (needle_mj.experiments.realdata.importing), so
    a simulated dataset's sensor6_quat_* give, through it, the label a real recording carries
    (the tracker's latency and noise included). A fixed tracker frame G (readings G·R_k)
    cancels exactly, and so does a coil mounting roll Rz(δ) (readings R_k·Rz(δ)): R_0ᵀR_k is
    then conjugated by Rz(δ), which keeps its quaternion's w and z, hence its twist. Dropped
    samples are not special: the reading held (simulator) or interpolated (importer) there is
    used as it is, as the importer does.
    """
    R = quat_to_mat(np.asarray(quat_wxyz, dtype=float))
    return np.unwrap(twist_angle(R[0].T @ R))


def from_swing_twist(eta: np.ndarray, theta: np.ndarray | float) -> np.ndarray:
    """R̃ = S(η)·Rz(θ): the full orientation rebuilt from a heading and a roll."""
    return swing(eta) @ rot_z(theta)


def from_swing_twist_scalar(eta: np.ndarray, theta: float) -> np.ndarray:
    """Scalar `from_swing_twist`: R̃ = S(η)·Rz(θ) for one unit axis η with η_z > −1, in closed
    form: S(η) = [[1 − ηx²/(1+ηz), −ηxηy/(1+ηz), ηx], [−ηxηy/(1+ηz), 1 − ηy²/(1+ηz), ηy],
    [−ηx, −ηy, ηz]]."""
    ex, ey, ez = float(eta[0]), float(eta[1]), float(eta[2])
    if ez <= -1.0 + 1e-12:  # straight back: the closed form divides by 0; `swing`'s half turn about e_x
        return from_swing_twist(eta, theta)
    k = 1.0 / (1.0 + ez)
    s00, s01, s11 = 1.0 - ex * ex * k, -ex * ey * k, 1.0 - ey * ey * k
    c, s = math.cos(theta), math.sin(theta)
    return np.array(
        [
            [s00 * c + s01 * s, s01 * c - s00 * s, ex],
            [s01 * c + s11 * s, s11 * c - s01 * s, ey],
            [-ex * c - ey * s, -ey * c + ex * s, ez],
        ]
    )


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap to (−π, π]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)


def wrap_angle_scalar(a: float) -> float:
    """Scalar `wrap_angle` (Python's float % is numpy's floor-mod, so the bits agree)."""
    return math.pi - (math.pi - a) % (2.0 * math.pi)


def unwrap_next_scalar(prev: float, raw: float) -> float:
    """Scalar `unwrap_next`."""
    d = raw - prev
    return prev + (d - 2.0 * math.pi * math.floor((d + math.pi) / (2.0 * math.pi)))


def angular_error(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """Ω = arccos((tr(R̃ᵀR) − 1)/2) in rad, batched."""
    M = np.swapaxes(np.asarray(R_est), -1, -2) @ np.asarray(R_true)
    cos = (np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix → unit quaternion (w, x, y, z) with w ≥ 0, batched.

    Shepperd's method, vectorised: each matrix uses the branch of its largest of
    (trace, R00, R11, R22), which keeps the square root well conditioned. Branch b's
    component b is s/4 with s = 2·√(its diagonal term), the others a sum or difference of
    two off-diagonal entries over s. All four branches share those six numerators, so they
    are formed once and each row picks its branch's (a few array calls whatever the mix of
    branches, which is what the per-period link frames of the lung cost).
    """
    R = np.asarray(R, dtype=float)
    shape = R.shape[:-2]
    m = R.reshape(-1, 3, 3)
    n = m.shape[0]
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    # (columns written into np.empty rather than np.stack: the same values, fewer Python calls)
    cand = np.empty((n, 4))
    cand[:, 0] = tr = m00 + m11 + m22
    cand[:, 1], cand[:, 2], cand[:, 3] = m00, m11, m22
    branch = np.argmax(cand, 1)
    diag = np.empty((n, 4))
    diag[:, 0] = tr + 1.0
    diag[:, 1] = 1.0 + m00 - m11 - m22
    diag[:, 2] = 1.0 + m11 - m00 - m22
    diag[:, 3] = 1.0 + m22 - m00 - m11
    rows = np.arange(n)
    s = 2.0 * np.sqrt(np.maximum(diag[rows, branch], 1e-300))
    num = np.empty((n, 6))  # 0 = m21 − m12, 1 = m02 − m20, 2 = m10 − m01, 3 = m01 + m10, 4 = m02 + m20, 5 = m12 + m21
    num[:, 0] = m[:, 2, 1] - m[:, 1, 2]
    num[:, 1] = m[:, 0, 2] - m[:, 2, 0]
    num[:, 2] = m[:, 1, 0] - m[:, 0, 1]
    num[:, 3] = m[:, 0, 1] + m[:, 1, 0]
    num[:, 4] = m[:, 0, 2] + m[:, 2, 0]
    num[:, 5] = m[:, 1, 2] + m[:, 2, 1]
    q = num[rows[:, None], _SHEPPERD[branch]] / s[:, None]
    q[rows, branch] = 0.25 * s
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.sqrt(np.add.reduce(q * q, axis=1, keepdims=True))  # np.linalg.norm's own arithmetic, without its wrapper
    return q.reshape(shape + (4,))


_SHEPPERD = np.array([[0, 0, 1, 2], [0, 0, 3, 4], [1, 3, 0, 5], [2, 4, 5, 0]])
"""For each branch of `mat_to_quat`, the numerator of every quaternion component (the
branch's own component, s/4, is overwritten)."""


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) → rotation matrix, batched."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
