"""Keyframe selection S(Pose(G)) (paper, "Gesture Embedding"): one frame per pause of the hand.

People hold still for a moment when they point at something; the keyframes are those moments.
The same function runs on a generated sample's exact landmarks, on MediaPipe's landmarks of a
rendered video and on a real video, so nothing here knows where the keypoints came from:

  1. positions of the gesture keypoints (wrist, index MCP, PIP, tip), gaps of missed detections up
     to `max_gap_s` filled linearly (a longer gap is unknown motion, never a pause);
  2. a running median (drops single-frame detector glitches), then a Gaussian (jitter);
  3. speed = mean keypoint speed in hand sizes per second (`landmarks.hand_size`), so thresholds
     hold for near and far hands and any resolution;
  4. hysteresis: a pause starts below `enter` and ends above `leave`; pauses shorter than
     `min_pause_s` are dropped;
  5. the keyframe of a pause is its detected frame nearest the middle, in the middle half of
     the pause (past the slow tails of stopping and starting), else the middle frame.

Given the video's frames too, stretches where the keypoints say nothing (MediaPipe lost the hand
for longer than `max_gap_s`) take their speed from the frames themselves (`image_speed`): the
camera is still, so a hand that holds still changes no pixel, and a pause MediaPipe never saw is
still found (its keyframe is then the pause's middle frame, with no keypoints of its own), and a
detector's landmark jitter on a hand that does not move is not taken for motion.
"""
from __future__ import annotations

import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from dataengine.errors import UserError
from dataengine.inspect import open_dataset
from dataengine.intervals import bootstrap_picks, clusters_of, rate_interval
from dataengine.keypoints import KeypointTrack, extract_keypoints
from schemas import gesture as G
from schemas import landmarks as LM


@dataclass(frozen=True)
class KeyframeConfig:
    enter: float = 0.35          # a pause starts below this speed (hand sizes / s)
    leave: float = 0.7           # and ends above this one
    min_pause_s: float = 0.2
    max_gap_s: float = 0.4       # missed detections up to this long are interpolated
    median_s: float = 0.15       # running-median window (odd number of frames at least 3)
    smooth_s: float = 0.05       # Gaussian sigma on positions


def _fill_gaps(x: np.ndarray, ok: np.ndarray, max_gap: int) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation over runs of missing frames of at most `max_gap` (not at the ends)."""
    x, ok = x.copy(), ok.copy()
    idx = np.flatnonzero(ok)
    for a, b in zip(idx[:-1], idx[1:]):
        if 1 < b - a <= max_gap + 1:
            t = (np.arange(a + 1, b) - a) / (b - a)
            x[a + 1:b] = x[a] + t.reshape(-1, *([1] * (x.ndim - 1))) * (x[b] - x[a])
            ok[a + 1:b] = True
    return x, ok


@contextmanager
def _all_nan_is_fine():
    """nanmedian warns on all-NaN windows (stretches without a hand); NaN is the answer there."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def _running_median(x: np.ndarray, window: int) -> np.ndarray:
    if window < 3:
        return x
    pad = window // 2
    padded = np.concatenate([np.repeat(x[:1], pad, 0), x, np.repeat(x[-1:], pad, 0)])
    with _all_nan_is_fine():
        return np.nanmedian(sliding_window_view(padded, window, axis=0), axis=-1)


