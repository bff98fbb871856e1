"""The model-based baseline: an error-state Extended Kalman Filter on SE(3), built on filterpy.

This is the paper's EKF (Emerson et al. 2020, "the EKF had knowledge of the same measured
5-DOF position and axis ... and the control input velocities applied at the actuators"):
the bevel-tip unicycle of Webster et al. 2006 with the tip roll rate taken as the actuator
roll rate, u2 = u_α. It has no torsion model, so it is blind to the wind-up lag; it can only
pull its roll back from how the measured heading and position evolve (Tully et al.: the full
state is observable under steering).

State and chart
---------------
Nominal state: the tip pose (R̂, p̂); R̂ (3, 3) maps tip-frame vectors to the insertion
frame, p̂ (3,) m. Error state δ = (δp, δφ) ∈ R⁶ with covariance P (6, 6):

    p = p̂ + δp        (δp in the insertion frame, m)
    R = R̂·Exp(δφ)     (δφ a rotation vector in the tip frame, rad)

so δφ_z is the roll error and (δφ_x, δφ_y) the heading error. The orientation never passes
through Euler angles; the chart is re-centred after every update (the error is injected
into the nominal state and reset to zero, with the reset Jacobian G = blkdiag(I, I − ½[δφ]×)).

Propagation (one control period dt with u1 = u_insert m/s and u2 = u_roll rad/s held)
-------------------------------------------------------------------------------------
    (dR, dp) = exp of the body twist v = (0, 0, u1), ω = (κ·u1, 0, u2) over dt (exact)
    R̂' = R̂·dR,  p̂' = p̂ + R̂·dp
    F  = [[I, −R̂·[dp]×], [0, dRᵀ]]
    P' = F·P·Fᵀ + Q,   Q = diag(q_pos·Δs·I₃, q_bend·Δs, q_bend·Δs, q_roll·|Δα|)

with Δs = |u1|·dt the inserted length and |Δα| = |u2|·dt the actuator rotation over the
period. The noise is scaled by the motion that causes it: curvature and path errors grow
with insertion, the unmodelled torsion with how far the base has turned; a needle at rest
accrues none. filterpy 2.0's `ExtendedKalmanFilter.predict()` is linear, so this module
propagates (R̂, p̂, P) itself and hands the update to filterpy (TOOLING.md).

Measurement (the 5-DOF reading)
-------------------------------
z = (p_meas − p̂, r) ∈ R⁵, where r is the measured axis in the predicted tip frame,
v = R̂ᵀ·η_meas, written in the tangent plane at e_z by the log map of the sphere:
r = ψ·(v_x, v_y)/‖(v_x, v_y)‖ with ψ = atan2(‖(v_x, v_y)‖, v_z). To first order
r = (δφ_y, −δφ_x), so h(δ) = H·δ with H = [[I₃, 0], [0, (0 1 0; −1 0 0)]].

R = diag(σ_p²·I₃, σ_a²·I₂) from the sensor model (`needle_mj.sensors.EMTracker`): the
3-D position RMS spread over three axes, σ_p = rms_p/√3, and the total axis-angle RMS over
the two tilt axes, σ_a = rms_a/√2. Aurora 5-DOF defaults (DESIGN.md, constants.py):
rms_p = 0.7 mm, rms_a = 0.2° → σ_p = 0.404 mm, σ_a = 2.47e-3 rad. A dataset's own sensor
parameters (its manifest) replace these when present. A noise-free sensor gets the floors
1e-6 m and 1e-6 rad so that S stays invertible. R treats the error as white, as the paper's
EKF does. Where the sensor's error is mostly slow (the simulator's `SensorParams`
`jitter_fraction` / `error_correlation_time_s`: a Gauss–Markov field error), consecutive
readings are not independent and a white-R filter is overconfident; the Q tuning on
training data absorbs part of that, and the NEES test checks consistency against white
errors, the case the model states. Sensor-error states would be the fix, beyond this baseline.

Curvature κ
-----------
κ is not estimated: it is the tissue's *nominal* mean curvature, a property the user of
an EKF knows from calibration (gelatin 5.0 /m). The CLI takes it from the dataset's
manifest (params.tissue.curvature.mean_per_m) or `--kappa-per-m`; the closed-loop runner
passes the tissue preset's value (`make_estimator("ekf", kappa_per_m=...)`).

Q and how it was chosen
-----------------------
Q has three free values: q_roll (rad² per rad of actuator rotation), q_bend (rad² per m
inserted) and q_pos (m² per m inserted). They are tuned on *training* insertions only by
`tune`: a full grid search (`TUNING_GRID`, 10 × 5 × 3 points) that minimises the pooled
RMSE of (sin θ̃, cos θ̃) (the `score` metric) over every sample of the training insertions,
with the innovation negative log-likelihood recorded beside it. R, κ and P0 are not tuned.
`needle-mj train` runs this on the LSTM's training split of its dataset (never the
validation split, never a test set) and writes the whole search to MODEL/ekf.json, which
`make_estimator("ekf", model_dir=MODEL)` and `score ekf --model-dir MODEL` load.

`DEFAULT_Q` (used without a model directory) came from that procedure on the training
split (240 insertions, 123 548 samples) of the 270-insertion closed-loop gelatin set
(`needle-mj generate --tissue gelatin --insertions 270 --seed 0`; `needle-mj train ...
--seed 0`), κ = 5.0 /m from its manifest:

    q_roll (rad²/rad)   0      1e-3   1e-2   0.03   0.1    0.3    1      3      10
    best training RMSE  0.601  0.537  0.473  0.430  0.381  0.353  0.380  0.504  0.758

(rigid, θ̃ = α, on the same insertions: 0.610). q_bend and q_pos end at their grid
floors (1e-7 rad²/m, 1e-10 m²/m) where the objective is flat: q_bend 1e-7 → 1e-5 changes it
by 0.1 %. The innovation negative log-likelihood, recorded beside it, ranks the grid much
the same way (its best, q_roll = 1, is 0.001 nats per sample better than q_roll = 0.3 and
0.57 better than q_roll = 0); the objective is the RMSE because that is the task's metric.

Initial covariance: position σ_p, heading σ_a (the first reading's noise), roll 0.05 rad
(an insertion starts with the tip roll equal to the actuator's, θ0 = α0).

Shapes: the pure functions take a leading batch dimension (n insertions) or none; the
stateful `EKFEstimator` uses filterpy for the update, `EKFBatch` the vectorised functions
(they agree to rounding; tests/estimation/test_ekf.py).
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from estimation.base import BatchEstimator, Estimate, Estimator, Measurement
from needle_mj import constants as C
from needle_mj.geometry import unicycle_increment, hat, rot_z, se3_exp, so3_exp, so3_exp_fast, swing, twist_angle_fast, unwrap_next

DIM_X = 6
DIM_Z = 5

H = np.zeros((DIM_Z, DIM_X))
H[0:3, 0:3] = np.eye(3)
H[3, 4] = 1.0   # r_x ≈ +δφ_y
H[4, 3] = -1.0  # r_y ≈ −δφ_x
"""Measurement Jacobian of h(δ) = (δp, r) at δ = 0 (constant in this chart)."""

POSITION_STD_FLOOR_M = 1e-6
AXIS_STD_FLOOR_RAD = 1e-6

DEFAULT_Q: dict[str, float] = {
    "q_roll_rad2_per_rad": 0.3,
    "q_bend_rad2_per_m": 1e-7,
    "q_pos_m2_per_m": 1e-10,
}
"""Process noise defaults (see "Q and how it was chosen" above)."""

TUNING_GRID: dict[str, tuple[float, ...]] = {
    "q_roll_rad2_per_rad": (0.0, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1, 3e-1, 1.0, 3.0, 10.0),
    "q_bend_rad2_per_m": (1e-7, 1e-6, 1e-5, 1e-4, 1e-3),
    "q_pos_m2_per_m": (1e-10, 1e-9, 1e-8),
}
"""The log-grid `tune` searches (every combination)."""

EKF_SCHEMA = "needle-mj/ekf/1"


class EKFParams(BaseModel):
    """Everything the EKF needs besides the measurements. SI units, frozen."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kappa_per_m: float = Field(default=5.0, gt=0, allow_inf_nan=False)
    """Nominal path curvature κ of the tissue (1/m); gelatin preset mean by default."""
    position_std_m: float = Field(default=C.AURORA_5DOF_POSITION_RMS_M / math.sqrt(3.0), gt=0, allow_inf_nan=False)
    """Per-axis standard deviation of the sensed position (m)."""
    axis_std_rad: float = Field(default=C.AURORA_5DOF_ANGLE_RMS_RAD / math.sqrt(2.0), gt=0, allow_inf_nan=False)
    """Per-tilt-axis standard deviation of the sensed axis (rad)."""
    q_roll_rad2_per_rad: float = Field(default=DEFAULT_Q["q_roll_rad2_per_rad"], ge=0, allow_inf_nan=False)
    q_bend_rad2_per_m: float = Field(default=DEFAULT_Q["q_bend_rad2_per_m"], ge=0, allow_inf_nan=False)
    q_pos_m2_per_m: float = Field(default=DEFAULT_Q["q_pos_m2_per_m"], ge=0, allow_inf_nan=False)
    init_roll_std_rad: float = Field(default=0.05, gt=0, allow_inf_nan=False)

    @classmethod
    def from_sensor(
        cls, position_rms_m: float = C.AURORA_5DOF_POSITION_RMS_M, angle_rms_rad: float = C.AURORA_5DOF_ANGLE_RMS_RAD,
        **values: Any,
    ) -> "EKFParams":
        """R from a 5-DOF sensor's RMS figures (3-D position RMS, total axis-angle RMS)."""
        return cls(
            position_std_m=max(position_rms_m / math.sqrt(3.0), POSITION_STD_FLOOR_M),
            axis_std_rad=max(angle_rms_rad / math.sqrt(2.0), AXIS_STD_FLOOR_RAD),
            **values,
        )

    def measurement_cov(self) -> np.ndarray:
        """R (5, 5): position (m²) then the two axis-tangent components (rad²)."""
        return np.diag([self.position_std_m**2] * 3 + [self.axis_std_rad**2] * 2)

    def initial_cov(self) -> np.ndarray:
        """P0 (6, 6) over (δp, δφ)."""
        return np.diag([self.position_std_m**2] * 3 + [self.axis_std_rad**2] * 2 + [self.init_roll_std_rad**2])


