"""The path the shaft slides along ("follow the leader").

Path arc length σ is measured from the tissue entry point (the insertion-frame origin):
σ < 0 inside the bronchoscope channel, σ > 0 along the curve the tip has cut in tissue.
Needle material at distance s from the base sits at σ = insert_len − (L − s).

Frames are parallel-transport (Bishop) frames: they carry no twist, so a link's roll DOF
is its absolute roll against the path, and twist between links is q_i − q_{i−1}.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from needle_mj.config import ChannelSegment
from needle_mj.geometry import rot_z, se3_exp, so3_exp_fast, so3_log

_SAMPLE_M = 1e-3  # channel centreline sampling for poses (display and collisions only)


@dataclass(frozen=True)
class ChannelPath:
    """Centreline of the channel, ending at the entry point with tangent +z and identity
    frame. Built from constant-curvature segments listed proximal to distal."""

    route: tuple[ChannelSegment, ...]
    sigma: np.ndarray = field(repr=False)  # (M,) sample arc lengths, −L_ch … 0
    positions: np.ndarray = field(repr=False)  # (M, 3)
    frames: np.ndarray = field(repr=False)  # (M, 3, 3)
    bounds: np.ndarray = field(repr=False)  # (K+1,) segment boundaries in σ
    curvatures: np.ndarray = field(repr=False)  # (K,)

    @classmethod
    def from_route(cls, route: tuple[ChannelSegment, ...]) -> "ChannelPath":
        R = np.eye(3)
        p = np.zeros(3)
        Rs, ps = [R], [p]
        for seg in route:
            n = max(1, int(np.ceil(seg.length_m / _SAMPLE_M)))
            h = seg.length_m / n
            axis = np.array([-np.sin(seg.plane_angle_rad), np.cos(seg.plane_angle_rad), 0.0])
            dR, dp = se3_exp(np.array([0.0, 0.0, h]), seg.curvature_per_m * h * axis)
            for _ in range(n):
                p = p + R @ dp
                R = R @ dR
                Rs.append(R)
                ps.append(p)
        Rs_a, ps_a = np.array(Rs), np.array(ps)
        Re, pe = Rs_a[-1], ps_a[-1]
        frames = Re.T @ Rs_a
        positions = (ps_a - pe) @ Re  # Reᵀ(p − pe) for each row
        lengths = np.array([seg.length_m for seg in route])
        total = lengths.sum()
        bounds = np.concatenate([[0.0], np.cumsum(lengths)]) - total
        # sample σ from the true per-segment spacing
        sig = [bounds[0]]
        for k, seg in enumerate(route):
            n = max(1, int(np.ceil(seg.length_m / _SAMPLE_M)))
            sig.extend(bounds[k] + seg.length_m * np.arange(1, n + 1) / n)
        return cls(
            route=route,
            sigma=np.array(sig),
            positions=positions,
            frames=frames,
            bounds=bounds,
            curvatures=np.array([seg.curvature_per_m for seg in route]),
        )

    @property
    def length_m(self) -> float:
        return float(-self.bounds[0])

    def curvature(self, sigma: np.ndarray) -> np.ndarray:
        """Centreline curvature κ(σ) (1/m) for σ in the channel; 0 outside it."""
        sigma = np.asarray(sigma)
        k = np.searchsorted(self.bounds, sigma, side="right") - 1
        inside = (k >= 0) & (k < len(self.curvatures)) & (sigma <= 0.0)
        return np.where(inside, self.curvatures[np.clip(k, 0, len(self.curvatures) - 1)], 0.0)

    def pose(self, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (n, 3) and frames (n, 3, 3) for σ ≤ 0. Proximal of the channel the path
        continues straight back along the channel's entry tangent."""
        sigma = np.asarray(sigma, dtype=float)
        s = np.clip(sigma, self.sigma[0], self.sigma[-1])
        pos = np.stack([np.interp(s, self.sigma, self.positions[:, j]) for j in range(3)], -1)
        before = sigma < self.sigma[0]
        if np.any(before):
            t0 = self.frames[0][:, 2]
            pos[before] = self.positions[0] + (sigma[before] - self.sigma[0])[:, None] * t0
        idx = np.clip(np.searchsorted(self.sigma, s), 0, len(self.sigma) - 1)
        return pos, self.frames[idx]


class TissuePath:
    """The curve the tip has cut, recorded once per control period as (σ, p, F) with
    F = R_tip·Rz(−q_tip) the parallel-transport frame under the tip."""

    def __init__(self, capacity: int = 4096):
        self._sigma = np.zeros(capacity)
        self._pos = np.zeros((capacity, 3))
        self._frames = np.zeros((capacity, 3, 3))
        self._n = 0

    def append(self, sigma: float, position: np.ndarray, frame: np.ndarray) -> None:
        if self._n == len(self._sigma):
            grow = len(self._sigma)
            self._sigma = np.concatenate([self._sigma, np.zeros(grow)])
            self._pos = np.concatenate([self._pos, np.zeros((grow, 3))])
            self._frames = np.concatenate([self._frames, np.zeros((grow, 3, 3))])
        if self._n and sigma <= self._sigma[self._n - 1]:
            # no new length cut (pure roll): the latest frame replaces the last sample
            self._n -= 1
        self._sigma[self._n] = sigma
        self._pos[self._n] = position
        self._frames[self._n] = frame
        self._n += 1

    @property
    def sigma(self) -> np.ndarray:
        return self._sigma[: self._n]

    @property
    def positions(self) -> np.ndarray:
        return self._pos[: self._n]

    def pose(self, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions and frames for 0 ≤ σ ≤ σ_tip (linear in position, nearest frame)."""
        sig = self.sigma
        s = np.clip(np.asarray(sigma, dtype=float), sig[0], sig[-1])
        pos = np.stack([np.interp(s, sig, self._pos[: self._n, j]) for j in range(3)], -1)
        idx = np.clip(np.searchsorted(sig, s), 0, self._n - 1)
        return pos, self._frames[idx]

    def pose_at(self, sigma: float) -> tuple[np.ndarray, np.ndarray]:
        """Position (3,) and frame (3, 3) at one σ (clipped to 0 … σ_tip), interpolated
        between the recorded samples: position linearly, the frame along the geodesic
        F_j·exp(t·log(F_jᵀF_{j+1})). For what rides the cut path between samples (the EM
        coil behind the tip), where the nearest sample's frame would be off by a period's
        turn of the heading."""
        sig = self.sigma
        s = min(max(float(sigma), float(sig[0])), float(sig[-1]))
        j = int(np.searchsorted(sig, s, side="right")) - 1
        if j >= self._n - 1:
            return self._pos[self._n - 1].copy(), self._frames[self._n - 1].copy()
        t = (s - sig[j]) / (sig[j + 1] - sig[j])
        pos = self._pos[j] + t * (self._pos[j + 1] - self._pos[j])
        F0 = self._frames[j]
        w = t * so3_log(F0.T @ self._frames[j + 1])
        return pos, F0 @ so3_exp_fast(float(w[0]), float(w[1]), float(w[2]))


def link_frames_to_quat(frames: np.ndarray, rolls: np.ndarray) -> np.ndarray:
    """World orientation F·Rz(q) of each link (n, 3, 3); used for display."""
    return frames @ rot_z(rolls)


__all__ = ["ChannelPath", "TissuePath", "link_frames_to_quat"]
