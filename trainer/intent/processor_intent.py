"""From a sample's raw parts to VLM_int's inputs, in small composable steps.

    letterbox keyframes -> (augment: affine + colour) -> pick the keyframe images -> gesture
    vectors into the model-input frame and normalised -> tokenise instruction and answer

Training and inference run the same steps (inference without augmentation), so a model sees at
`predict` exactly what it saw in training. Every geometric step is one 2x3 affine in model-input
pixels, applied alike to the images, the answer's target pixels and the gesture keypoints, so an
augmented image keeps labels that still point at the right pixels.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dataengine.errors import UserError
from dataengine.geometry import backproject_pixels, project
from schemas import gesture as G
from schemas.answer import AnswerTarget
from schemas.scene import Intrinsics
from schemas.tokens import CoordinateBins, Letterbox
from trainer.tokenizer import Tokenizer


NOMINAL_FOCAL = 0.72   # focal length / image width of a typical RGB-D camera (RealSense D435: 0.71)


def nominal_intrinsics(image_size: tuple[int, int]) -> Intrinsics:
    """A centred pinhole for images whose camera is unknown (e.g. `predict` on a frames folder)."""
    w, h = image_size
    return Intrinsics(NOMINAL_FOCAL * w, NOMINAL_FOCAL * w, (w - 1) / 2, (h - 1) / 2, w, h)


@dataclass(frozen=True)
class Augment:
    """Training augmentation (paper: colour jitter, cropping, translation).

    No hue jitter: target labels name colours ("orange block"), and a hue shift would make the
    label wrong. `scale` > 1 zooms in (a crop), < 1 zooms out (the image shrinks in its frame).
    """

    translate: float = 0.08                 # of the input width / height, each way
    scale: tuple[float, float] = (0.9, 1.2)
    brightness: float = 0.25                # multiplicative, each way
    contrast: float = 0.25
    saturation: float = 0.2


def letterbox(image: np.ndarray, input_size: tuple[int, int], interpolation: int = cv2.INTER_AREA) -> np.ndarray:
    """An image of any size into the model input (aspect kept, centred, zero bars).

    `image` may be a decoded-at-reduced-size version of the original: the letterbox of the
    original image size is what labels use, and a reduced image maps onto the same frame. Depth
    maps pass with INTER_NEAREST, so that holes (0) are not blended into valid depths.
    """
    h, w = image.shape[:2]
    lb = Letterbox.fit((w, h), input_size)
    W, H = input_size
    out = np.zeros((H, W, *image.shape[2:]), image.dtype)
    cw, ch = round(w * lb.scale), round(h * lb.scale)
    x0, y0 = round(lb.offset_x), round(lb.offset_y)
    out[y0:y0 + ch, x0:x0 + cw] = cv2.resize(image, (cw, ch), interpolation=interpolation)
    return out


def sample_affine(rng: np.random.Generator, aug: Augment, input_size: tuple[int, int]) -> np.ndarray:
    """A random zoom about the input's centre plus a translation, as a 2x3 matrix."""
    W, H = input_size
    s = rng.uniform(*aug.scale)
    tx, ty = rng.uniform(-aug.translate, aug.translate, 2) * np.array([W, H])
    cx, cy = (W - 1) / 2, (H - 1) / 2
    return np.array([[s, 0, cx - s * cx + tx], [0, s, cy - s * cy + ty]])


def apply_affine(M: np.ndarray, xy: np.ndarray) -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float64)
    return xy @ M[:, :2].T + M[:, 2]


def warp(images: np.ndarray, M: np.ndarray) -> np.ndarray:
    """(k, H, W, 3) model-input images through the affine M; uncovered pixels are black."""
    H, W = images.shape[1:3]
    return np.stack([cv2.warpAffine(im, M, (W, H), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0)) for im in images])


def warp_depth(depth: np.ndarray, M: np.ndarray) -> np.ndarray:
    """The scene depth through the same affine as the images (nearest: no depths are invented
    across object edges); uncovered pixels are 0 = missing."""
    H, W = depth.shape
    return cv2.warpAffine(depth.astype(np.float32), M, (W, H), flags=cv2.INTER_NEAREST, borderValue=0)


