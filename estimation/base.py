"""The one estimator interface, and the two baselines (oracle, rigid).

An estimator is reset with the first measurement of an insertion and then updated once per
40 Hz control step. Each measurement carries the 5-DOF tracker reading (p, η), the
actuator roll α and the commands applied over the period that just ended. It returns the
roll estimate θ̃ and the full pose estimate (p̃, R̃); roll-only estimators rebuild
R̃ = S(η)·Rz(θ̃) from the sensed axis (docs/conventions.md "Angles").

Frames: insertion frame; R̃ maps tip-frame vectors to it. Units: m, rad, s.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from needle_mj import constants as C
from needle_mj.geometry import from_swing_twist_scalar, twist_angle, unwrap_next_scalar
from needle_mj.kernels import unwrap_roll_rows


@dataclass(frozen=True)
class Measurement:
    """What an estimator sees at one control step.

    position_m (3,) and axis (3,) unit: the 5-DOF reading (held values when `valid` is False).
    alpha_rad: actuator roll α, from the encoder. insert_len_m: the insertion length.
    u_insert_m_per_s, u_roll_rad_per_s: the rates the drive executed over the period ending at
    this sample (zero at reset). u_roll_command_rad_per_s: the roll rate the controller commanded
    for that period, where known (the closed loop, a simulated dataset); None where it is not (a
    real recording), and then the executed rate is the best knowledge of it. With actuator
    latency the drive executes a command periods late, and a skipped short reversal not at all.
    dt_s: the period. rotation6 (3, 3) and position6_m (3,): the 6-DOF reading, given only to
    the oracle.
    """

    position_m: np.ndarray
    axis: np.ndarray
    alpha_rad: float
    u_insert_m_per_s: float = 0.0
    u_roll_rad_per_s: float = 0.0
    insert_len_m: float = 0.0
    valid: bool = True
    dt_s: float = C.CONTROL_PERIOD_S
    rotation6: np.ndarray | None = None
    position6_m: np.ndarray | None = None
    u_roll_command_rad_per_s: float | None = None

    @property
    def u_roll_commanded_or_executed(self) -> float:
        """The commanded roll rate where known, else the executed one (rad/s)."""
        return self.u_roll_rad_per_s if self.u_roll_command_rad_per_s is None else self.u_roll_command_rad_per_s

    @classmethod
    def from_observation(cls, obs, with_6dof: bool = False, u_roll_command: float | None = None) -> "Measurement":
        return cls(
            position_m=obs.sensor5.position_m,
            axis=obs.sensor5.axis,
            alpha_rad=obs.alpha_rad,
            u_insert_m_per_s=obs.u_insert_m_per_s,
            u_roll_rad_per_s=obs.u_roll_rad_per_s,
            insert_len_m=obs.insert_len_m,
            valid=obs.sensor5.valid,
            rotation6=obs.sensor6.rotation if with_6dof else None,
            position6_m=obs.sensor6.position_m if with_6dof else None,
            u_roll_command_rad_per_s=None if u_roll_command is None else float(u_roll_command),
        )


@dataclass(frozen=True)
class Estimate:
    """theta_rad θ̃ (unwrapped where the estimator tracks it), position_m p̃ (3,) and rotation R̃ (3, 3)."""

    theta_rad: float
    position_m: np.ndarray
    rotation: np.ndarray


class Estimator(ABC):
    """Base class. Subclasses set `name` and implement `reset` and `update`."""

    name: ClassVar[str] = "estimator"
    needs_6dof: ClassVar[bool] = False

    @abstractmethod
    def reset(self, m: Measurement) -> Estimate:
        """Start an insertion with its first measurement; returns the first estimate."""

    @abstractmethod
    def update(self, m: Measurement) -> Estimate:
        """One control step (25 ms) later: the next measurement in, the estimate out."""

    # Batched form: many insertions in lockstep. The default loops over independent copies;
    # estimators with a vectorised core override `batch`.
    def batch(self, n: int) -> "BatchEstimator":
        """n insertions in lockstep, each starting from a copy of this estimator."""
        return LoopBatch([self.clone() for _ in range(n)])

    def clone(self) -> "Estimator":
        """An independent copy (its own state), e.g. one per insertion."""
        import copy

        return copy.deepcopy(self)


class BatchEstimator(ABC):
    """n insertions at once: lists of measurements in, lists of estimates out."""

    @abstractmethod
    def reset(self, ms: Sequence[Measurement]) -> list[Estimate]:
        """Start every insertion with its first measurement (one per insertion, in order)."""

    @abstractmethod
    def update(self, ms: Sequence[Measurement]) -> list[Estimate]:
        """One control step of every insertion."""


class LoopBatch(BatchEstimator):
    """The default batch: independent estimators, stepped one after another."""

    def __init__(self, members: list[Estimator]):
        self.members = members

    def reset(self, ms: Sequence[Measurement]) -> list[Estimate]:
        return [e.reset(m) for e, m in zip(self.members, ms, strict=True)]

    def update(self, ms: Sequence[Measurement]) -> list[Estimate]:
        return [e.update(m) for e, m in zip(self.members, ms, strict=True)]


class BatchOfOne(Estimator):
    """An estimator of one insertion that runs its vectorised batch on one row, so that single
    and batched runs are one piece of code with the same bits. A subclass implements `batch(n)`
    and calls `super().__init__()` once `batch` can build (its parameters set); the row's state
    lives in `_one`."""

    def __init__(self):
        self._one = self.batch(1)

    @abstractmethod
    def batch(self, n: int) -> "BatchEstimator":
        """n insertions of this estimator in lockstep."""

    def reset(self, m: Measurement) -> Estimate:
        return self._one.reset((m,))[0]

    def update(self, m: Measurement) -> Estimate:
        return self._one.update((m,))[0]


class FilterOfOne(BatchOfOne):
    """A `BatchOfOne` of a filter whose batch holds R (n, 3, 3), p (n, 3) m and P (n, k, k):
    this insertion's rows."""

    @property
    def R(self) -> np.ndarray:
        return self._one.R[0]

    @property
    def p(self) -> np.ndarray:
        return self._one.p[0]

    @property
    def P(self) -> np.ndarray:
        return self._one.P[0]