def _gaussian(x: np.ndarray, ok: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along time that ignores missing frames (normalised convolution)."""
    if sigma <= 0:
        return x
    r = max(1, int(np.ceil(3 * sigma)))
    w = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    m = ok.astype(np.float64).reshape(-1, *([1] * (x.ndim - 1)))
    xv = np.where(m > 0, x, 0.0)
    # Edge frames repeat outward, so a video that ends in a pause stays still to its last frame.
    xv = np.concatenate([np.repeat(xv[:1], r, 0), xv, np.repeat(xv[-1:], r, 0)])
    mv = np.concatenate([np.repeat(m[:1], r, 0), m, np.repeat(m[-1:], r, 0)])
    num = sum(w[i] * xv[i:i + len(x)] for i in range(2 * r + 1))
    den = sum(w[i] * mv[i:i + len(x)] for i in range(2 * r + 1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ok.reshape(m.shape), num / den, np.nan)


# Image motion: a pixel of the 4x-reduced grey frame "changed" when it differs from the previous
# frame by more than MOTION_LEVEL grey levels (sensor noise averages far below that). A hand
# moving d pixels a frame changes about MOTION_GAIN x (hand size) x d of them; the gain is the
# median over the moving frames (exact speed > 1 hand size / s) of 20 generated videos
# (3.6, quartiles 1.7-6.2: blur and sleeves widen what a hand sweeps).
MOTION_REDUCE = 4
MOTION_LEVEL = 10
MOTION_GAIN = 3.6
# The hand size assumed when the detector never found the hand: the median of generated videos
# (171 px at 1280x720, 0.117 of the diagonal; 10-90 % 116-287 px). A hand at rest changes no
# pixel whatever its size, so only the speed of a moving hand is off by the size's error.
NOMINAL_HAND_DIAGONALS = 0.12


def image_speed(frames, track: KeypointTrack) -> np.ndarray:
    """The hand's speed (hand sizes / s) estimated from frame differences, from the area that
    changes between consecutive frames. The hand's size is the median over the frames where it
    was found, else `NOMINAL_HAND_DIAGONALS` of the image diagonal."""
    F = len(track)
    sizes = LM.hand_size(track.pixels[track.detected]) if track.detected.any() else np.array([])
    sizes = sizes[np.isfinite(sizes) & (sizes > 0)]
    if F < 2:
        return np.full(F, np.nan)
    size = float(np.median(sizes)) if len(sizes) else NOMINAL_HAND_DIAGONALS * float(np.hypot(track.width, track.height))
    hs = size / MOTION_REDUCE
    f = 1 / MOTION_REDUCE
    prev, changed, n = None, np.full(F, np.nan), 0
    for k, frame in enumerate(frames):        # any iterable: a long video is never held whole
        n = k + 1
        if k >= F:
            continue
        grey = None
        if frame is not None:                 # an undecodable frame (None) is unknown motion
            grey = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
            grey = cv2.resize(grey, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
            if prev is not None:
                changed[k] = np.count_nonzero(cv2.absdiff(grey, prev) > MOTION_LEVEL)
        prev = grey
    if n != F:
        raise ValueError(f"{n} frames for a track of {F}")
    changed[0] = changed[1]
    return changed / (MOTION_GAIN * hs) / hs * track.fps


def hand_speed(track: KeypointTrack, cfg: KeyframeConfig = KeyframeConfig(), frames=None) -> np.ndarray:
    """Smoothed speed of the gesture keypoints per frame in hand sizes per second; NaN = unknown.
    With the video's `frames`, unknown stretches take the `image_speed` there instead."""
    speed = _keypoint_speed(track, cfg)
    if frames is not None:
        window = max(1, int(round(cfg.median_s * track.fps)) | 1)
        img = _running_median(image_speed(frames, track), window)
        # Either still is still: pixels that do not change rule out a moving hand, whatever a
        # detector's landmarks jitter; where the keypoints are unknown the image decides alone.
        speed = np.where(np.isfinite(speed), np.fmin(speed, img), img)
    return speed


def _keypoint_speed(track: KeypointTrack, cfg: KeyframeConfig) -> np.ndarray:
    fps = track.fps
    if len(track) < 2:
        return np.full(len(track), np.nan)
    pts = track.pixels[:, list(G.KEYPOINTS)].astype(np.float64)
    size = LM.hand_size(track.pixels)
    ok = track.detected & np.isfinite(pts).all(axis=(1, 2)) & (size > 0)
    gap = int(round(cfg.max_gap_s * fps))
    pts, filled = _fill_gaps(pts, ok, gap)
    size, _ = _fill_gaps(size, ok, gap)
    window = max(1, int(round(cfg.median_s * fps)) | 1)
    pts = _running_median(np.where(filled[:, None, None], pts, np.nan), window)
    size = _running_median(np.where(filled, size, np.nan), window)
    pts = _gaussian(pts, filled, cfg.smooth_s * fps)
    v = np.gradient(pts, axis=0)                      # pixels per frame; NaN next to unknown frames
    return np.linalg.norm(v, axis=2).mean(axis=1) * fps / size


def find_pauses(track: KeypointTrack, cfg: KeyframeConfig = KeyframeConfig(), frames=None
                ) -> list[tuple[int, int]]:
    """[start, end) frame ranges where the hand holds still, in time order (`frames`: see
    `hand_speed`)."""
    speed = hand_speed(track, cfg, frames)
    pauses, start = [], None
    for k, s in enumerate(speed):
        if start is None and s < cfg.enter:
            start = k
        elif start is not None and not s <= cfg.leave:   # NaN (unknown) ends a pause too
            pauses.append((start, k))
            start = None
    if start is not None:
        pauses.append((start, len(speed)))
    min_len = max(1, int(round(cfg.min_pause_s * track.fps)))
    return [(a, b) for a, b in pauses if b - a >= min_len]


def select_keyframes(track: KeypointTrack, max_keyframes: int | None = None,
                     cfg: KeyframeConfig = KeyframeConfig(), frames=None) -> list[int]:
    """S(·): one keyframe per pause, in time order, at most `max_keyframes` (the longest pauses).
    `frames` (the video, optional) finds pauses where the keypoints are missing (`hand_speed`).

    An empty list means the hand never paused (or was never seen).
    """
    return keyframes_in(track, find_pauses(track, cfg, frames), max_keyframes)


def check_max_keyframes(max_keyframes: int | None, name: str = "--max") -> None:
    """None: a keyframe for every pause found; a number: at least 1 (0 gave none, -1 one fewer)."""
    if max_keyframes is not None and max_keyframes < 1:
        raise UserError(f"{name} must be at least 1, got {max_keyframes}")


def keyframes_in(track: KeypointTrack, pauses: list[tuple[int, int]], max_keyframes: int | None = None
                 ) -> list[int]:
    """The keyframe of each of `find_pauses`' pauses, the longest `max_keyframes` in time order."""
    check_max_keyframes(max_keyframes)
    if max_keyframes is not None and len(pauses) > max_keyframes:
        longest = sorted(range(len(pauses)), key=lambda i: (-(pauses[i][1] - pauses[i][0]), i))[:max_keyframes]
        pauses = [pauses[i] for i in sorted(longest)]
    keyframes = []
    for a, b in pauses:
        # A frame where the hand was found, in the middle half of the pause (away from the slow
        # tails, where a pause found from the frames alone may overshoot); else the middle frame.
        core = np.arange(a + (b - a) // 4, b - (b - a) // 4)
        seen = core[track.detected[core]]
        mid = (a + b - 1) / 2
        pick = seen if len(seen) else core
        keyframes.append(int(pick[np.argmin(np.abs(pick - mid))]))
    return keyframes


# --- scoring against a dataset's ground-truth pauses -------------------------------------------

KEYPOINT_SOURCES = ("gt", "mediapipe")


def check_keypoint_source(keypoints: str) -> None:
    if keypoints not in KEYPOINT_SOURCES:
        raise UserError(f"--keypoints must be one of {', '.join(KEYPOINT_SOURCES)}, got {keypoints!r}")


def score_keyframes(keyframes: list[int], pauses: list[list[int]]) -> str:
    """'ok' when keyframe i lies in pause i for every target, else what went wrong."""
    if len(keyframes) < len(pauses):
        return "too few"
    if len(keyframes) > len(pauses):
        return "too many"
    return "ok" if all(a <= k < b for k, (a, b) in zip(keyframes, pauses)) else "outside its pause"


def evaluate_keyframes(path, keypoints: str = "gt", max_samples: int | None = None,
                       cfg: KeyframeConfig = KeyframeConfig(), zoom: bool = True,
                       image_motion: bool = True) -> dict:
    """`select_keyframes` on each sample (as many keyframes as targets) against its labelled pauses.

    keypoints: `gt` (the exact landmarks) or `mediapipe` (MediaPipe in video mode on the decoded
    video, as on a real one; `image_motion`: the frames fill in where MediaPipe lost the hand).
    A sample counts only if every keyframe falls in its own target's pause.
    """
    check_keypoint_source(keypoints)
    if max_samples is not None and max_samples < 1:
        raise UserError(f"--max-samples must be at least 1, got {max_samples}")
    ds = open_dataset(path, "to score keyframes on")
    rows, frames, t_mp = [], 0, 0.0
    try:
        n = len(ds) if max_samples is None else min(max_samples, len(ds))
        for i in range(n):
            s = ds[i]
            if keypoints == "gt":
                track = KeypointTrack.from_sample(s)
            else:
                if not s.video:
                    raise UserError(f"{path}: sample {s.label['sample_index']} has no video (the dataset was made "
                                    "with --no-video); --eval with --keypoints mediapipe needs a dataset generated "
                                    "with video")
                video = s.frames()
                t0 = time.perf_counter()
                track = extract_keypoints(video, fps=s.label["fps"], zoom=zoom,
                                          origin=s.where)
                t_mp += time.perf_counter() - t0
                frames += len(video)
            kf = select_keyframes(track, len(s.label["targets"]), cfg,
                                  frames=video if keypoints == "mediapipe" and image_motion else None)
            rows.append({"sample": s.label["sample_index"], "scene": s.label.get("scene_id"),
                         "pauses": s.label["pauses"], "keyframes": kf,
                         "result": score_keyframes(kf, s.label["pauses"]),
                         "detected_frames": round(float(track.detected.mean()), 4)})
    finally:
        ds.close()
    results = [r["result"] for r in rows]
    # The interval resamples whole scenes: a scene's samples are not draws of their own.
    correct = clusters_of(rows, lambda r: r["scene"], lambda r: r["result"] == "ok")
    summary = {"path": str(path), "keypoints": keypoints, "samples": len(rows),
               "fully_correct": round(results.count("ok") / max(len(rows), 1), 4),
               "fully_correct_ci95": [round(x, 4) for x in rate_interval(correct, bootstrap_picks(len(correct)))],
               "failures": {k: results.count(k) for k in ("too few", "too many", "outside its pause") if k in results},
               "detected_frames": round(float(np.mean([r["detected_frames"] for r in rows])), 4) if rows else None,
               "mediapipe_ms_per_frame": round(1000 * t_mp / frames, 1) if frames else None,
               "zoom": zoom if keypoints == "mediapipe" else None,
               "image_motion": image_motion if keypoints == "mediapipe" else None, "config": cfg.__dict__}
    return {"summary": summary, "samples": rows}
