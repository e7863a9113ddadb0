"""The gesture feature vector h_i in R^12 (paper, "Gesture Embedding").

Four keypoints per keyframe — the wrist and three joints of the index finger — each as (x, y, d):
x, y are the pixel coordinates divided by the image width and height (MediaPipe's normalised
image coordinates, so the vector does not depend on the resolution), d is the depth of the keypoint
along the optical axis in metres. Order: keypoint-major,
[wrist_x, wrist_y, wrist_d, mcp_x, mcp_y, mcp_d, pip_x, pip_y, pip_d, tip_x, tip_y, tip_d].

Where the numbers come from is the label's `gesture.source` (`dataengine.features` makes them):
  gt         the engine's exact landmarks: pixels are their projections, d the joint centre's depth.
  gt+noise   gt perturbed by `NoiseModel` (below): a stand-in for a detector and a depth sensor.
  mediapipe  (x, y) from MediaPipe's hand landmarker run on the keyframe image, as the paper
             trained on. d is what an RGB-D camera would read at that pixel. A shard does not
             store the hand's own depth image (only the scene's), so d is rebuilt from the exact
             hand: where the pixel lies on the hand (within `HAND_RADIUS_M` of the nearest bone of
             the exact skeleton, in the image), d is that bone's joint-centre depth interpolated at
             the pixel — the same surface convention as gt, so the two sources differ only by where
             MediaPipe puts the point; off the hand, the camera sees past it: d is the scene depth
             there (0 where the scene has none). On a real RGB-D video d is the measured depth at
             the pixel, i.e. the skin, about one finger radius (~8 mm) nearer than a joint centre.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas import landmarks as LM

KEYPOINTS = (LM.WRIST, LM.INDEX_MCP, LM.INDEX_PIP, LM.INDEX_TIP)
KEYPOINT_NAMES = tuple(LM.NAMES[i] for i in KEYPOINTS)
DIM = 3 * len(KEYPOINTS)
SOURCES = ("gt", "gt+noise", "mediapipe")
HAND_RADIUS_M = 0.012   # a pixel this near a bone (in 3D, projected) is on the hand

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


@dataclass(frozen=True)
class NoiseModel:
    """What `gt+noise` adds to the exact landmarks, in units that carry across resolutions.

    Pixels: one offset shared by the hand (a detector misplaces its whole crop) plus an independent
    offset per landmark, both Gaussian with standard deviations in units of the hand's size
    (`landmarks.hand_size`). Depth: Gaussian with sigma = depth_floor + depth_quadratic * z^2, the
    shape of a stereo or structured-light sensor's error (about 2 mm at 0.7 m with the defaults).
    The defaults are assumptions, not fits: once the rendered hand passes the realism goals,
    `gesdata realism` measures MediaPipe's real errors to set them from.
    """

    shift: float = 0.015            # shared pixel offset, x hand size
    jitter: float = 0.02            # per-landmark pixel offset, x hand size
    depth_floor: float = 0.001      # m
    depth_quadratic: float = 0.002  # m per m^2

    def apply(self, pixels: np.ndarray, depths: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Noisy copies of one hand's 21 landmarks: pixels (21, 2), depths (21,) in metres."""
        px = np.asarray(pixels, dtype=np.float64)
        d = np.asarray(depths, dtype=np.float64)
        size = float(LM.hand_size(px))
        px = px + size * (self.shift * rng.standard_normal(2) + self.jitter * rng.standard_normal(px.shape))
        d = d + (self.depth_floor + self.depth_quadratic * d ** 2) * rng.standard_normal(d.shape)
        return px, d


def normalize(h: np.ndarray) -> np.ndarray:
    """(..., 3k) points laid out like h (x/W, y/H, depth each) to a model's input scale:
    2x - 1, 2y - 1, (d - DEPTH_CENTRE_M) / DEPTH_SCALE_M."""
    k = np.asarray(h, dtype=np.float32).reshape(*np.shape(h)[:-1], -1, 3)
    out = np.concatenate([2 * k[..., :2] - 1, (k[..., 2:] - DEPTH_CENTRE_M) / DEPTH_SCALE_M], axis=-1)
    return out.reshape(np.shape(h)).astype(np.float32)
