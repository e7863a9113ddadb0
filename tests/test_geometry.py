import numpy as np
import pytest

from dataengine.geometry import (angle_between, backproject, estimate_table_plane, fit_plane_ransac, project,
                                 robust_depth, rotation_between)
from dataengine.targets import jittered_pixel
from schemas.scene import Intrinsics
from synthetic import table_scene

K = Intrinsics(910.0, 905.0, 641.3, 358.7, 1280, 720)


def test_backprojection_round_trips_through_projection():
    rng = np.random.default_rng(0)
    for _ in range(100):
        u, v, z = rng.uniform(0, 1280), rng.uniform(0, 720), rng.uniform(0.2, 3.0)
        p = backproject(u, v, z, K)
        assert p[2] == z
        assert np.allclose(project(p, K), (u, v), atol=1e-9)


def test_backprojection_is_the_papers_equation():
    u, v, z = 100.0, 600.0, 0.8
    assert np.allclose(backproject(u, v, z, K), ((u - K.cx) * z / K.fx, (v - K.cy) * z / K.fy, z))


def test_robust_depth_ignores_holes_and_single_outliers():
    d = np.full((20, 20), 0.75, np.float32)
    d[10, 10] = 0.0      # a hole under the pixel
    d[9, 11] = 5.0       # an outlier in the window
    assert robust_depth(d, 10, 10, radius=2) == pytest.approx(0.75)
    d[:] = 0
    assert robust_depth(d, 10, 10) == 0.0


@pytest.mark.parametrize("jitter", [0.0, 0.1, 0.25])
def test_jitter_stays_within_its_fraction_of_the_box(jitter):
    rng = np.random.default_rng(1)
    box = (100.0, 200.0, 180.0, 240.0)
    pts = np.array([jittered_pixel(box, jitter, rng)[0] for _ in range(2000)])
    # Pixels 100..179 by 200..239: centred on pixel (139.5, 219.5) in OpenCV's (u, v).
    cx, cy, w, h = 139.5, 219.5, 80.0, 40.0
    assert np.all(np.abs(pts[:, 0] - cx) <= jitter * w + 1e-9)
    assert np.all(np.abs(pts[:, 1] - cy) <= jitter * h + 1e-9)
    if jitter > 0:  # and it fills the range (uniform), not just the centre
        assert np.abs(pts[:, 0] - cx).max() > 0.9 * jitter * w


def test_plane_fit_recovers_a_tilted_plane_with_holes_and_clutter():
    scene = table_scene(320, 180, tilt_deg=55.0, height_m=0.7)
    depth = scene.depth.copy()
    depth[::7, ::5] = 0  # holes
    n, d = estimate_table_plane(depth, scene.intrinsics)
    truth = np.array(scene.meta["table_plane"]["normal"])
    assert np.degrees(np.arccos(abs(n @ truth))) < 0.5
    assert d == pytest.approx(scene.meta["table_plane"]["offset"], rel=0.01)
    assert n @ truth > 0  # oriented toward the camera like the truth


def test_plane_fit_normal_points_toward_the_camera():
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-1, 1, (500, 2)), np.full(500, 2.0)]
    n, d, inliers = fit_plane_ransac(pts, 0.01, rng=rng)
    assert inliers.all() and d > 0 and n[2] < 0


def test_angle_between_is_exact_near_zero_and_right_elsewhere():
    rng = np.random.default_rng(3)
    for _ in range(20):
        a = rng.normal(size=3)
        # Parallel vectors of different lengths: arccos of the rounded cosine gives up to ~1e-6 degrees.
        assert angle_between(a, 3.7 * a) < 1e-9
        tiny = 1e-7 * np.cross(a, rng.normal(size=3)) / np.linalg.norm(a)  # a tilt of about 1e-7 rad
        assert angle_between(a, a + tiny) == pytest.approx(np.degrees(np.linalg.norm(tiny) / np.linalg.norm(a)),
                                                           rel=1e-3)
    assert angle_between([1, 0, 0], [0, 2, 0]) == pytest.approx(90.0)
    assert angle_between([1, 0, 0], [-1, 0, 0]) == pytest.approx(180.0)


def test_rotation_between_maps_a_to_b():
    rng = np.random.default_rng(2)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        R = rotation_between(a, b)
        assert np.allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b))
        assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)


def test_a_target_pixel_names_its_own_candidate_under_the_evaluation_rule():
    """A cup on a plate: "point at the plate" never lands in the cup's box (evaluation would read
    it as the cup), while "place on the plate" may (only places are read for a place clause)."""
    from dataengine.config import TargetConfig
    from dataengine.targets import ground_target
    from schemas.answer import assign
    from schemas.scene import OBJECT, PLACE
    scene = table_scene(objects=[("green plate", PLACE, (0.5, 0.4), (0.2, 0.14), 0.01),
                                 ("blue cup", OBJECT, (0.5, 0.4), (0.05, 0.05), 0.06)])
    plate, cup = scene.candidates
    boxes = np.array([c.box for c in scene.candidates], float)
    roles = [c.role for c in scene.candidates]
    rng = np.random.default_rng(0)
    cfg = TargetConfig()

    def in_cup(p):   # boxes run along pixel edges: pixel u is in [x0, x1) when x0 - 0.5 <= u <= x1 - 0.5
        x0, y0, x1, y1 = np.asarray(cup.box, float) - 0.5
        return x0 <= p[0] <= x1 and y0 <= p[1] <= y1
    pointed = [ground_target(scene, plate, rng, cfg, 0, "point")[0] for _ in range(300)]
    placed = [ground_target(scene, plate, rng, cfg, 0, "place")[0] for _ in range(300)]
    assert not any(in_cup(p) for p in pointed)
    assert all(assign(p, boxes, roles, "point") == 0 for p in pointed)
    assert sum(in_cup(p) for p in placed) > 10
    assert all(assign(p, boxes, roles, "place") == 0 for p in placed)
