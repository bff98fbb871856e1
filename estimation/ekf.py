"""The model-based baseline: an error-state Extended Kalman Filter on SE(3), compiled over rows.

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

`DEFAULT_Q` (used without a model directory) came from that procedure on the training split
of reproduce's 270-insertion closed-loop gelatin set; the search's figures are in
benchmarks/RESULTS.md, "Where `DEFAULT_Q` comes from".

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
The period is written once, as compiled functions of one filter's row (numba, as the
simulator's kernels and the torsion filter): predict (the SE(3) step, F, Q), update (the
innovation; filterpy's `ExtendedKalmanFilter.update` — gain P Hᵀ S⁻¹, Joseph covariance — and
the innovation likelihood; the injection and reset). `EKFBatch` runs them over n rows in
lockstep (the closed-loop runner, `score`), `EKFEstimator` is an `EKFBatch` of one, and
`filter_sequences`/`tune` (the Q search of `needle-mj train`) run each filter of a grid over its
whole insertion in one compiled loop. `predict`, `innovation`, `kalman_update`, `inject` and
`update` take any leading batch shape (or none) and run the same row functions.
tests/estimation/test_ekf.py checks that the three uses agree bit for bit, that the step equals
the equations written out with numpy, and that `kalman_update` equals filterpy's update on the
same linearisation to 1e-12.

Why compiled rather than a filterpy subclass or stacked numpy: filterpy filters step one
insertion each, so a batch of n costs n filter objects per period; stacked 6 × 6 numpy costs
about 100 numpy calls per period whatever the batch, which a single insertion pays alone and
the Q search pays per filter-step. Compiled, a single insertion's update is mostly the Python
around it (the Measurement in, numba's dispatch, the Estimate out). The floating-point order follows the numpy filter this replaced
where that is cheap (the comment above the row functions); the measurements, and the round-off
between the two, are in benchmarks/RESULTS.md, "2026-12-22 (session 3): the compiled EKF".
"""

from __future__ import annotations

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
from needle_mj.geometry import rot_z, swing, twist_angle
from needle_mj.kernels import fma, mm3, mv3, njit_cached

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
# The step is written once, over rows, and compiled (numba, `njit_cached`): `_predict_row`,
# `_kalman_row` (gain, Joseph form, likelihood), `_inject_row`, `_innovation_row` and
# `_roll_row`. The closed loop's batch (`_step_rows`, n ≥ 1 rows), whole insertions and the
# Q grid (`_sequence_rows`), and the public functions below (any leading batch shape, or none,
# run as rows) all call these; there is no numpy copy.
#
# Floating-point order (numba without fastmath neither reorders nor fuses): the 3×3 products
# are `kernels.mm3`/`mv3`, OpenBLAS's fma order on the project's machine; a 6×6 product entry
# is one fma chain over k in index order (the order of OpenBLAS's gemm microkernel); ηᵀ·R is
# numpy's own loop (no fma); products with H are exact picks of entries, as numpy's were. So
# predict, the innovation, S and inject keep the numpy filter's bits (measured on the AMD EPYC
# machine). The gain comes from a Cholesky factor of S instead of LAPACK's LU inverse, and the
# log-determinant from its diagonal: there the figures move at round-off (benchmarks/RESULTS.md,
# "2026-12-22 (session 3): the compiled EKF").

_LOG_2PI_DZ = DIM_Z * math.log(2.0 * math.pi)


@njit_cached()
def _workspace():
    """Scratch of one row's step: K, K², Exp, a 3×3 product; F (or G, I − KH), F·P, P'; P·Hᵀ, gain
    (6, 5); S, its Cholesky factor L (5, 5); δ (6,), a 3-vector, L⁻¹·y (5,), 1/L_ii (5,). Rows of
    five stacked buffers: fifteen allocations cost ~0.7 µs a call, half a single row's compute."""
    m3, m6, m65 = np.empty((4, 3, 3)), np.empty((3, 6, 6)), np.empty((2, 6, 5))
    m5, v = np.empty((2, 5, 5)), np.empty((4, 6))
    return (m3[0], m3[1], m3[2], m3[3], m6[0], m6[1], m6[2], m65[0], m65[1], m5[0], m5[1], v[0], v[1, :3], v[2, :5],
            v[3, :5])


@njit_cached()
def _mm6(A, B, C):
    """C = A·B for 6×6 arrays (C aliases neither): each entry one fma chain over k in index order."""
    for i in range(6):
        for j in range(6):
            acc = A[i, 0] * B[0, j]
            for k in range(1, 6):
                acc = fma(A[i, k], B[k, j], acc)
            C[i, j] = acc


@njit_cached()
def _mm6t(A, B, C):
    """C = A·Bᵀ for 6×6 arrays (C aliases neither), in `_mm6`'s order."""
    for i in range(6):
        for j in range(6):
            acc = A[i, 0] * B[j, 0]
            for k in range(1, 6):
                acc = fma(A[i, k], B[j, k], acc)
            C[i, j] = acc


