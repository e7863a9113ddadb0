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

from schemas import gesture as G
from schemas.answer import AnswerTarget
from schemas.tokens import CoordinateBins, Letterbox
from trainer.tokenizer import Tokenizer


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


def letterbox(image: np.ndarray, input_size: tuple[int, int]) -> np.ndarray:
    """An RGB image of any size into the model input (aspect kept, centred, black bars).

    `image` may be a decoded-at-reduced-size version of the original: the letterbox of the
    original image size is what labels use, and a reduced image maps onto the same frame.
    """
    h, w = image.shape[:2]
    lb = Letterbox.fit((w, h), input_size)
    W, H = input_size
    out = np.zeros((H, W, 3), np.uint8)
    cw, ch = round(w * lb.scale), round(h * lb.scale)
    x0, y0 = round(lb.offset_x), round(lb.offset_y)
    out[y0:y0 + ch, x0:x0 + cw] = cv2.resize(image, (cw, ch), interpolation=cv2.INTER_AREA)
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

    @property
    def input_size(self) -> tuple[int, int]:
        return self.bins.input_size

    def gesture_to_model(self, gesture: np.ndarray, image_size: tuple[int, int], M: np.ndarray | None) -> np.ndarray:
        """(n, 12) vectors of the original image -> the same layout in the model-input frame, normalised."""
        w, h = image_size
        W, H = self.input_size
        k = np.asarray(gesture, dtype=np.float64).reshape(len(gesture), len(G.KEYPOINTS), 3).copy()
        xy = Letterbox.fit(image_size, self.input_size).to_model(k[..., :2] * np.array([w, h]))
        if M is not None:
            xy = apply_affine(M, xy)
        k[..., :2] = xy / np.array([W, H])
        return G.normalize(k.reshape(len(gesture), G.DIM))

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
                aug: Augment | None = None) -> dict:
        """One model example. `images`: (n, H, W, 3) letterboxed keyframes, one per gesture vector.

        With `rng` and `aug` the example is augmented; `targets` (original-image pixels) give the
        answer tokens for training, and are left out at inference.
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
              "gesture": self.gesture_to_model(gesture, image_size, M),
              "text": np.array(self.tokenizer.encode_text(instruction), dtype=np.int64)}
        if targets is not None:
            xy = self.targets_to_model(targets, image_size, M)
            ex["answer"] = np.array(self.tokenizer.encode_answer(targets, self.bins, xy), dtype=np.int64)
        return ex
