"""Coordinate-bin tokens: how an answer's pixel coordinates become tokens and back.

A model sees the original image letterboxed into its input (scaled to fit, aspect kept, centred,
padded). Each coordinate of a target is discretised into `num_bins` equal bins over that axis of
the model input (paper, "Intent Reasoning Pre-training": coordinates as special tokens), named
like PaliGemma's `<locNNNN>` and shared by both axes: the clause order (u, then v) says which.

Pixels follow `schemas/scene.py`: pixel centres at integer coordinates, so the image spans
[-0.5, W - 0.5]. A bin decodes to its centre, which is within half a bin of every point in it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_BINS = 256
MAX_BINS = 1024           # PaliGemma's <loc0000> .. <loc1023>


def loc_token(b: int) -> str:
    return f"<loc{b:04d}>"


@dataclass(frozen=True)
class Letterbox:
    """The similarity that puts an original image (width x height) into the model input.

    model = scale * (pixel + 0.5) + offset - 0.5, the same for both axes up to the offset.
    """

    scale: float
    offset_x: float
    offset_y: float

    @classmethod
    def fit(cls, image_size: tuple[int, int], input_size: tuple[int, int]) -> "Letterbox":
        (w, h), (W, H) = image_size, input_size
        s = min(W / w, H / h)
        return cls(s, (W - w * s) / 2, (H - h * s) / 2)

    def to_model(self, uv: np.ndarray) -> np.ndarray:
        uv = np.asarray(uv, dtype=np.float64)
        return self.scale * (uv + 0.5) + np.array([self.offset_x, self.offset_y]) - 0.5

    def to_image(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        return (xy + 0.5 - np.array([self.offset_x, self.offset_y])) / self.scale - 0.5


@dataclass(frozen=True)
class CoordinateBins:
    """`num_bins` bins per axis over a model input of `input_size` = (width, height) pixels."""

    num_bins: int = DEFAULT_BINS
    input_size: tuple[int, int] = (256, 144)

    def __post_init__(self):
        if not 2 <= self.num_bins <= MAX_BINS:
            raise ValueError(f"num_bins must be in 2..{MAX_BINS}, got {self.num_bins}")

    def bin_size(self) -> tuple[float, float]:
        """Bin width and height in model-input pixels."""
        return self.input_size[0] / self.num_bins, self.input_size[1] / self.num_bins

    def model_to_bins(self, xy: np.ndarray) -> np.ndarray:
        """Model-input pixels (..., 2) to integer bins (..., 2), clipped into the input."""
        edge = np.asarray(xy, dtype=np.float64) + 0.5
        b = np.floor(edge / np.array(self.input_size) * self.num_bins)
        return np.clip(b, 0, self.num_bins - 1).astype(np.int64)

    def bins_to_model(self, bins: np.ndarray) -> np.ndarray:
        """Bin centres in model-input pixels."""
        return (np.asarray(bins, dtype=np.float64) + 0.5) * np.array(self.input_size) / self.num_bins - 0.5

    def to_bins(self, uv: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
        """Original-image pixels (..., 2) of an image of `image_size` to bins (..., 2)."""
        return self.model_to_bins(Letterbox.fit(image_size, self.input_size).to_model(uv))

    def to_pixels(self, bins: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
        """Bins (..., 2) to original-image pixels: the inverse of `to_bins` up to half a bin."""
        return Letterbox.fit(image_size, self.input_size).to_image(self.bins_to_model(bins))

    def half_bin_pixels(self, image_size: tuple[int, int]) -> tuple[float, float]:
        """Half a bin in original-image pixels per axis: the round-trip tolerance."""
        s = Letterbox.fit(image_size, self.input_size).scale
        bw, bh = self.bin_size()
        return bw / 2 / s, bh / 2 / s