# The two sandwiches below skip F's and G's exact zeros and ones: an fma with a zero factor,
# or 1·x + 0, leaves a chain unchanged, so they give `_mm6`/`_mm6t`'s bits in half the work.
@njit_cached()
def _sandwich_f(M, E, P, T, out):
    """out = F·P·Fᵀ for F = [[I, M], [0, Eᵀ]] (6, 6) (T scratch (6, 6); out aliases neither)."""
    for j in range(6):
        p3, p4, p5 = P[3, j], P[4, j], P[5, j]
        for i in range(3):
            T[i, j] = fma(M[i, 2], p5, fma(M[i, 1], p4, fma(M[i, 0], p3, P[i, j])))
            T[3 + i, j] = fma(E[2, i], p5, fma(E[1, i], p4, E[0, i] * p3))
    for i in range(6):
        t3, t4, t5 = T[i, 3], T[i, 4], T[i, 5]
        for j in range(3):
            out[i, j] = fma(M[j, 2], t5, fma(M[j, 1], t4, fma(M[j, 0], t3, T[i, j])))
            out[i, 3 + j] = fma(E[2, j], t5, fma(E[1, j], t4, E[0, j] * t3))


@njit_cached()
def _sandwich_g(C, P, T, out):
    """out = G·P·Gᵀ for G = blkdiag(I, C) (6, 6) (T scratch (6, 6); out aliases neither)."""
    for j in range(6):
        p3, p4, p5 = P[3, j], P[4, j], P[5, j]
        for i in range(3):
            T[i, j] = P[i, j]
            T[3 + i, j] = fma(C[i, 2], p5, fma(C[i, 1], p4, C[i, 0] * p3))
    for i in range(6):
        t3, t4, t5 = T[i, 3], T[i, 4], T[i, 5]
        for j in range(3):
            out[i, j] = T[i, j]
            out[i, 3 + j] = fma(C[j, 2], t5, fma(C[j, 1], t4, C[j, 0] * t3))


@njit_cached()
def _rodrigues(wx, wy, wz, K, K2, E):
    """E = exp([w]×) (3, 3), with K = [w]× and K² = K·K written too; returns (θ, sin θ, b),
    b = (1 − cos θ)/θ² (for the SE(3) exponential's V in `_predict_row`).

    No small-angle branch: (1 − cos θ)/θ² is written 2·sin²(θ/2)/θ², which has no
    cancellation, and θ is floored at 1e-150 so that θ = 0 gives I.
    """
    th2 = wx * wx + wy * wy + wz * wz
    th = math.sqrt(1e-300 if th2 < 1e-300 else th2)
    sn = math.sin(th)
    h = math.sin(0.5 * th) / th
    b = 2.0 * h * h
    a = sn / th
    K[0, 0], K[0, 1], K[0, 2] = 0.0, -wz, wy
    K[1, 0], K[1, 1], K[1, 2] = wz, 0.0, -wx
    K[2, 0], K[2, 1], K[2, 2] = -wy, wx, 0.0
    mm3(K, K, K2)
    for i in range(3):
        for j in range(3):
            E[i, j] = ((1.0 if i == j else 0.0) + a * K[i, j]) + b * K2[i, j]
    return th, sn, b


@njit_cached()
def _q_row(ds, da, q_roll, q_bend, q_pos, out):
    """Q's diagonal (6,) from the inserted length ds (m) and the actuator turn da (rad) of a period."""
    qp = q_pos * ds
    qb = q_bend * ds
    out[0], out[1], out[2], out[3], out[4], out[5] = qp, qp, qp, qb, qb, q_roll * da


@njit_cached()
def _predict_row(R, p, P, u1, u2, dt, kappa, q_roll, q_bend, q_pos, ws):
    """`predict` of one row, in place: R (3, 3), p (3,) m, P (6, 6)."""
    K, K2, E, M3, _f, T, Pn, _pht, _kg, _s, _l, q, dp, _w, _inv = ws
    vz = u1 * dt  # the body twist over the period: v = (0, 0, u1)·dt, ω = (κ·u1, 0, u2)·dt
    wx = kappa * vz
    wz = u2 * dt
    th, sn, b = _rodrigues(wx, 0.0, wz, K, K2, E)
    # dp = V·(0, 0, vz) with V = I + b·K + c·K²: the third columns. c = (θ − sin θ)/θ³ loses digits
    # for small θ but multiplies K²·e_z = O(θ²), so its error stays ~1e-16·|dp|
    c = (th - sn) / th / (th * th)  # in this order: θ³ would underflow at the floor θ = 1e-150
    for i in range(3):
        dp[i] = vz * (((1.0 if i == 2 else 0.0) + b * K[i, 2]) + c * K2[i, 2])
    # F = [[I, −R·[dp]×], [0, dRᵀ]]
    T[0, 0], T[0, 1], T[0, 2] = 0.0, dp[2], -dp[1]  # [−dp]× (T as scratch)
    T[1, 0], T[1, 1], T[1, 2] = -dp[2], 0.0, dp[0]
    T[2, 0], T[2, 1], T[2, 2] = dp[1], -dp[0], 0.0
    mm3(R, T, M3)
    _sandwich_f(M3, E, P, T, Pn)
    # |u1|·dt = |u1·dt| exactly (dt ≥ 0): the inserted length and the actuator turn of the period
    _q_row(abs(vz), abs(wz), q_roll, q_bend, q_pos, q)
    for i in range(6):
        Pn[i, i] = Pn[i, i] + q[i]
    P[:, :] = Pn
    mv3(R, dp[0], dp[1], dp[2], q)  # R·dp, with the period's start R
    for i in range(3):
        p[i] = p[i] + q[i]
    mm3(R, E, M3)
    R[:, :] = M3