def load_params(path: str | Path) -> tuple[EKFParams, dict[str, Any]]:
    """Read an `ekf.json` written by `tune`/`needle-mj train`: (params, the whole record)."""
    p = Path(path)
    try:
        rec = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"cannot read EKF parameters {p}: {err}") from None
    if not isinstance(rec, dict) or rec.get("schema_version") != EKF_SCHEMA or "params" not in rec:
        raise ValueError(f"{p} is not an EKF parameter file (schema_version {EKF_SCHEMA!r} with 'params')")
    try:
        return EKFParams(**rec["params"]), rec
    except (ValidationError, TypeError) as err:
        msg = err.errors()[0]["msg"] if isinstance(err, ValidationError) else str(err)
        raise ValueError(f"{p}: invalid EKF parameters: {msg}") from None


# ------------------------------------------------------------------------ pure functions
def process_noise(u_insert: np.ndarray | float, u_roll: np.ndarray | float, dt: np.ndarray | float,
                  params: EKFParams, q: tuple | None = None) -> np.ndarray:
    """Diagonal of Q (..., 6) for one period: see the module docstring.

    q = (q_roll, q_bend, q_pos), each broadcastable to the batch, overrides the params' values
    per filter (used by `tune` to run a whole grid at once)."""
    q_roll, q_bend, q_pos = q if q is not None else (
        params.q_roll_rad2_per_rad, params.q_bend_rad2_per_m, params.q_pos_m2_per_m)
    ds = np.abs(np.asarray(u_insert, dtype=float)) * dt
    da = np.abs(np.asarray(u_roll, dtype=float)) * dt
    ds, da = np.broadcast_arrays(ds, da)
    qp = q_pos * ds
    qb = q_bend * ds
    return np.stack([qp, qp, qp, qb, qb, q_roll * da], -1)


