"""Compositing the rendered hand onto the real scene with a per-pixel depth test.

The hand is drawn where it was rendered and is nearer than the scene (a hand behind an object is
hidden by it); missing scene depth (0) counts as far, so holes never cut the hand (the engine
first fills a sensor's small holes from the far side around them: `worker.occlusion_depth`). Edges are
anti-aliased by feathering the coverage mask inward (a 3x3 blur kept inside the mask), so every
blended pixel mixes real hand colour with the scene, never the render's black background.

A renderer's hand is sharper, cleaner and stiller than a camera's; `Look` carries what makes it
match the scene: the camera's blur, its sensor noise (estimated from the scene itself), motion
blur along the hand's image motion during the exposure, a soft contact shadow on the table, and
the scene's own JPEG compression (`jpeg_settings`, `match_compression`) where its image is a JPEG.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from io import BytesIO
from pathlib import Path

import cv2
import numpy as np


@dataclass(frozen=True)
class Look:
    """Per-sample camera effects applied to the hand layer."""

    blur_sigma: float = 0.0       # optical blur of the camera (pixels)
    noise_sigma: float = 0.0      # sensor noise of the scene (grey levels)
    shutter: float = 0.0          # exposure as a fraction of the frame time (motion blur length)
    shadow: float = 0.0           # contact shadow opacity when the hand touches the table
    jpeg: "JpegSettings | None" = None   # the scene's JPEG compression, applied to the hand's blocks
    # Gaussian noise (a `NoiseTile`); each frame reads it at a random offset.
    noise_tile: "NoiseTile | None" = field(default=None, compare=False, repr=False)


NOISE_ONE = 256   # fixed-point scale of the noise tile: values are sigma units times this


class NoiseTile:
    """Unit Gaussian noise, periodic with `period` pixels, stored as 16-bit fixed point (NOISE_ONE
    = 1 sigma, for OpenCV's integer arithmetic) and already extended by `reach` pixels past one
    period, so a window up to `reach` in size at any offset is a slice, not a gather.

    Drawn once per engine from a fixed seed: which noise a frame gets is decided by the sample's
    generator through the offset, so samples stay a function of their seed alone.
    """

    def __init__(self, rng: np.random.Generator, period: int = 512, reach: tuple[int, int] = (720, 1280)):
        unit = rng.standard_normal((period, period, 3), dtype=np.float32)
        base = np.clip(np.round(unit * NOISE_ONE), -32767, 32767).astype(np.int16)
        ry, rx = -(-(period + reach[0]) // period), -(-(period + reach[1]) // period)
        self.period = period
        self.array = np.tile(base, (ry, rx, 1))[:period + reach[0], :period + reach[1]]

    def window(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        """Noise of `shape` (h, w[, c]) at a random offset, wrapping around the period."""
        t = self.period
        h, w = shape[:2]
        c = shape[2] if len(shape) > 2 else 1
        oy, ox = (int(o) for o in rng.integers(t, size=2))
        a = self.array
        if oy + h <= a.shape[0] and ox + w <= a.shape[1]:
            return a[oy:oy + h, ox:ox + w, :c]
        rows, cols = np.arange(oy, oy + h) % t, np.arange(ox, ox + w) % t
        return a[rows[:, None], cols[None, :], :c]


_LAPLACE_DIFF = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


def scene_noise_sigma(rgb: np.ndarray) -> float:
    """Sensor noise level (grey levels) of an image, by Immerkaer's estimator (1996): the mean
    absolute response to a difference of Laplacians, which cancels smooth image structure."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    response = cv2.filter2D(grey, -1, _LAPLACE_DIFF)[1:-1, 1:-1]
    return float(np.sqrt(np.pi / 2) * np.abs(response).mean() / 6.0)


@dataclass(frozen=True)
class JpegSettings:
    """How a JPEG image was most likely written: IJG quality and chroma subsampling."""

    quality: int            # 1..100, the IJG quality whose quantisation tables are nearest
    subsampling: str        # "4:2:0", "4:2:2" or "4:4:4"

    def to_dict(self) -> dict:
        return {"quality": self.quality, "subsampling": self.subsampling}


_PILLOW_SAMPLING = {0: "4:4:4", 1: "4:2:2", 2: "4:2:0"}
_CV_SAMPLING = {"4:4:4": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444, "4:2:2": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422,
                "4:2:0": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420}


@lru_cache(maxsize=1)
def _ijg_tables() -> np.ndarray:
    """(100, 2, 64) luma and chroma quantisation tables of IJG qualities 1..100 (libjpeg's scaling
    of the standard tables, which libjpeg-turbo, OpenCV, Pillow and most cameras use)."""
    from PIL import Image
    out = np.zeros((100, 2, 64))
    for q in range(1, 101):
        buf = BytesIO()
        Image.new("RGB", (16, 16)).save(buf, "JPEG", quality=q)
        tables = Image.open(buf).quantization
        out[q - 1] = [tables[0], tables[1]]
    return out


def jpeg_settings(path: str | Path) -> JpegSettings | None:
    """The quality and subsampling a JPEG file was written with, estimated from its quantisation
    tables and sampling factors (Pillow reads them from the header); None for any other format."""
    from PIL import Image, JpegImagePlugin, UnidentifiedImageError
    try:
        with Image.open(path) as im:
            if im.format != "JPEG" or not im.quantization:
                return None
            tables = [np.asarray(t, dtype=float) for _, t in sorted(im.quantization.items())]
            grey = im.mode == "L"
            sampling = "4:4:4" if grey else _PILLOW_SAMPLING.get(JpegImagePlugin.get_sampling(im), "4:2:0")
    except (OSError, UnidentifiedImageError, SyntaxError):
        return None
    ref = _ijg_tables()
    # Log distance: a table is the standard one scaled, and the scale is what the quality sets.
    dist = np.abs(np.log(ref[:, 0]) - np.log(np.maximum(tables[0], 1))).sum(axis=1)
    if len(tables) > 1 and not grey:
        dist += np.abs(np.log(ref[:, 1]) - np.log(np.maximum(tables[1], 1))).sum(axis=1)
    return JpegSettings(int(np.argmin(dist)) + 1, sampling)


JPEG_GRID = 16   # pixels: a 4:2:0 JPEG's block (MCU) grid; windows are aligned to it to recompress


def match_compression(window: np.ndarray, original: np.ndarray, jpeg: JpegSettings) -> np.ndarray:
    """The blocks of a frame window that the hand changed, compressed as the scene's JPEG was.

    `window` is composited over `original` (the scene's own decoded pixels there) and starts on
    the JPEG_GRID of the frame, so its blocks are the blocks the camera compressed: each block with
    a changed pixel is replaced by its JPEG round trip at the scene's quality and subsampling, the
    rest keep the scene's pixels exactly. A camera compresses the hand with its surroundings, so
    a hand as clean as the render would stand out of a compressed picture.
    """
    g = JPEG_GRID
    h, w = window.shape[:2]
    H, W = -(-h // g) * g, -(-w // g) * g

    def on_grid(a):   # padded to whole blocks as a JPEG encoder pads the image's last blocks
        return a if (H, W) == (h, w) else cv2.copyMakeBorder(a, 0, H - h, 0, W - w, cv2.BORDER_REPLICATE)

    diff = on_grid(cv2.absdiff(window, original))
    blocks = diff.reshape(H // g, g, W // g, g * 3).max(axis=(1, 3)) > 0
    rows, cols = np.flatnonzero(blocks.any(axis=1)), np.flatnonzero(blocks.any(axis=0))
    if not len(rows):
        return window
    # Only the blocks' bounding box is coded, with one block around it: a block's coefficients
    # are its own, and the decoder's chroma upsampling reads one block further.
    (r0, r1), (c0, c1) = (max(rows[0] - 1, 0), min(rows[-1] + 2, H // g)), (max(cols[0] - 1, 0), min(cols[-1] + 2, W // g))
    full = on_grid(window)
    full = full.copy() if full is window else full   # never write into the caller's window
    box = full[r0 * g:r1 * g, c0 * g:c1 * g]
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(box, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, jpeg.quality,
                            cv2.IMWRITE_JPEG_SAMPLING_FACTOR, _CV_SAMPLING[jpeg.subsampling]])
    assert ok
    coded = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    shape = (r1 - r0, g, c1 - c0, g, 3)
    box[:] = np.where(blocks[r0:r1, None, c0:c1, None, None], coded.reshape(shape), box.reshape(shape)).reshape(box.shape)
    return full[:h, :w]


def visibility_mask(hand_depth: np.ndarray, scene_depth: np.ndarray, margin: float) -> np.ndarray:
    """Pixels where the hand was drawn and no scene surface lies in front of it."""
    drawn = hand_depth > 0
    occluded = (scene_depth > 0) & (scene_depth < hand_depth - margin)
    return drawn & ~occluded


MAX_BLUR = 25  # pixels: longer streaks only happen for hands faster than any pointing motion


def _line_kernel(dx: float, dy: float) -> np.ndarray | None:
    length = float(np.hypot(dx, dy))
    if length < 2.0:
        return None
    n = int(np.ceil(length)) | 1
    c = n // 2
    t = np.linspace(-0.5, 0.5, 4 * n)
    xs = np.clip(np.round(c + t * dx).astype(int), 0, n - 1)
    ys = np.clip(np.round(c + t * dy).astype(int), 0, n - 1)
    k = np.bincount(ys * n + xs, minlength=n * n).astype(np.float32).reshape(n, n)
    return k / k.sum()


SHORT_BLUR = 8  # pixels: the longest streak drawn with one dense kernel (OpenCV is fast up to 9x9)


def motion_streak(dx: float, dy: float) -> tuple[np.ndarray, list[tuple[int, int]]] | None:
    """A streak of (dx, dy) pixels as a short dense line kernel and the integer offsets of the
    copies of it that tile the whole length: a 25-pixel line costs a 9x9 filter and 4 shifted
    adds instead of a 25x25 filter, which OpenCV runs ten times slower. None below 2 pixels."""
    length = float(np.hypot(dx, dy))
    if length < 2.0:
        return None
    if length > MAX_BLUR:
        dx, dy = dx * MAX_BLUR / length, dy * MAX_BLUR / length
        length = MAX_BLUR
    m = int(np.ceil(length / SHORT_BLUR))
    offsets = [(int(round((j - (m - 1) / 2) * dx / m)), int(round((j - (m - 1) / 2) * dy / m))) for j in range(m)]
    return _line_kernel(dx / m, dy / m), offsets


def streak_radius(streak) -> int:
    """How far (pixels) a streak reaches from the pixel it blurs."""
    if streak is None:
        return 0
    kernel, offsets = streak
    return kernel.shape[0] // 2 + max(max(abs(ox), abs(oy)) for ox, oy in offsets)


def apply_streak(image: np.ndarray, streak) -> np.ndarray:
    """`image` (uint8, any channels) blurred along the streak, zero outside (BORDER_CONSTANT)."""
    kernel, offsets = streak
    # 8-bit in and out (rounded): six times faster than filtering in float32.
    f = cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_CONSTANT)
    if len(offsets) == 1:
        return f
    h, w = f.shape[:2]
    acc = np.zeros(f.shape, np.uint16)
    for ox, oy in offsets:              # acc(p) += f(p - o): the copy shifted by o
        acc[max(oy, 0):h + min(oy, 0), max(ox, 0):w + min(ox, 0)] += \
            f[max(-oy, 0):h - max(oy, 0), max(-ox, 0):w - max(ox, 0)]
    return cv2.convertScaleAbs(acc, alpha=1 / len(offsets))   # a second rounding: <= 1 grey level


def composite(background: np.ndarray, scene_depth: np.ndarray, hand_rgb: np.ndarray,
              hand_depth: np.ndarray, margin: float = 0.005, feather: bool = True, look: Look = Look(),
              motion: tuple[float, float] = (0.0, 0.0), rng: np.random.Generator | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Blend a hand render over a background window of the same size.

    `motion` is the hand's image displacement since the previous frame (pixels), blurred over
    look.shutter of it. Returns (composited uint8 window, boolean mask of visible hand pixels).

    The blend is premultiplied, out = P + (1 - a) background + a noise, with P the hand colour
    times its coverage a, both filtered together (camera blur, motion blur), so edges soften
    without dark fringes. It runs in 8-bit (16-bit for the noise) with OpenCV's saturating
    arithmetic: a grey level of rounding, far below the sensor noise, for less than half the
    time of the same in float32 (2.2-2.9x faster on a 220x360 window, with and without streaks).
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
    streak = motion_streak(motion[0] * look.shutter, motion[1] * look.shutter)
    pad = 1 + streak_radius(streak) + int(np.ceil(2 * look.blur_sigma))
    y0, x0 = max(y - pad, 0), max(x - pad, 0)
    y1, x1 = min(y + h + pad, mask.shape[0]), min(x + w + pad, mask.shape[1])
    win = (slice(y0, y1), slice(x0, x1))
    cover = m8[win] * np.uint8(255)
    # Feathered coverage, kept inside the mask: 0/255 coverage blurred, then ANDed with itself.
    alpha = cv2.bitwise_and(cv2.GaussianBlur(cover, (3, 3), 0.65, borderType=cv2.BORDER_CONSTANT), cover)
    premult = cv2.multiply(hand_rgb[win], cv2.merge([alpha] * 3), scale=1 / 255)
    if look.blur_sigma > 0 or streak is not None:
        rgba = cv2.merge([premult, alpha])
        if look.blur_sigma > 0:
            rgba = cv2.GaussianBlur(rgba, (0, 0), look.blur_sigma)
        if streak is not None:
            rgba = apply_streak(rgba, streak)
        premult, alpha = cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB), cv2.extractChannel(rgba, 3)
    alpha3 = cv2.merge([alpha] * 3)
    res = cv2.add(premult, cv2.multiply(background[win], cv2.bitwise_not(alpha3), scale=1 / 255))
    if look.noise_sigma > 0 and rng is not None:
        tile = look.noise_tile if look.noise_tile is not None else NoiseTile(rng, 64, res.shape[:2])
        noise = tile.window(rng, res.shape)
        shade = cv2.multiply(noise, alpha3.astype(np.int16), scale=look.noise_sigma / (255 * NOISE_ONE),
                             dtype=cv2.CV_16S)
        res = cv2.add(res, shade, dtype=cv2.CV_8U)
    out[win] = res
    return out, mask


def shadow_window(points_px: np.ndarray, radii_px: np.ndarray, heights: np.ndarray, on_table: np.ndarray,
                  strength: float, image_size: tuple[int, int], reach: float = 0.15
                  ) -> tuple[tuple[slice, slice], np.ndarray] | None:
    """A soft contact shadow: the hand's parts dropped onto the table, darker and sharper as
    they get closer to it (nothing beyond `reach` metres).

    points_px: the parts' feet on the table, projected to pixels; radii_px their image radii;
    heights their heights above the table; on_table: H×W bool of pixels that are table.
    Returns (window slices, light kept as uint8, 255 = unshaded) or None when there is no shadow.
    """
    H, W = image_size
    near = heights < reach
    if strength <= 0 or not near.any():
        return None
    pts, rad, hgt = points_px[near], radii_px[near], heights[near]
    sigma = float(4 + 40 * np.partition(hgt, len(hgt) // 2)[len(hgt) // 2] / reach)  # softer the higher the hand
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
    # The rest in 8-bit: darkness 0..255·strength (circles overwrite, so small <= 1), masked to
    # the table, inverted into the fraction of light kept.
    dark = cv2.resize(cv2.convertScaleAbs(small, alpha=255.0 * strength), (x1 - x0, y1 - y0),
                      interpolation=cv2.INTER_LINEAR)
    win = (slice(y0, y1), slice(x0, x1))
    return win, cv2.bitwise_not(cv2.multiply(dark, on_table[win].view(np.uint8)))