@njit_cached()
def _innovation_row(R, p, z_pos, z_axis, y):
    """y (5,) = z − h(0): the position residual (m), then the measured axis in the predicted tip
    frame on its tangent plane at e_z by the log map of the sphere (rad; exact, not a projection)."""
    for i in range(3):
        y[i] = z_pos[i] - p[i]
    a0, a1, a2 = z_axis[0], z_axis[1], z_axis[2]
    # v = Rᵀ·η, summed as numpy's ηᵀ·R was (its own loop, not BLAS: no fma)
    vx = (a0 * R[0, 0] + a1 * R[1, 0]) + a2 * R[2, 0]
    vy = (a0 * R[0, 1] + a1 * R[1, 1]) + a2 * R[2, 1]
    vz = (a0 * R[0, 2] + a1 * R[1, 2]) + a2 * R[2, 2]
    s = math.hypot(vx, vy)
    f = math.atan2(s, vz) / (1e-300 if s < 1e-300 else s)  # ψ/s; at s = 0, v_xy = 0 and r = 0
    y[3] = vx * f
    y[4] = vy * f


@njit_cached()
def _kalman_row(P, y, Rd, likelihood, ws):
    """The linear Kalman update of one row at δ = 0 in filterpy's form (gain P·Hᵀ·S⁻¹, Joseph
    covariance): writes δ (ws[11]), P⁺ (ws[6]) and S (ws[9]); returns the log-likelihood of y
    (0.0 without `likelihood`). Rd (5,): R's diagonal."""
    _k, _k2, _e, _m3, F, T, Pn, PHt, Kg, S, L, d, _dp, w, inv = ws
    # H picks (δp, δφ_y, −δφ_x): P·Hᵀ and H·P·Hᵀ are entries of P (exact, as numpy's products were)
    for i in range(6):
        PHt[i, 0], PHt[i, 1], PHt[i, 2], PHt[i, 3], PHt[i, 4] = P[i, 0], P[i, 1], P[i, 2], P[i, 4], -P[i, 3]
    for j in range(5):
        S[0, j], S[1, j], S[2, j], S[3, j], S[4, j] = PHt[0, j], PHt[1, j], PHt[2, j], PHt[4, j], -PHt[3, j]
    for i in range(5):
        S[i, i] = S[i, i] + Rd[i]
    # S = L·Lᵀ (S is symmetric positive definite: R > 0); the gain solves S·Kᵀ = (P·Hᵀ)ᵀ. One
    # division per diagonal entry (inv): the solves multiply by it (a division per entry cost ~20 %)
    for i in range(5):
        for j in range(i + 1):
            acc = S[i, j]
            for m in range(j):
                acc -= L[i, m] * L[j, m]
            if i == j:
                L[i, i] = math.sqrt(acc)
                inv[i] = 1.0 / L[i, i]
            else:
                L[i, j] = acc * inv[j]
    for col in range(6):
        for i in range(5):
            acc = PHt[col, i]
            for m in range(i):
                acc -= L[i, m] * Kg[col, m]
            Kg[col, i] = acc * inv[i]
        for i in range(4, -1, -1):
            acc = Kg[col, i]
            for m in range(i + 1, 5):
                acc -= L[m, i] * Kg[col, m]
            Kg[col, i] = acc * inv[i]
    for i in range(6):
        acc = Kg[i, 0] * y[0]
        for j in range(1, 5):
            acc = fma(Kg[i, j], y[j], acc)
        d[i] = acc
    # Joseph form (I − K·H)·P·(I − K·H)ᵀ + K·R·Kᵀ; K·H is K's columns, picked (exact)
    for i in range(6):
        F[i, 0], F[i, 1], F[i, 2] = -Kg[i, 0], -Kg[i, 1], -Kg[i, 2]
        F[i, 3], F[i, 4], F[i, 5] = Kg[i, 4], -Kg[i, 3], 0.0
        F[i, i] = F[i, i] + 1.0
    _mm6(F, P, T)
    _mm6t(T, F, Pn)
    for i in range(6):
        for j in range(6):
            acc = (Kg[i, 0] * Rd[0]) * Kg[j, 0]
            for k in range(1, 5):
                acc = fma(Kg[i, k] * Rd[k], Kg[j, k], acc)
            Pn[i, j] = Pn[i, j] + acc
    if not likelihood:
        return 0.0
    # −½·(yᵀS⁻¹y + log det S + 5·log 2π), both from the factor: yᵀS⁻¹y = |L⁻¹y|², det S = Π L_ii²
    maha = 0.0
    det_l = 1.0  # Π L_ii ≥ the floors' 1e-30: no underflow
    for i in range(5):
        acc = y[i]
        for m in range(i):
            acc -= L[i, m] * w[m]
        w[i] = acc * inv[i]
        maha += w[i] * w[i]
        det_l *= L[i, i]
    return -0.5 * ((maha + 2.0 * math.log(det_l)) + _LOG_2PI_DZ)


