"""Targets: uniform in volume in the paper's reachable workspace, and reachability checks.

The workspace (Emerson et al. 2020: "a cone with bounding curvature of 200 mm, along an
insertion interval of 40–75 mm"; the paper also calls it "trumpet-shaped").

A bevel-tip needle that enters at the origin heading +z and is rolled once, then inserted
without further roll, cuts a circular arc of its radius ρ = 1/κ in the plane of its bending
direction. The arc through the origin, tangent to +z, of radius ρ that passes through a
point at depth z and lateral distance r = √(x²+y²) has

    ρ = (r² + z²)/(2r),      i.e.  κ_req = 2r/(r² + z²).

A point is reachable with radii of at least R (curvatures of at most 1/R: sliding-mode
rolling can only straighten the path, never bend it harder than the bevel does) iff
ρ ≥ R, i.e. r² − 2Rr + z² ≥ 0. For 0 ≤ z ≤ R this holds on two branches, r ≤ R − √(R² − z²)
and r ≥ R + √(R² − z²). The second lies beyond the circle of radius R and is reached only
by curving sideways past 90°; the workspace is the first branch, the solid of revolution
about z bounded by the arcs of radius R themselves:

    W = { (x, y, z) :  z_min ≤ z ≤ z_max,  √(x² + y²) ≤ r_max(z) = R − √(R² − z²) }.

This is exactly the set that lies outside Rucker et al.'s torus of tube radius R around the
tip at the start of the insertion, restricted to the depth interval and the inner branch.
With R = 200 mm and 40–75 mm, r_max grows from 4.04 mm to 14.6 mm: a narrow trumpet.

Uniform in volume: the density is constant in (x, y, z) inside W. So the depth has density
∝ π r_max(z)² (not uniform), and given z the radius has density ∝ r on [0, r_max(z)]
(CDF (r/r_max)²) and the azimuth is uniform. `Workspace.depth_cdf` gives the depth CDF in
closed form, from ∫ r_max(s)² ds = 2R²s − s³/3 − R(s√(R² − s²) + R² asin(s/R)).

Reachability by a particular needle. The workspace is defined by the paper's 200 mm; the
simulated needle may bend less (a preset's κ is drawn per insertion around its mean), and
the controller first rolls its bending plane onto the target, running nearly straight
meanwhile (up to π/λ2 seconds). `reachable` therefore applies the torus condition from the
tip position after a straight lead (by default none) with a curvature floor; the dataset
generator uses the preset's mean minus two spreads and the worst-case alignment lead
λ1·π/λ2 (2.5 mm at the paper's gains). Rejection sampling against that check keeps the
accepted targets uniform in the reachable part of W.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from control.sliding_mode import required_curvature_per_m
from needle_mj import constants as C
from needle_mj.config import TissuePreset

_BLOCK = 64
"""Candidates drawn per rejection round. Fixed, because the targets drawn from a Generator
depend on it: changing it changes every dataset's targets."""
_MAX_CANDIDATES = 1_000_000


@dataclass(frozen=True)
class Workspace:
    """The trumpet-shaped reachable workspace W (see the module docstring). Units: m."""

    arc_radius_m: float = C.WORKSPACE_ARC_RADIUS_M
    depth_min_m: float = C.TARGET_DEPTH_RANGE_M[0]
    depth_max_m: float = C.TARGET_DEPTH_RANGE_M[1]

    def __post_init__(self) -> None:
        vals = (self.arc_radius_m, self.depth_min_m, self.depth_max_m)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f"workspace values must be finite, got {vals}")
        if not 0.0 < self.depth_min_m < self.depth_max_m <= self.arc_radius_m:
            raise ValueError(
                "workspace needs 0 < depth_min_m < depth_max_m ≤ arc_radius_m, got "
                f"{self.depth_min_m}, {self.depth_max_m}, {self.arc_radius_m}"
            )

    def max_radius_m(self, depth_m: np.ndarray | float) -> np.ndarray:
        """r_max(z) = R − √(R² − z²) (m), for 0 ≤ z ≤ R."""
        z = np.asarray(depth_m, dtype=float)
        R = self.arc_radius_m
        return R - np.sqrt(np.maximum(R * R - z * z, 0.0))

    def contains(self, points_m: np.ndarray) -> np.ndarray:
        """Whether each point (..., 3) lies in W → (...) bool."""
        p = np.asarray(points_m, dtype=float)
        z = p[..., 2]
        r = np.hypot(p[..., 0], p[..., 1])
        inside_depth = (z >= self.depth_min_m) & (z <= self.depth_max_m)
        return inside_depth & (r <= self.max_radius_m(np.clip(z, 0.0, self.arc_radius_m)))

    def _area_integral(self, z: np.ndarray | float) -> np.ndarray:
        """∫₀^z r_max(s)² ds (m³/π)."""
        z = np.asarray(z, dtype=float)
        R = self.arc_radius_m
        root = np.sqrt(np.maximum(R * R - z * z, 0.0))
        return 2 * R * R * z - z**3 / 3 - R * (z * root + R * R * np.arcsin(np.clip(z / R, -1.0, 1.0)))

    @property
    def volume_m3(self) -> float:
        return float(math.pi * (self._area_integral(self.depth_max_m) - self._area_integral(self.depth_min_m)))

    def depth_cdf(self, depth_m: np.ndarray | float) -> np.ndarray:
        """CDF of the depth z of a point uniform in W."""
        z = np.clip(np.asarray(depth_m, dtype=float), self.depth_min_m, self.depth_max_m)
        lo = self._area_integral(self.depth_min_m)
        return (self._area_integral(z) - lo) / (self._area_integral(self.depth_max_m) - lo)

    def sample(
        self,
        rng: np.random.Generator,
        n: int,
        accept: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> np.ndarray:
        """n points (n, 3) uniform in W (m), by rejection from the enclosing cylinder.

        accept: an optional further test, points (m, 3) → (m,) bool (e.g. a needle's
        reachability); rejection keeps the accepted points uniform in W ∩ {accept}.
        Deterministic given the Generator's state. Raises ValueError if fewer than n of
        the first million candidates pass (an `accept` that W barely meets).
        """
        if n < 0:
            raise ValueError(f"n must be ≥ 0, got {n}")
        r_cyl = float(self.max_radius_m(self.depth_max_m))
        out: list[np.ndarray] = []
        have = drawn = 0
        while have < n:
            if drawn >= _MAX_CANDIDATES:
                raise ValueError(
                    f"only {have} of {drawn} candidate targets were accepted; the reachability test "
                    "leaves (almost) none of the workspace"
                )
            u = rng.random((_BLOCK, 3))
            drawn += _BLOCK
            z = self.depth_min_m + (self.depth_max_m - self.depth_min_m) * u[:, 0]
            r = r_cyl * np.sqrt(u[:, 1])  # uniform in the disc of radius r_cyl
            phi = 2.0 * np.pi * u[:, 2]
            pts = np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)
            ok = r <= self.max_radius_m(z)
            if accept is not None and ok.any():
                ok[ok] = np.asarray(accept(pts[ok]), dtype=bool)
            out.append(pts[ok])
            have += int(ok.sum())
        return np.concatenate(out)[:n] if out else np.zeros((0, 3))


