"""EM tracker (NDI Aurora class) with a 6-DOF and a 5-DOF tip sensor, and the encoders.

The 6-DOF sensor is the training ground truth and the oracle; the 5-DOF sensor (position
and axis only) is what an external tracker gives at deployment. Both read the same true
tip pose through the same per-insertion field distortion and bias, with independent
noise, then pass through the same latency and dropout model. All randomness comes from the
Generators handed in; MuJoCo adds none.

Frames: readings are in the insertion frame (m, unit axis, rotation tip→insertion). The coil
is mounted on the tip by `coil_mount` (a roll offset and an axis tilt; none by default): both
readings see the coil's frame R·M, the position the tracker's pivot-calibrated tip.

One sensor model, two drivers: `EMTracker` reads one insertion; `TrackerRows` reads many at
once (for `needle_mj.batch`) with the bits of `EMTracker`. They share the noise kernel
(`NoiseModel.step`), the state (`TrackerState`) and the noise supply: every tracker draws its
white noise `NOISE_BLOCK` periods at a time from its own Generators (`EMTracker.draw_noise`),
and numpy's Generators fill a block with the same values as that many single draws, so the
block size and the driver never change a value, and handing state between the drivers never
has to rewind a Generator.
"""

from __future__ import annotations

import math
from collections import deque
from itertools import repeat
from dataclasses import dataclass

import numpy as np

from needle_mj import constants as C
from needle_mj.config import SensorParams
from needle_mj.geometry import mat_vec_rows, rot_z_scalar, so3_exp_rows, so3_exp_scalar


@dataclass(frozen=True)
class Reading5:
    """5-DOF reading: position_m (3,) and unit axis η (3,). `valid` is False on a dropout,
    in which case the values are the last valid reading (as a tracker's "Missing" is held)."""

    position_m: np.ndarray
    axis: np.ndarray
    valid: bool


@dataclass(frozen=True)
class Reading6:
    """6-DOF reading: position_m (3,) and rotation (3, 3) tip→insertion frame."""

    position_m: np.ndarray
    rotation: np.ndarray
    valid: bool


NOISE_BLOCK = 64
"""Periods of white noise a tracker draws at a time (any value gives the same readings)."""


@dataclass(frozen=True)
class NoiseModel:
    """The error model's constants, from `SensorParams`: per component, with a = exp(−T/τ),
    g_{k+1} = a·g_k + √(1−a²)·w_k, g_0 ~ N(0, 1), and error_k = σ·(√(1−f²)·g_k + f·n_k), so
    the stationary RMS is σ whatever the white share f and τ are."""

    a: float
    b: float
    slow: float
    jitter: float
    sigma5: np.ndarray  # (5,): 5-DOF x, y, z (m) and two axis tilts (rad)
    sigma6: np.ndarray  # (6,): 6-DOF x, y, z (m) and three body-frame rotations (rad)

    @classmethod
    def from_params(cls, params: SensorParams) -> "NoiseModel":
        sig5 = np.array([params.position_rms_5dof_m / np.sqrt(3.0)] * 3 + [params.angle_rms_5dof_rad / np.sqrt(2.0)] * 2)
        sig6 = np.array([params.position_rms_6dof_m / np.sqrt(3.0)] * 3 + [params.angle_rms_6dof_rad / np.sqrt(3.0)] * 3)
        if params.roll_rms_6dof_rad is not None:  # the body-frame rotation noise's z component is the roll
            sig6[5] = params.roll_rms_6dof_rad
        f = params.jitter_fraction
        a = math.exp(-C.CONTROL_PERIOD_S / params.error_correlation_time_s)
        return cls(a=a, b=math.sqrt(1.0 - a * a), slow=math.sqrt(max(0.0, 1.0 - f * f)), jitter=f, sigma5=sig5, sigma6=sig6)

    def step(self, g5: np.ndarray, g6: np.ndarray, w5: np.ndarray, w6: np.ndarray):
        """One period: slow states g5 (..., 5), g6 (..., 6) and white draws w5 (..., 10),
        w6 (..., 12) → the new g5, g6 and the errors e5 (..., 5), e6 (..., 6)."""
        g5 = self.a * g5 + self.b * w5[..., :5]
        g6 = self.a * g6 + self.b * w6[..., :6]
        e5 = self.sigma5 * (self.slow * g5 + self.jitter * w5[..., 5:])
        e6 = self.sigma6 * (self.slow * g6 + self.jitter * w6[..., 6:])
        return g5, g6, e5, e6

    def step_scalar(self, g5: list[float], g6: list[float], w5: np.ndarray, w6: np.ndarray):
        """`step` for one tracker in Python floats, with its bits (the same elementwise
        operations): g5 (5), g6 (6) lists, w5 (10,), w6 (12,) → lists g5, g6, e5, e6 (numpy's
        per-call overhead on these 5- and 6-vectors was most of a single insertion's reading)."""
        a, b, slow, jit = self.a, self.b, self.slow, self.jitter
        w5, w6 = w5.tolist(), w6.tolist()
        g5 = [a * g + b * w for g, w in zip(g5, w5)]
        g6 = [a * g + b * w for g, w in zip(g6, w6)]
        e5 = [s * (slow * g + jit * w) for s, g, w in zip(self.sigma5.tolist(), g5, w5[5:])]
        e6 = [s * (slow * g + jit * w) for s, g, w in zip(self.sigma6.tolist(), g6, w6[6:])]
        return g5, g6, e5, e6


