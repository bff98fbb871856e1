"""The paper's learned roll estimator: an LSTM from the sensed 5-DOF state and α to (sin θ, cos θ).

Network (Emerson et al. 2020, "Learned Roll Estimation"; docs/design.md "Estimators and control"):

    X (8) → LSTM (30) → fully connected (30) → dropout (0.2) → fully connected (2) = Y

- X = [p/z_max, η, sin α, cos α]: the sensed position p (m, insertion frame) scaled
  isotropically by z_max = 0.075 m (the paper's min–max scaling by the maximum insertion
  length), the sensed axis η (unit), and the actuator roll α (rad). The paper's "5 units"
  input layer is a slip: its X has 8 components.
- Y = [sin θ, cos θ], θ the true tip roll of the swing–twist decomposition R = S(η)·Rz(θ).
- Layer stack. The paper lists "LSTM layer (30 units), fully-connected layer (30 units),
  output regression layer (2 units)". That is MATLAB's sequence-to-sequence regression
  template (sequenceInputLayer → lstmLayer → fullyConnectedLayer → dropoutLayer →
  fullyConnectedLayer(numResponses) → regressionLayer), so dropout sits between the two
  fully connected layers and there is no activation between them (`fc_activation="none"`;
  "tanh" and "relu" are options). Dropout p = 0.2 follows the authors' public demo
  (docs/literature.md). Initialisation follows MATLAB's defaults: Glorot-uniform input and
  dense weights, orthogonal recurrent weights, zero biases except a unit forget-gate bias.
- θ̃ = atan2(Y_sin, Y_cos), unwrapped along the insertion (its first value is taken on α's
  branch, as the true roll starts at α); R̃ = S(η)·Rz(θ̃) with the *sensed* axis η; p̃ = p.

Online use (`LSTMEstimator`) steps one sample at a time carrying (h, c), in numpy with the
exported float32 weights cast to float64: about 10 µs per update on one core, against
about 40 µs for a torch eager step (docs/tooling.md). It equals the torch full-sequence forward
to well within 1e-5 (tests/estimation/test_lstm.py).

Ensembles. A model directory may hold K members trained on different validation folds
(the authors' demo uses 3). The estimate averages the members' (sin, cos) outputs; the
spread, the RMS angular deviation of the members' θ̃ from the ensemble's (rad), is kept in
`LSTMEstimator.spread_rad` (and `LSTMBatch.spread_rad`); 0 for K = 1. The spread ranks the real
error poorly; a model directory calibrated by `needle-mj confidence` (estimation.confidence)
also gives `interval_rad`: the bound on |θ̃ − θ| that the stated share of steps stays under
(NaN without a calibration).

Shapes: T samples of one insertion, n insertions, K members, H hidden units.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping, Sequence

import numpy as np

from needle_mj.geometry import from_swing_twist_scalar, unwrap_next_scalar, wrap_angle, wrap_angle_scalar

from estimation.base import BatchEstimator, Estimate, Estimator, Measurement

from estimation.lstm_spec import (  # noqa: F401  (re-exported: the network's definition)
    FEATURE_SPEC,
    N_FEATURES,
    N_OUTPUTS,
    TARGET_SPEC,
    Z_MAX_M,
    Architecture,
    weight_shapes,
)


# ---------------------------------------------------------------------------- features
def features(position: np.ndarray, axis: np.ndarray, alpha: np.ndarray, z_max_m: float = Z_MAX_M) -> np.ndarray:
    """X (..., 8) from positions (..., 3) m, unit axes (..., 3) and α (...,) rad."""
    a = np.asarray(alpha, dtype=float)
    return np.concatenate(
        [np.asarray(position, dtype=float) / z_max_m, np.asarray(axis, dtype=float), np.sin(a)[..., None], np.cos(a)[..., None]],
        -1,
    )


def features_from_columns(cols: Mapping[str, np.ndarray]) -> np.ndarray:
    """X (T, 8) float32 from one insertion's dataset columns."""
    spec = FEATURE_SPEC["columns"]
    pos = np.stack([cols[c] for c in spec["position"]], -1)
    axis = np.stack([cols[c] for c in spec["axis"]], -1)
    return features(pos, axis, cols[spec["alpha"]]).astype(np.float32)


def targets_from_columns(cols: Mapping[str, np.ndarray]) -> np.ndarray:
    """Y (T, 2) float32 = [sin θ, cos θ] from the `roll` column."""
    th = np.asarray(cols[TARGET_SPEC["column"]], dtype=float)
    return np.stack([np.sin(th), np.cos(th)], -1).astype(np.float32)


