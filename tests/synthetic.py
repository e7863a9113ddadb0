"""Small synthetic scenes for tests: a tilted table plane with raised box-shaped objects.

Built analytically (no renderer), so tests that need a scene stay fast and exact.
"""
from __future__ import annotations

import numpy as np

from schemas.scene import OBJECT, PLACE, Candidate, Intrinsics, Scene


def table_scene(width=640, height=360, tilt_deg=50.0, height_m=0.6, objects=None, seed=0,
                scene_id="synthetic-0") -> Scene:
    """A table seen `tilt_deg` from its normal by a camera `height_m` above it.

    `objects` is a list of (label, role, (u, v), (w, h) pixels, height above the table in metres);
    each becomes a patch of the image nearer to the camera by its height (a flat-topped block).
    """
    f = 0.72 * width
    K = Intrinsics(f, f, width / 2 - 0.5, height / 2 - 0.5, width, height)
    t = np.radians(tilt_deg)
    n = np.array([0.0, -np.sin(t), -np.cos(t)])
    d = height_m
    vs, us = np.mgrid[0:height, 0:width].astype(np.float64)
    ray_dot = n[1] * (vs - K.cy) / K.fy + n[2]
    depth = np.where(ray_dot < -1e-6, d / -ray_dot, 0.0)
    rng = np.random.default_rng(seed)
    rgb = np.empty((height, width, 3), np.uint8)
    rgb[:] = (150, 120, 90)
    rgb = np.clip(rgb + rng.normal(0, 6, rgb.shape), 0, 255).astype(np.uint8)
    if objects is None:
        objects = [("red block", OBJECT, (0.35, 0.55), (0.07, 0.1), 0.04),
                   ("blue block", OBJECT, (0.6, 0.6), (0.07, 0.1), 0.04),
                   ("green plate", PLACE, (0.5, 0.35), (0.16, 0.1), 0.01)]
    colours = {"red": (200, 40, 40), "blue": (40, 60, 200), "green": (40, 170, 60), "yellow": (220, 200, 40)}
    cands = []
    for label, role, (cu, cv), (bw, bh), h in objects:
        x0, x1 = int((cu - bw / 2) * width), int((cu + bw / 2) * width)
        y0, y1 = int((cv - bh / 2) * height), int((cv + bh / 2) * height)
        patch = depth[y0:y1, x0:x1]
        # A surface h closer along the table normal sits at depth z' with n.p' + d - h = 0.
        depth[y0:y1, x0:x1] = patch * (d - h) / d
        rgb[y0:y1, x0:x1] = colours.get(label.split()[0], (128, 128, 128))
        mask = np.zeros((height, width), bool)
        mask[y0:y1, x0:x1] = True
        cands.append(Candidate(label, (x0, y0, x1, y1), role, 1.0, mask))
    meta = {"table_plane": {"normal": n.tolist(), "offset": d}}
    return Scene(scene_id, rgb, depth.astype(np.float32), K, cands, True, "synthetic", meta)