# ------------------------------------------------------------------------------ reachability
@dataclass(frozen=True)
class Reachability:
    """Whether a needle can reach a target, and if not, why (one line)."""

    ok: bool
    reason: str
    required_curvature_per_m: float

    def __bool__(self) -> bool:
        return self.ok


def reachable(target_m: np.ndarray, kappa_per_m: float, lead_m: float = 0.0) -> Reachability:
    """Can a needle with curvature (at least) `kappa_per_m` reach `target_m` (3,) from the
    entry point (origin, heading +z), after first running straight for `lead_m`?

    The test is Rucker et al.'s torus condition from the tip at (0, 0, lead): with
    e = target − (0, 0, lead), reachable iff e_z > 0 (the controller stops once the target is
    no longer ahead) and κ ≥ κ_req = 2r/(r² + e_z²).
    """
    t = np.asarray(target_m, dtype=float).reshape(3)
    if not np.all(np.isfinite(t)):
        return Reachability(False, f"target {t.tolist()} is not finite", math.nan)
    e = t - np.array([0.0, 0.0, lead_m])
    k_req = float(required_curvature_per_m(e))
    if e[2] <= 0.0:
        where = f" after the {lead_m * 1e3:.1f} mm alignment lead" if lead_m > 0 else ""
        return Reachability(False, f"target at depth {t[2] * 1e3:.1f} mm is not ahead of the tip{where}", k_req)
    if k_req > kappa_per_m:
        radius = f"{1e3 / k_req:.0f} mm" if k_req > 0 else "∞"
        return Reachability(
            False,
            f"target needs curvature {k_req:.2f} 1/m (radius {radius}) but the needle bends at most "
            f"{kappa_per_m:.2f} 1/m (radius {1e3 / kappa_per_m:.0f} mm): it lies inside the unreachable torus",
            k_req,
        )
    return Reachability(True, "reachable", k_req)


def reachable_mask(targets_m: np.ndarray, kappa_per_m: float, lead_m: float = 0.0) -> np.ndarray:
    """Vectorised `reachable(...).ok` for targets (..., 3) → (...) bool."""
    t = np.asarray(targets_m, dtype=float)
    e = t - np.array([0.0, 0.0, lead_m])
    finite = np.all(np.isfinite(t), axis=-1)
    return finite & (e[..., 2] > 0.0) & (required_curvature_per_m(np.where(finite[..., None], e, 0.0)) <= kappa_per_m)


def draw_target(rng: np.random.Generator, kappa_per_m: float, lead_m: float = 0.0, workspace: Workspace | None = None,
                difficulty: float = 1.0) -> np.ndarray:
    """One target (3,) m: uniform in `workspace` (the paper's by default), rejected unless a
    needle of curvature `kappa_per_m` reaches it after a straight lead of `lead_m` (`reachable`);
    the lateral offset then scaled by `difficulty` (1: as drawn; the RL curriculum's easier
    targets lie nearer the axis). The one target draw of `generate`, `evaluate` and the RL
    environment, each from its own "targets" stream."""
    w = workspace if workspace is not None else Workspace()
    t = w.sample(rng, 1, accept=lambda p: reachable_mask(p, kappa_per_m, lead_m))[0]
    return t if difficulty == 1.0 else np.array([t[0] * difficulty, t[1] * difficulty, t[2]])


def needle_curvature_floor_per_m(preset: TissuePreset, n_sigma: float = 2.0) -> float:
    """The curvature (1/m) a preset's needle can be relied on to reach: mean − n_sigma·spread
    of its between-insertion draw (a 2σ floor misses ~2 % of insertions), never below the
    quarter of the mean at which the tissue model clamps a draw. The along-depth variation is
    left to the feedback: it averages over the path (correlation lengths of 6–20 mm against
    40–75 mm of insertion) and the sliding mode corrects for it as it goes."""
    c = preset.curvature
    return max(c.mean_per_m - n_sigma * c.spread_per_m, 0.25 * c.mean_per_m)


__all__ = ["Reachability", "Workspace", "draw_target", "needle_curvature_floor_per_m", "reachable", "reachable_mask"]
