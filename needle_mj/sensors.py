"""EM tracker (NDI Aurora class) with a 6-DOF and a 5-DOF tip sensor, and the encoders.

The 6-DOF sensor is the training ground truth and the oracle; the 5-DOF sensor (position
and axis only) is what an external tracker gives at deployment. Both read the same true
tip pose through the same per-insertion field distortion and bias, with independent
noise, then pass through the same latency and dropout model. All randomness comes from the
Generators handed in; MuJoCo adds none.

Frames: readings are in the insertion frame (m, unit axis, rotation tip→insertion).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from needle_mj import constants as C
from needle_mj.config import SensorParams
from needle_mj.geometry import rot_z_fast, so3_exp_fast


@dataclass(frozen=True)
class Reading5:
    """5-DOF reading: position (3,) m and unit axis η (3,). `valid` is False on a dropout,
    in which case the values are the last valid reading (as a tracker's "Missing" is held)."""

    position: np.ndarray
    axis: np.ndarray
    valid: bool


@dataclass(frozen=True)
class Reading6:
    """6-DOF reading: position (3,) m and rotation (3, 3) tip→insertion frame."""

    position: np.ndarray
    rotation: np.ndarray
    valid: bool


class EMTracker:
    """Both sensors' error = slow Gauss–Markov part + white jitter (see `SensorParams`).

    Per component, with a = exp(−T/τ): g_{k+1} = a·g_k + √(1−a²)·w_k, g_0 ~ N(0, 1), and
    error_k = σ·(√(1−f²)·g_k + f·n_k), so the stationary RMS is σ whatever f and τ are.
    """

    def __init__(self, params: SensorParams):
        self.params = params
        # per-component standard deviations: 5-DOF (x, y, z, two axis tilts), 6-DOF (x, y, z, 3 rotations)
        self._sig5 = np.array([params.position_rms_5dof_m / np.sqrt(3.0)] * 3 + [params.angle_rms_5dof_rad / np.sqrt(2.0)] * 2)
        self._sig6 = np.array([params.position_rms_6dof_m / np.sqrt(3.0)] * 3 + [params.angle_rms_6dof_rad / np.sqrt(3.0)] * 3)
        if params.roll_rms_6dof_rad is not None:  # the body-frame rotation noise's z component is the roll
            self._sig6[5] = params.roll_rms_6dof_rad
        f = params.jitter_fraction
        self._jit, self._slow = f, math.sqrt(max(0.0, 1.0 - f * f))
        self._a = math.exp(-C.CONTROL_PERIOD_S / params.error_correlation_time_s)
        self._b = math.sqrt(1.0 - self._a * self._a)

    def reset(
        self,
        rng_5dof: np.random.Generator,
        rng_6dof: np.random.Generator,
        rng_faults: np.random.Generator,
    ) -> None:
        """Start an insertion: draw its bias and field distortion, clear latency and hold."""
        p = self.params
        self._rng5, self._rng6, self._rngf = rng_5dof, rng_6dof, rng_faults
        self.bias_m = np.asarray(p.bias_m, dtype=float) + rng_faults.normal(0.0, 1.0, 3) * p.bias_spread_m
        self.distortion = np.eye(3) + rng_faults.normal(0.0, 1.0, (3, 3)) * p.distortion_per_m
        self._g5 = rng_5dof.standard_normal(5)  # stationary start of the slow errors
        self._g6 = rng_6dof.standard_normal(6)
        self._delay: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=p.latency_steps + 1)
        self._last5: Reading5 | None = None
        self._last6: Reading6 | None = None

    def measure(self, position: np.ndarray, rotation: np.ndarray) -> tuple[Reading5, Reading6]:
        """Read the true tip pose (position (3,) m, rotation (3, 3)) once per control period."""
        p = self.params
        self._delay.append((position.copy(), rotation.copy()))
        pos, R = self._delay[0]  # oldest held sample = latency_steps periods ago
        seen = self.distortion @ pos + self.bias_m

        # noise streams advance every sample, whether or not it drops out
        w5, w6 = self._rng5.standard_normal(10), self._rng6.standard_normal(12)
        self._g5 = self._a * self._g5 + self._b * w5[:5]
        self._g6 = self._a * self._g6 + self._b * w6[:6]
        e5 = self._sig5 * (self._slow * self._g5 + self._jit * w5[5:])
        e6 = self._sig6 * (self._slow * self._g6 + self._jit * w6[6:])
        n5p, n5a = e5[:3], e5[3:]
        n6p, n6a = e6[:3], e6[3:]
        dropped = p.dropout_probability > 0 and self._rngf.random() < p.dropout_probability

        if dropped and self._last5 is not None:
            r5 = Reading5(self._last5.position, self._last5.axis, False)
            r6 = Reading6(self._last6.position, self._last6.rotation, False)
        else:
            # axis noise: a rotation about an axis perpendicular to η (tip x/y)
            w = R[:, 0] * n5a[0] + R[:, 1] * n5a[1]
            axis = so3_exp_fast(w[0], w[1], w[2]) @ R[:, 2]
            r5 = Reading5(seen + n5p, axis / math.sqrt(axis @ axis), True)
            # a mounting roll δ of the coil frame: R·Rz(δ) (skipped at δ = 0, keeping those bits)
            R6 = R if p.roll_offset_rad == 0.0 else R @ rot_z_fast(p.roll_offset_rad)
            r6 = Reading6(seen + n6p, R6 @ so3_exp_fast(n6a[0], n6a[1], n6a[2]), True)
            self._last5, self._last6 = r5, r6
        return r5, r6
