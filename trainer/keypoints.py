"""Where a sample's gesture vectors come from: a parameter of training, evaluation and predict.

The model and the geometric baseline take the same source, so a comparison between them is
fair. "gt" is the label's renderer keypoints; "gt+noise" perturbs them the way a hand-pose
estimator would (pixel and depth noise, drawn per sample from a fixed seed) until estimated
(MediaPipe) keypoints are stored with the samples.
"""
from __future__ import annotations

import numpy as np

from dataengine.errors import UserError
from schemas import gesture as G

NOISE_PX = 3.0        # "gt+noise": keypoint pixel noise (sigma), original-image pixels
NOISE_DEPTH_M = 0.01  # and depth noise (sigma), metres


def gesture_vectors(record: dict, source: str = "gt", seed: int = 0) -> np.ndarray:
    """(n, 12) vectors of one cached sample record (trainer/data.py) from `source`."""
    h = np.asarray(record["gesture"], dtype=np.float64)
    if source == "gt":
        return h.astype(np.float32)
    if source == "gt+noise":
        w, hgt = record["image_size"]
        rng = np.random.default_rng([seed, record["sample_index"]])
        k = h.reshape(len(h), len(G.KEYPOINTS), 3).copy()
        k[..., 0] += rng.normal(0, NOISE_PX / w, k.shape[:2])
        k[..., 1] += rng.normal(0, NOISE_PX / hgt, k.shape[:2])
        k[..., 2] += rng.normal(0, NOISE_DEPTH_M, k.shape[:2])
        return k.reshape(len(h), G.DIM).astype(np.float32)
    if source in G.SOURCES:
        raise UserError(f"keypoint source {source!r}: these samples carry no {source} keypoints yet "
                        f"(available: gt, gt+noise)")
    raise UserError(f"unknown keypoint source {source!r}; sources: {', '.join(G.SOURCES)}")
