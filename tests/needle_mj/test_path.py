"""The cut path's interpolated pose (what the EM coil behind the tip reads) against closed forms."""

import math

import numpy as np
import pytest

from needle_mj.geometry import so3_exp
from needle_mj.path import TissuePath


def arc_path(kappa, h, n):
    """Samples every h of a circular arc of curvature κ bending toward −y (frames rotate about
    x at κ per metre), recorded as the Simulator does."""
    tp = TissuePath(capacity=4)  # small: the storage grows
    for k in range(n + 1):
        s = k * h
        F = so3_exp(np.array([kappa * s, 0.0, 0.0]))
        p = np.array([0.0, -(1 - math.cos(kappa * s)) / kappa, math.sin(kappa * s) / kappa])
        tp.append(s, p, F)
    return tp


def test_pose_at_a_sample_is_the_sample_and_beyond_the_ends_is_clipped():
    tp = arc_path(8.0, 1e-4, 50)
    for k in (0, 7, 50):
        p, F = tp.pose_at(k * 1e-4)
        np.testing.assert_allclose(p, tp.positions_m[k], atol=1e-15)
        np.testing.assert_allclose(F, tp.pose(np.array([k * 1e-4]))[1][0], atol=1e-15)
    np.testing.assert_allclose(tp.pose_at(1.0)[0], tp.positions_m[-1])
    np.testing.assert_allclose(tp.pose_at(-1.0)[0], tp.positions_m[0])


@pytest.mark.parametrize("t", [0.25, 0.5, 0.9])
def test_between_samples_the_frame_is_the_arcs_own(t):
    kappa, h = 8.0, 1.25e-4
    tp = arc_path(kappa, h, 40)
    s = (12 + t) * h
    p, F = tp.pose_at(s)
    # a planar arc turns its frame about one axis: the geodesic is exact
    np.testing.assert_allclose(F, so3_exp(np.array([kappa * s, 0.0, 0.0])), atol=1e-13)
    # the position is on the chord: within κh²/8 of the arc
    exact = np.array([0.0, -(1 - math.cos(kappa * s)) / kappa, math.sin(kappa * s) / kappa])
    assert np.linalg.norm(p - exact) <= kappa * h * h / 8 * 1.01


def test_append_slot_replaces_the_last_sample_only_without_new_length():
    from needle_mj.path import append_slot

    assert append_slot(0, 0.0, 0.0) == 0  # an empty path takes anything
    assert append_slot(3, 0.01, 0.011) == 3
    assert append_slot(3, 0.01, 0.01) == 2 and append_slot(3, 0.01, 0.009) == 2  # pure roll: replace
    np.testing.assert_array_equal(append_slot(np.array([0, 3, 3]), np.array([0.0, 0.01, 0.01]), np.array([0.0, 0.02, 0.01])),
                                  [0, 3, 2])


def test_path_rows_append_as_tissue_paths_do():
    """PathRows (the batch's storage) holds, row for row, what TissuePath.append records,
    across pure-roll replacements and growth past its capacity."""
    from needle_mj.path import PathRows

    rng = np.random.default_rng(3)
    B, n = 3, 40
    paths, rows = [TissuePath(4) for _ in range(B)], PathRows(B, capacity=4)
    sig = np.zeros(B)
    for k in range(n):
        ids = np.array([i for i in range(B) if (k + i) % 4 != 1])  # not every row every period
        sig[ids] += np.where(rng.random(len(ids)) < 0.3, 0.0, 1e-4)  # some periods cut nothing
        pos, fr = rng.normal(size=(len(ids), 3)), so3_exp(rng.normal(size=(len(ids), 3)))
        for j, i in enumerate(ids):
            paths[i].append(float(sig[i]), pos[j], fr[j])
        rows.append(ids, sig[ids], pos, fr)
    for i, p in enumerate(paths):
        for q in (rows.path(i), rows.path(i, copy=False)):
            assert len(q) == len(p) < n
            np.testing.assert_array_equal(q.sigma_m, p.sigma_m)
            np.testing.assert_array_equal(q.positions_m, p.positions_m)
            np.testing.assert_array_equal(q.frames, p.frames)
    copy = rows.path(0)
    copy.append(1.0, np.ones(3), np.eye(3))  # a copy is the Simulator's own
    assert rows.n[0] == len(paths[0])


