"""The seeded split of recorded insertions into a fitting part and a held-out part.

Every command that calibrates on recordings (`calibrate`, estimator fitting) and every report
on held-out recordings (`replay`, `score` on a held-out subset) uses this one function, so a
seed and a fraction name the same insertions everywhere.
"""

from __future__ import annotations

from collections.abc import Sequence

from needle_mj.seeding import stream

DEFAULT_HOLDOUT_FRACTION = 0.3
"""Share of insertions held out of calibration (at least one insertion on each side)."""


def holdout_split(ids: Sequence[int], seed: int = 0, fraction: float = DEFAULT_HOLDOUT_FRACTION) -> tuple[list[int], list[int]]:
    """(fit_ids, heldout_ids), both sorted, from the insertion ids `ids`.

    The draw depends only on the sorted set of ids, the seed and the fraction: the order in
    which ids are given does not matter. Raises ValueError for fewer than two insertions or a
    fraction outside (0, 1).
    """
    if not (0.0 < float(fraction) < 1.0):
        raise ValueError(f"holdout fraction must lie strictly between 0 and 1, got {fraction}")
    unique = sorted({int(i) for i in ids})
    if len(unique) < 2:
        raise ValueError(f"a split needs at least two insertions, got {len(unique)}")
    n_held = min(max(1, round(fraction * len(unique))), len(unique) - 1)
    order = stream(seed, "holdout").permutation(len(unique))
    held = sorted(unique[k] for k in order[:n_held])
    held_set = set(held)
    return [i for i in unique if i not in held_set], held
