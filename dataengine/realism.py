"""How real the rendered hand looks to a hand-pose model: MediaPipe on the rendered keyframes.

The intent model is trained on MediaPipe's keypoints of rendered hands and used on MediaPipe's
keypoints of real ones, so a rendered hand is real enough when MediaPipe finds it and puts the
landmarks where the engine knows they are. Per keyframe: detected or not, the mean landmark error
in pixels and in hand sizes (`landmarks.hand_size` of the exact landmarks) over the landmarks
that lie in the image, and whether the handedness agrees. The issue's goals: detection >= 90 %,
median error <= 8 px at 1280 x 720 (errors at other sizes are scaled by the image diagonal).

The same error in palm sizes (wrist to middle-finger knuckle in the image) is the measure the
MediaPipe Hands paper reports for its own landmark model (Zhang et al. 2020, arXiv:2006.10214,
Table 1: 13.4 %, "MSE normalized by palm size", on its real-world test images). It tells how far
our score is from the error MediaPipe makes on real hands, which no rendered hand can beat by
looking more real. The two test sets differ, so the comparison is a yardstick, not a bound.
"""
from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from dataengine.errors import UserError
from dataengine.inspect import caption, draw_overlay, image_path, open_dataset, tile_grid, write_png
from dataengine.intervals import BOOTSTRAP_DRAWS, bootstrap_picks, clusters_of, rate_interval
from dataengine.keypoints import check_views, extract_keypoints
from schemas import gesture as G
from schemas import landmarks as LM

GOALS = {"detection_rate": 0.90, "median_error_px_at_1280x720": 8.0}
MEDIAPIPE_PAPER_PALM_ERROR = 0.134   # its landmark model's error on real hands, in palm sizes (above)
_MEDIAPIPE_COLOUR = (255, 60, 255)
_LUMA = (0.2126, 0.7152, 0.0722)     # Rec. 709 luminance of linear RGB


def realism_score(path: str | Path, max_samples: int | None = None, zoom: bool = True, refine: bool = True,
                  views: int = 1) -> dict:
    """MediaPipe against the exact landmarks on every keyframe of the first `max_samples` samples
    (`zoom` and `refine` as in `extract_keypoints`: looking closer at crops where the whole frame
    shows no hand, and again at a crop around each hand found). Keypoints from MediaPipe in the
    data engine (`--keypoints mediapipe`) are extracted the same way, refined. `views=6` reads each
    hand from six views of its crop and takes the median (`extract_keypoints`): a better reader,
    not a more real hand, so the summary says which was used.

    Returns {"summary": {...}, "keyframes": [one record per keyframe]}; a record's "mediapipe" holds
    MediaPipe's 21 pixels (for the worst-case sheet) and its "offsets" MediaPipe minus the exact
    pixels (NaN outside the image); those two (`ARRAY_FIELDS`) are not meant for JSON.
    """
    if max_samples is not None and max_samples < 1:
        raise UserError(f"--max-samples must be at least 1, got {max_samples}")
    check_views(views)
    ds = open_dataset(path, "to score")
    records, t_mp = [], 0.0
    try:
        n = len(ds) if max_samples is None else min(max_samples, len(ds))
        for i in range(n):
            s = ds[i]
            side = s.label["hand"]["side"]
            kfs = [k for k, _ in s.keyframes]
            t0 = time.perf_counter()
            track = extract_keypoints(s.keyframe_images(), static=True, zoom=zoom, refine=refine, views=views,
                                      origin=s.where)
            t_mp += time.perf_counter() - t0
            skin = s.label["hand"].get("appearance", {}).get("skin_rgb")
            for j, k in enumerate(kfs):
                rec = _record(i, s.label["sample_index"], k, side, s.landmarks_px[k], track, j)
                rec["skin_luminance"] = None if skin is None else round(float(np.dot(_LUMA, skin)), 4)
                rec["scene"] = s.label.get("scene_id")
                records.append(rec)
    finally:
        ds.close()
    return {"summary": {**_summary(records, t_mp, path), "zoom": zoom, "refine": refine, "views": views},
            "keyframes": records}


ARRAY_FIELDS = ("mediapipe", "offsets")