def _bits(a):
    return np.asarray(a, dtype=float).view(np.int64)


def _random_path(rng, n, path):
    """Append n random samples going on from the path's end (about a third of them pure rolls,
    which replace the last sample)."""
    sig = float(path.sigma_m[-1]) if len(path) else 0.0
    for k in range(n):
        sig += 0.0 if rng.random() < 0.3 else float(rng.uniform(1e-5, 2e-4))
        path.append(sig, rng.normal(size=3) * 1e-2, so3_exp(rng.normal(size=3)))
    return path


def test_pose_is_np_interp_with_the_nearest_frame_and_pose_quat_its_cached_quaternion():
    """TissuePath.pose: position np.interp per coordinate, frame the sample searchsorted (left)
    finds, σ clipped to the path; pose_quat: exactly mat_to_quat of those frames, also while
    pure-roll appends replace the last sample (the cache must not keep a stale quaternion).
    ChannelPath likewise, straight back along the entry tangent proximal of the channel."""
    from needle_mj.config import default_route
    from needle_mj.geometry import mat_to_quat
    from needle_mj.path import ChannelPath

    rng = np.random.default_rng(5)
    tp = TissuePath(4)
    for k in range(80):
        _random_path(rng, 1, tp) if k else tp.append(0.0, np.zeros(3), np.eye(3))
        sig = tp.sigma_m
        s = np.concatenate([sig, rng.uniform(0, sig[-1], 5), [-1.0, sig[-1] + 1.0]])
        pos, F = tp.pose(s)
        sc = np.clip(s, sig[0], sig[-1])
        ref = np.stack([np.interp(sc, sig, tp.positions_m[:, c]) for c in range(3)], 1)
        np.testing.assert_array_equal(_bits(pos), _bits(ref))
        np.testing.assert_array_equal(F, tp.frames[np.minimum(np.searchsorted(sig, sc), len(sig) - 1)])
        if k % 3 == 0:  # (not every period: the cache then fills several samples at once)
            pq, q = tp.pose_quat(s)
            np.testing.assert_array_equal(_bits(pq), _bits(pos))
            np.testing.assert_array_equal(_bits(q), _bits(mat_to_quat(F)))

    ch = ChannelPath.from_route(default_route())
    s = np.concatenate([ch.sigma_m[::7], rng.uniform(ch.sigma_m[0], 0.0, 50), [ch.sigma_m[0] - 0.01, 0.0]])
    pos, F = ch.pose(s)
    sc = np.clip(s, ch.sigma_m[0], ch.sigma_m[-1])
    ref = np.stack([np.interp(sc, ch.sigma_m, ch.positions_m[:, c]) for c in range(3)], 1)
    ref[-2] = ch.positions_m[0] + (s[-2] - ch.sigma_m[0]) * ch.frames[0][:, 2]
    np.testing.assert_array_equal(_bits(pos), _bits(ref))
    np.testing.assert_array_equal(F, ch.frames[np.minimum(np.searchsorted(ch.sigma_m, sc), len(ch.sigma_m) - 1)])
    pq, q = ch.pose_quat(s)
    np.testing.assert_array_equal(_bits(pq), _bits(pos))
    np.testing.assert_array_equal(_bits(q), _bits(mat_to_quat(F)))