def patch_depth(depth: np.ndarray, patch: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean valid depth of each `patch`-pixel square (raster order, like the image tokens),
    normalised like the gesture depths, and whether at least half the square has depth."""
    H, W = depth.shape
    ph, pw = -(-H // patch), -(-W // patch)
    d = np.zeros((ph * patch, pw * patch), np.float32)
    d[:H, :W] = depth
    blocks = d.reshape(ph, patch, pw, patch).transpose(0, 2, 1, 3).reshape(ph * pw, -1)
    valid = blocks > 0
    n = valid.sum(1)
    mean = np.where(n > 0, (blocks * valid).sum(1) / np.maximum(n, 1), 0)
    return ((mean - G.DEPTH_CENTRE_M) / G.DEPTH_SCALE_M).astype(np.float32), n >= valid.shape[1] / 2


def depth_at(depth: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The depth under model-input pixels xy (..., 2), normalised, and where it is known."""
    H, W = depth.shape
    j, i = np.round(xy[..., 0]).astype(int), np.round(xy[..., 1]).astype(int)
    inside = (j >= 0) & (j < W) & (i >= 0) & (i < H)
    z = np.where(inside, depth[i.clip(0, H - 1), j.clip(0, W - 1)], 0)
    return ((z - G.DEPTH_CENTRE_M) / G.DEPTH_SCALE_M).astype(np.float32), inside & (z > 0)


def colour_jitter(images: np.ndarray, rng: np.random.Generator, aug: Augment) -> np.ndarray:
    """One brightness, contrast and saturation change for all keyframes of a sample (one camera)."""
    x = images.astype(np.float32)
    x *= rng.uniform(1 - aug.brightness, 1 + aug.brightness)
    mean = x.mean(axis=(1, 2, 3), keepdims=True)
    x = (x - mean) * rng.uniform(1 - aug.contrast, 1 + aug.contrast) + mean
    grey = x.mean(axis=3, keepdims=True)
    x = (x - grey) * rng.uniform(1 - aug.saturation, 1 + aug.saturation) + grey
    return np.clip(x, 0, 255).astype(np.uint8)


def image_keyframes(n: int, k: int) -> np.ndarray:
    """Which of n keyframes get an image when the model takes at most k: evenly spread, first and
    last always (every keyframe keeps its gesture token whatever is dropped here)."""
    if n <= k:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, k).round().astype(int))


