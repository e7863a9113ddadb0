"""Compositing the rendered hand onto the real scene with a per-pixel depth test.

The hand is drawn where it was rendered and is nearer than the scene (a hand behind an object is
hidden by it); missing scene depth (0) counts as far, so holes never cut the hand. Edges are
anti-aliased by feathering the coverage mask inward (a 3x3 blur kept inside the mask), so every
blended pixel mixes real hand colour with the scene, never the render's black background.

A renderer's hand is sharper, cleaner and stiller than a camera's; `Look` carries what makes it
match the scene: the camera's blur, its sensor noise (estimated from the scene itself), motion
blur along the hand's image motion during the exposure, and a soft contact shadow on the table.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass(frozen=True)
class Look:
    """Per-sample camera effects applied to the hand layer."""

    blur_sigma: float = 0.0       # optical blur of the camera (pixels)
    noise_sigma: float = 0.0      # sensor noise of the scene (grey levels)
    shutter: float = 0.0          # exposure as a fraction of the frame time (motion blur length)
    shadow: float = 0.0           # contact shadow opacity when the hand touches the table
    # Unit Gaussian noise drawn once per sample; each frame reads it at a random offset.
    noise_tile: np.ndarray | None = field(default=None, compare=False, repr=False)

    @staticmethod
    def noise_for(rng: np.random.Generator, size: int = 512) -> np.ndarray:
        return rng.standard_normal((size, size, 3), dtype=np.float32)


_LAPLACE_DIFF = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


def scene_noise_sigma(rgb: np.ndarray) -> float:
    """Sensor noise level (grey levels) of an image, by Immerkaer's estimator (1996): the mean
    absolute response to a difference of Laplacians, which cancels smooth image structure."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    response = cv2.filter2D(grey, -1, _LAPLACE_DIFF)[1:-1, 1:-1]
    return float(np.sqrt(np.pi / 2) * np.abs(response).mean() / 6.0)


def visibility_mask(hand_depth: np.ndarray, scene_depth: np.ndarray, margin: float) -> np.ndarray:
    """Pixels where the hand was drawn and no scene surface lies in front of it."""
    drawn = hand_depth > 0
    occluded = (scene_depth > 0) & (scene_depth < hand_depth - margin)
    return drawn & ~occluded