def predict(R: np.ndarray, p: np.ndarray, P: np.ndarray, u_insert, u_roll, dt, params: EKFParams,
            kappa_per_m=None, q: tuple | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Propagate the nominal pose exactly and the error covariance to first order.

    R (..., 3, 3), p (..., 3) m, P (..., 6, 6); u_insert (...,) m/s, u_roll (...,) rad/s,
    dt (...,) s, kappa_per_m (...,) 1/m (default params.kappa_per_m); q per-filter process
    noise (see `process_noise`). Returns (R', p', P').
    """
    u1 = np.asarray(u_insert, dtype=float)
    u2 = np.asarray(u_roll, dtype=float)
    dt = np.asarray(dt, dtype=float)
    kap = params.kappa_per_m if kappa_per_m is None else np.asarray(kappa_per_m, dtype=float)
    u1, u2, dt = np.broadcast_arrays(u1, u2, dt)
    z = np.zeros(u1.shape)
    dR, dp = se3_exp(np.stack([z, z, u1 * dt], -1), np.stack([kap * u1 * dt, z, u2 * dt], -1))
    R_new = R @ dR
    p_new = p + (R @ dp[..., None])[..., 0]
    F = np.zeros(u1.shape + (6, 6))
    F[..., 0:3, 0:3] = np.eye(3)
    F[..., 0:3, 3:6] = -R @ hat(dp)
    F[..., 3:6, 3:6] = np.swapaxes(dR, -1, -2)
    qd = process_noise(u1, u2, dt, params, q)
    P_new = F @ P @ np.swapaxes(F, -1, -2)
    P_new[..., range(6), range(6)] += qd
    return R_new, p_new, P_new


def axis_tangent(R: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """r (..., 2): the measured axis (..., 3) in the tangent plane of the predicted tip frame
    R (..., 3, 3) at e_z, by the log map of the sphere (exact, not a projection)."""
    v = (np.swapaxes(R, -1, -2) @ np.asarray(axis, dtype=float)[..., None])[..., 0]
    s = np.hypot(v[..., 0], v[..., 1])
    psi = np.arctan2(s, v[..., 2])
    f = np.where(s > 1e-12, psi / np.where(s > 1e-12, s, 1.0), 1.0)
    return v[..., :2] * f[..., None]


def innovation(R: np.ndarray, p: np.ndarray, z_position: np.ndarray, z_axis: np.ndarray) -> np.ndarray:
    """y (..., 5) = z − h(0): position residual (insertion frame, m) and axis tangent (rad)."""
    return np.concatenate([np.asarray(z_position, dtype=float) - p, axis_tangent(R, z_axis)], -1)


def inject(R: np.ndarray, p: np.ndarray, P: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Move the nominal state by the estimated error δ (..., 6) and re-centre P on it."""
    R_new = R @ so3_exp(delta[..., 3:6])
    p_new = p + delta[..., 0:3]
    G = np.zeros(delta.shape[:-1] + (6, 6))
    G[..., range(6), range(6)] = 1.0
    G[..., 3:6, 3:6] -= 0.5 * hat(delta[..., 3:6])
    return R_new, p_new, G @ P @ np.swapaxes(G, -1, -2)


def update(R: np.ndarray, p: np.ndarray, P: np.ndarray, z_position: np.ndarray, z_axis: np.ndarray,
           params: EKFParams, valid: np.ndarray | bool = True):
    """Kalman update with the 5-DOF reading, batched: Joseph form, as filterpy does.

    Returns (R', p', P', y (..., 5), S (..., 5, 5), log_likelihood (...,)). Where `valid`
    is False (a sensor dropout) nothing changes and the log-likelihood is 0.
    """
    Rm = params.measurement_cov()
    y = innovation(R, p, z_position, z_axis)
    PHt = P @ H.T
    S = H @ PHt + Rm
    K = np.swapaxes(np.linalg.solve(S, np.swapaxes(PHt, -1, -2)), -1, -2)  # P Hᵀ S⁻¹ (S symmetric)
    v = np.asarray(valid, dtype=bool)
    K = K * v[..., None, None]
    delta = (K @ y[..., None])[..., 0]
    IKH = np.eye(DIM_X) - K @ H
    P_post = IKH @ P @ np.swapaxes(IKH, -1, -2) + K @ Rm @ np.swapaxes(K, -1, -2)
    maha = (y[..., None, :] @ np.linalg.solve(S, y[..., None]))[..., 0, 0]
    _, logdet = np.linalg.slogdet(S)
    loglik = np.where(v, -0.5 * (maha + logdet + DIM_Z * math.log(2.0 * math.pi)), 0.0)
    R_new, p_new, P_new = inject(R, p, P_post, delta)
    return R_new, p_new, P_new, y, S, loglik


def error_state(R_est: np.ndarray, p_est: np.ndarray, R_true: np.ndarray, p_true: np.ndarray) -> np.ndarray:
    """The true error δ (..., 6) in the filter's chart: (p − p̂, Log(R̂ᵀR))."""
    from needle_mj.geometry import so3_log

    return np.concatenate([p_true - p_est, so3_log(np.swapaxes(R_est, -1, -2) @ R_true)], -1)


def roll_of(R: np.ndarray) -> np.ndarray:
    """Swing–twist roll θ of R (..., 3, 3), wrapped: 2·atan2(q_z, q_w) written in R's entries
    (4w·z = R10 − R01, 4w² = 1 + tr R; a common factor of either sign changes 2·atan2 by 2π)."""
    return 2.0 * np.arctan2(R[..., 1, 0] - R[..., 0, 1], 1.0 + R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2])


def initial_state(position: np.ndarray, axis: np.ndarray, alpha, params: EKFParams):
    """(R̂0, p̂0, P0) from the first reading: heading from the sensed axis, roll θ0 = α0."""
    R0 = swing(np.asarray(axis, dtype=float)) @ rot_z(np.asarray(alpha, dtype=float))
    p0 = np.array(position, dtype=float)
    P0 = np.broadcast_to(params.initial_cov(), p0.shape[:-1] + (6, 6)).copy()
    return R0, p0, P0


# ------------------------------------------------------------------------ stateful filter
def _h_jacobian(x: np.ndarray) -> np.ndarray:
    return H


def _hx(x: np.ndarray) -> np.ndarray:
    return H @ x


class EKFEstimator(Estimator):
    """The EKF behind the estimator interface; filterpy's `ExtendedKalmanFilter` does the update.

    Attributes after each call: `R` (3, 3), `p` (3,) m, `P` (6, 6) over (δp, δφ), `kf` (the
    filterpy object: its `y`, `S`, `K`, `log_likelihood` describe the last update).
    """

    name = "ekf"

    def __init__(self, params: EKFParams | None = None):
        self.params = params or EKFParams()
        self._Rm = self.params.measurement_cov()
        self._F = np.eye(DIM_X)  # work buffers: only their off-identity blocks change
        self._G = np.eye(DIM_X)
        self.kf: ExtendedKalmanFilter | None = None

    def reset(self, m: Measurement) -> Estimate:
        p = self.params
        self.R, self.p, self.P = initial_state(m.position, m.axis, m.alpha, p)
        kf = ExtendedKalmanFilter(dim_x=DIM_X, dim_z=DIM_Z)
        kf.x = np.zeros(DIM_X)
        kf.R = self._Rm.copy()
        kf.P = self.P.copy()
        self.kf = kf
        self._theta = unwrap_next(float(m.alpha), twist_angle_fast(self.R))
        return Estimate(self._theta, self.p.copy(), self.R.copy())

    def _predict(self, u_insert: float, u_roll: float, dt: float) -> None:
        # Scalar fast path of `predict` (the same maths, tests check it): Python floats for the
        # twist exponential and one numpy array per matrix, because at 6×6 the cost is the
        # number of numpy calls, not the arithmetic (the ≤ 100 µs per-update budget).
        pr = self.params
        dR, dp = unicycle_increment(u_insert, u_roll, pr.kappa_per_m, dt)
        dpx, dpy, dpz = dp.tolist()
        R = self.R
        F = self._F
        F[0:3, 3:6] = R @ np.array((0.0, dpz, -dpy, -dpz, 0.0, dpx, dpy, -dpx, 0.0)).reshape(3, 3)  # −R·[dp]×
        F[3:6, 3:6] = dR.T
        P = F @ self.P @ F.T
        ds, da = abs(u_insert) * dt, abs(u_roll) * dt
        qp, qb = pr.q_pos_m2_per_m * ds, pr.q_bend_rad2_per_m * ds
        P.flat[::7] += (qp, qp, qp, qb, qb, pr.q_roll_rad2_per_rad * da)  # the diagonal of the 6×6
        self.p = self.p + R @ np.array((dpx, dpy, dpz))
        self.R = R @ dR
        self.P = P

    def _correct(self, position: np.ndarray, axis: np.ndarray) -> None:
        R = self.R
        vx, vy, vz = (R.T @ axis).tolist()
        s = math.hypot(vx, vy)
        f = math.atan2(s, vz) / s if s > 1e-12 else 1.0
        px, py, pz = self.p.tolist()
        qx, qy, qz = position.tolist()
        z = np.array((qx - px, qy - py, qz - pz, vx * f, vy * f))
        kf = self.kf
        kf.x = np.zeros(DIM_X)  # the error state is re-centred after every update
        kf.P = self.P
        kf.update(z, _h_jacobian, _hx)
        d0, d1, d2, d3, d4, d5 = kf.x.tolist()
        self.p = np.array((px + d0, py + d1, pz + d2))
        self.R = R @ so3_exp_fast(d3, d4, d5)
        G = self._G
        G[3:6, 3:6] = np.array((1.0, 0.5 * d5, -0.5 * d4, -0.5 * d5, 1.0, 0.5 * d3, 0.5 * d4, -0.5 * d3, 1.0)).reshape(3, 3)
        self.P = G @ kf.P @ G.T

    def update(self, m: Measurement) -> Estimate:
        if self.kf is None:
            raise RuntimeError("call reset() with the first measurement before update()")
        self._predict(float(m.u_insert), float(m.u_roll), float(m.dt))
        if m.valid:
            self._correct(np.asarray(m.position, dtype=float), np.asarray(m.axis, dtype=float))
        self._theta = unwrap_next(self._theta, twist_angle_fast(self.R))
        return Estimate(self._theta, self.p.copy(), self.R.copy())

    def batch(self, n: int) -> "EKFBatch":
        return EKFBatch(self.params, n)


class EKFBatch(BatchEstimator):
    """n independent EKFs stepped in lockstep with the vectorised pure functions."""

    def __init__(self, params: EKFParams, n: int):
        self.params = params
        self.n = n

    def reset(self, ms: Sequence[Measurement]) -> list[Estimate]:
        self._check(ms)
        pos = np.array([m.position for m in ms], dtype=float)
        axis = np.array([m.axis for m in ms], dtype=float)
        alpha = np.array([m.alpha for m in ms], dtype=float)
        self.R, self.p, self.P = initial_state(pos, axis, alpha, self.params)
        self.theta = alpha + _wrap(roll_of(self.R) - alpha)
        return self._estimates()

    def update(self, ms: Sequence[Measurement]) -> list[Estimate]:
        self._check(ms)
        u1 = np.array([m.u_insert for m in ms], dtype=float)
        u2 = np.array([m.u_roll for m in ms], dtype=float)
        dt = np.array([m.dt for m in ms], dtype=float)
        R, p, P = predict(self.R, self.p, self.P, u1, u2, dt, self.params)
        valid = np.array([m.valid for m in ms], dtype=bool)
        pos = np.array([m.position for m in ms], dtype=float)
        axis = np.array([m.axis for m in ms], dtype=float)
        self.R, self.p, self.P, *_ = update(R, p, P, pos, axis, self.params, valid)
        self.theta = self.theta + _wrap(roll_of(self.R) - self.theta)
        return self._estimates()

    def _check(self, ms: Sequence[Measurement]) -> None:
        if len(ms) != self.n:
            raise ValueError(f"this batch holds {self.n} insertions, got {len(ms)} measurements")

    def _estimates(self) -> list[Estimate]:
        return [Estimate(float(self.theta[i]), self.p[i].copy(), self.R[i].copy()) for i in range(self.n)]


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


# ------------------------------------------------------------------------ whole sequences
@dataclass(frozen=True)
class SequenceInputs:
    """n insertions padded to T samples (row-major in time), everything the EKF reads.

    position, axis (n, T, 3); alpha, u_insert, u_roll, dt (n, T); valid (n, T) bool;
    lengths (n,). Padded samples have valid False and zero commands.
    """

    position: np.ndarray
    axis: np.ndarray
    alpha: np.ndarray
    u_insert: np.ndarray
    u_roll: np.ndarray
    dt: np.ndarray
    valid: np.ndarray
    lengths: np.ndarray

    @classmethod
    def from_insertions(cls, insertions: Sequence[Mapping[str, np.ndarray]]) -> "SequenceInputs":
        """From per-insertion column dicts in the dataset schema (sensor_pos_*, sensor_axis_*,
        alpha, u_insert, u_roll, t; optional sensor_valid)."""
        n = len(insertions)
        lengths = np.array([len(c["t"]) for c in insertions], dtype=int)
        T = int(lengths.max()) if n else 0
        out = {
            "position": np.zeros((n, T, 3)), "axis": np.zeros((n, T, 3)), "alpha": np.zeros((n, T)),
            "u_insert": np.zeros((n, T)), "u_roll": np.zeros((n, T)), "dt": np.zeros((n, T)),
            "valid": np.zeros((n, T), dtype=bool),
        }
        out["axis"][..., 2] = 1.0
        for i, c in enumerate(insertions):
            L = lengths[i]
            out["position"][i, :L] = np.stack([c[f"sensor_pos_{a}"] for a in "xyz"], -1)
            out["axis"][i, :L] = np.stack([c[f"sensor_axis_{a}"] for a in "xyz"], -1)
            out["alpha"][i, :L] = c["alpha"]
            out["alpha"][i, L:] = c["alpha"][-1]
            out["u_insert"][i, :L] = c["u_insert"]
            out["u_roll"][i, :L] = c["u_roll"]
            out["dt"][i, 1:L] = np.diff(np.asarray(c["t"], dtype=float))
            out["valid"][i, :L] = np.asarray(c["sensor_valid"], dtype=bool) if "sensor_valid" in c else True
        return cls(lengths=lengths, **out)


def _steps(inputs: SequenceInputs, params: EKFParams, q: tuple | None = None, kappa_per_m=None, initial=None):
    """Yield (k, θ (n,), R (n, 3, 3), p (n, 3), P (n, 6, 6), log-likelihood (n,)) after each
    sample k of the padded insertions (k = 0 is the reset, from `initial` = (R0, p0, P0) if
    given, else from the first reading)."""
    if initial is None:
        R, p, P = initial_state(inputs.position[:, 0], inputs.axis[:, 0], inputs.alpha[:, 0], params)
    else:
        R, p, P = (np.array(a, dtype=float) for a in initial)
    th = inputs.alpha[:, 0] + _wrap(roll_of(R) - inputs.alpha[:, 0])
    lk = np.zeros(len(th))
    yield 0, th, R, p, P, lk
    for k in range(1, inputs.alpha.shape[1]):
        R, p, P = predict(R, p, P, inputs.u_insert[:, k], inputs.u_roll[:, k], inputs.dt[:, k], params,
                          kappa_per_m=kappa_per_m, q=q)
        R, p, P, _, _, lk = update(R, p, P, inputs.position[:, k], inputs.axis[:, k], params, inputs.valid[:, k])
        th = th + _wrap(roll_of(R) - th)
        yield k, th, R, p, P, lk


def filter_sequences(inputs: SequenceInputs, params: EKFParams, keep_rotation: bool = True, keep_cov: bool = False,
                     initial: tuple | None = None):
    """Run the EKF over whole insertions at once (vectorised over insertions).

    Returns a dict: theta (n, T) rad unwrapped; position (n, T, 3); rotation (n, T, 3, 3) if
    keep_rotation; cov (n, T, 6, 6) if keep_cov; log_likelihood (n,) summed over updates.
    Sample 0 is the reset; sample k ≥ 1 predicts over the period ending at k, then updates.
    Values past an insertion's length are padding (the filter coasts with zero commands).
    `initial` = (R0 (n, 3, 3), p0 (n, 3), P0 (n, 6, 6)) replaces the reset from the first reading.
    """
    n, T = inputs.alpha.shape
    theta = np.empty((n, T))
    pos = np.empty((n, T, 3))
    rot = np.empty((n, T, 3, 3)) if keep_rotation else None
    cov = np.empty((n, T, 6, 6)) if keep_cov else None
    ll = np.zeros(n)
    for k, th, R, p, P, lk in _steps(inputs, params, initial=initial):
        theta[:, k] = th
        pos[:, k] = p
        if rot is not None:
            rot[:, k] = R
        if cov is not None:
            cov[:, k] = P
        ll += lk
    return {"theta": theta, "position": pos, "rotation": rot, "cov": cov, "log_likelihood": ll}


def sincos_sq_error(theta_est: np.ndarray, theta_true: np.ndarray) -> np.ndarray:
    """Mean over the two components of the squared error of (sin θ, cos θ): 2·sin²(Δθ/2)."""
    return 2.0 * np.sin(0.5 * (theta_est - theta_true)) ** 2


def _tile(inputs: SequenceInputs, reps: int) -> SequenceInputs:
    return SequenceInputs(**{f: np.concatenate([getattr(inputs, f)] * reps, axis=0) for f in inputs.__dataclass_fields__})


def tune(
    inputs: SequenceInputs,
    roll_true: np.ndarray,
    base: EKFParams,
    grid: Mapping[str, Sequence[float]] = TUNING_GRID,
    progress=None,
    max_filters: int = 8192,
) -> tuple[EKFParams, dict[str, Any]]:
    """Choose Q on *training* insertions: every combination of `grid`, scored by the pooled
    RMSE of (sin θ̃, cos θ̃) against the true roll `roll_true` (n, T) over all real samples.

    R, κ and the initial covariance stay those of `base` (from the sensor model and the
    tissue). Grid points run side by side as extra filters (at most `max_filters` at once).
    Returns the best parameters and a JSON-ready record of the whole search.
    `progress(done, total)` is called after each chunk of grid points.
    """
    names = ("q_roll_rad2_per_rad", "q_bend_rad2_per_m", "q_pos_m2_per_m")
    unknown = set(grid) - set(names)
    if unknown:
        raise ValueError(f"unknown EKF tuning parameter(s): {', '.join(sorted(unknown))}")
    axes = [tuple(grid.get(k, (getattr(base, k),))) for k in names]
    combos = np.array(list(itertools.product(*axes)), dtype=float)  # (m, 3)
    n = len(inputs.lengths)
    T = inputs.alpha.shape[1]
    mask = np.arange(T)[None, :] < inputs.lengths[:, None]
    n_samples = int(mask.sum())
    per_chunk = max(1, max_filters // max(n, 1))
    sq = np.zeros(len(combos))
    nll = np.zeros(len(combos))
    for c0 in range(0, len(combos), per_chunk):
        chunk = combos[c0:c0 + per_chunk]
        m = len(chunk)
        tiled = _tile(inputs, m)
        q = tuple(np.repeat(chunk[:, j], n) for j in range(3))
        acc = np.zeros(m * n)
        ll = np.zeros(m * n)
        tm = np.tile(mask, (m, 1))
        tr = np.tile(roll_true, (m, 1))
        for k, th, *_rest, lk in _steps(tiled, base, q=q):
            acc += np.where(tm[:, k], sincos_sq_error(th, tr[:, k]), 0.0)
            ll += lk
        sq[c0:c0 + m] = acc.reshape(m, n).sum(1)
        nll[c0:c0 + m] = -ll.reshape(m, n).sum(1)
        if progress:
            progress(c0 + m, len(combos))
    rmse = np.sqrt(sq / n_samples)
    i_best = int(np.argmin(rmse))
    best = base.model_copy(update=dict(zip(names, map(float, combos[i_best]))))
    EKFParams(**best.model_dump())  # re-validate the chosen values
    rows = [
        {**dict(zip(names, map(float, c))), "rmse": float(r), "nll_per_sample": float(l / n_samples)}
        for c, r, l in zip(combos, rmse, nll)
    ]
    record = {
        "schema_version": EKF_SCHEMA,
        "params": best.model_dump(),
        "procedure": (
            "full grid search over q_roll_rad2_per_rad × q_bend_rad2_per_m × q_pos_m2_per_m on training "
            "insertions only; objective: pooled RMSE of (sin θ̃, cos θ̃) over all their samples; R from the "
            "sensor model; κ the tissue's nominal curvature"
        ),
        "objective": "rmse",
        "best_rmse": float(rmse[i_best]),
        "best_nll_per_sample": float(nll[i_best] / n_samples),
        "n_insertions": int(n),
        "n_samples": n_samples,
        "grid": {k: list(map(float, a)) for k, a in zip(names, axes)},
        "results": rows,
    }
    return best, record
