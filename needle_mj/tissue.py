"""One insertion's tissue: a preset's distributions drawn into concrete profiles.

Heterogeneity has two levels, as the preset states it:
- between insertions: the curvature κ and the scale of the Coulomb friction are drawn once;
- along depth: smooth random fields modulate both (random Fourier features with a Gaussian
  spectrum of the preset's correlation length, normalised to unit variance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from needle_mj.config import SetupParams, TissuePreset
from needle_mj.path import ChannelPath

_N_MODES = 16


@dataclass(frozen=True)
class SmoothField:
    """g(σ) = √(2/K)·Σ cos(ω_k σ + φ_k): zero mean, unit variance, correlation length ℓ."""

    omega_per_m: np.ndarray
    phase_rad: np.ndarray

    @classmethod
    def draw(cls, rng: np.random.Generator, correlation_length_m: float) -> "SmoothField":
        return cls(
            omega_per_m=rng.normal(0.0, 1.0 / correlation_length_m, _N_MODES),
            phase_rad=rng.uniform(0.0, 2.0 * np.pi, _N_MODES),
        )

    def __call__(self, sigma: np.ndarray) -> np.ndarray:
        s = np.asarray(sigma, dtype=float)[..., None]
        return np.sqrt(2.0 / _N_MODES) * np.cos(self.omega_per_m * s + self.phase_rad).sum(-1)


_GRID_M = 1e-4        # tissue cumulative-friction table resolution
MAX_DEPTH_M = 0.30
"""Depth the tissue tables cover (m); an insertion deeper than this is refused."""


def friction_from_tables(
    bounds_sigma: np.ndarray,
    tip_sigma: np.ndarray | float,
    channel_bounds: np.ndarray,
    channel_cum_nm: np.ndarray,
    viscous_setup_nms_per_m: float,
    viscous_tissue_nms_per_m: float,
    lookup,
    *tables,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The link friction kernel, for one insertion or a batch (trailing axes).

    bounds_sigma (N+1, ...): σ of the link boundaries, base to tip, the links on the first
    axis (so one slice rule serves both); tip_sigma: σ of the tip, broadcasting against a
    row of bounds_sigma (a float, or (b,)); channel_bounds, channel_cum_nm: the channel's
    segment boundaries and cumulative Coulomb table (one for all insertions);
    lookup(σ, *tables): the cumulative tissue Coulomb table M(σ) (np.interp with one
    insertion's grid and table). The numpy reference of `kernels.link_friction_rows`, which
    the simulators step with (tests/needle_mj/test_kernels.py checks the bits). Returns (coulomb_nm,
    tissue_coulomb_nm, viscous_nms), each (N, ...): the links' kinetic Coulomb torques, their
    tissue part, and their viscous coefficients."""
    b = bounds_sigma
    cum_ch = np.interp(b, channel_bounds, channel_cum_nm)  # 0 proximal of the channel, total distal
    in_tis = np.minimum(np.maximum(b, 0.0), tip_sigma)
    cum_t = lookup(in_tis, *tables)
    in_ch = np.minimum(np.maximum(b, channel_bounds[0]), 0.0)
    chan = cum_ch[1:] - cum_ch[:-1]
    tis = cum_t[1:] - cum_t[:-1]
    visc = viscous_setup_nms_per_m * (in_ch[1:] - in_ch[:-1]) + viscous_tissue_nms_per_m * (in_tis[1:] - in_tis[:-1])
    return chan + tis, tis, visc