# ---------------------------------------------------------------------------- torch model
def torch_module(arch: Architecture):
    """A fresh `RollLSTM` (imports torch only when a network is trained or checked)."""
    import torch
    from torch import nn

    class RollLSTM(nn.Module):
        """One member. forward(x (B, T, 8), state=None) → (y (B, T, 2), (h, c) each (1, B, H))."""

        def __init__(self, arch: Architecture):
            super().__init__()
            self.arch = arch
            self.lstm = nn.LSTM(N_FEATURES, arch.hidden_size, batch_first=True)
            self.fc = nn.Linear(arch.hidden_size, arch.fc_size)
            self.drop = nn.Dropout(arch.dropout)
            self.out = nn.Linear(arch.fc_size, N_OUTPUTS)
            self.act = {"none": nn.Identity(), "tanh": nn.Tanh(), "relu": nn.ReLU()}[arch.fc_activation]

        def forward(self, x, state=None):
            h, state = self.lstm(x, state)
            return self.out(self.drop(self.act(self.fc(h)))), state

        @torch.no_grad()
        def init_matlab(self, generator: "torch.Generator") -> None:
            """MATLAB's defaults: Glorot-uniform input/dense weights, orthogonal recurrent
            weights, zero biases with a unit forget-gate bias."""

            def glorot(w):
                fan_out, fan_in = w.shape
                bound = math.sqrt(6.0 / (fan_in + fan_out))
                w.copy_(torch.rand(w.shape, generator=generator, dtype=w.dtype) * 2 * bound - bound)

            Hs = self.arch.hidden_size
            glorot(self.lstm.weight_ih_l0)
            q, r = torch.linalg.qr(torch.randn((4 * Hs, Hs), generator=generator, dtype=torch.float64))
            q = q * torch.sign(torch.diagonal(r))  # a uniformly random orthogonal matrix
            self.lstm.weight_hh_l0.copy_(q.to(self.lstm.weight_hh_l0.dtype))
            self.lstm.bias_ih_l0.zero_()
            self.lstm.bias_hh_l0.zero_()
            self.lstm.bias_ih_l0[Hs:2 * Hs] = 1.0  # forget gate (PyTorch gate order i, f, g, o)
            for lin in (self.fc, self.out):
                glorot(lin.weight)
                lin.bias.zero_()

    return RollLSTM(arch)


_TORCH_NAMES = {
    "lstm.weight_ih": "lstm.weight_ih_l0",
    "lstm.weight_hh": "lstm.weight_hh_l0",
    "lstm.bias_ih": "lstm.bias_ih_l0",
    "lstm.bias_hh": "lstm.bias_hh_l0",
    "fc.weight": "fc.weight",
    "fc.bias": "fc.bias",
    "out.weight": "out.weight",
    "out.bias": "out.bias",
}


def module_to_arrays(module) -> dict[str, np.ndarray]:
    """One member's weights as float32 arrays under the names of `weight_shapes`."""
    sd = module.state_dict()
    return {k: sd[v].detach().cpu().numpy().astype(np.float32).copy() for k, v in _TORCH_NAMES.items()}


def module_from_arrays(arch: Architecture, arrays: Mapping[str, np.ndarray]):
    """A `RollLSTM` (eval mode) holding the given member weights."""
    import torch

    m = torch_module(arch)
    m.load_state_dict({v: torch.from_numpy(np.asarray(arrays[k], dtype=np.float32).copy()) for k, v in _TORCH_NAMES.items()})
    return m.eval()


