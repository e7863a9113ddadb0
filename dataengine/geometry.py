"""Camera geometry: back-projection (the paper's 3D grounding), projection, robust depth, planes."""
from __future__ import annotations

import numpy as np

from schemas.scene import Intrinsics


def backproject(u: float, v: float, z: float, K: Intrinsics) -> np.ndarray:
    """p = ((u - cx) z / fx, (v - cy) z / fy, z): pixel (u, v) at depth z to the camera frame."""
    return np.array([(u - K.cx) * z / K.fx, (v - K.cy) * z / K.fy, z], dtype=np.float64)


def backproject_pixels(us: np.ndarray, vs: np.ndarray, z: np.ndarray, K: Intrinsics) -> np.ndarray:
    """`backproject` for arrays of pixels and depths (any one shape): points of shape (..., 3)."""
    z = np.asarray(z, dtype=np.float64)
    return np.stack([(us - K.cx) * z / K.fx, (vs - K.cy) * z / K.fy, z], axis=-1)


def backproject_depth(depth: np.ndarray, K: Intrinsics, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """All valid depth pixels (every `stride`-th) as camera-frame points; returns (points, (v, u))."""
    d = depth[::stride, ::stride]
    vs, us = np.nonzero(d > 0)
    z = d[vs, us]
    us = us * stride
    vs = vs * stride
    return backproject_pixels(us, vs, z, K), np.stack([vs, us], axis=1)


def project(points: np.ndarray, K: Intrinsics) -> np.ndarray:
    """Camera-frame points (..., 3) to pixels (..., 2). Points behind the camera give inf."""
    p = np.asarray(points, dtype=np.float64)
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(z > 0, K.fx * p[..., 0] / z + K.cx, np.inf)
        v = np.where(z > 0, K.fy * p[..., 1] / z + K.cy, np.inf)
    return np.stack([u, v], axis=-1)


def robust_depth(depth: np.ndarray, u: float, v: float, radius: int = 2) -> float:
    """Median of the valid depths in a (2r+1)² window around (u, v); 0 if none is valid.

    A single pixel is often a hole or an edge outlier in real captures; the window median keeps
    the 3D target on the surface that the pixel sees.
    """
    h, w = depth.shape
    iu, iv = int(round(u)), int(round(v))
    if not (0 <= iu < w and 0 <= iv < h):
        return 0.0
    win = depth[max(0, iv - radius): iv + radius + 1, max(0, iu - radius): iu + radius + 1]
    valid = win[win > 0]
    return float(np.median(valid)) if valid.size else 0.0


def fit_plane_ransac(points: np.ndarray, threshold: float, iters: int = 200,
                     rng: np.random.Generator | None = None) -> tuple[np.ndarray, float, np.ndarray]:
    """Fit n·p + d = 0 to 3D points with RANSAC, refined by least squares on the inliers.

    Returns (unit normal n, offset d, inlier mask). The normal is oriented toward the camera
    (d > 0 means the origin is on the positive side), so for a table seen from above it is the
    table's "up" direction in the camera frame.
    """
    rng = rng or np.random.default_rng(0)
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 3:
        raise ValueError("need at least 3 points to fit a plane")
    best_count, best = -1, None
    for _ in range(iters):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        d = -n @ a
        count = int(np.count_nonzero(np.abs(pts @ n + d) < threshold))
        if count > best_count:
            best_count, best = count, (n, d)
    if best is None:
        raise ValueError("points are degenerate (collinear)")
    n, d = best
    inliers = np.abs(pts @ n + d) < threshold
    q = pts[inliers]
    centroid = q.mean(axis=0)
    _, _, vt = np.linalg.svd(q - centroid, full_matrices=False)
    n = vt[-1]
    d = -n @ centroid
    if d < 0:  # orient toward the camera (origin)
        n, d = -n, -d
    inliers = np.abs(pts @ n + d) < threshold
    return n, float(d), inliers


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation matrix taking unit vector a to unit vector b."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-9:  # opposite: rotate pi about any axis orthogonal to a
        axis = np.cross(a, [1.0, 0, 0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in degrees between two vectors.

    atan2(|a x b|, a . b) rather than arccos of the cosine: near 0 the cosine's last bit alone
    is worth 1e-6 degrees, so arccos cannot tell an exact aim from rounding.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b))))


def on_plane(points: np.ndarray, normal: np.ndarray, d: float) -> np.ndarray:
    """Which points lie on the plane n.p + d = 0: within 1.2 % of its distance from the camera
    (at least 12 mm), so the same test holds for metric and relative depth."""
    return np.abs(points @ normal + d) < 0.012 * max(1.0, abs(d))


def estimate_table_plane(depth: np.ndarray, K: Intrinsics, rng: np.random.Generator | None = None,
                         min_share: float = 0.15, max_tilt_deg: float = 10.0, min_gap: float = 0.15
                         ) -> tuple[np.ndarray, float]:
    """The table plane of a tabletop view (RANSAC on the back-projected depth).

    The inlier threshold is relative to the scene's median depth (0.8 %), so it works for depth in
    metres and for relative (non-metric) units alike. The dominant plane is not always the table:
    around a small table the floor can hold more points. So the table is the highest plane that is
    parallel to the dominant one (within `max_tilt_deg`), at least `min_gap` x the camera's height
    above it, and holds at least `min_share` of the points; objects on the table are too small or
    too low to count (several plates side by side are one plane, a few centimetres up). Returns
    (unit normal toward the camera, d).
    """
    pts, _ = backproject_depth(depth, K, stride=max(1, min(depth.shape) // 120))
    if len(pts) < 50:
        raise ValueError("too few valid depth pixels to find the table plane")
    rng = rng or np.random.default_rng(0)
    if len(pts) > 20000:
        pts = pts[rng.choice(len(pts), 20000, replace=False)]
    threshold = 0.008 * float(np.median(pts[:, 2]))
    n, d, _ = fit_plane_ransac(pts, threshold, iters=300, rng=rng)
    above = pts[pts @ n + d > min_gap * d]
    while len(above) >= min_share * len(pts):
        n2, d2, inliers = fit_plane_ransac(above, threshold, iters=300, rng=rng)
        if inliers.sum() < min_share * len(pts) or angle_between(n, n2) > max_tilt_deg:
            break
        n, d = n2, d2
        above = above[above @ n + d > min_gap * d]
    return n, d