def _record(position: int, index: int, k: int, side: str, gt: np.ndarray, track, j: int) -> dict:
    rec = {"position": position, "sample": index, "frame": k, "side": side, "detected": bool(track.detected[j]),
           "image": f"{track.width}x{track.height}", "hand_size_px": round(float(LM.hand_size(gt)), 2)}
    if not rec["detected"]:
        return rec
    mp = track.pixels[j]
    inside = (gt[:, 0] >= 0) & (gt[:, 0] < track.width) & (gt[:, 1] >= 0) & (gt[:, 1] < track.height)
    diff = mp - gt
    err = np.linalg.norm(diff, axis=1)
    rec.update(error_px=round(float(err[inside].mean()), 3) if inside.any() else None,
               gesture_error_px=round(float(err[list(G.KEYPOINTS)].mean()), 3),
               handedness=str(track.handedness[j]), handedness_score=round(float(track.score[j]), 4),
               handedness_ok=bool(track.handedness[j] == side), mediapipe=mp,
               offsets=np.where(inside[:, None], diff, np.nan))
    rec["error_frac"] = None if rec["error_px"] is None else round(rec["error_px"] / rec["hand_size_px"], 4)
    # At 1280x720: scaled by the image diagonal, each keyframe by its own image's.
    rec["error_px_at_1280x720"] = None if rec["error_px"] is None else round(
        rec["error_px"] * float(np.hypot(1280, 720) / np.hypot(track.width, track.height)), 3)
    palm = float(LM.palm_size(gt))
    rec["error_palm"] = None if rec["error_px"] is None or palm < 1.0 else round(rec["error_px"] / palm, 4)
    return rec


def _summary(records: list[dict], t_mp: float, path) -> dict:
    hits = [r for r in records if r["detected"]]
    err = np.array([r["error_px"] for r in hits if r["error_px"] is not None])
    err_1280 = np.array([r["error_px_at_1280x720"] for r in hits if r["error_px"] is not None])
    sizes = list(dict.fromkeys(r["image"] for r in records))    # each image size, in order of first use
    frac = np.array([r["error_frac"] for r in hits if r["error_frac"] is not None])
    gerr = np.array([r["gesture_error_px"] for r in hits])
    palm = np.array([r["error_palm"] for r in hits if r.get("error_palm") is not None])

    def med(a):
        return round(float(np.median(a)), 3) if a.size else None

    out = {"path": str(path), "samples": len({r["position"] for r in records}), "keyframes": len(records),
           "image": ", ".join(sizes) if sizes else None,
           "detection_rate": round(len(hits) / len(records), 4) if records else None,
           "median_error_px": med(err), "p90_error_px": round(float(np.percentile(err, 90)), 3) if err.size else None,
           "median_error_px_at_1280x720": med(err_1280),
           "median_error_frac": med(frac), "median_gesture_error_px": med(gerr),
           "mean_error_palm": round(float(palm.mean()), 4) if palm.size else None, "median_error_palm": med(palm),
           "handedness_agreement": round(np.mean([r["handedness_ok"] for r in hits]), 4) if hits else None,
           "detection_by_skin_quarter": _by_skin_quarter(records),
           "mediapipe_ms_per_frame": round(1000 * t_mp / max(len(records), 1), 1),
           **_by_landmark(hits), **_intervals(records), "goals": GOALS}
    out["meets_goals"] = all(out[k] is not None and (out[k] >= v if k == "detection_rate" else out[k] <= v)
                             for k, v in GOALS.items())
    return out


def _intervals(records: list[dict], draws: int = BOOTSTRAP_DRAWS, seed: int = 0) -> dict:
    """95 % intervals of the goals' two figures, from resampling the scenes with replacement, each
    with all its samples and keyframes (`dataengine.intervals`): how far another set of as many
    scenes could land. Records without a scene are taken one sample each. None with fewer than 10
    scenes."""
    def scene(r):
        return ("sample", r["position"]) if r.get("scene") is None else r["scene"]

    def error(r):   # NaN where there is none to score
        return r["error_px_at_1280x720"] if r["detected"] and r.get("error_px") is not None else np.nan

    found = clusters_of(records, scene, lambda r: float(r["detected"]))
    if len(found) < 10:
        return {"detection_rate_ci95": None, "median_error_px_at_1280x720_ci95": None}
    errors = [e[~np.isnan(e)] for e in clusters_of(records, scene, error)]
    picks = bootstrap_picks(len(found), draws, seed)
    medians = [np.median(e) for e in (np.concatenate([errors[i] for i in pick]) for pick in picks) if e.size]
    median = [round(float(v), 3) for v in np.percentile(medians, [2.5, 97.5])] if medians else None
    return {"detection_rate_ci95": [round(v, 4) for v in rate_interval(found, picks)],
            "median_error_px_at_1280x720_ci95": median}