def coil_mount(params: SensorParams) -> np.ndarray | None:
    """The coil's mounting rotation M (3, 3), so that the coil frame is R·M for a tip frame R:
    M = Rz(δ)·exp([−ε_y, ε_x, 0]×) with δ = `roll_offset_rad` and (ε_x, ε_y) = `axis_tilt_rad`
    (the tilt's rotation vector is chosen so that Mᵀ·e_z, the tangent seen from the coil, is
    e_z − (ε_x, ε_y, 0) to first order). None for a coaxial coil with no roll offset, which
    the trackers skip (keeping those bits)."""
    ex, ey = (float(v) for v in params.axis_tilt_rad)
    if params.roll_offset_rad == 0.0 and ex == 0.0 and ey == 0.0:
        return None
    M = rot_z_scalar(params.roll_offset_rad)
    return M if ex == 0.0 and ey == 0.0 else M @ so3_exp_scalar(-ey, ex, 0.0)


def coil_mount_angle_rad(params: SensorParams) -> float:
    """The rotation angle of `coil_mount` (rad, 0 for a coaxial coil): how far the 6-DOF reading
    is turned from the bevel frame before noise and latency (with the shipped presets' mount,
    0.53 rad)."""
    M = coil_mount(params)
    return 0.0 if M is None else math.acos(max(-1.0, min(1.0, (float(np.trace(M)) - 1.0) / 2.0)))


@dataclass(frozen=True)
class NoiseBlock:
    """`NOISE_BLOCK` periods of one tracker's white noise: w5 (n, 10), w6 (n, 12) standard
    normals, and the dropout uniforms uf (n,) (zeros when dropouts are off: none are drawn)."""

    w5: np.ndarray
    w6: np.ndarray
    uf: np.ndarray


@dataclass(frozen=True)
class TrackerState:
    """What a tracker's next readings depend on, besides its Generators and its per-insertion
    bias and distortion: the slow errors, the latency line (true poses (position, rotation),
    oldest first), the readings a dropout holds, and the noise block being used."""

    g5: np.ndarray
    g6: np.ndarray
    delay: tuple[tuple[np.ndarray, np.ndarray], ...]
    last5: "Reading5 | None"
    last6: "Reading6 | None"
    noise: NoiseBlock | None
    noise_used: int  # periods of `noise` consumed (NOISE_BLOCK: the next reading draws a block)


