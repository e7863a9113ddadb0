"""The paper's geometric pipeline (Sec. "Intent Reasoning Experiment Results", Baseline-2).

For each keyframe: back-project the index finger's MCP and tip with their depths, which gives
the index ray from the MCP through the tip; back-project each candidate's box centre with the
scene depth; the pointed target is the candidate whose 3D centre is nearest to the ray, among
those in front of the fingertip. It uses the same gesture vectors (keypoint source) as the model.
"""
from __future__ import annotations

import numpy as np

from dataengine.geometry import backproject, robust_depth
from schemas import gesture as G
from schemas.scene import Intrinsics


def index_ray(h: np.ndarray, K: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(MCP, tip, unit direction MCP -> tip) in the camera frame from one 12-vector."""
    px, d = G.keypoints_from_vector(h, K.width, K.height)
    mcp = backproject(*px[1], d[1], K)
    tip = backproject(*px[3], d[3], K)
    v = tip - mcp
    return mcp, tip, v / max(np.linalg.norm(v), 1e-9)


def candidate_centres(boxes: np.ndarray, depth: np.ndarray, K: Intrinsics) -> np.ndarray:
    """(n, 3) box centres at the median depth of a window a quarter of the box across (a single
    pixel is often a hole or an edge); NaN where the box has no valid depth."""
    out = np.full((len(boxes), 3), np.nan)
    for i, (x0, y0, x1, y1) in enumerate(np.asarray(boxes, dtype=np.float64)):
        u, v = (x0 + x1) / 2, (y0 + y1) / 2
        z = robust_depth(depth, u, v, radius=max(2, int(min(x1 - x0, y1 - y0) / 8)))
        if z > 0:
            out[i] = backproject(u, v, z, K)
    return out


def pointed_candidate(h: np.ndarray, centres: np.ndarray, K: Intrinsics) -> int:
    """The candidate nearest to the index ray among those in front of the tip (any if none is)."""
    mcp, tip, d = index_ray(h, K)
    rel = centres - mcp
    along = rel @ d
    dist = np.linalg.norm(rel - along[:, None] * d, axis=1)
    ahead = (centres - tip) @ d > 0
    score = np.where(np.isnan(dist), np.inf, dist)
    if np.any(ahead & np.isfinite(score)):
        score = np.where(ahead, score, np.inf)
    return int(np.argmin(score))