def _by_landmark(hits: list[dict]) -> dict:
    """Where the error is: each landmark's median error (pixels, MediaPipe order; None where it
    was never in the picture), and the mean of MediaPipe minus the exact pixels over every
    landmark in the picture: the direction, if any, in which MediaPipe misreads these renders."""
    if not hits:
        return {"median_error_px_by_landmark": None, "mean_offset_px": None, "median_offset_palm_by_landmark": None}
    off = np.stack([r["offsets"] for r in hits])                      # (keyframes, 21, 2)
    err = np.linalg.norm(off, axis=2)
    seen = np.isfinite(err)
    by = [round(float(np.median(err[seen[:, i], i])), 2) if seen[:, i].any() else None for i in range(LM.COUNT)]
    mean = [round(float(x), 2) for x in np.nanmean(off.reshape(-1, 2), axis=0)] if seen.any() else None
    return {"median_error_px_by_landmark": by, "mean_offset_px": mean,
            "median_offset_palm_by_landmark": _offsets_in_the_hand(hits, off)}


def _offsets_in_the_hand(hits: list[dict], off: np.ndarray) -> list[list[float] | None] | None:
    """Each landmark's median offset, MediaPipe minus exact, in the picture's own hand frame and in
    palm sizes: [along the hand (from the wrist to the middle knuckle), across it (toward the index
    knuckle)]. Where a landmark sits in a rendered hand other than where MediaPipe, trained on real
    hands, puts it, it shows here as a bias of one sign (a hand model's error), where the error of
    a reader is spread around zero. Keyframes whose wrist, middle or index knuckle lies outside the
    picture are left out; None for a landmark never seen."""
    exact = np.stack([r["mediapipe"] for r in hits]) - off            # NaN outside the picture
    axis = exact[:, LM.MIDDLE_MCP] - exact[:, LM.WRIST]
    palm = np.linalg.norm(axis, axis=1)
    ok = np.isfinite(palm) & (palm >= 1.0) & np.isfinite(exact[:, LM.INDEX_MCP]).all(axis=1)
    if not ok.any():
        return None
    along = axis[ok] / palm[ok, None]
    across = np.stack([-along[:, 1], along[:, 0]], axis=1)
    toward_index = np.sign(np.einsum("kd,kd->k", exact[ok, LM.INDEX_MCP] - exact[ok, LM.MIDDLE_MCP], across))
    across *= np.where(toward_index == 0, 1.0, toward_index)[:, None]
    o = off[ok] / palm[ok, None, None]
    a, c = np.einsum("kid,kd->ki", o, along), np.einsum("kid,kd->ki", o, across)
    out = []
    for i in range(LM.COUNT):
        seen = np.isfinite(a[:, i])
        out.append([round(float(np.median(a[seen, i])), 3), round(float(np.median(c[seen, i])), 3)]
                   if seen.any() else None)
    return out


