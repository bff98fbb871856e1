"""Airways and vessels of the lung scenario: capsules placed from a seeded generator.

Obstacles are MuJoCo capsule geoms in the scene. A link touching one is a collision. As in
the paper, nothing steers around them; collisions are only counted (the paper reports
collision-free steers). Placement: centres uniform in the block ahead of the entry point,
axes uniform on the sphere, radii uniform in the preset's range; an obstacle may not
contain the target or cover the entry point (the needle must be able to start and the
target must be tissue, as the paper picked targets visibly free of anatomy).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from needle_mj.config import ObstacleParams

_REGION_M = ((-0.035, 0.035), (-0.035, 0.035), (0.008, 0.085))
_CLEARANCE_M = 0.002


@dataclass(frozen=True)
class Capsule:
    """A capsule from `a_m` to `b_m` (insertion frame) of radius `radius_m`."""

    a_m: np.ndarray
    b_m: np.ndarray
    radius_m: float


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    u = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-300), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + u * ab)))


def generate_obstacles(
    params: ObstacleParams, rng: np.random.Generator, keep_clear: list[np.ndarray] = (), max_tries: int = 10_000
) -> list[Capsule]:
    """`params.count` capsules none of which comes within 2 mm of a `keep_clear` point or of
    the first 5 mm of the insertion axis."""
    out: list[Capsule] = []
    entry = (np.zeros(3), np.array([0.0, 0.0, 0.0025]), np.array([0.0, 0.0, 0.005]))
    for _ in range(max_tries):
        if len(out) == params.count:
            break
        centre = np.array([rng.uniform(lo, hi) for lo, hi in _REGION_M])
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        r = float(rng.uniform(*params.radius_range_m))
        a, b = centre - 0.5 * params.length_m * d, centre + 0.5 * params.length_m * d
        if any(point_segment_distance(np.asarray(p), a, b) < r + _CLEARANCE_M for p in keep_clear):
            continue
        if min(point_segment_distance(e, a, b) for e in entry) < r + _CLEARANCE_M:
            continue
        out.append(Capsule(a, b, r))
    if len(out) < params.count:
        raise ValueError(f"could place only {len(out)} of {params.count} obstacles clear of the target")
    return out
