"""The model-based baseline: an error-state Extended Kalman Filter on SE(3), vectorised.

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
accrues none.

Measurement (the 5-DOF reading)
-------------------------------
z = (p_meas − p̂, r) ∈ R⁵, where r is the measured axis in the predicted tip frame,
v = R̂ᵀ·η_meas, written in the tangent plane at e_z by the log map of the sphere:
r = ψ·(v_x, v_y)/‖(v_x, v_y)‖ with ψ = atan2(‖(v_x, v_y)‖, v_z). To first order
r = (δφ_y, −δφ_x), so h(δ) = H·δ with H = [[I₃, 0], [0, (0 1 0; −1 0 0)]].

R = diag(σ_p²·I₃, σ_a²·I₂) from the sensor model (`needle_mj.sensors.EMTracker`): the
3-D position RMS spread over three axes, σ_p = rms_p/√3, and the total axis-angle RMS over
the two tilt axes, σ_a = rms_a/√2. Aurora 5-DOF defaults (docs/design.md, constants.py):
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
κ is not estimated: it is a nominal mean curvature, a property the user of an EKF knows from
calibration. `score` takes it from the dataset's manifest (params.tissue.curvature.mean_per_m)
or `--kappa-per-m`. In `evaluate` the paper's EKF gets the κ calibrated in gelatin in every
tissue (`calibrated_kappa_per_m`), and `ekf-informed` gets the tissue's own (estimation.registry).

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

Two tunings
-----------
`tune` ranks the same grid two ways and ekf.json records both optima:
- "rmse" (`params`): the pooled roll RMSE against the training insertions' 6-DOF truth.
  On oracle-steered gelatin it lands at q_roll = 0: the filter never moves its roll off α,
  i.e. θ = α with a filtered position, and its innovations are far from consistent.
- "likelihood" (`params_likelihood`): the innovations' negative log-likelihood. This needs
  nothing but the 5-DOF readings and the commands, which is how a Kalman filter is tuned
  when its state cannot be measured in use. On the same insertions it picks a large q_roll:
  the filter does correct its roll from the heading (figures in docs/closed-loop.md).
`estimation.registry` builds the paper's EKF (`ekf`) from the likelihood optimum and
`ekf-informed` from the RMSE optimum. docs/closed-loop.md, "What the paper's EKF knew",
says why.

The start
---------
`start_roll="actuator"` puts θ̃0 = α0. In the simulator's insertion frame the bevel starts
there, so this start is exact. `start_roll="tracker"` puts θ̃0 at the roll of the first
6-DOF reading. That is the lab's frame: the recordings' insertion frame is the first coil
pose, and the coil sits rolled `SensorParams.roll_offset_rad` (about 0.5 rad) off the
bending direction. Only the reset reads the 6-DOF sensor, and a measurement without one
starts at α0. On a real recording the two starts are the same, since both rolls are zero at
the first sample.

The inputs
----------
The prediction integrates the roll rate `roll_input` names. The paper's EKF "had knowledge
of ... the control input velocities applied at the actuators", while its LSTM read the
actuator position α = ∫u_α dt: the commands, not the encoder. With the drive's latency and
its skipped short reversals (`SetupParams`) the two differ, and a filter fed the commands
integrates a roll the drive did not turn. `roll_input="commanded"` is that filter (the
registry's `ekf`); "executed" reads the drive's own rate. A real recording holds no command,
so there both read the executed rate.

One implementation
------------------
The filter is written once, as functions over a leading batch shape (n filters, or none):
`predict`, `innovation`, `kalman_update` (filterpy's `ExtendedKalmanFilter.update` — gain
P Hᵀ S⁻¹, Joseph covariance — written for a batch) and `inject`. `EKFBatch` steps n insertions
in lockstep with them (the closed-loop runner, `score`), `EKFEstimator` is an `EKFBatch` of
one, and `filter_sequences`/`tune` (the Q search of `needle-mj train`) run them over padded
whole insertions. tests/estimation/test_ekf.py checks that the three agree to 1e-12 and that
`kalman_update` equals filterpy's update on the same linearisation to 1e-12.

Why vectorised rather than a filterpy subclass: filterpy filters step one insertion each,
so a batch of n costs n filter objects per period, and the Q search (a grid of Q values over
every training sample) costs about ten times as much. At 6 × 6 the cost is the number of numpy
calls, not the arithmetic, so the functions are written for few calls. A batch of one pays
that per-call cost alone and is slower than a scalar path would be; the measurements (before
and after, latency percentiles, the Q search, and the round-off between the old and the new
filter) are in benchmarks/RESULTS.md, "One EKF: latency before and after".
"""