def _by_skin_quarter(records: list[dict]) -> list[float] | None:
    """Detection rate in each quarter of the keyframes ranked by skin luminance, darkest first
    (None without skin colours or with fewer than 8 keyframes)."""
    rated = sorted((r["skin_luminance"], r["detected"]) for r in records if r.get("skin_luminance") is not None)
    if len(rated) < 8:
        return None
    n = len(rated)
    return [round(float(np.mean([d for _, d in rated[q * n // 4:(q + 1) * n // 4]])), 4) for q in range(4)]


def worst_keyframes(records: list[dict], count: int) -> list[dict]:
    """Half misses with the largest hands (the plainest failures), half detections with the largest
    errors in hand sizes; one kind fills up for the other when it runs short."""
    misses = sorted((r for r in records if not r["detected"]), key=lambda r: -r["hand_size_px"])
    wrong = sorted((r for r in records if r["detected"]), key=lambda r: -(r.get("error_frac") or 0.0))
    n_miss = min(max(count // 2, count - len(wrong)), len(misses))
    return misses[:n_miss] + wrong[:count - n_miss]


def check_sheet_args(out: str | Path, count: int) -> None:
    """The sheet's arguments, checked before MediaPipe runs for minutes."""
    if count < 1:
        raise UserError(f"--worst must be at least 1, got {count}")
    image_path(out)


def worst_sheet(path: str | Path, report: dict, out: str | Path, count: int = 12, tile: int = 320,
                columns: int = 4) -> Path:
    """`worst_keyframes` cropped to the hand: the exact skeleton in green, MediaPipe's in magenta."""
    check_sheet_args(out, count)
    ranked = worst_keyframes(report["keyframes"], count)
    ds = open_dataset(path)
    tiles = []
    try:
        for r in ranked:
            s = ds[r["position"]]
            img = dict(zip([k for k, _ in s.keyframes], s.keyframe_images()))[r["frame"]]
            gt = s.landmarks_px[r["frame"]]
            pic = draw_overlay(img, s.label, gt, s.visible[r["frame"]])
            if r["detected"]:
                pic = draw_overlay(pic, {"targets": []}, r["mediapipe"], None, colour=_MEDIAPIPE_COLOUR)
            text = (f"err {r['error_px']:.1f} px ({r['error_frac']:.2f} hand)" if r.get("error_px") is not None
                    else "detected, hand outside the image" if r["detected"] else "MediaPipe: no hand")
            tiles.append(caption(_crop(pic, gt, tile), [f"#{r['sample']} frame {r['frame']} {r['side']}", text]))
    finally:
        ds.close()
    return write_png(out, tile_grid(tiles, columns))


def _crop(img: np.ndarray, gt: np.ndarray, tile: int) -> np.ndarray:
    """A square around the exact hand (1.6 x its size), resized to tile x tile."""
    h, w = img.shape[:2]
    centre = (np.clip(gt.min(0), 0, [w, h]) + np.clip(gt.max(0), 0, [w, h])) / 2
    half = int(max(0.8 * float(LM.hand_size(gt)), 48))
    x0, y0 = int(centre[0]) - half, int(centre[1]) - half
    padded = cv2.copyMakeBorder(img, half, half, half, half, cv2.BORDER_CONSTANT)
    crop = padded[y0 + half:y0 + 3 * half, x0 + half:x0 + 3 * half]
    return cv2.resize(crop, (tile, tile), interpolation=cv2.INTER_AREA)


def format_report(summary: dict) -> str:
    def pct(x):
        return "n/a" if x is None else f"{100 * x:.1f} %"

    lines = [f"{summary['path']}: {summary['keyframes']} keyframes of {summary['samples']} samples ({summary['image']})",
             f"  detection: {pct(summary['detection_rate'])} "
             f"({_ci(summary, 'detection_rate', pct)}goal >= {100 * GOALS['detection_rate']:.0f} %)",
             f"  landmark error: median {summary['median_error_px']} px, p90 {summary['p90_error_px']} px, "
             f"median {summary['median_error_frac']} hand sizes; at 1280x720 {summary['median_error_px_at_1280x720']} px "
             f"({_ci(summary, 'median_error_px_at_1280x720', lambda x: f'{x:.2f}')}"
             f"goal <= {GOALS['median_error_px_at_1280x720']:g})",
             f"  in palm sizes (wrist to middle knuckle): mean {pct(summary.get('mean_error_palm'))}, median "
             f"{pct(summary.get('median_error_palm'))} (MediaPipe Hands paper, its real test images: mean "
             f"{100 * MEDIAPIPE_PAPER_PALM_ERROR:.1f} %)",
             f"  gesture keypoints (wrist, index MCP/PIP/tip): median {summary['median_gesture_error_px']} px",
             *_landmark_lines(summary),
             f"  handedness agreement: {pct(summary['handedness_agreement'])} of detected",
             f"  detection by skin tone, in quarters from the darkest: "
             + (", ".join(pct(x) for x in summary["detection_by_skin_quarter"])
                if summary.get("detection_by_skin_quarter") else "n/a"),
             f"  MediaPipe: {summary['mediapipe_ms_per_frame']} ms per keyframe"
             + "".join(f", {k} off" for k in ("zoom", "refine") if summary.get(k) is False)
             + (f", {summary['views']} views per hand (a better reader, not a more real hand)"
                if summary.get("views", 1) > 1 else ""),
             f"  goals {'met' if summary['meets_goals'] else 'not met'}"]
    return "\n".join(lines)


def _ci(summary: dict, key: str, fmt) -> str:
    ci = summary.get(f"{key}_ci95")
    return "" if not ci else f"95 % interval {fmt(ci[0])} to {fmt(ci[1])} over the scenes; "


def _landmark_lines(summary: dict) -> list[str]:
    by, mean = summary.get("median_error_px_by_landmark"), summary.get("mean_offset_px")
    if not by:
        return []

    def px(i):
        return "-" if by[i] is None else f"{by[i]:.1f}"

    joints = " | ".join(f"{f} " + " ".join(px(i) for i in idx) for f, idx in LM.FINGERS.items())
    lines = [f"  median error by landmark, px (wrist | each finger from its base): {px(LM.WRIST)} | {joints}",
             f"  MediaPipe minus exact, mean over landmarks: dx {mean[0]:+.2f} px, dy {mean[1]:+.2f} px"]
    bias = summary.get("median_offset_palm_by_landmark")
    if bias:
        for j, way in enumerate(("along the hand (wrist to middle knuckle)", "across it (toward the index knuckle)")):
            def off(i):
                return "-" if bias[i] is None else f"{bias[i][j]:+.2f}"
            fingers = " | ".join(f"{f} " + " ".join(off(i) for i in idx) for f, idx in LM.FINGERS.items())
            lines.append(f"  MediaPipe minus exact, median {way}, palm sizes: {off(LM.WRIST)} | {fingers}")
    return lines