@njit_cached()
def _inject_row(R, p, P, Pn, d, ws):
    """Move the nominal state of one row by δ (6,) and re-centre: R ← R·Exp(δφ), p ← p + δp,
    P ← G·Pn·Gᵀ with the reset Jacobian G = blkdiag(I, I − ½[δφ]×) (Pn may be ws's P⁺)."""
    K, K2, E, M3, _g, T, _pn, _pht, _kg, _s, _l, _d, _dp, _w, _inv = ws
    _rodrigues(d[3], d[4], d[5], K, K2, E)
    for i in range(3):  # G's lower block I − ½[δφ]× (M3 as scratch)
        for j in range(3):
            M3[i, j] = (1.0 if i == j else 0.0) - 0.5 * K[i, j]
    _sandwich_g(M3, Pn, T, P)
    for i in range(3):
        p[i] = p[i] + d[i]
    mm3(R, E, M3)
    R[:, :] = M3


@njit_cached()
def _update_row(R, p, P, z_pos, z_axis, Rd, likelihood, ws, y):
    """`update` of one valid row, in place (innovation into y (5,), `_kalman_row`, `_inject_row`);
    returns the log-likelihood."""
    _innovation_row(R, p, z_pos, z_axis, y)
    ll = _kalman_row(P, y, Rd, likelihood, ws)
    _inject_row(R, p, P, ws[6], ws[11], ws)
    return ll


@njit_cached()
def _roll_row(prev, R):
    """The swing–twist roll of R (3, 3) (`roll_of`: 2·atan2(R10 − R01, 1 + tr R)), unwrapped to
    the nearest of prev (rad; `geometry.wrap_angle`'s arithmetic)."""
    raw = 2.0 * math.atan2(R[1, 0] - R[0, 1], 1.0 + ((R[0, 0] + R[1, 1]) + R[2, 2]))
    return prev + (math.pi - (math.pi - (raw - prev)) % (2.0 * math.pi))


# ---- compiled entry points (each a loop over rows; outputs are passed in)
@njit_cached()
def _step_rows(R, p, P, theta, z, cfg, Rd):
    """One period of every row of the closed loop (`EKFBatch.update`), in place on R (n, 3, 3),
    p (n, 3), P (n, 6, 6), theta (n,): z (n, 10) = u1 m/s, u2 rad/s, dt s, position (3) m,
    axis (3), valid (1.0 or 0.0); cfg (4,) = κ 1/m, q_roll, q_bend, q_pos; Rd (5,)."""
    ws = _workspace()
    y = np.empty(5)
    for r in range(R.shape[0]):
        zr = z[r]
        _predict_row(R[r], p[r], P[r], zr[0], zr[1], zr[2], cfg[0], cfg[1], cfg[2], cfg[3], ws)
        if zr[9] != 0.0:  # a dropout predicts only
            _update_row(R[r], p[r], P[r], zr[3:6], zr[6:9], Rd, False, ws, y)
        theta[r] = _roll_row(theta[r], R[r])