from __future__ import annotations

import functools
import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from estimation.base import BatchEstimator, Estimate, FilterOfOne, Measurement
from needle_mj import constants as C
from needle_mj.geometry import rot_z, swing, twist_angle, wrap_angle

DIM_X = 6
DIM_Z = 5

H = np.zeros((DIM_Z, DIM_X))
H[0:3, 0:3] = np.eye(3)
H[3, 4] = 1.0   # r_x ≈ +δφ_y
H[4, 3] = -1.0  # r_y ≈ −δφ_x
"""Measurement Jacobian of h(δ) = (δp, r) at δ = 0 (constant in this chart)."""
_HT = H.T.copy()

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
    start_roll: Literal["actuator", "tracker"] = "actuator"
    """Where the roll starts (see "The start" above): "actuator" θ̃0 = α0, the bevel's roll in
    the simulator's insertion frame; "tracker" θ̃0 = the roll of the first 6-DOF reading, the
    lab's frame (the recordings' insertion frame is the first coil pose), which differs from
    the bevel by the coil's roll offset; α0 where a measurement carries no 6-DOF reading. Only
    the reset reads the 6-DOF sensor: the closed-loop runner and `estimation.training.measurements`
    give every reset measurement the tracker's starting pose."""
    roll_input: Literal["executed", "commanded"] = "executed"
    """Which roll rate drives the kinematic prediction (see "The inputs" above): "executed", the
    rate the drive executed (`Measurement.u_roll_rad_per_s`); "commanded", the rate the
    controller commanded (`Measurement.u_roll_command_rad_per_s`, the executed one where a
    measurement carries no command: a real recording)."""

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


TUNING_OBJECTIVES = ("likelihood", "rmse")
"""How `tune`'s search is ranked (module docstring, "Two tunings"): "likelihood", the
innovations' negative log-likelihood, which needs only what the filter itself sees (the
paper's EKF); "rmse", the roll error against the 6-DOF truth of the training insertions."""


def load_params(path: str | Path, objective: str = "rmse") -> tuple[EKFParams, dict[str, Any]]:
    """Read an `ekf.json` written by `tune`/`needle-mj train`: (params, the whole record).
    objective: which of the search's optima (`TUNING_OBJECTIVES`); a record written before
    the likelihood optimum was recorded gives its RMSE optimum for both."""
    p = Path(path)
    try:
        rec = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"cannot read EKF parameters {p}: {err}") from None
    if not isinstance(rec, dict) or rec.get("schema_version") != EKF_SCHEMA or "params" not in rec:
        raise ValueError(f"{p} is not an EKF parameter file (schema_version {EKF_SCHEMA!r} with 'params')")
    if objective not in TUNING_OBJECTIVES:
        raise ValueError(f"unknown EKF tuning objective {objective!r}: choose from {', '.join(TUNING_OBJECTIVES)}")
    key = "params_likelihood" if objective == "likelihood" and "params_likelihood" in rec else "params"
    try:
        return EKFParams(**rec[key]), rec
    except (ValidationError, TypeError) as err:
        msg = err.errors()[0]["msg"] if isinstance(err, ValidationError) else str(err)
        raise ValueError(f"{p}: invalid EKF parameters: {msg}") from None


