"""Hand landmarks in MediaPipe order (21 points), shared by the hand model and keypoint code."""
import numpy as np


NAMES = (
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "pinky_mcp", "pinky_pip", "pinky_dip", "pinky_tip",
)
COUNT = len(NAMES)
INDEX = {name: i for i, name in enumerate(NAMES)}

WRIST = 0
INDEX_MCP, INDEX_PIP, INDEX_DIP, INDEX_TIP = 5, 6, 7, 8
MIDDLE_MCP = 9

FINGERS = {
    "thumb": (1, 2, 3, 4),
    "index": (5, 6, 7, 8),
    "middle": (9, 10, 11, 12),
    "ring": (13, 14, 15, 16),
    "pinky": (17, 18, 19, 20),
}

# Skeleton edges as MediaPipe draws them (used for annotations and contact sheets).
EDGES = (
    (0, 1), (1, 2), (2, 3), (3, 4),
    (0, 5), (5, 6), (6, 7), (7, 8),
    (5, 9), (9, 10), (10, 11), (11, 12),
    (9, 13), (13, 14), (14, 15), (15, 16),
    (13, 17), (0, 17), (17, 18), (18, 19), (19, 20),
)

# The WebXR Hand Input joints (the XRHandJoint enum, in its order): the names a rigged glTF hand
# uses (`--hand-asset`). WebXR has 25, one more per long finger than MediaPipe: the metacarpal
# base near the wrist, which MediaPipe does not mark.
WEBXR_JOINTS = (
    "wrist",
    "thumb-metacarpal", "thumb-phalanx-proximal", "thumb-phalanx-distal", "thumb-tip",
    *(f"{f}-finger-{j}" for f in ("index", "middle", "ring", "pinky")
      for j in ("metacarpal", "phalanx-proximal", "phalanx-intermediate", "phalanx-distal", "tip")),
)
# The WebXR joint at each of our 21 landmarks. A WebXR joint sits at the base of its bone, so the
# proximal phalanx joint is the knuckle (MCP), the thumb's metacarpal joint its CMC.
WEBXR_NAMES = (
    "wrist",
    "thumb-metacarpal", "thumb-phalanx-proximal", "thumb-phalanx-distal", "thumb-tip",
    *(f"{f}-finger-{j}" for f in ("index", "middle", "ring", "pinky")
      for j in ("phalanx-proximal", "phalanx-intermediate", "phalanx-distal", "tip")),
)


def hand_size(pixels: np.ndarray) -> np.ndarray:
    """A hand's size in pixels: the longer side of its landmarks' bounding box, (..., N, 2) -> (...).

    Speeds (keyframe selection), noise (gt+noise) and detector errors (realism) are measured in
    it. A box side never collapses as a bone's length does when that finger points at the camera.
    NaN landmarks are ignored; a hand with none gives NaN.
    """
    p = np.asarray(pixels, dtype=np.float64)
    ok = np.isfinite(p).all(axis=-1, keepdims=True)
    side = np.max(np.max(np.where(ok, p, -np.inf), axis=-2) - np.min(np.where(ok, p, np.inf), axis=-2), axis=-1)
    return np.where(ok.any(axis=(-2, -1)), side, np.nan)


def palm_size(pixels: np.ndarray) -> np.ndarray:
    """Wrist to middle-finger knuckle in pixels, (..., N, 2) -> (...): the size the MediaPipe Hands
    paper normalises its landmark error by (realism compares with it)."""
    p = np.asarray(pixels, dtype=np.float64)
    return np.linalg.norm(p[..., MIDDLE_MCP, :] - p[..., WRIST, :], axis=-1)
