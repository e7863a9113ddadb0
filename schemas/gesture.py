"""The gesture feature vector h_i in R^12 (paper, "Gesture Embedding").

Four keypoints per keyframe — the wrist and three joints of the index finger — each as (x, y, d):
x, y are the pixel coordinates divided by the image width and height (MediaPipe's normalised
image coordinates), d is the depth of the keypoint along the optical axis in metres (from the
RGB-D camera at inference, from the renderer or the scene depth here). Order: keypoint-major,
[wrist_x, wrist_y, wrist_d, mcp_x, mcp_y, mcp_d, pip_x, pip_y, pip_d, tip_x, tip_y, tip_d].
"""
from __future__ import annotations

import numpy as np

from schemas import landmarks as LM

KEYPOINTS = (LM.WRIST, LM.INDEX_MCP, LM.INDEX_PIP, LM.INDEX_TIP)
KEYPOINT_NAMES = tuple(LM.NAMES[i] for i in KEYPOINTS)
DIM = 3 * len(KEYPOINTS)
SOURCES = ("gt", "gt+noise", "mediapipe")

# A model's input scale: image coordinates to [-1, 1], depth centred on a tabletop working
# distance. Fixed numbers rather than dataset statistics, so that one model reads every dataset's
# vectors (sim, real captures, MediaPipe at inference) on the same scale.
DEPTH_CENTRE_M = 1.0
DEPTH_SCALE_M = 0.5


def gesture_vector(pixels: np.ndarray, depths: np.ndarray, width: int, height: int) -> np.ndarray:
    """The 12-vector from 21 landmark pixels (21, 2) and their depths (21,)."""
    px = np.asarray(pixels, dtype=np.float64)[list(KEYPOINTS)]
    d = np.asarray(depths, dtype=np.float64)[list(KEYPOINTS)]
    return np.stack([px[:, 0] / width, px[:, 1] / height, d], axis=1).reshape(DIM).astype(np.float32)


def keypoints_from_vector(h: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of gesture_vector: (4, 2) pixels and (4,) depths."""
    k = np.asarray(h, dtype=np.float64).reshape(len(KEYPOINTS), 3)
    return np.stack([k[:, 0] * width, k[:, 1] * height], axis=1), k[:, 2]


def normalize(h: np.ndarray) -> np.ndarray:
    """(..., 3k) points laid out like h (x/W, y/H, depth each) to a model's input scale:
    2x - 1, 2y - 1, (d - DEPTH_CENTRE_M) / DEPTH_SCALE_M."""
    k = np.asarray(h, dtype=np.float32).reshape(*np.shape(h)[:-1], -1, 3)
    out = np.concatenate([2 * k[..., :2] - 1, (k[..., 2:] - DEPTH_CENTRE_M) / DEPTH_SCALE_M], axis=-1)
    return out.reshape(np.shape(h)).astype(np.float32)