# ------------------------------------------------------------------------ the one filter
# Every function below takes a leading batch shape (...) or none; the batch of one is the
# scalar case. Written for few numpy calls: at 6×6 the cost is the number of calls, not
# the arithmetic (the ≤ 100 µs per-update budget of a single insertion).

_I6 = np.eye(DIM_X)
_I3 = np.eye(3)
_E_Z = np.array([0.0, 0.0, 1.0])
_HAT = np.array([
    [0, 0, 0, 0, 0, -1, 0, 1, 0],
    [0, 0, 1, 0, 0, 0, -1, 0, 0],
    [0, -1, 0, 1, 0, 0, 0, 0, 0],
], dtype=float)
"""w @ _HAT is [w]× flattened row-major: exact (each entry is ±one component of w)."""
_HAT_X, _HAT_Z = _HAT[0].reshape(3, 3), _HAT[2].reshape(3, 3)


def _hat(w: np.ndarray) -> np.ndarray:
    return (w @ _HAT).reshape(w.shape[:-1] + (3, 3))


def _rodrigues(K: np.ndarray, th2: np.ndarray):
    """exp(K) for K = [w]× (..., 3, 3) with θ² = |w|² given: (R (..., 3, 3), K², b, θ, sin θ),
    b = (1 − cos θ)/θ² (..., ), the rest for the SE(3) exponential's V (see `predict`).

    No small-angle branch: (1 − cos θ)/θ² is written 2·sin²(θ/2)/θ², which has no
    cancellation, and θ is floored at 1e-150 so that θ = 0 gives I.
    """
    th = np.sqrt(np.maximum(th2, 1e-300))
    sn = np.sin(th)
    h = np.sin(0.5 * th) / th
    b = 2.0 * h * h
    K2 = K @ K
    return _I3 + (sn / th)[..., None, None] * K + b[..., None, None] * K2, K2, b, th, sn


def process_noise(u_insert: np.ndarray | float, u_roll: np.ndarray | float, dt: np.ndarray | float,
                  params: EKFParams, q: tuple | None = None) -> np.ndarray:
    """Diagonal of Q (..., 6) for one period: see the module docstring.

    q = (q_roll, q_bend, q_pos), each broadcastable to the batch, overrides the params' values
    per filter (used by `tune` to run a whole grid at once)."""
    return _q_diag(np.abs(u_insert) * dt, np.abs(u_roll) * dt, params, q)


def _q_diag(ds, da, params: EKFParams, q: tuple | None):
    """Q's diagonal (..., 6) from the inserted length ds (...,) m and actuator turn da (...,) rad."""
    if q is None:
        q = (params.q_roll_rad2_per_rad, params.q_bend_rad2_per_m, params.q_pos_m2_per_m)
    q_roll, q_bend, q_pos = q
    ds, da = np.broadcast_arrays(ds, da)
    qp = q_pos * ds
    qb = q_bend * ds
    return np.stack([qp, qp, qp, qb, qb, q_roll * da], -1)


def _q_matrix(ds, da, params: EKFParams, q: tuple | None):
    """Q (..., 6, 6) from the inserted length ds (...,) m and actuator turn da (...,) rad."""
    if q is not None:
        return _q_diag(ds, da, params, q)[..., None] * _I6
    # the module's parameters: ds·Q_s + da·Q_a with two constant diagonal matrices, fewer numpy
    # calls than the stack, the same bits (each diagonal entry has one non-zero term)
    Qs, Qa = _q_basis(params.q_pos_m2_per_m, params.q_bend_rad2_per_m, params.q_roll_rad2_per_rad)
    return ds[..., None, None] * Qs + da[..., None, None] * Qa