@njit_cached()
def _sequence_rows(src, stop, alpha, u1, u2, dt, pos, axis, valid, lengths, roll_true, cfg, Rd, R, p, P,
                   theta_out, pos_out, rot_out, cov_out, ll, sq):
    """Filter r of m runs over insertion src[r] of the padded inputs (alpha, u1, u2, dt, valid
    (n, T), pos, axis (n, T, 3), lengths (n,)) from R, p, P (m, ...) (updated in place) for
    samples 0 … stop[r] − 1, with cfg[r] = (κ, q_roll, q_bend, q_pos): sample 0 the reset, sample
    k ≥ 1 a predict over the period ending at k, then the update where valid. Writes ll (m,) the
    summed log-likelihood; where theta_out, pos_out, rot_out, cov_out have m rows, the states per
    sample; where roll_true has rows, sq (m,) the summed squared (sin, cos) error
    (`sincos_sq_error`) over the insertion's real samples."""
    ws = _workspace()
    y = np.empty(5)
    keep_th, keep_pos, keep_rot, keep_cov = (theta_out.shape[0] > 0, pos_out.shape[0] > 0, rot_out.shape[0] > 0,
                                             cov_out.shape[0] > 0)
    score = roll_true.shape[0] > 0
    for r in range(R.shape[0]):
        s = src[r]
        Rr, pr, Pr, c = R[r], p[r], P[r], cfg[r]
        th = _roll_row(alpha[s, 0], Rr)
        acc = 0.0
        lk = 0.0
        for k in range(stop[r]):
            if k > 0:
                _predict_row(Rr, pr, Pr, u1[s, k], u2[s, k], dt[s, k], c[0], c[1], c[2], c[3], ws)
                if valid[s, k]:
                    lk += _update_row(Rr, pr, Pr, pos[s, k], axis[s, k], Rd, True, ws, y)
                th = _roll_row(th, Rr)
            if keep_th:
                theta_out[r, k] = th
            if keep_pos:
                pos_out[r, k, :] = pr
            if keep_rot:
                rot_out[r, k, :, :] = Rr
            if keep_cov:
                cov_out[r, k, :, :] = Pr
            if score and k < lengths[s]:
                e = math.sin(0.5 * (th - roll_true[s, k]))
                acc += 2.0 * (e * e)
        ll[r] = lk
        sq[r] = acc


@njit_cached()
def _predict_rows(R, p, P, c):
    ws = _workspace()
    for r in range(R.shape[0]):
        _predict_row(R[r], p[r], P[r], c[r, 0], c[r, 1], c[r, 2], c[r, 3], c[r, 4], c[r, 5], c[r, 6], ws)


@njit_cached()
def _q_rows(c, out):
    for r in range(c.shape[0]):
        _q_row(c[r, 0], c[r, 1], c[r, 2], c[r, 3], c[r, 4], out[r])


@njit_cached()
def _innovation_rows(R, p, z_pos, z_axis, y):
    for r in range(R.shape[0]):
        _innovation_row(R[r], p[r], z_pos[r], z_axis[r], y[r])


@njit_cached()
def _kalman_rows(P, y, Rd, valid, likelihood, delta, P_post, S, ll):
    ws = _workspace()
    for r in range(P.shape[0]):
        if not valid[r]:  # a dropout: K = 0, δ = 0, P⁺ = P (S is still the predicted one's)
            delta[r, :] = 0.0
            P_post[r, :, :] = P[r]
            _kalman_row(P[r], y[r], Rd, False, ws)
            S[r, :, :] = ws[9]
            ll[r] = 0.0
            continue
        ll[r] = _kalman_row(P[r], y[r], Rd, likelihood, ws)
        delta[r, :] = ws[11]
        P_post[r, :, :] = ws[6]
        S[r, :, :] = ws[9]


@njit_cached()
def _inject_rows(R, p, P, delta):
    ws = _workspace()
    for r in range(R.shape[0]):
        ws[6][:, :] = P[r]
        _inject_row(R[r], p[r], P[r], ws[6], delta[r], ws)


@njit_cached()
def _update_rows(R, p, P, z_pos, z_axis, Rd, valid, likelihood, y, S, ll):
    ws = _workspace()
    for r in range(R.shape[0]):
        if valid[r]:
            ll[r] = _update_row(R[r], p[r], P[r], z_pos[r], z_axis[r], Rd, likelihood, ws, y[r])
        else:  # a dropout changes nothing; y and S are still this reading's
            _innovation_row(R[r], p[r], z_pos[r], z_axis[r], y[r])
            _kalman_row(P[r], y[r], Rd, False, ws)
            ll[r] = 0.0
        S[r, :, :] = ws[9]


@njit_cached()
def _roll_rows(prev, R):
    for r in range(R.shape[0]):
        prev[r] = _roll_row(prev[r], R[r])


# ---- the public functions: any leading batch shape (...) or none, run as rows of the kernels
def _rows(a, shape: tuple, tail: tuple = ()) -> np.ndarray:
    """a broadcast to shape + tail, as a fresh C-ordered float array of rows (-1,) + tail."""
    full = np.broadcast_to(np.asarray(a, dtype=float), shape + tail)
    return np.array(full, dtype=float, order="C").reshape((-1,) + tail)


def _batch_shape(*parts) -> tuple:
    return np.broadcast_shapes(*(np.shape(a)[: np.ndim(a) - k] for a, k in parts))