def test_path_rows_pose_at_and_pose_quat_rows_have_the_tissue_paths_bits():
    """The batch's row-wise lookups give each row's TissuePath bits: pose_at (the coil's
    geodesic interpolation; at samples, between them, clipped beyond both ends) and
    pose_quat_rows (the links' positions and cached quaternions), on rows of different
    lengths appended in subsets, across pure-roll replacements and growth."""
    from needle_mj.path import PathRows

    rng = np.random.default_rng(6)
    B = 4
    paths, rows = [TissuePath(4) for _ in range(B)], PathRows(B, capacity=4)
    for p in paths:
        p.append(0.0, np.zeros(3), np.eye(3))
    for i, p in enumerate(paths):
        rows.load(i, p)
    sig = np.zeros(B)
    for k in range(60):
        ids = np.array([i for i in range(B) if (k + i) % 3 != 1 or i == 0])
        sig[ids] += np.where(rng.random(len(ids)) < 0.3, 0.0, rng.uniform(1e-5, 2e-4, len(ids)))
        pos, fr = rng.normal(size=(len(ids), 3)), so3_exp(rng.normal(size=(len(ids), 3)))
        for j, i in enumerate(ids):
            paths[i].append(float(sig[i]), pos[j], fr[j])
        rows.append(ids, sig[ids], pos, fr)
        # coil lookups: a sample, between samples, beyond both ends
        q = np.array([paths[i].sigma_m[rng.integers(len(paths[i]))] if k % 4 == 0 else
                      rng.uniform(-1e-4, sig[i] + 1e-4) for i in ids])
        p_rows, F_rows = rows.pose_at(ids, q)
        for j, i in enumerate(ids):
            p1, F1 = paths[i].pose_at(float(q[j]))
            np.testing.assert_array_equal(_bits(p_rows[j]), _bits(p1))
            np.testing.assert_array_equal(_bits(F_rows[j]), _bits(F1))
        full = slice(None)
        if all(len(p) >= 2 for p in paths):  # link lookups (0 < σ ≤ σ_tip), some at samples, most near the tip
            r = np.repeat(np.arange(B), 4)
            s = np.array([sig[i] * u for i, u in zip(r, np.where(rng.random(len(r)) < 0.3, rng.uniform(0.05, 1.0, len(r)),
                                                                   rng.uniform(0.97, 1.0, len(r))))])
            s[::4] = [paths[i].sigma_m[-1] for i in r[::4]]
            pq, qq = rows.pose_quat_rows(r, s)
            for m, i in enumerate(r):
                p1, q1 = paths[i].pose_quat(s[m : m + 1])
                np.testing.assert_array_equal(_bits(pq[m]), _bits(p1[0]))
                np.testing.assert_array_equal(_bits(qq[m]), _bits(q1[0]))
        if k == 30:
            p_rows, F_rows = rows.pose_at(full, sig.copy())  # every row at its tip: the last sample itself
            for i in range(B):
                np.testing.assert_array_equal(F_rows[i], paths[i].frames[-1])


def test_a_route_is_built_once_per_process_into_read_only_arrays_with_the_builds_bits():
    """Every simulator of a preset asks for the same channel path: it is built once and shared,
    so nothing may write into it, and it is exactly what a fresh build gives."""
    from needle_mj.config import ChannelSegment
    from needle_mj.path import ChannelPath

    route = (ChannelSegment(length_m=0.30, curvature_per_m=0.0), ChannelSegment(length_m=0.25, curvature_per_m=4.0, plane_angle_rad=0.7))
    again = tuple(ChannelSegment(**seg.model_dump()) for seg in route)  # equal, not the same objects
    path = ChannelPath.from_route(route)
    assert ChannelPath.from_route(again) is path
    fresh = ChannelPath.build(route)
    for name in ("sigma_m", "positions_m", "frames", "bounds_m", "curvatures_per_m", "quats"):
        a = getattr(path, name)
        np.testing.assert_array_equal(a, getattr(fresh, name), err_msg=name)
        assert not a.flags.writeable, name
        with pytest.raises(ValueError):
            a[...] = 0.0