def _noise(rng: np.random.Generator, tile: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Unit noise of `shape` read from a tile at a random offset, wrapping around its edges:
    per-pixel noise that changes every frame, without drawing a normal per pixel per frame."""
    t = tile.shape[0]
    h, w = shape[:2]
    oy, ox = (int(o) for o in rng.integers(t, size=2))
    if oy + h <= t and ox + w <= t:
        return tile[oy:oy + h, ox:ox + w, : shape[-1]]
    rows, cols = np.arange(oy, oy + h) % t, np.arange(ox, ox + w) % t
    return tile[rows[:, None], cols[None, :], : shape[-1]]


MAX_BLUR = 25  # pixels: longer streaks only happen for hands faster than any pointing motion


def _line_kernel(dx: float, dy: float) -> np.ndarray | None:
    length = float(np.hypot(dx, dy))
    if length < 2.0:
        return None
    if length > MAX_BLUR:
        dx, dy = dx * MAX_BLUR / length, dy * MAX_BLUR / length
        length = MAX_BLUR
    n = int(np.ceil(length)) | 1
    k = np.zeros((n, n), np.float32)
    c = n // 2
    t = np.linspace(-0.5, 0.5, 4 * n)
    xs = np.clip(np.round(c + t * dx).astype(int), 0, n - 1)
    ys = np.clip(np.round(c + t * dy).astype(int), 0, n - 1)
    np.add.at(k, (ys, xs), 1.0)
    return k / k.sum()


def composite(background: np.ndarray, scene_depth: np.ndarray, hand_rgb: np.ndarray,
              hand_depth: np.ndarray, margin: float = 0.005, feather: bool = True, look: Look = Look(),
              motion: tuple[float, float] = (0.0, 0.0), rng: np.random.Generator | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Blend a hand render over a background window of the same size.

    `motion` is the hand's image displacement since the previous frame (pixels), blurred over
    look.shutter of it. Returns (composited uint8 window, boolean mask of visible hand pixels).
    """
    mask = visibility_mask(hand_depth, scene_depth, margin)
    out = background.copy()
    m8 = mask.view(np.uint8)
    x, y, w, h = cv2.boundingRect(m8)
    if w == 0 or h == 0:
        return out, mask
    if not feather:
        win = (slice(y, y + h), slice(x, x + w))
        out[win][mask[win]] = hand_rgb[win][mask[win]]
        return out, mask
    kernel = _line_kernel(motion[0] * look.shutter, motion[1] * look.shutter)
    pad = 1 + (kernel.shape[0] // 2 if kernel is not None else 0) + int(np.ceil(2 * look.blur_sigma))
    y0, x0 = max(y - pad, 0), max(x - pad, 0)
    y1, x1 = min(y + h + pad, mask.shape[0]), min(x + w + pad, mask.shape[1])
    win = (slice(y0, y1), slice(x0, x1))
    m = m8[win].astype(np.float32)
    alpha = cv2.GaussianBlur(m, (3, 3), 0.65, borderType=cv2.BORDER_CONSTANT) * m
    colour = hand_rgb[win].astype(np.float32)
    if look.blur_sigma > 0 or kernel is not None:
        # Blur premultiplied colour and coverage together (one RGBA image, one pass per filter),
        # so edges soften without dark fringes.
        rgba = np.dstack([colour * alpha[..., None], alpha])
        if look.blur_sigma > 0:
            rgba = cv2.GaussianBlur(rgba, (0, 0), look.blur_sigma)
        if kernel is not None:
            rgba = cv2.filter2D(rgba, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        alpha = rgba[..., 3]
        colour = rgba[..., :3] / np.maximum(alpha, 1e-6)[..., None]
    if look.noise_sigma > 0 and rng is not None:
        tile = look.noise_tile if look.noise_tile is not None else Look.noise_for(rng)
        colour += look.noise_sigma * _noise(rng, tile, colour.shape)
    bg = background[win].astype(np.float32)
    a = np.clip(alpha, 0.0, 1.0)[..., None]
    out[win] = np.clip(bg + a * (colour - bg) + 0.5, 0, 255).astype(np.uint8)
    return out, mask


def shadow_window(points_px: np.ndarray, radii_px: np.ndarray, heights: np.ndarray, on_table: np.ndarray,
                  strength: float, image_size: tuple[int, int], reach: float = 0.15
                  ) -> tuple[tuple[slice, slice], np.ndarray] | None:
    """A soft contact shadow: the hand's parts dropped onto the table, darker and sharper as
    they get closer to it (nothing beyond `reach` metres).

    points_px: the parts' feet on the table, projected to pixels; radii_px their image radii;
    heights their heights above the table; on_table: H×W bool of pixels that are table.
    Returns (window slices, multiplicative shade in (0, 1]) or None when there is no shadow.
    """
    H, W = image_size
    near = heights < reach
    if strength <= 0 or not near.any():
        return None
    pts, rad, hgt = points_px[near], radii_px[near], heights[near]
    sigma = float(4 + 40 * np.median(hgt) / reach)      # softer the higher the hand
    lo = np.floor((pts - rad[:, None]).min(axis=0) - 2.5 * sigma).astype(int)
    hi = np.ceil((pts + rad[:, None]).max(axis=0) + 2.5 * sigma).astype(int)
    x0, y0 = max(lo[0], 0), max(lo[1], 0)
    x1, y1 = min(hi[0], W), min(hi[1], H)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None
    # The shadow is blurry by nature: draw and blur it at a quarter of the resolution.
    s = 4
    small = np.zeros(((y1 - y0 + s - 1) // s, (x1 - x0 + s - 1) // s), np.float32)
    for (u, v), r, h in zip(pts, rad, hgt):
        cv2.circle(small, (int((u - x0) / s), int((v - y0) / s)), max(1, int(r / s)), float(1.0 - h / reach), -1)
    small = cv2.GaussianBlur(small, (0, 0), sigma / s)
    dark = cv2.resize(small, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR)
    win = (slice(y0, y1), slice(x0, x1))
    shade = 1.0 - strength * np.clip(dark, 0, 1) * on_table[win]
    return win, shade