# ---------------------------------------------------------------------------- numpy core
class NumpyEnsemble:
    """The K members' weights, stacked for one vectorised numpy step (float64).

    step(x (n, 8), h (n, K, H), c (n, K, H)) → (y (n, K, 2), h, c).
    """

    def __init__(self, arch: Architecture, members: Sequence[Mapping[str, np.ndarray]]):
        if len(members) != arch.n_members:
            raise ValueError(f"architecture says {arch.n_members} member(s), got {len(members)} weight sets")
        self.arch = arch
        H = arch.hidden_size
        st = lambda k: np.stack([np.asarray(m[k], dtype=np.float64) for m in members])  # noqa: E731
        Wx, Wh = st("lstm.weight_ih"), st("lstm.weight_hh")      # (K, 4H, 8), (K, 4H, H)
        # [x, h] @ Wᵀ in one product; the sigmoid gates use σ(a) = ½·(1 + tanh(a/2)), so the
        # weights and biases of i, f, o are pre-scaled by ½ and one tanh serves all four gates.
        scale = np.ones(4 * H)
        scale[0:2 * H] = 0.5
        scale[3 * H:] = 0.5
        self.Wt = np.swapaxes(np.concatenate([Wx, Wh], -1), -1, -2) * scale  # (K, 8+H, 4H)
        self.b = (st("lstm.bias_ih") + st("lstm.bias_hh")) * scale            # (K, 4H)
        self.W1t = np.swapaxes(st("fc.weight"), -1, -2)                       # (K, H, F)
        self.b1 = st("fc.bias")
        self.W2t = np.swapaxes(st("out.weight"), -1, -2)                      # (K, F, 2)
        self.b2 = st("out.bias")
        self.K, self.H = arch.n_members, H
        self._act = {"none": None, "tanh": np.tanh, "relu": lambda v: np.maximum(v, 0.0)}[arch.fc_activation]
        # per-member views for the one-insertion fast path (`step1`)
        self.views = [(self.Wt[k], self.b[k], self.W1t[k], self.b1[k], self.W2t[k], self.b2[k]) for k in range(self.K)]

    def zero_state(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros((n, self.K, self.H)), np.zeros((n, self.K, self.H))

    def step(self, x: np.ndarray, h: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        H = self.H
        n = x.shape[0]
        z = np.concatenate([np.broadcast_to(x[:, None, :], (n, self.K, x.shape[-1])), h], -1)  # (n, K, 8+H)
        g = np.tanh(np.matmul(z[:, :, None, :], self.Wt)[:, :, 0, :] + self.b)               # (n, K, 4H)
        i, f, gg, o = g[..., :H], g[..., H:2 * H], g[..., 2 * H:3 * H], g[..., 3 * H:]
        c = 0.5 * ((1.0 + f) * c + (1.0 + i) * gg)
        h = 0.5 * (1.0 + o) * np.tanh(c)
        a = np.matmul(h[:, :, None, :], self.W1t)[:, :, 0, :] + self.b1
        if self._act is not None:
            a = self._act(a)
        y = np.matmul(a[:, :, None, :], self.W2t)[:, :, 0, :] + self.b2
        return y, h, c

    def step1(self, k: int, x: np.ndarray, h: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Member k, one insertion: x (8,), h and c (H,) → (y (2,), h, c). Same maths as
        `step` with the fewest numpy calls (the ≤ 50 µs per-update budget)."""
        H = self.H
        Wt, b, W1t, b1, W2t, b2 = self.views[k]
        g = np.tanh(np.concatenate((x, h)) @ Wt + b)
        c = 0.5 * ((1.0 + g[H:2 * H]) * c + (1.0 + g[:H]) * g[2 * H:3 * H])
        h = 0.5 * (1.0 + g[3 * H:]) * np.tanh(c)
        a = h @ W1t + b1
        if self._act is not None:
            a = self._act(a)
        return a @ W2t + b2, h, c

    def forward(self, X: np.ndarray) -> np.ndarray:
        """Y (n, T, K, 2) for X (n, T, 8), stepping from a zero state."""
        n, T, _ = X.shape
        h, c = self.zero_state(n)
        Y = np.empty((n, T, self.K, N_OUTPUTS))
        for t in range(T):
            Y[:, t], h, c = self.step(X[:, t], h, c)
        return Y


def combine(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ensemble outputs y (..., K, 2) → (θ̃ wrapped (...,), spread (...,) rad)."""
    m = y.mean(-2)
    th = np.arctan2(m[..., 0], m[..., 1])
    if y.shape[-2] == 1:
        return th, np.zeros(th.shape)
    dev = np.arctan2(y[..., 0], y[..., 1]) - th[..., None]
    dev = wrap_angle(dev)
    return th, np.sqrt((dev**2).mean(-1))


# ---------------------------------------------------------------------------- estimators
class LSTMEstimator(Estimator):
    """The trained network behind the estimator interface (numpy online stepping).

    Build it with `LSTMEstimator.from_model_dir(path)` (validated, no code is run) or from
    an architecture and member weight dicts. `spread_rad` holds the ensemble spread of the
    last estimate (0 for one member).
    """

    name = "lstm"

    def __init__(self, arch: Architecture, members: Sequence[Mapping[str, np.ndarray]], z_max_m: float = Z_MAX_M,
                 confidence=None):
        self.arch = arch
        self.core = NumpyEnsemble(arch, members)
        self.z_max_m = float(z_max_m)
        self.spread_rad = 0.0
        self.confidence = confidence  # estimation.confidence.Calibration or None
        self.interval_rad = math.nan
        if confidence is not None:
            from estimation.confidence import ReversalClock

            self._clock = ReversalClock()
            self._edges, self._bounds = list(confidence.edges), list(confidence.bounds_rad)
        self._members = [dict(m) for m in members]
        self._h: list[np.ndarray] | None = None
        self._c: list[np.ndarray] | None = None
        self._theta: float | None = None

    @classmethod
    def from_model_dir(cls, path) -> "LSTMEstimator":
        from estimation.modeldir import load_model_dir

        from estimation.confidence import read as read_confidence

        bundle = load_model_dir(path)
        return cls(bundle.architecture, bundle.members, bundle.z_max_m, read_confidence(path))

    def reset(self, m: Measurement) -> Estimate:
        self._h = [np.zeros(self.core.H) for _ in range(self.core.K)]
        self._c = [np.zeros(self.core.H) for _ in range(self.core.K)]
        self._theta = None
        if self.confidence is not None:
            self._clock.reset()
        return self.update(m)

    def update(self, m: Measurement) -> Estimate:
        px, py, pz = np.asarray(m.position_m, dtype=float).tolist()
        ex, ey, ez = np.asarray(m.axis, dtype=float).tolist()
        al = float(m.alpha_rad)
        zm = self.z_max_m
        x = np.array((px / zm, py / zm, pz / zm, ex, ey, ez, math.sin(al), math.cos(al)))
        core, hs, cs = self.core, self._h, self._c
        if hs is None:
            raise RuntimeError("call reset() with the first measurement before update()")
        if core.K == 1:
            y, hs[0], cs[0] = core.step1(0, x, hs[0], cs[0])
            s, c = y.tolist()
            raw = math.atan2(s, c)
        else:
            ys = []
            for k in range(core.K):
                y, hs[k], cs[k] = core.step1(k, x, hs[k], cs[k])
                ys.append(y.tolist())
            # `combine` in Python floats (numpy calls on 2-vectors cost more than the maths)
            raw = math.atan2(sum(v[0] for v in ys), sum(v[1] for v in ys))
            dev = [wrap_angle_scalar(math.atan2(v[0], v[1]) - raw) for v in ys]
            self.spread_rad = math.sqrt(sum(d * d for d in dev) / len(dev))
        if self.confidence is not None:
            cond = self.confidence.condition
            since = self._clock.update(al, 0.0 if self._theta is None else float(m.dt_s))
            f = self.spread_rad if cond == "spread_rad" else (since if cond == "time_since_reversal_s" else 0.0)
            self.interval_rad = self._bounds[bisect.bisect_right(self._edges, f)]
        # unwrap along the insertion; the first estimate goes on α's branch (θ starts at α)
        self._theta = unwrap_next_scalar(al if self._theta is None else self._theta, raw)
        return Estimate(self._theta, np.array((px, py, pz)), from_swing_twist_scalar((ex, ey, ez), self._theta))

    def batch(self, n: int) -> "LSTMBatch":
        return LSTMBatch(self, n)

    def clone(self) -> "LSTMEstimator":
        return LSTMEstimator(self.arch, self._members, self.z_max_m, self.confidence)


class LSTMBatch(BatchEstimator):
    """n insertions in lockstep: one vectorised numpy step for all of them (and all members)."""

    def __init__(self, est: LSTMEstimator, n: int):
        self.core = est.core
        self.z_max_m = est.z_max_m
        self.n = n
        self.spread_rad = np.zeros(n)
        self.confidence = est.confidence
        self.interval_rad = np.full(n, math.nan)

    def reset(self, ms: Sequence[Measurement]) -> list[Estimate]:
        self._h, self._c = self.core.zero_state(self.n)
        self._theta = None
        if self.confidence is not None:
            from estimation.confidence import ReversalClock

            self._clocks = [ReversalClock() for _ in range(self.n)]
        return self.update(ms)

    def update(self, ms: Sequence[Measurement]) -> list[Estimate]:
        if len(ms) != self.n:
            raise ValueError(f"this batch holds {self.n} insertions, got {len(ms)} measurements")
        pos = np.array([m.position_m for m in ms], dtype=float)
        axis = np.array([m.axis for m in ms], dtype=float)
        alpha = np.array([m.alpha_rad for m in ms], dtype=float)
        y, self._h, self._c = self.core.step(features(pos, axis, alpha, self.z_max_m), self._h, self._c)
        raw, self.spread_rad = combine(y)
        if self.confidence is not None:
            cond = self.confidence.condition
            since = np.array([c.update(float(a), 0.0 if self._theta is None else float(m.dt_s))
                              for c, a, m in zip(self._clocks, alpha, ms)])
            f = self.spread_rad if cond == "spread_rad" else (since if cond == "time_since_reversal_s" else np.zeros(self.n))
            self.interval_rad = self.confidence.interval_rad(f)
        prev = alpha if self._theta is None else self._theta
        d = raw - prev
        self._theta = prev + wrap_angle(d)
        from needle_mj.geometry import from_swing_twist

        R = from_swing_twist(axis, self._theta)
        return [Estimate(float(self._theta[i]), pos[i], R[i]) for i in range(self.n)]


def unwrap_sequence(raw: np.ndarray, alpha0: np.ndarray | float) -> np.ndarray:
    """Unwrap wrapped estimates raw (..., T) along time, the first onto α0's branch."""
    first = np.asarray(alpha0, dtype=float) + wrap_angle(raw[..., 0] - alpha0)
    d = np.diff(raw, axis=-1)
    d = wrap_angle(d)
    return np.concatenate([first[..., None], first[..., None] + np.cumsum(d, axis=-1)], -1)