@functools.lru_cache(maxsize=64)
def _q_basis(q_pos: float, q_bend: float, q_roll: float) -> tuple[np.ndarray, np.ndarray]:
    Qs = np.diag([q_pos] * 3 + [q_bend] * 2 + [0.0])
    Qa = np.diag([0.0] * 5 + [q_roll])
    Qs.flags.writeable = Qa.flags.writeable = False  # shared through the cache
    return Qs, Qa


def predict(R: np.ndarray, p: np.ndarray, P: np.ndarray, u_insert, u_roll, dt, params: EKFParams,
            kappa_per_m=None, q: tuple | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Propagate the nominal pose exactly and the error covariance to first order.

    R (..., 3, 3), p (..., 3) m, P (..., 6, 6); u_insert (...,) m/s, u_roll (...,) rad/s,
    dt (...,) s, kappa_per_m (...,) 1/m (default params.kappa_per_m); q per-filter process
    noise (see `process_noise`). Returns (R', p', P').
    """
    kap = params.kappa_per_m if kappa_per_m is None else np.asarray(kappa_per_m, dtype=float)
    u1 = np.asarray(u_insert, dtype=float)
    u2 = np.asarray(u_roll, dtype=float)
    dt = np.asarray(dt, dtype=float)
    vz = u1 * dt  # the body twist over the period: v = (0, 0, u1)·dt, ω = (κ·u1, 0, u2)·dt
    wx = kap * vz
    wz = u2 * dt
    K = wx[..., None, None] * _HAT_X + wz[..., None, None] * _HAT_Z
    dR, K2, b, th, sn = _rodrigues(K, wx * wx + wz * wz)
    # dp = V·(0, 0, vz) with V = I + b·K + c·K²: the third columns. c = (θ − sin θ)/θ³ loses digits
    # for small θ but multiplies K²·e_z = O(θ²), so its error stays ~1e-16·|dp|
    c = (th - sn) / th / (th * th)  # in this order: θ³ would underflow at the floor θ = 1e-150
    dp = vz[..., None] * (_E_Z + b[..., None] * K[..., :, 2] + c[..., None] * K2[..., :, 2])
    F = np.empty(dR.shape[:-2] + (6, 6))
    F[...] = _I6
    F[..., 0:3, 3:6] = R @ _hat(-dp)  # −R·[dp]×
    F[..., 3:6, 3:6] = dR.mT
    # |u1|·dt = |u1·dt| exactly (dt ≥ 0): the inserted length and the actuator turn of the period
    P_new = F @ P @ F.mT + _q_matrix(np.abs(vz), np.abs(wz), params, q)
    return R @ dR, p + (R @ dp[..., None])[..., 0], P_new


def axis_tangent(R: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """r (..., 2): the measured axis (..., 3) in the tangent plane of the predicted tip frame
    R (..., 3, 3) at e_z, by the log map of the sphere (exact, not a projection)."""
    v = (np.asarray(axis, dtype=float)[..., None, :] @ R)[..., 0, :]  # ηᵀR = (Rᵀη)ᵀ
    s = np.hypot(v[..., 0], v[..., 1])
    f = np.arctan2(s, v[..., 2]) / np.maximum(s, 1e-300)  # ψ/s; at s = 0, v_xy = 0 and r = 0
    return v[..., :2] * f[..., None]


def innovation(R: np.ndarray, p: np.ndarray, z_position: np.ndarray, z_axis: np.ndarray) -> np.ndarray:
    """y (..., 5) = z − h(0): position residual (insertion frame, m) and axis tangent (rad)."""
    return np.concatenate([np.asarray(z_position, dtype=float) - p, axis_tangent(R, z_axis)], -1)


def inject(R: np.ndarray, p: np.ndarray, P: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Move the nominal state by the estimated error δ (..., 6) and re-centre P on it with the
    reset Jacobian G = blkdiag(I, I − ½[δφ]×)."""
    dphi = delta[..., 3:6]
    K = _hat(dphi)
    G = np.empty(delta.shape[:-1] + (6, 6))
    G[...] = _I6
    G[..., 3:6, 3:6] -= 0.5 * K
    dR = _rodrigues(K, (dphi * dphi).sum(-1))[0]
    return R @ dR, p + delta[..., 0:3], G @ P @ G.mT


def kalman_update(P: np.ndarray, y: np.ndarray, R_meas: np.ndarray, valid: np.ndarray | bool = True,
                  likelihood: bool = True):
    """The linear Kalman update of the error state at δ = 0, in filterpy's form
    (`ExtendedKalmanFilter.update`: K = P Hᵀ S⁻¹, Joseph covariance update).

    P (..., 6, 6), y (..., 5) the innovation, R_meas (5, 5) diagonal. Returns (δ (..., 6),
    P⁺ (..., 6, 6), S (..., 5, 5), log-likelihood (...,) or None without `likelihood`).
    Where `valid` is False (a sensor dropout) δ = 0, P⁺ = P and the log-likelihood is 0.
    """
    PHt = P @ _HT
    S = H @ PHt + R_meas
    Si = np.linalg.inv(S)
    K = PHt @ Si
    v = np.asarray(valid, dtype=bool)
    if valid is not True and not v.all():  # a dropout: K = 0, so δ = 0 and the Joseph form returns P itself
        K = K * v[..., None, None]
    delta = (K @ y[..., None])[..., 0]
    IKH = _I6 - K @ H
    # K·R·Kᵀ with R diagonal: K * diag(R) has the bits of K @ R (the other terms are exact zeros)
    P_post = IKH @ P @ IKH.mT + (K * R_meas.diagonal()) @ K.mT
    loglik = None
    if likelihood:
        maha = (y[..., None, :] @ Si @ y[..., None])[..., 0, 0]
        loglik = np.where(v, -0.5 * (maha + np.linalg.slogdet(S)[1] + DIM_Z * math.log(2.0 * math.pi)), 0.0)
    return delta, P_post, S, loglik


def update(R: np.ndarray, p: np.ndarray, P: np.ndarray, z_position: np.ndarray, z_axis: np.ndarray,
           params: EKFParams, valid: np.ndarray | bool = True, likelihood: bool = True):
    """Kalman update with the 5-DOF reading, batched (`kalman_update`, then `inject`).

    Returns (R', p', P', y (..., 5), S (..., 5, 5), log_likelihood (...,) or None without
    `likelihood`). Where `valid` is False nothing changes and the log-likelihood is 0.
    """
    return _update(R, p, P, z_position, z_axis, params.measurement_cov(), valid, likelihood)


def _update(R, p, P, z_position, z_axis, R_meas, valid, likelihood):
    y = innovation(R, p, z_position, z_axis)
    delta, P_post, S, loglik = kalman_update(P, y, R_meas, valid, likelihood)
    R_new, p_new, P_new = inject(R, p, P_post, delta)
    return R_new, p_new, P_new, y, S, loglik


def error_state(R_est: np.ndarray, p_est: np.ndarray, R_true: np.ndarray, p_true: np.ndarray) -> np.ndarray:
    """The true error δ (..., 6) in the filter's chart: (p − p̂, Log(R̂ᵀR))."""
    from needle_mj.geometry import so3_log

    return np.concatenate([p_true - p_est, so3_log(R_est.mT @ R_true)], -1)


def roll_of(R: np.ndarray) -> np.ndarray:
    """Swing–twist roll θ of R (..., 3, 3), wrapped: 2·atan2(q_z, q_w) written in R's entries
    (4w·z = R10 − R01, 4w² = 1 + tr R; a common factor of either sign changes 2·atan2 by 2π)."""
    return 2.0 * np.arctan2(R[..., 1, 0] - R[..., 0, 1], 1.0 + R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2])


_ROLL = np.zeros((9, 2))
_ROLL[[3, 1], 0] = (1.0, -1.0)  # R10 − R01
_ROLL[[0, 4, 8], 1] = 1.0       # tr R
"""R (..., 9) @ _ROLL = (R10 − R01, tr R): `roll_of`'s two arguments in one numpy call."""


def _unwrap(prev: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The roll of R (..., 3, 3) (`roll_of`, to round-off) unwrapped to the nearest of prev (...,)."""
    yx = R.reshape(R.shape[:-2] + (9,)) @ _ROLL
    return prev + wrap_angle(2.0 * np.arctan2(yx[..., 0], 1.0 + yx[..., 1]) - prev)


def initial_state(position: np.ndarray, axis: np.ndarray, alpha, params: EKFParams):
    """(R̂0, p̂0, P0) from the first reading: heading from the sensed axis, roll θ0 = α0."""
    R0 = swing(np.asarray(axis, dtype=float)) @ rot_z(np.asarray(alpha, dtype=float))
    p0 = np.array(position, dtype=float)
    P0 = np.broadcast_to(params.initial_cov(), p0.shape[:-1] + (6, 6)).copy()
    return R0, p0, P0


# ------------------------------------------------------------------------ the estimator interface
class EKFBatch(BatchEstimator):
    """n independent EKFs stepped in lockstep (the closed-loop runner, `score`).

    Attributes after each call: `R` (n, 3, 3), `p` (n, 3) m, `P` (n, 6, 6) over (δp, δφ),
    `theta` (n,) rad unwrapped.
    """

    def __init__(self, params: EKFParams, n: int):
        self.params = params
        self.n = n
        self._R_meas = params.measurement_cov()
        self.theta_rad: np.ndarray | None = None

    def reset(self, ms: Sequence[Measurement]) -> list[Estimate]:
        self._check(ms)
        reading = np.array([(m.position_m, m.axis) for m in ms], dtype=float)  # (n, 2, 3)
        alpha = np.array([m.alpha_rad for m in ms], dtype=float)
        start = alpha
        if self.params.start_roll == "tracker":
            # without a tracker reading (a dataset with no 6-DOF columns) the lab's frame is the actuator's
            start = np.array([a if m.rotation6 is None else float(twist_angle(np.asarray(m.rotation6, dtype=float)))
                              for a, m in zip(alpha, ms)])
        self.R, self.p, self.P = initial_state(reading[:, 0], reading[:, 1], start, self.params)
        self.theta_rad = _unwrap(start, self.R)
        return self._estimates()

    def update(self, ms: Sequence[Measurement]) -> list[Estimate]:
        if self.theta_rad is None:
            raise RuntimeError("call reset() with the first measurements before update()")
        self._check(ms)
        commanded = self.params.roll_input == "commanded"
        u = np.array([(m.u_insert_m_per_s, m.u_roll_commanded_or_executed if commanded else m.u_roll_rad_per_s, m.dt_s)
                      for m in ms], dtype=float)  # (n, 3)
        reading = np.array([(m.position_m, m.axis) for m in ms], dtype=float)
        valid = True if all(m.valid for m in ms) else np.array([m.valid for m in ms], dtype=bool)
        R, p, P = predict(self.R, self.p, self.P, u[:, 0], u[:, 1], u[:, 2], self.params)
        self.R, self.p, self.P, *_ = _update(R, p, P, reading[:, 0], reading[:, 1], self._R_meas, valid, False)
        self.theta_rad = _unwrap(self.theta_rad, self.R)
        return self._estimates()

    def _check(self, ms: Sequence[Measurement]) -> None:
        if len(ms) != self.n:
            raise ValueError(f"this batch holds {self.n} insertions, got {len(ms)} measurements")

    def _estimates(self) -> list[Estimate]:
        return [Estimate(th, p, R) for th, p, R in zip(self.theta_rad.tolist(), self.p.copy(), self.R.copy())]


class EKFEstimator(FilterOfOne):
    """The EKF of one insertion: an `EKFBatch` of one (the same code, the same bits).

    Attributes after each call: `R` (3, 3), `p` (3,) m, `P` (6, 6) over (δp, δφ).
    """

    name = "ekf"

    def __init__(self, params: EKFParams | None = None):
        self.params = params or EKFParams()
        super().__init__()

    def batch(self, n: int) -> EKFBatch:
        return EKFBatch(self.params, n)




# ------------------------------------------------------------------------ whole sequences
@dataclass(frozen=True)
class SequenceInputs:
    """n insertions padded to T samples (row-major in time), everything the EKF reads.

    position_m, axis (n, T, 3); alpha_rad, u_insert_m_per_s, u_roll_rad_per_s, dt_s (n, T); valid (n, T) bool;
    lengths (n,). Padded samples have valid False and zero commands.
    """

    position_m: np.ndarray
    axis: np.ndarray
    alpha_rad: np.ndarray
    u_insert_m_per_s: np.ndarray
    u_roll_rad_per_s: np.ndarray
    dt_s: np.ndarray
    valid: np.ndarray
    lengths: np.ndarray

    @classmethod
    def from_insertions(cls, insertions: Sequence[Mapping[str, np.ndarray]],
                        roll_input: str = "executed") -> "SequenceInputs":
        """From per-insertion column dicts in the dataset schema (sensor_pos_*, sensor_axis_*,
        alpha, u_insert, u_roll, t; optional sensor_valid, u_roll_command). `roll_input`
        "commanded" takes the roll rate from u_roll_command where an insertion has it
        (`EKFParams.roll_input`)."""
        n = len(insertions)
        lengths = np.array([len(c["t"]) for c in insertions], dtype=int)
        T = int(lengths.max()) if n else 0
        out = {
            "position_m": np.zeros((n, T, 3)), "axis": np.zeros((n, T, 3)), "alpha_rad": np.zeros((n, T)),
            "u_insert_m_per_s": np.zeros((n, T)), "u_roll_rad_per_s": np.zeros((n, T)), "dt_s": np.zeros((n, T)),
            "valid": np.zeros((n, T), dtype=bool),
        }
        out["axis"][..., 2] = 1.0
        for i, c in enumerate(insertions):
            L = lengths[i]
            out["position_m"][i, :L] = np.stack([c[f"sensor_pos_{a}"] for a in "xyz"], -1)
            out["axis"][i, :L] = np.stack([c[f"sensor_axis_{a}"] for a in "xyz"], -1)
            out["alpha_rad"][i, :L] = c["alpha"]
            out["alpha_rad"][i, L:] = c["alpha"][-1]
            out["u_insert_m_per_s"][i, :L] = c["u_insert"]
            out["u_roll_rad_per_s"][i, :L] = c["u_roll_command"] if roll_input == "commanded" and "u_roll_command" in c else c["u_roll"]
            out["dt_s"][i, 1:L] = np.diff(np.asarray(c["t"], dtype=float))
            out["valid"][i, :L] = np.asarray(c["sensor_valid"], dtype=bool) if "sensor_valid" in c else True
        return cls(lengths=lengths, **out)


def _steps(inputs: SequenceInputs, params: EKFParams, q: tuple | None = None, kappa_per_m=None, initial=None):
    """Yield (k, θ (n,), R (n, 3, 3), p (n, 3), P (n, 6, 6), log-likelihood (n,)) after each
    sample k of the padded insertions (k = 0 is the reset, from `initial` = (R0, p0, P0) if
    given, else from the first reading)."""
    if initial is None:
        R, p, P = initial_state(inputs.position_m[:, 0], inputs.axis[:, 0], inputs.alpha_rad[:, 0], params)
    else:
        R, p, P = (np.array(a, dtype=float) for a in initial)
    th = _unwrap(inputs.alpha_rad[:, 0], R)
    lk = np.zeros(len(th))
    yield 0, th, R, p, P, lk
    R_meas = params.measurement_cov()
    for k in range(1, inputs.alpha_rad.shape[1]):
        R, p, P = predict(R, p, P, inputs.u_insert_m_per_s[:, k], inputs.u_roll_rad_per_s[:, k], inputs.dt_s[:, k], params,
                          kappa_per_m=kappa_per_m, q=q)
        R, p, P, _, _, lk = _update(R, p, P, inputs.position_m[:, k], inputs.axis[:, k], R_meas, inputs.valid[:, k], True)
        th = _unwrap(th, R)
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
    n, T = inputs.alpha_rad.shape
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


TUNE_NAMES = ("q_roll_rad2_per_rad", "q_bend_rad2_per_m", "q_pos_m2_per_m")


def grid_axes(base: EKFParams, grid: Mapping[str, Sequence[float]] = TUNING_GRID) -> list[tuple[float, ...]]:
    """The values `tune` tries for each of TUNE_NAMES (a name the grid leaves out keeps base's)."""
    unknown = set(grid) - set(TUNE_NAMES)
    if unknown:
        raise ValueError(f"unknown EKF tuning parameter(s): {', '.join(sorted(unknown))}")
    return [tuple(grid.get(k, (getattr(base, k),))) for k in TUNE_NAMES]


def grid_combos(axes: Sequence[Sequence[float]]) -> np.ndarray:
    """Every combination (m, 3) of the axes, in `tune`'s order (q_roll slowest)."""
    return np.array(list(itertools.product(*axes)), dtype=float)


def grid_scores(inputs: SequenceInputs, roll_true: np.ndarray, base: EKFParams, combos: np.ndarray,
                max_filters: int = 8192, progress=None) -> tuple[np.ndarray, np.ndarray]:
    """For each combination (m, 3) of TUNE_NAMES: the summed squared (sin, cos) error over all
    real samples and the negative log-likelihood of the innovations, each (m,). Grid points run
    side by side as extra filters (at most `max_filters` at once); a point's figures depend only
    on that point and these inputs."""
    n = len(inputs.lengths)
    T = inputs.alpha_rad.shape[1]
    mask = np.arange(T)[None, :] < inputs.lengths[:, None]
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
    return sq, nll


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
    axes = grid_axes(base, grid)
    combos = grid_combos(axes)
    sq, nll = grid_scores(inputs, roll_true, base, combos, max_filters, progress)
    return tune_record(base, axes, combos, sq, nll, inputs.lengths)


def tune_record(base: EKFParams, axes: Sequence[Sequence[float]], combos: np.ndarray, sq: np.ndarray, nll: np.ndarray,
                lengths: np.ndarray) -> tuple[EKFParams, dict[str, Any]]:
    """`tune`'s result from the grid's scores (`grid_scores`, however they were computed):
    the best parameters by RMSE and the JSON-ready record of the search."""
    names = TUNE_NAMES
    n = len(lengths)
    n_samples = int(np.sum(lengths))
    rmse = np.sqrt(sq / n_samples)
    i_best = int(np.argmin(rmse))
    best = base.model_copy(update=dict(zip(names, map(float, combos[i_best]))))
    EKFParams(**best.model_dump())  # re-validate the chosen values
    i_ml = int(np.argmin(nll))
    best_ml = base.model_copy(update=dict(zip(names, map(float, combos[i_ml]))))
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
        # the same search ranked by the innovations alone (no roll truth): the paper's EKF
        # (`load_params(..., objective="likelihood")`, module docstring "Two tunings")
        "params_likelihood": best_ml.model_dump(),
        "likelihood_rmse": float(rmse[i_ml]),
        "likelihood_nll_per_sample": float(nll[i_ml] / n_samples),
        "n_insertions": int(n),
        "n_samples": n_samples,
        "grid": {k: list(map(float, a)) for k, a in zip(names, axes)},
        "results": rows,
    }
    return best, record
