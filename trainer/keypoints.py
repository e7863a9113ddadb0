"""Where a sample's gesture vectors come from: the data engine, once, for the whole dataset.

`gesdata generate --keypoints gt|gt+noise|mediapipe` (schemas/gesture.py) computes the 12-vectors
of every keyframe into the labels and records the source in the manifest. Training, evaluation and
predict read those vectors; asking for another source names the dataset and the command that makes
it, so the model and the geometric baseline always see the same keypoints.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dataengine.errors import UserError
from schemas import gesture as G


def dataset_source(manifest: dict | None) -> str:
    """The keypoint source a dataset was generated with (datasets from before the option: gt)."""
    return ((manifest or {}).get("config") or {}).get("keypoints", "gt")


def check_source(requested: str | None, available: str, where: str | Path) -> str:
    """The source to use: `requested` if the dataset carries it (None: whatever it carries)."""
    if requested is None:
        return available
    if requested not in G.SOURCES:
        raise UserError(f"unknown keypoint source {requested!r}; sources: {', '.join(G.SOURCES)}")
    if requested != available:
        raise UserError(f"{where}: its gesture vectors come from {available} keypoints, not {requested}; "
                        f"make a dataset with `gesdata generate --keypoints {requested}`")
    return requested


def gesture_vectors(record: dict) -> np.ndarray:
    """(n, 12) vectors of one cached sample record (trainer/data.py)."""
    return np.asarray(record["gesture"], dtype=np.float32)
