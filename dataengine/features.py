"""Gesture features h_i = Pose(g_i): one 12-vector per keyframe (layout and sources: schemas/gesture.py).

    features = gesture_features(sample, sample.label["keyframes"], "mediapipe")    # (K, 12)

A generated sample gives all three sources (`gt`, `gt+noise`, `mediapipe`); a real video's
`KeypointTrack` gives its own pixels, with d read from the RGB-D camera's depth image.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dataengine.keypoints import HandNotFound, KeypointTrack, extract_keypoints
from dataengine.shards import Sample
from schemas import gesture as G
from schemas import landmarks as LM
from schemas.scene import Intrinsics

_EDGES = np.array(LM.EDGES)


def gesture_features(data: Sample | KeypointTrack, keyframes: Sequence[int], source: str = "gt",
                     rng: np.random.Generator | None = None, depth: np.ndarray | None = None,
                     noise: G.NoiseModel = G.NoiseModel(), views: int = 1) -> np.ndarray:
    """(K, 12) float32, one row per keyframe.

    Sample: `source` is one of schemas.gesture.SOURCES; `gt+noise` draws from `rng` (required, so a
    sample stays a function of its seed). `mediapipe` runs MediaPipe on the keyframe images and
    raises `HandNotFound` when it misses the hand on one (inside `generate`: skip the sample);
    `views` as in `extract_keypoints`.
    KeypointTrack: `source` is ignored (the track is its own source); `depth` is the depth image
    in metres that d is read from, one for the video or one per keyframe.
    """
    keyframes = [int(k) for k in keyframes]
    if isinstance(data, KeypointTrack):
        return _track_features(data, keyframes, depth)
    K = data.intrinsics
    if source == "gt":
        rows = [(data.landmarks_px[k], data.landmarks_cam[k][:, 2]) for k in keyframes]
    elif source == "gt+noise":
        if rng is None:
            raise ValueError("gt+noise needs an rng (the sample's own generator)")
        rows = [noise.apply(data.landmarks_px[k], data.landmarks_cam[k][:, 2], rng) for k in keyframes]
    elif source == "mediapipe":
        track = extract_keypoints(_images(data, keyframes), static=True, views=views,
                                  origin=f"sample {data.label['sample_index']}")
        missed = [k for k, ok in zip(keyframes, track.detected) if not ok]
        if missed:
            raise HandNotFound(f"sample {data.label['sample_index']}: MediaPipe finds no hand on keyframe(s) {missed}")
        scene_depth = data.depth()
        rows = [(track.pixels[j], depth_on_hand(track.pixels[j], data.landmarks_px[k], data.landmarks_cam[k],
                                                  scene_depth, K)) for j, k in enumerate(keyframes)]
    else:
        raise ValueError(f"unknown gesture source {source!r}; one of {G.SOURCES}")
    return np.stack([G.gesture_vector(px, d, K.width, K.height) for px, d in rows]).reshape(len(keyframes), G.DIM)


def _images(sample: Sample, keyframes: list[int]) -> list[np.ndarray]:
    """The images of these frames: the stored keyframe JPEGs (what a trainer reads), else the video."""
    stored = [k for k, _ in sample.keyframes]
    if all(k in stored for k in keyframes):
        images = dict(zip(stored, sample.keyframe_images()))
        return [images[k] for k in keyframes]
    frames = sample.frames()
    return [frames[k] for k in keyframes]


def depth_on_hand(pixels: np.ndarray, hand_px: np.ndarray, hand_cam: np.ndarray, scene_depth: np.ndarray,
                  K: Intrinsics) -> np.ndarray:
    """What an RGB-D camera would read at `pixels` (N, 2), given the exact hand and the scene depth.

    On the hand (within HAND_RADIUS_M of a bone of the exact skeleton, projected): the bone's
    depth, interpolated along it; elsewhere, or where the scene is nearer (the hand is behind
    something), the scene's depth; 0 where neither has one. See schemas/gesture.py, `mediapipe`.
    """
    p = np.asarray(pixels, dtype=np.float64)[:, None, :]                    # (N, 1, 2)
    a, b = hand_px[_EDGES[:, 0]].astype(np.float64), hand_px[_EDGES[:, 1]].astype(np.float64)  # (E, 2)
    za, zb = hand_cam[_EDGES[:, 0], 2].astype(np.float64), hand_cam[_EDGES[:, 1], 2].astype(np.float64)
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-9), 0.0, 1.0)   # (N, E)
    dist = np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)
    z = za + t * (zb - za)
    nearest = np.argmin(dist, axis=1)
    rows = np.arange(len(p))
    z_hand = z[rows, nearest]
    on_hand = dist[rows, nearest] <= K.fx * G.HAND_RADIUS_M / np.maximum(z_hand, 1e-6)
    z_hand = np.where(on_hand, z_hand, np.inf)
    z_scene = np.array([_depth_at(scene_depth, u, v) for u, v in p[:, 0]])
    z_scene = np.where(z_scene > 0, z_scene, np.inf)
    d = np.minimum(z_hand, z_scene)
    return np.where(np.isfinite(d), d, 0.0)


def _depth_at(depth: np.ndarray, u: float, v: float) -> float:
    """The median of the valid (> 0) depths in a 5 x 5 window at (u, v) (holes and edge noise of a
    depth camera); 0 if none or outside the image."""
    window = 2
    h, w = depth.shape
    iu, iv = int(round(u)), int(round(v))
    if not (0 <= iu < w and 0 <= iv < h):
        return 0.0
    patch = depth[max(iv - window, 0):iv + window + 1, max(iu - window, 0):iu + window + 1]
    valid = patch[patch > 0]
    return float(np.median(valid)) if valid.size else 0.0


def _track_features(track: KeypointTrack, keyframes: list[int], depth) -> np.ndarray:
    """A real video: the track's pixels, d measured by the depth camera at each keypoint."""
    if depth is None:
        raise ValueError("a KeypointTrack's features need the depth image (metres) of the RGB-D camera")
    depths = [depth] * len(keyframes) if np.ndim(depth) == 2 else list(depth)
    if len(depths) != len(keyframes):
        raise ValueError(f"{len(depths)} depth images for {len(keyframes)} keyframes")
    missed = [k for k in keyframes if not track.detected[k]]
    if missed:
        raise HandNotFound(f"{track.origin}: no hand detected on keyframe(s) {missed}")
    rows = []
    for k, dimg in zip(keyframes, depths):
        if dimg.shape != (track.height, track.width):
            raise ValueError(f"depth image is {dimg.shape}, the video {track.height}x{track.width}")
        px = track.pixels[k]
        d = np.array([_depth_at(dimg, u, v) for u, v in px])
        rows.append(G.gesture_vector(px, d, track.width, track.height))
    return np.stack(rows)