def process_noise(u_insert: np.ndarray | float, u_roll: np.ndarray | float, dt: np.ndarray | float,
                  params: EKFParams, q: tuple | None = None) -> np.ndarray:
    """Diagonal of Q (..., 6) for one period: see the module docstring.

    q = (q_roll, q_bend, q_pos), each broadcastable to the batch, overrides the params' values
    per filter (used by `tune` to run a whole grid at once)."""
    if q is None:
        q = (params.q_roll_rad2_per_rad, params.q_bend_rad2_per_m, params.q_pos_m2_per_m)
    shape = _batch_shape((u_insert, 0), (u_roll, 0), (dt, 0), *((v, 0) for v in q))
    ds = np.abs(np.asarray(u_insert, dtype=float)) * dt
    da = np.abs(np.asarray(u_roll, dtype=float)) * dt
    c = np.stack([_rows(v, shape) for v in (ds, da, *q)], -1)
    out = np.empty((len(c), 6))
    _q_rows(c, out)
    return out.reshape(shape + (6,))


def predict(R: np.ndarray, p: np.ndarray, P: np.ndarray, u_insert, u_roll, dt, params: EKFParams,
            kappa_per_m=None, q: tuple | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Propagate the nominal pose exactly and the error covariance to first order.

    R (..., 3, 3), p (..., 3) m, P (..., 6, 6); u_insert (...,) m/s, u_roll (...,) rad/s,
    dt (...,) s, kappa_per_m (...,) 1/m (default params.kappa_per_m); q per-filter process
    noise (see `process_noise`). Returns (R', p', P').
    """
    kap = params.kappa_per_m if kappa_per_m is None else kappa_per_m
    if q is None:
        q = (params.q_roll_rad2_per_rad, params.q_bend_rad2_per_m, params.q_pos_m2_per_m)
    scalars = (u_insert, u_roll, dt, kap, *q)
    shape = _batch_shape((R, 2), (p, 1), (P, 2), *((v, 0) for v in scalars))
    Rr, pr, Pr = _rows(R, shape, (3, 3)), _rows(p, shape, (3,)), _rows(P, shape, (6, 6))
    _predict_rows(Rr, pr, Pr, np.stack([_rows(v, shape) for v in scalars], -1))
    return Rr.reshape(shape + (3, 3)), pr.reshape(shape + (3,)), Pr.reshape(shape + (6, 6))


def axis_tangent(R: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """r (..., 2): the measured axis (..., 3) in the tangent plane of the predicted tip frame
    R (..., 3, 3) at e_z, by the log map of the sphere (exact, not a projection)."""
    return innovation(R, np.zeros(3), np.zeros(3), axis)[..., 3:]


def innovation(R: np.ndarray, p: np.ndarray, z_position: np.ndarray, z_axis: np.ndarray) -> np.ndarray:
    """y (..., 5) = z − h(0): position residual (insertion frame, m) and axis tangent (rad)."""
    shape = _batch_shape((R, 2), (p, 1), (z_position, 1), (z_axis, 1))
    y = np.empty((math.prod(shape), 5))
    _innovation_rows(_rows(R, shape, (3, 3)), _rows(p, shape, (3,)), _rows(z_position, shape, (3,)),
                     _rows(z_axis, shape, (3,)), y)
    return y.reshape(shape + (5,))


def inject(R: np.ndarray, p: np.ndarray, P: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Move the nominal state by the estimated error δ (..., 6) and re-centre P on it with the
    reset Jacobian G = blkdiag(I, I − ½[δφ]×)."""
    shape = _batch_shape((R, 2), (p, 1), (P, 2), (delta, 1))
    Rr, pr, Pr = _rows(R, shape, (3, 3)), _rows(p, shape, (3,)), _rows(P, shape, (6, 6))
    _inject_rows(Rr, pr, Pr, _rows(delta, shape, (6,)))
    return Rr.reshape(shape + (3, 3)), pr.reshape(shape + (3,)), Pr.reshape(shape + (6, 6))


def _measurement_diag(R_meas: np.ndarray) -> np.ndarray:
    """R's diagonal (5,): the kernels take R diagonal, as the sensor model makes it."""
    R_meas = np.asarray(R_meas, dtype=float)
    if np.any(R_meas != np.diag(np.diagonal(R_meas))):
        raise ValueError("the EKF's measurement covariance R must be diagonal")
    return np.ascontiguousarray(np.diagonal(R_meas))


def kalman_update(P: np.ndarray, y: np.ndarray, R_meas: np.ndarray, valid: np.ndarray | bool = True,
                  likelihood: bool = True):
    """The linear Kalman update of the error state at δ = 0, in filterpy's form
    (`ExtendedKalmanFilter.update`: K = P Hᵀ S⁻¹, Joseph covariance update).

    P (..., 6, 6), y (..., 5) the innovation, R_meas (5, 5) diagonal. Returns (δ (..., 6),
    P⁺ (..., 6, 6), S (..., 5, 5), log-likelihood (...,) or None without `likelihood`).
    Where `valid` is False (a sensor dropout) δ = 0, P⁺ = P and the log-likelihood is 0.
    """
    shape = _batch_shape((P, 2), (y, 1), (valid, 0))
    n = math.prod(shape)
    delta, P_post, S, ll = np.empty((n, 6)), np.empty((n, 6, 6)), np.empty((n, 5, 5)), np.empty(n)
    v = np.array(np.broadcast_to(np.asarray(valid, dtype=bool), shape), order="C").reshape(-1)
    _kalman_rows(_rows(P, shape, (6, 6)), _rows(y, shape, (5,)), _measurement_diag(R_meas), v, likelihood,
                 delta, P_post, S, ll)
    return (delta.reshape(shape + (6,)), P_post.reshape(shape + (6, 6)), S.reshape(shape + (5, 5)),
            ll.reshape(shape) if likelihood else None)


def update(R: np.ndarray, p: np.ndarray, P: np.ndarray, z_position: np.ndarray, z_axis: np.ndarray,
           params: EKFParams, valid: np.ndarray | bool = True, likelihood: bool = True):
    """Kalman update with the 5-DOF reading, batched (`kalman_update`, then `inject`).

    Returns (R', p', P', y (..., 5), S (..., 5, 5), log_likelihood (...,) or None without
    `likelihood`). Where `valid` is False nothing changes and the log-likelihood is 0.
    """
    shape = _batch_shape((R, 2), (p, 1), (P, 2), (z_position, 1), (z_axis, 1), (valid, 0))
    n = math.prod(shape)
    Rr, pr, Pr = _rows(R, shape, (3, 3)), _rows(p, shape, (3,)), _rows(P, shape, (6, 6))
    y, S, ll = np.empty((n, 5)), np.empty((n, 5, 5)), np.empty(n)
    v = np.array(np.broadcast_to(np.asarray(valid, dtype=bool), shape), order="C").reshape(-1)
    _update_rows(Rr, pr, Pr, _rows(z_position, shape, (3,)), _rows(z_axis, shape, (3,)),
                 _measurement_diag(params.measurement_cov()), v, likelihood, y, S, ll)
    return (Rr.reshape(shape + (3, 3)), pr.reshape(shape + (3,)), Pr.reshape(shape + (6, 6)), y.reshape(shape + (5,)),
            S.reshape(shape + (5, 5)), ll.reshape(shape) if likelihood else None)


def error_state(R_est: np.ndarray, p_est: np.ndarray, R_true: np.ndarray, p_true: np.ndarray) -> np.ndarray:
    """The true error δ (..., 6) in the filter's chart: (p − p̂, Log(R̂ᵀR))."""
    from needle_mj.geometry import so3_log

    return np.concatenate([p_true - p_est, so3_log(R_est.mT @ R_true)], -1)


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


# ------------------------------------------------------------------------ the estimator interface
class EKFBatch(BatchEstimator):
    """n independent EKFs stepped in lockstep (the closed-loop runner, `score`): one compiled
    step over the rows (`_step_rows`), which a single insertion (`EKFEstimator`) runs as a batch
    of one.

    Attributes after each call: `R` (n, 3, 3), `p` (n, 3) m, `P` (n, 6, 6) over (δp, δφ),
    `theta_rad` (n,) rad unwrapped. `update` moves them in place.
    """

    def __init__(self, params: EKFParams, n: int):
        self.params = params
        self.n = n
        self._R_meas = params.measurement_cov()
        self._Rd = _measurement_diag(self._R_meas)
        self._cfg = np.array([params.kappa_per_m, params.q_roll_rad2_per_rad, params.q_bend_rad2_per_m,
                              params.q_pos_m2_per_m])
        self._z = np.empty((n, 10))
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
        R, p, P = initial_state(reading[:, 0], reading[:, 1], start, self.params)
        # C-ordered float rows: the compiled step moves them in place
        self.R, self.p, self.P = (np.ascontiguousarray(a, dtype=float) for a in (R, p, P))
        self.theta_rad = np.array(start, dtype=float)
        _roll_rows(self.theta_rad, self.R)
        return self._estimates()

    def update(self, ms: Sequence[Measurement]) -> list[Estimate]:
        if self.theta_rad is None:
            raise RuntimeError("call reset() with the first measurements before update()")
        self._check(ms)
        commanded = self.params.roll_input == "commanded"
        z = self._z  # per row: u1, u2, dt, position (3), axis (3), valid
        for i, m in enumerate(ms):
            u2 = m.u_roll_commanded_or_executed if commanded else m.u_roll_rad_per_s
            z[i, 0:3] = (m.u_insert_m_per_s, u2, m.dt_s)
            z[i, 3:6] = m.position_m
            z[i, 6:9] = m.axis
            z[i, 9] = 1.0 if m.valid else 0.0
        _step_rows(self.R, self.p, self.P, self.theta_rad, z, self._cfg, self._Rd)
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


def _run_sequences(inputs: SequenceInputs, params: EKFParams, cfg: np.ndarray, src: np.ndarray, stop: np.ndarray,
                   initial=None, keep=(False, False, False, False), roll_true: np.ndarray | None = None):
    """`_sequence_rows` for filters r reading insertion src[r] with cfg[r] = (κ, q_roll, q_bend,
    q_pos), run for stop[r] samples from `initial` = (R0, p0, P0) (m, ...) or the first reading.
    keep: (theta, position, rotation, cov). Returns (theta (m, T), position (m, T, 3),
    rotation (m, T, 3, 3), cov (m, T, 6, 6): None where not kept; log-likelihood (m,); summed
    squared (sin, cos) error (m,) against roll_true (n, T), or zeros without it)."""
    m, T = len(src), inputs.alpha_rad.shape[1]
    if initial is None:
        R, p, P = initial_state(inputs.position_m[src, 0], inputs.axis[src, 0], inputs.alpha_rad[src, 0], params)
    else:
        R, p, P = (_rows(a, (m,), tail) for a, tail in zip(initial, ((3, 3), (3,), (6, 6))))
    R, p, P = (np.ascontiguousarray(a, dtype=float) for a in (R, p, P))
    outs = [np.empty((m if k else 0, T) + tail) for k, tail in zip(keep, ((), (3,), (3, 3), (6, 6)))]
    ll, sq = np.zeros(m), np.zeros(m)
    truth = np.zeros((0, T)) if roll_true is None else np.ascontiguousarray(roll_true, dtype=float)
    c = np.ascontiguousarray
    _sequence_rows(c(src, dtype=np.int64), c(stop, dtype=np.int64), c(inputs.alpha_rad, dtype=float),
                   c(inputs.u_insert_m_per_s, dtype=float), c(inputs.u_roll_rad_per_s, dtype=float),
                   c(inputs.dt_s, dtype=float), c(inputs.position_m, dtype=float), c(inputs.axis, dtype=float),
                   c(inputs.valid, dtype=bool), c(inputs.lengths, dtype=np.int64), truth, c(cfg, dtype=float),
                   _measurement_diag(params.measurement_cov()), R, p, P, *outs, ll, sq)
    return (*(o if k else None for o, k in zip(outs, keep)), ll, sq)


def filter_sequences(inputs: SequenceInputs, params: EKFParams, keep_rotation: bool = True, keep_cov: bool = False,
                     initial: tuple | None = None):
    """Run the EKF over whole insertions at once (the compiled step, one filter per insertion).

    Returns a dict: theta (n, T) rad unwrapped; position (n, T, 3); rotation (n, T, 3, 3) if
    keep_rotation; cov (n, T, 6, 6) if keep_cov; log_likelihood (n,) summed over updates.
    Sample 0 is the reset; sample k ≥ 1 predicts over the period ending at k, then updates.
    Values past an insertion's length are padding (the filter coasts with zero commands).
    `initial` = (R0 (n, 3, 3), p0 (n, 3), P0 (n, 6, 6)) replaces the reset from the first reading.
    """
    n, T = inputs.alpha_rad.shape
    cfg = np.tile([params.kappa_per_m, params.q_roll_rad2_per_rad, params.q_bend_rad2_per_m, params.q_pos_m2_per_m],
                  (n, 1))
    theta, pos, rot, cov, ll, _ = _run_sequences(inputs, params, cfg, np.arange(n), np.full(n, T), initial,
                                                 (True, True, keep_rotation, keep_cov))
    return {"theta": theta, "position": pos, "rotation": rot, "cov": cov, "log_likelihood": ll}


def sincos_sq_error(theta_est: np.ndarray, theta_true: np.ndarray) -> np.ndarray:
    """Mean over the two components of the squared error of (sin θ, cos θ): 2·sin²(Δθ/2)."""
    return 2.0 * np.sin(0.5 * (theta_est - theta_true)) ** 2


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
    per_chunk = max(1, max_filters // max(n, 1))
    sq = np.zeros(len(combos))
    nll = np.zeros(len(combos))
    for c0 in range(0, len(combos), per_chunk):
        chunk = np.asarray(combos[c0:c0 + per_chunk], dtype=float)
        m = len(chunk)
        # filter j·n + i: grid point j on insertion i, run to the insertion's end (padding adds nothing)
        src = np.tile(np.arange(n), m)
        cfg = np.column_stack([np.full(m * n, base.kappa_per_m), *(np.repeat(chunk[:, j], n) for j in range(3))])
        *_, ll, acc = _run_sequences(inputs, base, cfg, src, inputs.lengths[src], roll_true=roll_true)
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
