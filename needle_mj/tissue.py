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

    omega: np.ndarray
    phase: np.ndarray

    @classmethod
    def draw(cls, rng: np.random.Generator, correlation_length_m: float) -> "SmoothField":
        return cls(
            omega=rng.normal(0.0, 1.0 / correlation_length_m, _N_MODES),
            phase=rng.uniform(0.0, 2.0 * np.pi, _N_MODES),
        )

    def __call__(self, sigma: np.ndarray) -> np.ndarray:
        s = np.asarray(sigma, dtype=float)[..., None]
        return np.sqrt(2.0 / _N_MODES) * np.cos(self.omega * s + self.phase).sum(-1)


_GRID_M = 1e-4        # tissue cumulative-friction table resolution
_MAX_DEPTH_M = 0.30   # tables cover this depth; beyond it the last density holds


@dataclass(frozen=True)
class TissueRealization:
    """Concrete friction and curvature profiles for one insertion.

    Friction enters the chain as the integral of the density over each link's material
    span. Both regions are tabulated as cumulative integrals M(σ) = ∫ m, so a link's torque
    is M(b) − M(a): exact for the piecewise-constant channel and to 0.1 mm for the tissue.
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
        grid = np.arange(0.0, _MAX_DEPTH_M + _GRID_M / 2, _GRID_M)
        dens = np.full_like(grid, f.coulomb_nm_per_m * self.coulomb_scale)
        if f.depth_variation > 0:
            dens *= np.maximum(0.0, 1.0 + f.depth_variation * self.coulomb_field(grid))
        cum = np.concatenate([[0.0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * _GRID_M)])
        kap = np.full_like(grid, self.curvature_per_m)
        if c.depth_variation > 0:
            kap *= np.maximum(0.0, 1.0 + c.depth_variation * self.curvature_field(grid))
        # channel: density base + curvature term per segment, integrated exactly
        seg_dens = self.setup.coulomb_nm_per_m + self.setup.coulomb_curvature_nm * self.channel.curvatures
        ch_cum = np.concatenate([[0.0], np.cumsum(seg_dens * np.diff(self.channel.bounds))])
        object.__setattr__(self, "_grid", grid)
        object.__setattr__(self, "_tissue_cum", cum)
        object.__setattr__(self, "_kappa", kap)
        object.__setattr__(self, "_channel_cum", ch_cum)

    # ------------------------------------------------------------------ profiles
    def tip_curvature(self, depth_m: float) -> float:
        """κ at tissue depth σ = depth (1/m); never negative."""
        return float(np.interp(depth_m, self._grid, self._kappa))

    def link_friction(self, bounds_sigma: np.ndarray, tip_sigma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Friction of each link from the path positions of its span boundaries.

        bounds_sigma: (N+1,) σ of the contiguous link boundaries, base to tip (m).
        Returns (coulomb_nm, tissue_coulomb_nm, viscous_nms), each (N,): the link's total
        kinetic Coulomb torque, the part of it from tissue, and its viscous coefficient.
        """
        if tip_sigma > _MAX_DEPTH_M:
            raise ValueError(f"insertion depth {tip_sigma:.3f} m is beyond the modelled {_MAX_DEPTH_M} m of tissue")
        b = bounds_sigma
        ch = self.channel.bounds
        cum_ch = np.interp(b, ch, self._channel_cum)  # 0 proximal of the channel, total distal
        in_tis = np.minimum(np.maximum(b, 0.0), tip_sigma)
        cum_t = np.interp(in_tis, self._grid, self._tissue_cum)
        in_ch = np.minimum(np.maximum(b, ch[0]), 0.0)
        chan = cum_ch[1:] - cum_ch[:-1]
        tis = cum_t[1:] - cum_t[:-1]
        visc = (
            self.setup.viscous_nms_per_m * (in_ch[1:] - in_ch[:-1])
            + self.preset.friction.viscous_nms_per_m * (in_tis[1:] - in_tis[:-1])
        )
        return chan + tis, tis, visc
