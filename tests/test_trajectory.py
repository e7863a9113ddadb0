import numpy as np
import pytest

from dataengine.config import MotionConfig
from dataengine.trajectory import approach_trajectory, min_jerk, plan_gesture, transfer_trajectory


def test_approach_follows_the_pointing_ray_and_stops_tau_short():
    target = np.array([0.1, 0.2, 0.8])
    d = np.array([0.3, 0.5, 0.4])
    d_unit = d / np.linalg.norm(d)
    tips = approach_trajectory(target, d, tau=0.1, length=0.3, n=20)
    # p_h = p_t - d (tau + k Delta): every position lies on the ray behind the target...
    back = target - tips
    dist = np.linalg.norm(back, axis=1)
    assert np.allclose(back / dist[:, None], d_unit)
    # ...from tau + length down to exactly tau, monotonically.
    assert dist[0] == pytest.approx(0.4)
    assert dist[-1] == pytest.approx(0.1)
    assert np.all(np.diff(dist) <= 1e-12)


def test_transfer_lift_is_the_papers_parabola():
    tip0, tip1 = np.array([0.0, 0.0, 1.0]), np.array([0.2, 0.0, 1.0])
    up = np.array([0.0, -1.0, 0.0])
    d0, d1 = np.array([1.0, 0, 0]), np.array([0, 0, 1.0])
    n = 40
    p, dirs, alpha = transfer_trajectory(tip0, d0, tip1, d1, h_max=0.07, n_up=up, n=n)
    p_h = (1 - alpha)[:, None] * tip0 + alpha[:, None] * tip1
    lift = (p - p_h) @ up
    assert np.allclose(lift, 0.07 * (1 - (2 * alpha - 1) ** 2))
    assert np.allclose(p - p_h, lift[:, None] * up)           # the lift is along n_up only
    assert np.allclose(p[-1], tip1) and alpha[-1] == 1.0        # ends on the next pause position
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0)
    assert np.allclose(dirs[-1], d1)


def test_min_jerk_starts_and_stops_at_rest():
    t = np.linspace(0, 1, 1001)
    s = min_jerk(t)
    v = np.gradient(s, t)
    assert s[0] == 0 and s[-1] == 1 and np.all(np.diff(s) >= 0)
    assert abs(v[0]) < 1e-3 and abs(v[-1]) < 1e-3 and v.max() == pytest.approx(1.875, rel=1e-3)


def test_plan_pauses_at_each_target_with_the_ray_through_it():
    rng = np.random.default_rng(0)
    targets = np.array([[0.0, 0.1, 0.8], [0.2, 0.12, 0.9], [-0.1, 0.05, 0.7]])
    origin = np.array([0.5, -0.3, 0.6])
    up = np.array([0.0, -0.77, -0.64])
    cfg = MotionConfig()
    plan = plan_gesture(targets, origin, up, rng, cfg)
    assert len(plan.pauses) == 3
    for (a, b), target, tau in zip(plan.pauses, targets, plan.taus):
        lo, hi = cfg.pause
        assert lo * cfg.fps <= b - a <= hi * cfg.fps
        assert np.all(plan.tips[a:b] == plan.tips[a]) and not plan.moving[a + 1:b].any()
        to_target = target - plan.tips[a]
        assert np.linalg.norm(to_target) == pytest.approx(tau)
        assert np.allclose(to_target / tau, plan.directions[a])
        # The direction is the person's sight line from the origin through the target.
        sight = (target - origin) / np.linalg.norm(target - origin)
        assert np.allclose(plan.directions[a], sight)
    assert plan.pauses[0][0] > 0 and plan.moving[1:plan.pauses[0][0]].all()
    assert plan.keyframes == [(a + b - 1) // 2 for a, b in plan.pauses]


def test_a_target_beyond_an_arms_reach_is_pointed_at_from_where_the_arm_reaches():
    """With no bound the fingertip stopped tau short of any target, as far as 1.15 m from the eye."""
    cfg = MotionConfig()
    origin, up = np.array([0.1, -0.4, 0.5]), np.array([0.0, -1.0, 0.0])
    targets = np.array([[0.0, 0.1, 0.8], [0.6, 0.1, 1.6]])     # 0.59 m and 1.33 m from the origin
    for seed in range(10):
        for scale in (0.85, 1.12):
            plan = plan_gesture(targets, origin, up, np.random.default_rng(seed), cfg, scale=scale, near=0.6)
            (a0, _), (a1, _) = plan.pauses
            reach = np.linalg.norm(plan.tips[[a0, a1]] - origin, axis=1)
            assert reach[1] == pytest.approx(cfg.max_reach * scale)          # as far as the arm goes
            assert plan.taus[1] == pytest.approx(np.linalg.norm(targets[1] - origin) - cfg.max_reach * scale)
            assert cfg.tau[0] <= plan.taus[0] <= cfg.tau[1]                  # a near target: as drawn
            # The approach is shortened to fit between `near` and the arm's reach (the caller moves
            # an origin it starts too close to back): 0.06-0.27 m of room for 0.12-0.30 m drawn.
            assert np.linalg.norm(plan.tips[a0] - plan.tips[0]) <= cfg.max_reach * scale - 0.6 + 1e-9
    # With no room at all it has no length (the engine refuses such a hand before planning).
    plan = plan_gesture(targets, origin, up, np.random.default_rng(0), cfg, scale=0.7, near=0.6)
    assert np.array_equal(plan.tips[0], plan.tips[plan.pauses[0][0]])


def test_movements_and_pauses_last_within_their_limits_in_whole_frames():
    """round(0.35 s x 30) = 10 frames, 0.333 s, and an approach of n frames lasted n - 1 intervals:
    movements drawn at the 0.35 s limit lasted 0.30 s."""
    cfg = MotionConfig(approach_speed=(9.0, 9.9), transfer_speed=(9.0, 9.9), pause=(0.35, 0.36))
    targets = np.array([[0.0, 0.1, 0.8], [0.05, 0.1, 0.8]])
    for seed in range(20):
        plan = plan_gesture(targets, np.array([0.1, -0.4, 0.5]), np.array([0.0, -1.0, 0.0]),
                            np.random.default_rng(seed), cfg)
        (a0, b0), (a1, b1) = plan.pauses
        lo = cfg.duration_limits[0] * cfg.fps
        assert a0 >= lo and a1 - (b0 - 1) >= lo            # frame intervals of the approach, the transfer
        assert b0 - a0 >= 0.35 * cfg.fps and b1 - a1 >= 0.35 * cfg.fps


def test_no_lift_makes_a_straight_transfer():
    rng = np.random.default_rng(3)
    targets = np.array([[0.0, 0.1, 0.8], [0.25, 0.1, 0.8]])
    cfg = MotionConfig(lift=False)
    plan = plan_gesture(targets, np.array([0.1, -0.4, 0.5]), np.array([0.0, -1.0, 0.0]), rng, cfg)
    (a0, b0), (a1, _) = plan.pauses
    seg = plan.tips[b0 - 1:a1 + 1]
    start, end = seg[0], seg[-1]
    rel = seg - start
    line = (end - start) / np.linalg.norm(end - start)
    assert np.allclose(rel - np.outer(rel @ line, line), 0, atol=1e-12)
