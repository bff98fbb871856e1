"""The path the shaft slides along ("follow the leader").

Path arc length σ is measured from the tissue entry point (the insertion-frame origin):
σ < 0 inside the bronchoscope channel, σ > 0 along the curve the tip has cut in tissue.
Needle material at distance s from the base sits at σ = insert_len − (L − s).

Frames are parallel-transport (Bishop) frames: they carry no twist, so a link's roll DOF
is its absolute roll against the path, and twist between links is q_i − q_{i−1}.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from needle_mj.config import ChannelSegment
from needle_mj.geometry import mat_to_quat, rot_z, se3_exp
from needle_mj.kernels import (
    channel_pose_rows,
    nearest_rows,
    path_append_rows,
    path_pose_at_row,
    path_pose_at_rows,
    path_pose_quat_rows,
)

_SAMPLE_M = 1e-3  # channel centreline sampling for poses (display and collisions only)


@dataclass(frozen=True)
class ChannelPath:
    """Centreline of the channel, ending at the entry point with tangent +z and identity
    frame. Built from constant-curvature segments listed proximal to distal."""

    route: tuple[ChannelSegment, ...]
    sigma_m: np.ndarray = field(repr=False)  # (M,) sample arc lengths, −L_ch … 0
    positions_m: np.ndarray = field(repr=False)  # (M, 3)
    frames: np.ndarray = field(repr=False)  # (M, 3, 3)
    bounds_m: np.ndarray = field(repr=False)  # (K+1,) segment boundaries in σ
    curvatures_per_m: np.ndarray = field(repr=False)  # (K,)
    quats: np.ndarray = field(repr=False, default=None)  # (M, 4): mat_to_quat(frames), filled in if not given

    def __post_init__(self):
        if self.quats is None:  # (frozen: set once, here)
            object.__setattr__(self, "quats", mat_to_quat(self.frames))

    @classmethod
    def from_route(cls, route: tuple[ChannelSegment, ...]) -> "ChannelPath":
        """The path of `route`. A path depends on its route alone, and every Simulator of a
        preset has the same one: it is built once per process (~11 ms each; its arrays are
        read-only, shared by every simulator that asks)."""
        return _path_of_route(cls, tuple(route))

    @classmethod
    def build(cls, route: tuple[ChannelSegment, ...]) -> "ChannelPath":
        """The path of `route`, built anew (`from_route` gives the shared, cached one)."""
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
            sigma_m=np.array(sig),
            positions_m=positions,
            frames=frames,
            bounds_m=bounds,
            curvatures_per_m=np.array([seg.curvature_per_m for seg in route]),
        )

    @property
    def length_m(self) -> float:
        return float(-self.bounds_m[0])

    def read_only(self) -> "ChannelPath":
        """This path, its arrays made read-only (so that it can be shared); returns self."""
        for a in (self.sigma_m, self.positions_m, self.frames, self.bounds_m, self.curvatures_per_m, self.quats):
            a.setflags(write=False)
        return self

    def curvature(self, sigma: np.ndarray) -> np.ndarray:
        """Centreline curvature κ(σ) (1/m) for σ in the channel; 0 outside it."""
        sigma = np.asarray(sigma)
        k = np.searchsorted(self.bounds_m, sigma, side="right") - 1
        inside = (k >= 0) & (k < len(self.curvatures_per_m)) & (sigma <= 0.0)
        return np.where(inside, self.curvatures_per_m[np.clip(k, 0, len(self.curvatures_per_m) - 1)], 0.0)

    def pose(self, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (n, 3) and frames (n, 3, 3) for σ ≤ 0. Proximal of the channel the path
        continues straight back along the channel's entry tangent."""
        pos, idx = self._lookup(sigma)
        return pos, self.frames[idx]

    def pose_quat(self, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`pose` with the frames as quaternions (n, 4) (w, x, y, z): mat_to_quat of them,
        with its bits, from the per-sample cache."""
        pos, idx = self._lookup(sigma)
        return pos, self.quats[idx]

    def _lookup(self, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (n, 3) and the frame index (n,) of every σ (1-D): the period's own lookup,
        `kernels.channel_pose_row`, at each."""
        sigma = np.ascontiguousarray(sigma, dtype=float).reshape(-1)
        pos, idx = np.empty((len(sigma), 3)), np.empty(len(sigma), dtype=np.int64)
        channel_pose_rows(sigma, self.sigma_m, self.positions_m, self.frames, pos, idx)
        return pos, idx


@functools.lru_cache(maxsize=32)
def _path_of_route(cls: type[ChannelPath], route: tuple[ChannelSegment, ...]) -> ChannelPath:
    return cls.build(route).read_only()


def append_slot(n, last_sigma, sigma):
    """Where a sample at σ goes in a path of n samples whose last is at last_sigma: slot n,
    or n − 1 when it cuts no new length (pure roll: the latest frame replaces the last
    sample). Works on Python numbers and elementwise on arrays alike."""
    return n - ((n > 0) & (sigma <= last_sigma))


class TissuePath:
    """The curve the tip has cut, recorded once per control period as (σ, p, F) with
    F = R_tip·Rz(−q_tip) the parallel-transport frame under the tip."""

    def __init__(self, capacity: int = 4096):
        self._sigma = np.zeros(capacity)
        self._pos = np.zeros((capacity, 3))
        self._frames = np.zeros((capacity, 3, 3))
        self._quats = np.zeros((capacity, 4))  # mat_to_quat of the frames, valid for the first _nq samples
        self._n = self._nq = 0

    @classmethod
    def from_arrays(cls, sigma: np.ndarray, positions: np.ndarray, frames: np.ndarray, copy: bool = True) -> "TissuePath":
        """A path holding the samples sigma (n,), positions (n, 3), frames (n, 3, 3). With
        copy=False it reads the given arrays themselves (a view for queries; an append then
        writes into them, or into new storage once they are full)."""
        path = cls(0)
        if copy:
            cap = max(4096, len(sigma))
            path._sigma, path._pos, path._frames = np.zeros(cap), np.zeros((cap, 3)), np.zeros((cap, 3, 3))
            n = len(sigma)
            path._sigma[:n], path._pos[:n], path._frames[:n] = sigma, positions, frames
        else:
            path._sigma, path._pos, path._frames = sigma, positions, frames
        path._quats = np.zeros((len(path._sigma), 4))
        path._n, path._nq = len(sigma), 0
        return path

    def __len__(self) -> int:
        return self._n

    def append(self, sigma: float, position: np.ndarray, frame: np.ndarray) -> None:
        if self._n == len(self._sigma):
            grow = max(len(self._sigma), 1)
            self._sigma = np.concatenate([self._sigma, np.zeros(grow)])
            self._pos = np.concatenate([self._pos, np.zeros((grow, 3))])
            self._frames = np.concatenate([self._frames, np.zeros((grow, 3, 3))])
            self._quats = np.concatenate([self._quats, np.zeros((grow, 4))])
        n = self._n
        if n:  # (Python numbers: numpy scalars would cost this per-period call ~2 µs)
            n = append_slot(n, float(self._sigma[n - 1]), float(sigma))
        self._sigma[n] = sigma
        self._pos[n] = position
        self._frames[n] = frame
        self._n = n + 1
        if self._nq > n:  # the sample's quaternion is stale
            self._nq = n

    @property
    def sigma_m(self) -> np.ndarray:
        return self._sigma[: self._n]

    @property
    def positions_m(self) -> np.ndarray:
        return self._pos[: self._n]

    @property
    def frames(self) -> np.ndarray:
        return self._frames[: self._n]

    def pose(self, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions and frames for 0 ≤ σ ≤ σ_tip (linear in position, nearest frame)."""
        pos, idx = self._lookup(sigma)
        return pos, self._frames[idx]

    def pose_quat(self, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`pose` with the frames as quaternions (n, 4) (w, x, y, z): mat_to_quat of them,
        with its bits, one per sample, converted once when first asked for
        (`kernels.path_pose_quat_rows` on a row of one)."""
        sig = np.asarray(sigma, dtype=float).reshape(-1)
        m = len(sig)
        pos, quat, n, nq = np.empty((m, 3)), np.empty((m, 4)), np.array([self._n]), np.array([self._nq])
        path_pose_quat_rows(np.zeros(m, dtype=np.int64), sig, self._sigma[None], self._pos[None], self._frames[None], n,
                            self._quats[None], nq, pos, quat)
        self._nq = int(nq[0])
        return pos, quat

    def _lookup(self, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (n, 3) and the frame index (n,) of every σ (1-D), σ clipped to the path:
        the period's own lookup, `kernels.nearest_row`, at each."""
        sigma = np.ascontiguousarray(sigma, dtype=float).reshape(-1)
        pos, idx = np.empty((len(sigma), 3)), np.empty(len(sigma), dtype=np.int64)
        nearest_rows(self._sigma, self._pos, self._n, sigma, pos, idx)
        return pos, idx

    def pose_at(self, sigma: float) -> tuple[np.ndarray, np.ndarray]:
        """Position (3,) and frame (3, 3) at one σ (clipped to 0 … σ_tip), interpolated
        between the recorded samples: position linearly, the frame along the geodesic
        F_j·exp(t·log(F_jᵀF_{j+1})). For what rides the cut path between samples (the EM
        coil behind the tip), where the nearest sample's frame would be off by a period's
        turn of the heading. (`kernels.path_pose_at_row`, the period's own lookup.)"""
        pos, F = np.empty(3), np.empty((3, 3))
        path_pose_at_row(self._sigma, self._pos, self._frames, self._n, float(sigma), pos, F)
        return pos, F


class PathRows:
    """B tissue paths stored as rows (σ (B, cap), positions (B, cap, 3), frames (B, cap, 3, 3),
    counts n (B,)), appended to together by the batched simulator with `append_slot`, the
    rule of `TissuePath.append`; grown on demand (`grow`). The unused σ slots hold +inf, so a row
    stays sorted over its whole capacity. `n_quats` (B,): how many of a row's samples have their
    quaternion cached (`pose_quat_rows`). The period kernel (`needle_mj.period`) appends to and
    reads these arrays directly."""

    def __init__(self, n: int, capacity: int = 512):
        self.sigma_m = np.full((n, capacity), np.inf)
        self.positions_m = np.zeros((n, capacity, 3))
        self.frames = np.zeros((n, capacity, 3, 3))
        self.n = np.zeros(n, dtype=np.int64)
        self.quats = np.zeros((n, capacity, 4))  # as TissuePath's: mat_to_quat of the frames, valid for the first _nq[i]
        self.n_quats = np.zeros(n, dtype=np.int64)
        self._all = np.arange(n)

    def load(self, i: int, path: TissuePath) -> None:
        k = len(path)
        while k > self.sigma_m.shape[1]:
            self.grow()
        self.sigma_m[i, :k], self.positions_m[i, :k], self.frames[i, :k] = path.sigma_m, path.positions_m, path.frames
        self.sigma_m[i, k:] = np.inf
        self.n[i] = k
        self.n_quats[i] = 0

    def path(self, i: int, copy: bool = True) -> TissuePath:
        """Row i as a TissuePath: its own copy, or (copy=False) a view for queries."""
        k = int(self.n[i])
        return TissuePath.from_arrays(self.sigma_m[i, :k], self.positions_m[i, :k], self.frames[i, :k], copy=copy)

    def grow(self) -> None:
        grow, B = self.sigma_m.shape[1], len(self.n)
        self.sigma_m = np.concatenate([self.sigma_m, np.full((B, grow), np.inf)], 1)
        self.positions_m = np.concatenate([self.positions_m, np.zeros((B, grow, 3))], 1)
        self.frames = np.concatenate([self.frames, np.zeros((B, grow, 3, 3))], 1)
        self.quats = np.concatenate([self.quats, np.zeros((B, grow, 4))], 1)

    def append(self, sel, sigma: np.ndarray, positions: np.ndarray, frames: np.ndarray) -> None:
        """`TissuePath.append` on the rows `sel` (a slice or sorted indices): sigma (b,),
        positions (b, 3), frames (b, 3, 3) (`kernels.path_append_rows`)."""
        if (self.n[sel] >= self.sigma_m.shape[1]).any():
            self.grow()
        path_append_rows(self._all[sel], np.asarray(sigma, dtype=float), np.ascontiguousarray(positions, dtype=float),
                         np.ascontiguousarray(frames, dtype=float), self.sigma_m, self.positions_m, self.frames, self.n,
                         self.n_quats)

    def pose_quat_rows(self, rows: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`pose_quat` of many (row, σ) pairs at once: rows (m,) int, sigma (m,) with 0 < σ ≤
        σ_tip of their row → positions (m, 3), quaternions (m, 4), with the bits of
        `TissuePath.pose_quat` (`kernels.path_pose_quat_rows`)."""
        m = len(rows)
        pos, quat = np.empty((m, 3)), np.empty((m, 4))
        path_pose_quat_rows(np.asarray(rows, dtype=np.int64), np.asarray(sigma, dtype=float), self.sigma_m,
                            self.positions_m, self.frames, self.n, self.quats, self.n_quats, pos, quat)
        return pos, quat

    def pose_at(self, sel, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`TissuePath.pose_at` on the rows `sel` (a slice or sorted indices) at sigma (b,):
        positions (b, 3) and frames (b, 3, 3), with its bits (the same kernel,
        `kernels.path_pose_at_row`, on each row)."""
        rows = self._all[sel]
        pos, F = np.empty((len(rows), 3)), np.empty((len(rows), 3, 3))
        path_pose_at_rows(rows, np.asarray(sigma, dtype=float), self.sigma_m, self.positions_m, self.frames, self.n, pos, F)
        return pos, F


def link_frames_to_quat(frames: np.ndarray, rolls: np.ndarray) -> np.ndarray:
    """World orientation F·Rz(q) of each link (n, 3, 3); used for display."""
    return frames @ rot_z(rolls)


__all__ = ["ChannelPath", "PathRows", "TissuePath", "append_slot", "link_frames_to_quat"]
