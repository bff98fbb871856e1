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
from needle_mj.geometry import from_swing_twist_fast, twist_angle_fast, twist_angle_fast_rows, unwrap_next_rows


@dataclass(frozen=True)
class Measurement:
    """What an estimator sees at one control step.

    position (3,) m and axis (3,) unit: the 5-DOF reading (held values when `valid` is False).
    alpha: actuator roll α (rad), from the encoder.
    u_insert (m/s), u_roll (rad/s): commands applied over the period ending at this sample
    (zero at reset). rotation6 (3, 3): the 6-DOF reading, given only to the oracle.
    """

    position: np.ndarray
    axis: np.ndarray
    alpha: float
    u_insert: float = 0.0
    u_roll: float = 0.0
    insert_len: float = 0.0
    valid: bool = True
    dt: float = C.CONTROL_PERIOD_S
    rotation6: np.ndarray | None = None
    position6: np.ndarray | None = None

    @classmethod
    def from_observation(cls, obs, with_6dof: bool = False) -> "Measurement":
        return cls(
            position=obs.sensor5.position,
            axis=obs.sensor5.axis,
            alpha=obs.alpha,
            u_insert=obs.u_insert,
            u_roll=obs.u_roll,
            insert_len=obs.insert_len,
            valid=obs.sensor5.valid,
            rotation6=obs.sensor6.rotation if with_6dof else None,
            position6=obs.sensor6.position if with_6dof else None,
        )


@dataclass(frozen=True)
class Estimate:
    """θ̃ (rad, unwrapped where the estimator tracks it), p̃ (3,) m and R̃ (3, 3)."""

    theta: float
    position: np.ndarray
    rotation: np.ndarray


class Estimator(ABC):
    """Base class. Subclasses set `name` and implement `reset` and `update`."""

    name: ClassVar[str] = "estimator"
    needs_6dof: ClassVar[bool] = False

    @abstractmethod
    def reset(self, m: Measurement) -> Estimate: ...

    @abstractmethod
    def update(self, m: Measurement) -> Estimate: ...

    # Batched form: many insertions in lockstep. The default loops over independent copies;
    # estimators with a vectorised core override `batch`.
    def batch(self, n: int) -> "BatchEstimator":
        return LoopBatch([self.clone() for _ in range(n)])

    def clone(self) -> "Estimator":
        import copy

        return copy.deepcopy(self)


class BatchEstimator(ABC):
    """n insertions at once: lists of measurements in, lists of estimates out."""

    @abstractmethod
    def reset(self, ms: Sequence[Measurement]) -> list[Estimate]: ...

    @abstractmethod
    def update(self, ms: Sequence[Measurement]) -> list[Estimate]: ...


class LoopBatch(BatchEstimator):
    def __init__(self, members: list[Estimator]):
        self.members = members

    def reset(self, ms: Sequence[Measurement]) -> list[Estimate]:
        return [e.reset(m) for e, m in zip(self.members, ms, strict=True)]

    def update(self, ms: Sequence[Measurement]) -> list[Estimate]:
        return [e.update(m) for e, m in zip(self.members, ms, strict=True)]


class OracleEstimator(Estimator):
    """The embedded 6-DOF EM sensor: how the paper collected its training data."""

    name = "oracle"
    needs_6dof = True

    def reset(self, m: Measurement) -> Estimate:
        self._theta = 0.0
        return self.update(m)

    def update(self, m: Measurement) -> Estimate:
        if m.rotation6 is None or m.position6 is None:
            raise ValueError("the oracle needs the 6-DOF reading (Measurement.rotation6/position6)")
        raw = twist_angle_fast(m.rotation6)
        from needle_mj.geometry import unwrap_next

        self._theta = unwrap_next(self._theta, raw)
        return Estimate(self._theta, m.position6, m.rotation6)

    def batch(self, n: int) -> "OracleBatch":
        return OracleBatch(n)


class OracleBatch(BatchEstimator):
    """n oracles in lockstep: the same bits as n `OracleEstimator`s (the swing–twist roll of
    the 6-DOF readings, vectorised with `twist_angle_fast_rows`), at a fraction of the cost
    per insertion (the closed loop of `needle-mj generate`)."""

    needs_6dof = True

    def __init__(self, n: int):
        self.n = n

    def reset(self, ms: Sequence[Measurement]) -> list[Estimate]:
        self._theta = np.zeros(self.n)
        return self.update(ms)

    def update(self, ms: Sequence[Measurement]) -> list[Estimate]:
        if len(ms) != self.n:
            raise ValueError(f"this batch holds {self.n} insertions, got {len(ms)} measurements")
        if any(m.rotation6 is None or m.position6 is None for m in ms):
            raise ValueError("the oracle needs the 6-DOF reading (Measurement.rotation6/position6)")
        self._theta = unwrap_next_rows(self._theta, twist_angle_fast_rows(np.array([m.rotation6 for m in ms])))
        return [Estimate(th, m.position6, m.rotation6) for th, m in zip(self._theta.tolist(), ms)]


class RigidEstimator(Estimator):
    """A torsionally rigid needle: θ̃ = α."""

    name = "rigid"

    def reset(self, m: Measurement) -> Estimate:
        return self.update(m)

    def update(self, m: Measurement) -> Estimate:
        return Estimate(m.alpha, m.position, from_swing_twist_fast(m.axis, m.alpha))
