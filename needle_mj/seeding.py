"""Seeded randomness: one numpy Generator per purpose, derived from a SeedSequence.

A purpose's stream depends only on the root seed (and spawn key) and on the purpose's
fixed index below, so adding a purpose never changes the others' streams.
"""

from __future__ import annotations

import numpy as np

PURPOSES = (
    "tissue",        # per-insertion tissue realization (curvature, friction profiles)
    "sensor_5dof",   # 5-DOF tracker noise
    "sensor_6dof",   # 6-DOF tracker noise
    "sensor_faults", # bias, field distortion, dropouts
    "targets",       # target sampling
    "obstacles",     # lung airway/vessel placement
    "registration",  # fiducial localisation noise
    "profile",       # open-loop actuation profiles (demo, studies)
    "split",         # train/validation split
    "init",          # network initialisation
    "holdout",       # calibration/held-out split of recorded insertions
    "randomize",     # per-insertion physical parameters (generate --randomize)
)


def as_seed_sequence(seed: int | np.random.SeedSequence) -> np.random.SeedSequence:
    if isinstance(seed, np.random.SeedSequence):
        return seed
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return np.random.SeedSequence(int(seed))


def child(seed: int | np.random.SeedSequence, *key: int) -> np.random.SeedSequence:
    """The sub-sequence of `seed` at spawn key `key` (e.g. one insertion of a dataset)."""
    ss = as_seed_sequence(seed)
    return np.random.SeedSequence(ss.entropy, spawn_key=tuple(ss.spawn_key) + tuple(int(k) for k in key))


def stream(seed: int | np.random.SeedSequence, purpose: str) -> np.random.Generator:
    """The Generator for `purpose` under `seed`."""
    if purpose not in PURPOSES:
        raise KeyError(f"unknown randomness purpose {purpose!r}")
    return np.random.default_rng(child(seed, 1_000_000 + PURPOSES.index(purpose)))
