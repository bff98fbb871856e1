"""EM tracker (NDI Aurora class) with a 6-DOF and a 5-DOF tip sensor, and the encoders.

The 6-DOF sensor is the training ground truth and the oracle; the 5-DOF sensor (position
and axis only) is what an external tracker gives at deployment. Both read the same true
tip pose through the same per-insertion field distortion and bias, with independent
noise, then pass through the same latency and dropout model. All randomness comes from the
Generators handed in; MuJoCo adds none.

Frames: readings are in the insertion frame (m, unit axis, rotation tip→insertion). The coil
is mounted on the tip by `coil_mount` (a roll offset and an axis tilt; none by default): both
readings see the coil's frame R·M, the position the tracker's pivot-calibrated tip.

One sensor model, one reading path: `EMTracker` is the component (its Generators, bias,
distortion and state); every reading, of one insertion or of a batch, goes through
`TrackerRows` (the trackers' states as rows) and the compiled `kernels.tracker_read_row`, which
the period kernel (`kernels.period_rows`) calls on the coil pose it computes and
`TrackerRows.read` on a pose given (what the sensor's own tests drive). A dropout holds the
last reading (`TrackerRows.reading`).
Every tracker draws its white noise `NOISE_BLOCK` periods at a time from its own Generators
(`EMTracker.draw_noise`), and numpy's Generators fill a block with the same values as that many
single draws, so the block size never changes a value, and handing state between `EMTracker`
and `TrackerRows` never has to rewind a Generator.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from itertools import repeat

import numpy as np

from needle_mj import constants as C
from needle_mj.config import SensorParams
from needle_mj.geometry import rot_z
from needle_mj import kernels as K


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


def coil_mount(params: SensorParams) -> np.ndarray | None:
    """The coil's mounting rotation M (3, 3), so that the coil frame is R·M for a tip frame R:
    M = Rz(δ)·exp([−ε_y, ε_x, 0]×) with δ = `roll_offset_rad` and (ε_x, ε_y) = `axis_tilt_rad`
    (the tilt's rotation vector is chosen so that Mᵀ·e_z, the tangent seen from the coil, is
    e_z − (ε_x, ε_y, 0) to first order). None for a coaxial coil with no roll offset, which
    the trackers skip (keeping those bits)."""
    ex, ey = (float(v) for v in params.axis_tilt_rad)
    if params.roll_offset_rad == 0.0 and ex == 0.0 and ey == 0.0:
        return None
    M = rot_z(float(params.roll_offset_rad))
    if ex == 0.0 and ey == 0.0:
        return M
    tilt = np.empty((3, 3))
    K.so3_exp_into(-ey, ex, 0.0, tilt)
    return M @ tilt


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
    """One insertion's tracker: both sensors' error = slow Gauss–Markov part + white jitter
    (`NoiseModel`), through its per-insertion bias and distortion. It is read through
    `TrackerRows` (`load` it into a row, `read` or step the period, `store` it back)."""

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
        self._g5 = rng_5dof.standard_normal(5)  # stationary start of the slow errors
        self._g6 = rng_6dof.standard_normal(6)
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
            self._g5.copy(), self._g6.copy(), tuple((p.copy(), R.copy()) for p, R in self._delay),
            self._last5, self._last6, self._noise, self._used,
        )

    @state.setter
    def state(self, s: TrackerState) -> None:
        self._g5, self._g6 = np.array(s.g5, dtype=float), np.array(s.g6, dtype=float)
        self._delay = deque(((p.copy(), R.copy()) for p, R in s.delay), maxlen=self.params.latency_steps + 1)
        self._last5, self._last6 = s.last5, s.last6
        self._noise, self._used = s.noise, s.noise_used


_NO_MOUNT = np.zeros((0, 0))  # the kernels' "coaxial coil, no roll offset"


class TrackerRows:
    """The state of B trackers of one `SensorParams`, as rows: what every reading goes through,
    of a batch of one and of B alike (`kernels.tracker_read_row`, from the period kernel
    `kernels.period_rows` or from `read`). Public arrays (layouts in `needle_mj.kernels`): `trk`
    (B, 23) bias, distortion, slow errors; `line` (B, L1, 12) the latency line; `noise`
    (B, NOISE_BLOCK, 23) the current noise block; `counts` (B, 2) samples in the line, noise
    periods used; `last5`, `last6` the readings a dropout holds; `kernel_mount` the coil mount
    as the kernels take it.

    `load(i, tracker)` takes over tracker i's state (and its Generators, for noise blocks);
    `store(i)` hands it back, after which the EMTracker reads on as if it had read every
    sample itself.
    """

    def __init__(self, params: SensorParams, n: int):
        self.params, self.model, self.n = params, NoiseModel.from_params(params), n
        self.latency_line = L1 = params.latency_steps + 1
        self._trackers: list[EMTracker | None] = [None] * n
        self.trk = np.zeros((n, 23))
        self.line = np.zeros((n, L1, 12))  # ring: sample c in slot c % L1
        self.noise = np.zeros((n, NOISE_BLOCK, 23))
        self.counts = np.zeros((n, 2), dtype=np.int64)
        self.counts[:, 1] = NOISE_BLOCK
        self.last5: list[Reading5 | None] = [None] * n
        self.last6: list[Reading6 | None] = [None] * n
        self.mount = coil_mount(params)
        self.kernel_mount = _NO_MOUNT if self.mount is None else self.mount

    def load(self, i: int, tracker: EMTracker) -> None:
        st = tracker.state
        self._trackers[i] = tracker
        t = self.trk[i]
        t[0:3], t[3:12], t[12:17], t[17:23] = tracker.bias_m, tracker.distortion.ravel(), st.g5, st.g6
        L1 = self.latency_line
        for c, (p, R) in enumerate(st.delay):  # held samples as samples 0…m−1 (only their order matters)
            self.line[i, c % L1, 0:3], self.line[i, c % L1, 3:12] = p, R.ravel()
        self.counts[i, 0] = len(st.delay)
        if st.noise is not None:
            self._fill(i, st.noise)
        self.counts[i, 1] = st.noise_used
        self.last5[i], self.last6[i] = st.last5, st.last6

    def _fill(self, i: int, blk: NoiseBlock) -> None:
        self.noise[i, :, 0:10], self.noise[i, :, 10:22], self.noise[i, :, 22] = blk.w5, blk.w6, blk.uf

    def store(self, i: int) -> None:
        c, L1 = int(self.counts[i, 0]), self.latency_line
        line = self.line[i]
        delay = tuple((line[j % L1, 0:3].copy(), line[j % L1, 3:12].reshape(3, 3).copy()) for j in range(max(0, c - L1), c))
        used = int(self.counts[i, 1])
        nz = self.noise[i]
        noise = NoiseBlock(nz[:, 0:10].copy(), nz[:, 10:22].copy(), nz[:, 22].copy()) if used < NOISE_BLOCK else None
        self._trackers[i].state = TrackerState(
            self.trk[i, 12:17].copy(), self.trk[i, 17:23].copy(), delay, self.last5[i], self.last6[i], noise, used,
        )

    def refill(self, rows: np.ndarray) -> None:
        """Draw the next noise block (`EMTracker.draw_noise`) for those of `rows` that used theirs up."""
        for i in rows[self.counts[rows, 1] >= NOISE_BLOCK].tolist():
            self._fill(i, self._trackers[i].draw_noise())
            self.counts[i, 1] = 0

    def read(self, rows: np.ndarray, positions_m: np.ndarray, rotations: np.ndarray) -> tuple[list[Reading5], list[Reading6]]:
        """The rows `rows` (sorted distinct int64) each read one true coil pose, positions_m
        (b, 3) and rotations (b, 3, 3), as a period reads the pose it computes: a new noise
        block where one is used up, then `kernels.tracker_read_rows` (the latency line, the
        noise, the tracker's arithmetic) and the dropout hold (`reading`). Their readings."""
        rows = np.asarray(rows, dtype=np.int64)
        self.refill(rows)
        m = self.model
        out = np.empty((len(rows), 19))
        flags = K.tracker_read_rows(rows, np.array(positions_m, dtype=float), np.array(rotations, dtype=float),
                                    self.kernel_mount, self.trk, self.line, self.noise, self.counts, self.latency_line,
                                    m.a, m.b, m.slow, m.jitter, m.sigma5, m.sigma6, self.params.dropout_probability, out)
        return self.readings(rows, out, bool(flags & K.STEP_DROPPED))

    def reading(self, r: int, o: np.ndarray, dropped: bool) -> tuple[Reading5, Reading6]:
        """Row r's Reading objects from the kernel's reading o (18,) (p5, axis5, p6, R6 row-major):
        a dropped one holds the row's last valid reading (as a tracker's "Missing" is held),
        marked invalid; a new one becomes the last."""
        if dropped and self.last5[r] is not None:
            l5, l6 = self.last5[r], self.last6[r]
            return Reading5(l5.position_m, l5.axis, False), Reading6(l6.position_m, l6.rotation, False)
        r5, r6 = Reading5(o[0:3], o[3:6], True), Reading6(o[6:9], o[9:18].reshape(3, 3), True)
        self.last5[r], self.last6[r] = r5, r6
        return r5, r6

    def readings(self, rows: np.ndarray, out: np.ndarray, any_dropped: bool) -> tuple[list[Reading5], list[Reading6]]:
        """`reading` of every row of `rows` from out (b, 19) (the reading and the dropped flag,
        `kernels.tracker_read_rows`'s layout); `any_dropped` False: none dropped out, so every
        reading is new."""
        b, ilist = len(rows), rows.tolist()
        if any_dropped:
            pairs = [self.reading(i, out[j, :18], out[j, 18] != 0.0) for j, i in enumerate(ilist)]
            return [p[0] for p in pairs], [p[1] for p in pairs]
        # every reading new: the objects made by map, without a Python loop body (a batch's period)
        r5s = list(map(Reading5, out[:, 0:3], out[:, 3:6], repeat(True, b)))
        r6s = list(map(Reading6, out[:, 6:9], out[:, 9:18].reshape(b, 3, 3), repeat(True, b)))
        if b == self.n:
            self.last5, self.last6 = r5s.copy(), r6s.copy()
        else:
            for j, i in enumerate(ilist):
                self.last5[i], self.last6[i] = r5s[j], r6s[j]
        return r5s, r6s


__all__ = ["NOISE_BLOCK", "EMTracker", "coil_mount", "coil_mount_angle_rad", "NoiseBlock", "NoiseModel", "Reading5", "Reading6", "TrackerRows", "TrackerState"]