class EMTracker:
    """Both sensors' error = slow Gauss–Markov part + white jitter (`NoiseModel`)."""

    def __init__(self, params: SensorParams):
        self.params = params
        self.noise_model = NoiseModel.from_params(params)
        self.mount = coil_mount(params)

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
        self._g5 = rng_5dof.standard_normal(5).tolist()  # stationary start of the slow errors (floats: `NoiseModel.step_scalar`)
        self._g6 = rng_6dof.standard_normal(6).tolist()
        self._delay: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=p.latency_steps + 1)
        self._last5: Reading5 | None = None
        self._last6: Reading6 | None = None
        self._noise: NoiseBlock | None = None
        self._used = NOISE_BLOCK

    def draw_noise(self) -> NoiseBlock:
        """The next `NOISE_BLOCK` periods of white noise from this insertion's Generators (the
        noise streams advance every sample, whether or not it drops out)."""
        n = NOISE_BLOCK
        uf = self._rngf.random(n) if self.params.dropout_probability > 0 else np.zeros(n)
        return NoiseBlock(self._rng5.standard_normal((n, 10)), self._rng6.standard_normal((n, 12)), uf)

    @property
    def generators(self) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
        """The 5-DOF, 6-DOF and fault Generators handed to `reset`."""
        return self._rng5, self._rng6, self._rngf

    @property
    def state(self) -> TrackerState:
        return TrackerState(
            np.array(self._g5), np.array(self._g6), tuple((p.copy(), R.copy()) for p, R in self._delay),
            self._last5, self._last6, self._noise, self._used,
        )

    @state.setter
    def state(self, s: TrackerState) -> None:
        self._g5, self._g6 = np.asarray(s.g5, dtype=float).tolist(), np.asarray(s.g6, dtype=float).tolist()
        self._delay = deque(((p.copy(), R.copy()) for p, R in s.delay), maxlen=self.params.latency_steps + 1)
        self._last5, self._last6 = s.last5, s.last6
        self._noise, self._used = s.noise, s.noise_used

    def measure(self, position: np.ndarray, rotation: np.ndarray) -> tuple[Reading5, Reading6]:
        """Read the true tip pose (position (3,) m, rotation (3, 3)) once per control period."""
        p = self.params
        self._delay.append((position.copy(), rotation.copy()))
        pos, R = self._delay[0]  # oldest held sample = latency_steps periods ago
        seen = self.distortion @ pos + self.bias_m

        if self._used == NOISE_BLOCK:
            self._noise, self._used = self.draw_noise(), 0
        k, noise = self._used, self._noise
        self._used = k + 1
        self._g5, self._g6, e5, e6 = self.noise_model.step_scalar(self._g5, self._g6, noise.w5[k], noise.w6[k])
        dropped = p.dropout_probability > 0 and noise.uf[k] < p.dropout_probability

        if dropped and self._last5 is not None:
            r5 = Reading5(self._last5.position_m, self._last5.axis, False)
            r6 = Reading6(self._last6.position_m, self._last6.rotation, False)
        else:
            # (the 3-vector sums in Python floats: the same elementwise operations as numpy's)
            # the coil frame R·M (`coil_mount`: roll offset and axis tilt; skipped when coaxial)
            Rc = R if self.mount is None else R @ self.mount
            (r00, r01, _), (r10, r11, _), (r20, r21, _) = Rc.tolist()
            sx, sy, sz = seen.tolist()
            # axis noise: a rotation about an axis perpendicular to η (coil x/y): w = Rc[:, 0]·n_x + Rc[:, 1]·n_y
            nx, ny = e5[3], e5[4]
            axis = so3_exp_scalar(r00 * nx + r01 * ny, r10 * nx + r11 * ny, r20 * nx + r21 * ny) @ Rc[:, 2]
            r5 = Reading5(np.array((sx + e5[0], sy + e5[1], sz + e5[2])), axis / math.sqrt(axis @ axis), True)
            r6 = Reading6(np.array((sx + e6[0], sy + e6[1], sz + e6[2])), Rc @ so3_exp_scalar(e6[3], e6[4], e6[5]), True)
            self._last5, self._last6 = r5, r6
        return r5, r6


