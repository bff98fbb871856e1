"""Lung obstacles: placement rules, MuJoCo contact detection, no effect on the roll."""

import numpy as np
import pytest

from needle_mj import constants as C
from needle_mj.config import ObstacleParams, load_tissue
from needle_mj.experiments.pipeline.demo import run_open_loop
from needle_mj.obstacles import Capsule, generate_obstacles, point_segment_distance
from needle_mj.simulator import Simulator


def lung_on_axis():
    """The lung with its tip travelling along its axis (`curvature.sideslip_rad` = 0), so that
    the path these tests place obstacles across is the unicycle's arc."""
    lung = load_tissue("lung")
    return lung.model_copy(update={"curvature": lung.curvature.model_copy(update={"sideslip_rad": (0.0, 0.0)})})


def test_obstacles_keep_clear_of_target_and_entry():
    target = np.array([0.0, -0.01, 0.06])
    obs = generate_obstacles(ObstacleParams(count=40), np.random.default_rng(0), [target])
    assert len(obs) == 40
    for c in obs:
        assert point_segment_distance(target, c.a_m, c.b_m) >= c.radius_m + 0.002
        assert point_segment_distance(np.zeros(3), c.a_m, c.b_m) >= c.radius_m + 0.002
        assert 0.001 <= c.radius_m <= 0.004
        assert np.linalg.norm(c.b_m - c.a_m) == pytest.approx(0.08)


def test_crossing_obstacle_is_detected_where_geometry_says():
    sim = Simulator(lung_on_axis())
    sim.reset(0, target=np.array([0.0, 0.0, 0.06]))
    r = 0.003
    sim.obstacles = [Capsule(np.array([-0.04, 0.0, 0.03]), np.array([0.04, 0.0, 0.03]), r)] + [
        Capsule(np.array([0.2, 0.2, 0.2 + k]), np.array([0.2, 0.2, 0.21 + k]), 0.001) for k in range(11)
    ]
    sim._place_obstacles()
    first = None
    for _ in range(480):
        o = sim.step(C.INSERTION_SPEED_M_PER_S, 0.0)
        # the tip link's surface reaches the obstacle when the tip is within r + OD/2 of its axis
        gap = point_segment_distance(o.tip_position_m, sim.obstacles[0].a_m, sim.obstacles[0].b_m) - r - 0.62e-3
        if o.obstacle_contacts:
            first = first or o.insert_len_m
            assert o.obstacle_contacts == (0,)
        else:
            assert gap > -1e-3 or first is not None
    assert first is not None and 0.025 < first < 0.029
    assert sim.collided == {0}


def test_obstacles_do_not_change_the_roll_dynamics():
    """Contacts are detected, never applied: the same seed without obstacles rolls the same."""
    lung = Simulator(lung_on_axis())
    a = run_open_loop(lung, 4, depth_m=0.07)
    assert lung.collided  # this seed does hit something
    plain = Simulator(lung.preset.model_copy(update={"obstacles": None}))
    b = run_open_loop(plain, 4, depth_m=0.07)
    np.testing.assert_array_equal([o.roll_rad for o in a], [o.roll_rad for o in b])


def test_collisions_are_seeded():
    s1, s2 = Simulator("lung"), Simulator("lung")
    run_open_loop(s1, 2, 0.07)
    run_open_loop(s2, 2, 0.07)
    assert s1.collided == s2.collided
    np.testing.assert_array_equal([c.a_m for c in s1.obstacles], [c.a_m for c in s2.obstacles])