@dataclass
class IntentProcessor:
    tokenizer: Tokenizer
    bins: CoordinateBins
    max_keyframes: int      # images per sample
    max_targets: int        # gesture tokens per sample (one per keyframe)
    ray_samples: tuple[float, ...] = ()     # metres along the index ray beyond the tip, for φ
    depth_input: bool = False               # the model reads the scene depth under the ray points

    @property
    def input_size(self) -> tuple[int, int]:
        return self.bins.input_size

    def gesture_to_model(self, gesture: np.ndarray, image_size: tuple[int, int], M: np.ndarray | None,
                         intrinsics: Intrinsics | None = None) -> np.ndarray:
        """(n, 12) vectors of the original image -> φ's input: the same layout in the model-input
        frame, then the index ray's points at `ray_samples` metres beyond the tip (u/W, v/H,
        depth each), all normalised. The ray comes from the keypoints back-projected with the
        camera's intrinsics (a nominal pinhole when none are known)."""
        w, h = image_size
        k = np.asarray(gesture, dtype=np.float64).reshape(len(gesture), len(G.KEYPOINTS), 3)
        pts = np.concatenate([k, self.ray_points(k, image_size, intrinsics)], axis=1)
        xy = Letterbox.fit(image_size, self.input_size).to_model(pts[..., :2] * np.array([w, h]))
        if M is not None:
            xy = apply_affine(M, xy)
        pts = np.concatenate([xy / np.array(self.input_size), pts[..., 2:]], axis=-1)
        return G.normalize(pts.reshape(len(gesture), -1))

    def ray_points(self, k: np.ndarray, image_size: tuple[int, int], K: Intrinsics | None) -> np.ndarray:
        """(n, S, 3): for each keyframe, tip + s d (d the unit MCP -> tip direction in 3D) for s in
        `ray_samples`, projected back to (u/W, v/H, depth)."""
        w, h = image_size
        K = K or nominal_intrinsics(image_size)
        P = backproject_pixels(k[..., 0] * w, k[..., 1] * h, k[..., 2], K)             # (n, 4, 3) camera frame
        d = P[:, 3] - P[:, 1]
        d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
        q = P[:, 3:4] + np.asarray(self.ray_samples)[None, :, None] * d[:, None]           # (n, S, 3)
        q[..., 2] = np.maximum(q[..., 2], 1e-3)       # a ray toward the camera stays just in front of it
        return np.concatenate([project(q, K) / [w, h], q[..., 2:]], axis=-1)

    def targets_to_model(self, targets: list[AnswerTarget], image_size: tuple[int, int], M: np.ndarray | None) -> np.ndarray:
        xy = Letterbox.fit(image_size, self.input_size).to_model(np.array([[t.u, t.v] for t in targets]))
        return xy if M is None else apply_affine(M, xy)

    def _affine_keeping_targets(self, rng, aug: Augment, targets, image_size, tries: int = 8) -> np.ndarray | None:
        """A random affine under which every target stays inside the input (a target pushed out
        would get a clipped, wrong bin); None (no warp) if `tries` draws all push one out."""
        W, H = self.input_size
        for _ in range(tries):
            M = sample_affine(rng, aug, self.input_size)
            if not targets:
                return M
            xy = self.targets_to_model(targets, image_size, M)
            if np.all((xy >= 0) & (xy <= np.array([W - 1, H - 1]))):
                return M
        return None

    def example(self, images: np.ndarray, gesture: np.ndarray, instruction: str, image_size: tuple[int, int],
                targets: list[AnswerTarget] | None = None, rng: np.random.Generator | None = None,
                aug: Augment | None = None, intrinsics: Intrinsics | None = None,
                depth: np.ndarray | None = None, patch: int = 0) -> dict:
        """One model example. `images`: (n, H, W, 3) letterboxed keyframes, one per gesture vector.

        With `rng` and `aug` the example is augmented; `targets` (original-image pixels) give the
        answer tokens for training, and are left out at inference. `depth` (H, W), the scene
        depth letterboxed like the images, gives the depth under each ray point (`ray_depth`, an
        input when `depth_input`, a target of the auxiliary depth loss otherwise) and, when
        `patch` > 0, per-patch depth targets (`patch` pixels square) for that loss.
        """
        n = len(gesture)
        if n == 0 or len(images) != n:
            raise ValueError(f"need one image per gesture vector, got {len(images)} images and {n} vectors")
        if n > self.max_targets:
            raise ValueError(f"{n} keyframes, the model takes at most {self.max_targets}")
        keep = image_keyframes(n, self.max_keyframes)
        images = np.asarray(images)[keep]
        M = None
        if aug is not None:
            M = self._affine_keeping_targets(rng, aug, targets, image_size)
            images = colour_jitter(images if M is None else warp(images, M), rng, aug)
        ex = {"images": np.ascontiguousarray(images.transpose(0, 3, 1, 2)),    # (k, 3, H, W) uint8
              "image_keyframe": keep.astype(np.int64),
              "gesture": self.gesture_to_model(gesture, image_size, M, intrinsics),
              "text": np.array(self.tokenizer.encode_text(instruction), dtype=np.int64)}
        if targets is not None:
            xy = self.targets_to_model(targets, image_size, M)
            ex["answer"] = np.array(self.tokenizer.encode_answer(targets, self.bins, xy), dtype=np.int64)
        if self.depth_input and depth is None:
            raise UserError("this model reads the scene depth under its ray tokens: give the depth image")
        if depth is not None:
            d = depth if M is None else warp_depth(depth, M)
            if patch:
                ex["depth"], ex["depth_mask"] = patch_depth(d, patch)
            if self.ray_samples:
                ray = ex["gesture"].reshape(n, -1, 3)[:, -len(self.ray_samples):]
                ex["ray_depth"], ex["ray_depth_mask"] = depth_at(d, (ray[..., :2] + 1) / 2 * np.array(self.input_size))
        return ex