class OracleEstimator(BatchOfOne):
    """The embedded 6-DOF EM sensor: how the paper collected its training data. It reports the
    coil's frame as it reads it: where the coil is mounted off the bevel
    (`SensorParams.roll_offset_rad`, `axis_tilt_rad`; the shipped presets' coil is rolled
    0.53 rad and tilted 2.3°), it is off the bevel by that mount, as the recorded set-up's
    6-DOF sensor was, and scoring it against the simulator's bevel roll shows that offset."""

    name = "oracle"
    needs_6dof = True

    def batch(self, n: int) -> "OracleBatch":
        return OracleBatch(n)


class OracleBatch(BatchEstimator):
    """n oracles in lockstep (`OracleEstimator` is a batch of one): the unwrapped swing–twist roll
    of the 6-DOF readings (`kernels.unwrap_roll_rows`; `geometry.twist_angle` near a half turn)."""

    needs_6dof = True

    def __init__(self, n: int):
        self.n = n
        self._raw = np.empty(n)

    def reset(self, ms: Sequence[Measurement]) -> list[Estimate]:
        self._theta = np.zeros(self.n)
        return self.update(ms)

    def update(self, ms: Sequence[Measurement]) -> list[Estimate]:
        if len(ms) != self.n:
            raise ValueError(f"this batch holds {self.n} insertions, got {len(ms)} measurements")
        if any(m.rotation6 is None or m.position6_m is None for m in ms):
            raise ValueError("the oracle needs the 6-DOF reading (Measurement.rotation6/position6)")
        R = np.array([m.rotation6 for m in ms], dtype=float)
        if unwrap_roll_rows(R, self._theta, self._raw):  # near a half turn: the reference split
            for i in np.flatnonzero(np.isnan(self._raw)).tolist():
                self._theta[i] = unwrap_next_scalar(float(self._theta[i]), float(twist_angle(R[i][None])[0]))
        return [Estimate(th, m.position6_m, m.rotation6) for th, m in zip(self._theta.tolist(), ms)]


class RigidEstimator(Estimator):
    """A torsionally rigid needle: θ̃ = α."""

    name = "rigid"

    def reset(self, m: Measurement) -> Estimate:
        return self.update(m)

    def update(self, m: Measurement) -> Estimate:
        return Estimate(m.alpha_rad, m.position_m, from_swing_twist_scalar(m.axis, m.alpha_rad))