@dataclass(frozen=True)
class TissueRealization:
    """Concrete friction and curvature profiles for one insertion.

    Friction enters the chain as the integral of the density over each link's material
    span. Both regions are tabulated as cumulative integrals M(σ) = ∫ m, so a link's torque
    is M(b) − M(a): exact for the piecewise-constant channel and to 0.1 mm for the tissue.

    Tables (set at construction): grid_m (G,) tissue depths 0…MAX_DEPTH_M; tissue_cum_nm
    (G,) cumulative tissue Coulomb friction N·m; kappa_per_m (G,) curvature; channel_cum_nm
    (K+1,) cumulative channel Coulomb friction at `channel.bounds`.
    """

    preset: TissuePreset
    setup: SetupParams
    channel: ChannelPath
    curvature_per_m: float
    coulomb_scale: float
    curvature_field: SmoothField
    coulomb_field: SmoothField

    @classmethod
    def draw(
        cls, preset: TissuePreset, setup: SetupParams, channel: ChannelPath, rng: np.random.Generator
    ) -> "TissueRealization":
        c, f = preset.curvature, preset.friction
        kappa = float(rng.normal(c.mean_per_m, c.spread_per_m)) if c.spread_per_m > 0 else c.mean_per_m
        kappa = max(kappa, 0.25 * c.mean_per_m)  # a draw cannot flip or kill the bevel
        scale = float(np.exp(rng.normal(0.0, f.coulomb_spread))) if f.coulomb_spread > 0 else 1.0
        return cls(
            preset=preset,
            setup=setup,
            channel=channel,
            curvature_per_m=kappa,
            coulomb_scale=scale,
            curvature_field=SmoothField.draw(rng, c.correlation_length_m),
            coulomb_field=SmoothField.draw(rng, f.correlation_length_m),
        )

    def __post_init__(self) -> None:
        f, c = self.preset.friction, self.preset.curvature
        grid = np.arange(0.0, MAX_DEPTH_M + _GRID_M / 2, _GRID_M)
        dens = np.full_like(grid, f.coulomb_nm_per_m * self.coulomb_scale)
        if f.depth_variation > 0:
            dens *= np.maximum(0.0, 1.0 + f.depth_variation * self.coulomb_field(grid))
        cum = np.concatenate([[0.0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * _GRID_M)])
        kap = np.full_like(grid, self.curvature_per_m)
        if c.depth_variation > 0:
            kap *= np.maximum(0.0, 1.0 + c.depth_variation * self.curvature_field(grid))
        # channel: density base + curvature term per segment, integrated exactly
        seg_dens = self.setup.coulomb_nm_per_m + self.setup.coulomb_curvature_nm * self.channel.curvatures_per_m
        ch_cum = np.concatenate([[0.0], np.cumsum(seg_dens * np.diff(self.channel.bounds_m))])
        # the public tables (read by the batched simulator; never written after this)
        object.__setattr__(self, "grid_m", grid)
        object.__setattr__(self, "tissue_cum_nm", cum)
        object.__setattr__(self, "kappa_per_m", kap)
        object.__setattr__(self, "channel_cum_nm", ch_cum)

    # ------------------------------------------------------------------ profiles
    def tip_curvature(self, depth_m: float) -> float:
        """κ at tissue depth σ = depth (1/m); never negative."""
        return float(np.interp(depth_m, self.grid_m, self.kappa_per_m))

    def link_friction(self, bounds_sigma: np.ndarray, tip_sigma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Friction of each link from the path positions of its span boundaries.

        bounds_sigma: (N+1,) σ of the contiguous link boundaries, base to tip (m).
        Returns (coulomb_nm, tissue_coulomb_nm, viscous_nms), each (N,): the link's total
        kinetic Coulomb torque, the part of it from tissue, and its viscous coefficient.
        """
        if tip_sigma > MAX_DEPTH_M:
            raise ValueError(f"insertion depth {tip_sigma:.3f} m is beyond the modelled {MAX_DEPTH_M} m of tissue")
        return friction_from_tables(
            bounds_sigma, tip_sigma, self.channel.bounds_m, self.channel_cum_nm, self.setup.viscous_nms_per_m,
            self.preset.friction.viscous_nms_per_m, np.interp, self.grid_m, self.tissue_cum_nm,
        )