class TrackerRows:
    """B trackers of one `SensorParams` read together, with the bits of each one's
    `EMTracker.measure`: the same kernel and operations over a leading batch axis (small
    products as stacked matmul, sin/cos from `math`, see `geometry`).

    `load(i, tracker)` takes over tracker i's state (and its Generators, for noise blocks);
    `store(i)` hands it back, after which the EMTracker reads on as if it had read every
    sample itself. Rows are selected by `sel`: a slice or sorted indices into 0…B−1.
    """

    def __init__(self, params: SensorParams, n: int):
        self.params, self.model, self.n = params, NoiseModel.from_params(params), n
        L1 = params.latency_steps + 1
        self._L1 = L1
        self._all = np.arange(n)
        self._trackers: list[EMTracker | None] = [None] * n
        self._bias, self._dist = np.zeros((n, 3)), np.zeros((n, 3, 3))
        self._g5, self._g6 = np.zeros((n, 5)), np.zeros((n, 6))
        self._line_p, self._line_R = np.zeros((n, L1, 3)), np.zeros((n, L1, 3, 3))  # ring: sample c in slot c % L1
        self._count = np.zeros(n, dtype=np.int64)
        self._w5, self._w6, self._uf = np.zeros((n, NOISE_BLOCK, 10)), np.zeros((n, NOISE_BLOCK, 12)), np.zeros((n, NOISE_BLOCK))
        self._used = np.full(n, NOISE_BLOCK, dtype=np.int64)
        self._last5: list[Reading5 | None] = [None] * n
        self._last6: list[Reading6 | None] = [None] * n
        self._mount = coil_mount(params)

    def load(self, i: int, tracker: EMTracker) -> None:
        st = tracker.state
        self._trackers[i] = tracker
        self._bias[i], self._dist[i] = tracker.bias_m, tracker.distortion
        self._g5[i], self._g6[i] = st.g5, st.g6
        for c, (p, R) in enumerate(st.delay):  # held samples as samples 0…m−1 (only their order matters)
            self._line_p[i, c % self._L1], self._line_R[i, c % self._L1] = p, R
        self._count[i] = len(st.delay)
        if st.noise is not None:
            self._w5[i], self._w6[i], self._uf[i] = st.noise.w5, st.noise.w6, st.noise.uf
        self._used[i] = st.noise_used
        self._last5[i], self._last6[i] = st.last5, st.last6

    def store(self, i: int) -> None:
        c, L1 = int(self._count[i]), self._L1
        delay = tuple((self._line_p[i, j % L1].copy(), self._line_R[i, j % L1].copy()) for j in range(max(0, c - L1), c))
        used = int(self._used[i])
        noise = NoiseBlock(self._w5[i].copy(), self._w6[i].copy(), self._uf[i].copy()) if used < NOISE_BLOCK else None
        self._trackers[i].state = TrackerState(
            self._g5[i].copy(), self._g6[i].copy(), delay, self._last5[i], self._last6[i], noise, used,
        )

    def _noise(self, rows: np.ndarray):
        k = self._used[rows]
        if (k >= NOISE_BLOCK).any():
            for i in rows[k >= NOISE_BLOCK].tolist():
                blk = self._trackers[i].draw_noise()
                self._w5[i], self._w6[i], self._uf[i] = blk.w5, blk.w6, blk.uf
                self._used[i] = 0
            k = self._used[rows]
        self._used[rows] = k + 1
        return self._w5[rows, k], self._w6[rows, k], self._uf[rows, k]

    def measure(self, sel, position: np.ndarray, rotation: np.ndarray) -> tuple[list[Reading5], list[Reading6]]:
        """`EMTracker.measure` for the rows `sel`, whose true poses are (b, 3), (b, 3, 3)."""
        rows = self._all[sel]
        L1 = self._L1
        c = self._count[rows]
        self._line_p[rows, c % L1], self._line_R[rows, c % L1] = position, rotation
        self._count[rows] = c + 1
        if L1 == 1:
            pos, R = position, rotation
        else:  # the oldest held sample
            oldest = np.maximum(c + 1 - L1, 0) % L1
            pos, R = self._line_p[rows, oldest], self._line_R[rows, oldest]
        seen = mat_vec_rows(self._dist[sel], pos) + self._bias[sel]
        w5, w6, uf = self._noise(rows)
        g5, g6, e5, e6 = self.model.step(self._g5[sel], self._g6[sel], w5, w6)
        self._g5[sel], self._g6[sel] = g5, g6
        # axis noise: a rotation about an axis perpendicular to η (coil x/y); both sensors'
        # rotation noise in one call
        b = len(rows)
        Rc = R if self._mount is None else R @ self._mount  # the coil frame (`coil_mount`)
        w = Rc[:, :, 0] * e5[:, 3:4] + Rc[:, :, 1] * e5[:, 4:5]
        rv = np.concatenate([w, e6[:, 3:]])
        S = so3_exp_rows(rv[:, 0], rv[:, 1], rv[:, 2])
        axis = np.matmul(S[:b], Rc[:, :, 2:3])[..., 0]
        axis = axis / np.sqrt(np.matmul(axis[:, None, :], axis[:, :, None])[:, 0])
        p5 = seen + e5[:, :3]
        p6 = seen + e6[:, :3]
        R6 = Rc @ S[b:]
        last5, last6 = self._last5, self._last6
        dropout = self.params.dropout_probability
        if dropout <= 0:  # no dropouts: every reading is new (map: the same objects, without a Python loop body)
            r5s = list(map(Reading5, p5, axis, repeat(True, b)))
            r6s = list(map(Reading6, p6, R6, repeat(True, b)))
            if b == self.n:
                self._last5, self._last6 = r5s.copy(), r6s.copy()
            else:
                for j, i in enumerate(rows.tolist()):
                    last5[i], last6[i] = r5s[j], r6s[j]
            return r5s, r6s
        r5s, r6s = [], []
        dropped = (uf < dropout).tolist()
        for j, i in enumerate(rows.tolist()):
            if dropped[j] and last5[i] is not None:
                l5, l6 = last5[i], last6[i]
                r5, r6 = Reading5(l5.position_m, l5.axis, False), Reading6(l6.position_m, l6.rotation, False)
            else:
                r5, r6 = Reading5(p5[j], axis[j], True), Reading6(p6[j], R6[j], True)
                last5[i], last6[i] = r5, r6
            r5s.append(r5)
            r6s.append(r6)
        return r5s, r6s


__all__ = ["NOISE_BLOCK", "EMTracker", "coil_mount", "coil_mount_angle_rad", "NoiseBlock", "NoiseModel", "Reading5", "Reading6", "TrackerRows", "TrackerState"]
