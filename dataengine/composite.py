"""Compositing the rendered hand onto the real scene with a per-pixel depth test.

The hand is drawn where it was rendered and is nearer than the scene (a hand behind an object is
hidden by it); missing scene depth (0) counts as far, so holes never cut the hand. Edges are
anti-aliased by feathering the coverage mask inward (a 3x3 blur kept inside the mask), so every
blended pixel mixes real hand colour with the scene, never the render's black background.
"""
from __future__ import annotations

import cv2
import numpy as np


def visibility_mask(hand_depth: np.ndarray, scene_depth: np.ndarray, margin: float) -> np.ndarray:
    """Pixels where the hand was drawn and no scene surface lies in front of it."""
    drawn = hand_depth > 0
    occluded = (scene_depth > 0) & (scene_depth < hand_depth - margin)
    return drawn & ~occluded


def composite(background: np.ndarray, scene_depth: np.ndarray, hand_rgb: np.ndarray,
              hand_depth: np.ndarray, margin: float = 0.005, feather: bool = True
              ) -> tuple[np.ndarray, np.ndarray]:
    """Blend a hand render over a background window of the same size.

    Returns (composited uint8 window, boolean mask of visible hand pixels).
    """
    mask = visibility_mask(hand_depth, scene_depth, margin)
    out = background.copy()
    m8 = mask.view(np.uint8)
    x, y, w, h = cv2.boundingRect(m8)
    if w == 0 or h == 0:
        return out, mask
    win = (slice(y, y + h), slice(x, x + w))
    if not feather:
        out[win][mask[win]] = hand_rgb[win][mask[win]]
        return out, mask
    # Pad by one pixel so the blur sees the mask's edge as an edge.
    y0, x0 = max(y - 1, 0), max(x - 1, 0)
    y1, x1 = min(y + h + 1, mask.shape[0]), min(x + w + 1, mask.shape[1])
    win = (slice(y0, y1), slice(x0, x1))
    m = m8[win].astype(np.float32)
    alpha = cv2.GaussianBlur(m, (3, 3), 0.65, borderType=cv2.BORDER_CONSTANT) * m
    out[win] = cv2.blendLinear(hand_rgb[win], background[win], alpha, 1.0 - alpha)
    return out, mask
