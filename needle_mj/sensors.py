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

from needle_mj.config import SensorParams
from needle_mj.geometry import so3_exp_fast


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
    def __init__(self, params: SensorParams):
        self.params = params
        self._sig_p5 = params.position_rms_5dof_m / np.sqrt(3.0)
        self._sig_a5 = params.angle_rms_5dof_rad / np.sqrt(2.0)
        self._sig_p6 = params.position_rms_6dof_m / np.sqrt(3.0)
        self._sig_a6 = params.angle_rms_6dof_rad / np.sqrt(3.0)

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
        n5 = self._rng5.standard_normal(5)
        n6 = self._rng6.standard_normal(6)
        n5p, n5a = n5[:3] * self._sig_p5, n5[3:] * self._sig_a5
        n6p, n6a = n6[:3] * self._sig_p6, n6[3:] * self._sig_a6
        dropped = p.dropout_probability > 0 and self._rngf.random() < p.dropout_probability

        if dropped and self._last5 is not None:
            r5 = Reading5(self._last5.position, self._last5.axis, False)
            r6 = Reading6(self._last6.position, self._last6.rotation, False)
        else:
            # axis noise: a rotation about an axis perpendicular to η (tip x/y)
            w = R[:, 0] * n5a[0] + R[:, 1] * n5a[1]
            axis = so3_exp_fast(w[0], w[1], w[2]) @ R[:, 2]
            r5 = Reading5(seen + n5p, axis / math.sqrt(axis @ axis), True)
            r6 = Reading6(seen + n6p, R @ so3_exp_fast(n6a[0], n6a[1], n6a[2]), True)
            self._last5, self._last6 = r5, r6
        return r5, r6
