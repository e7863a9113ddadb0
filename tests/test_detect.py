"""Candidate objects on scenes without annotations (`dataengine.detect`, `gesdata detect`)."""
from __future__ import annotations

import numpy as np
import pytest

from dataengine.geometry import estimate_table_plane
from schemas.scene import Intrinsics

K = Intrinsics(400.0, 400.0, 199.5, 149.5, 400, 300)


def plane_depth(normal, offset: float, K: Intrinsics = K) -> np.ndarray:
    """Depth of the plane n·p + d = 0 (n toward the camera) seen through every pixel."""
    vs, us = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    rays = np.stack([(us - K.cx) / K.fx, (vs - K.cy) / K.fy, np.ones_like(us)], -1)
    return (offset / -(rays @ np.asarray(normal))).astype(np.float32)


def tilted_normal(deg: float) -> np.ndarray:
    t = np.radians(deg)
    return np.array([0.0, -np.sin(t), -np.cos(t)])


# ----------------------------------------------------------------------------------------------
# the table plane


def test_table_plane_is_found_on_a_tilted_plane_with_holes():
    n_true = tilted_normal(55.0)
    depth = plane_depth(n_true, 0.7)
    rng = np.random.default_rng(0)
    depth[rng.random(depth.shape) < 0.3] = 0      # speckle holes
    depth[:, :80] = 0                              # and a wedge of missing columns
    n, d = estimate_table_plane(depth, K)
    assert np.degrees(np.arccos(n @ n_true)) < 0.3 and d == pytest.approx(0.7, rel=0.005)


def test_table_plane_is_the_table_not_the_larger_floor_around_it():
    n_true = tilted_normal(50.0)
    depth = plane_depth(n_true, 1.2)               # the floor fills most of the view ...
    table = plane_depth(n_true, 0.5)
    depth[100:220, 120:300] = table[100:220, 120:300]   # ... a table 0.7 m above it the middle
    n, d = estimate_table_plane(depth, K)
    assert d == pytest.approx(0.5, rel=0.01) and np.degrees(np.arccos(n @ n_true)) < 0.5


def test_plates_side_by_side_do_not_count_as_a_higher_table():
    n_true = tilted_normal(50.0)
    depth = plane_depth(n_true, 0.6)
    depth[100:220, 80:320] = plane_depth(n_true, 0.585)[100:220, 80:320]  # 1.5 cm up, 24 % of it
    n, d = estimate_table_plane(depth, K)
    assert d == pytest.approx(0.6, rel=0.005)
