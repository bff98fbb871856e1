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
        np.testing.assert_allclose(p, tp.positions[k], atol=1e-15)
        np.testing.assert_allclose(F, tp.pose(np.array([k * 1e-4]))[1][0], atol=1e-15)
    np.testing.assert_allclose(tp.pose_at(1.0)[0], tp.positions[-1])
    np.testing.assert_allclose(tp.pose_at(-1.0)[0], tp.positions[0])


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
