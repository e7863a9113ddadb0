"""Looking at a dataset: a summary, a full consistency check, contact sheets and videos."""
from __future__ import annotations

import contextlib
import functools
import json
import os
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from dataengine import fileio
from dataengine.errors import UserError, only_replacing, suffix_said, writable_parent
from dataengine.geometry import angle_between, project
from dataengine.video import BT601_VUI, rgb_to_i420
from dataengine.shards import (Dataset, Sample, ShardReader, crc_problem, label_problem, read_manifest,
                               shard_mismatch, split_totals)
from schemas import landmarks as LM
from schemas import shard as S
from schemas.answer import parse_answer
from schemas.scene import Intrinsics


def dataset_path(path: str | Path) -> Path:
    """A dataset folder, a shard, or a folder's manifest.json (taken as its folder)."""
    p = Path(path)
    if not p.exists():
        raise UserError(f"{p}: no such file or folder")
    return p.parent if p.is_file() and p.name == S.MANIFEST else p


def open_dataset(path: str | Path, purpose: str | None = None) -> Dataset:
    """The dataset at `path`; with a `purpose` ("to score"), one with no samples is an error."""
    ds = Dataset(dataset_path(path))
    if purpose is not None and len(ds) == 0:
        ds.close()
        complete = (ds.manifest or {}).get("complete", True)
        raise UserError(f"{path}: the dataset has no samples {purpose}"
                        + ("" if complete else " (its run ended before the first was written)"))
    return ds


def summarize(path: str | Path) -> dict:
    """Counts and sizes from the manifest (or the shard) and the labels."""
    ds = open_dataset(path)
    tasks, splits, frames, scenes, rates = Counter(), Counter(), [], set(), Counter()
    try:
        for i in range(len(ds)):
            label = ds.label(i)
            tasks[label["task"]] += 1
            splits[label["split"]] += 1
            frames.append(label["num_frames"])
            scenes.add(label["scene_id"])
            rates[label["fps"]] += 1
    finally:
        ds.close()
    size = sum(p.stat().st_size for p in ds.shard_paths)
    return {"path": str(path), "format": f"{S.FORMAT} v{ds.version}", "samples": len(ds),
            "shards": len(ds.shard_paths), "tasks": dict(tasks), "splits": dict(splits), "scenes": len(scenes),
            "frames": int(sum(frames)), "mean_frames": float(np.mean(frames)) if frames else 0.0,
            "fps": sorted(rates), "bytes": size, "mb_per_sample": size / max(len(ds), 1) / 1e6,
            "config_hash": (ds.manifest or {}).get("config_hash"),
            "complete": None if ds.manifest is None else ds.manifest.get("complete", True)}


def motion_stats(path: str | Path, max_samples: int | None = None, progress: bool = False) -> dict:
    """How the hands move and where they pause, from the labels and the per-frame landmarks: the
    fingertip's mean speed along its path in each movement (the approach, each transfer), the
    movements' and pauses' durations, the approach's length, and at each pause the fingertip's and
    the wrist's distance from the pointing origin (the eye) and tau (fingertip to target). Each
    figure is its min, median and max (None for a dataset without samples)."""
    from dataengine.progress import progress_bar
    ds = open_dataset(path)
    n = len(ds) if max_samples is None else min(max_samples, len(ds))
    acc: dict[str, list[float]] = {key: [] for key in MOTION_FIGURES}
    try:
        with progress_bar("samples", progress) as bar:   # 16,000 samples take some minutes
            task = bar.add_task("reading the motion", total=n)
            for i in range(n):
                _add_motion(ds[i], acc)
                bar.advance(task)
    finally:
        ds.close()

    def spread(values: list[float]) -> dict | None:
        if not values:
            return None
        lo, med, hi = np.percentile(values, [0, 50, 100])
        return {"min": round(float(lo), 4), "median": round(float(med), 4), "max": round(float(hi), 4)}
    return {"samples": n, "movements": len(acc["speed_m_s"]), **{key: spread(v) for key, v in acc.items()}}


# motion_stats' figures (JSON keys) and how format_motion names them.
MOTION_FIGURES = {"speed_m_s": "fingertip speed, m/s", "movement_s": "movement, s", "pause_s": "pause, s",
                  "approach_m": "approach length, m", "pause_fingertip_to_eye_m": "at a pause: fingertip to eye, m",
                  "pause_wrist_to_eye_m": "at a pause: wrist to eye, m", "tau_m": "tau (fingertip to target), m"}


def _add_motion(s: Sample, acc: dict[str, list[float]]) -> None:
    """One sample's share of `motion_stats`."""
    fps, pauses = s.label["fps"], s.label["pauses"]
    tip = s.landmarks_cam[:, LM.INDEX_TIP].astype(np.float64)
    eye = np.array(s.label["pointing"]["origin"])
    # A movement runs from the last frame at rest (the first frame, for the approach) to the first
    # frame of the next pause.
    for a, b in [(0, pauses[0][0])] + [(pauses[j - 1][1] - 1, pauses[j][0]) for j in range(1, len(pauses))]:
        acc["speed_m_s"].append(float(np.linalg.norm(np.diff(tip[a:b + 1], axis=0), axis=1).sum()) / ((b - a) / fps))
        acc["movement_s"].append((b - a) / fps)
    acc["approach_m"].append(float(np.linalg.norm(tip[pauses[0][0]] - tip[0])))
    acc["pause_s"] += [(b - a) / fps for a, b in pauses]
    acc["pause_fingertip_to_eye_m"] += [float(np.linalg.norm(tip[a] - eye)) for a, _ in pauses]
    acc["pause_wrist_to_eye_m"] += [float(np.linalg.norm(s.landmarks_cam[a, LM.WRIST] - eye)) for a, _ in pauses]
    acc["tau_m"] += [float(t) for t in s.label["pointing"]["tau"]]


def format_motion(m: dict) -> str:
    lines = [f"  motion of {m['samples']} samples, {m['movements']} movements (min / median / max):"]
    for key, name in MOTION_FIGURES.items():
        v = m[key]
        lines.append(f"    {name}: " + ("-" if v is None else f"{v['min']:.3f} / {v['median']:.3f} / {v['max']:.3f}"))
    return "\n".join(lines)


# --- check -------------------------------------------------------------------------------------

def check_sample(sample: Sample) -> list[str]:
    """Everything a label promises, checked against the frames and the other messages."""
    problems = []
    label = sample.label
    where = f"sample {label.get('sample_index')}"
    problem = label_problem(label)   # (a sample read back was checked as it was read)
    if problem is not None:
        return [f"{where}: {problem}"]
    K = Intrinsics.from_dict(label["intrinsics"])
    F = label["num_frames"]
    # Video: every stored frame decodes, at the image size, opening on a keyframe.
    frames = None
    if sample.video or label["video_frames"]:
        try:
            frames = sample.frames()
        except Exception as e:   # a decoder error of any kind: said, and the rest is still checked
            problems.append(f"{where}: video does not decode ({str(e).removeprefix(sample.where + ': ')})")
    if frames is not None:
        if len(frames) != F or any(f.shape != (K.height, K.width, 3) for f in frames):
            problems.append(f"{where}: video gives {len(frames)} frames of {frames[0].shape if frames else None}, "
                            f"label says {F} of {K.height}x{K.width}")
        if [f for f, _ in sample.video] != label["video_frames"] or label["video_frames"][:1] != [0]:
            problems.append(f"{where}: stored video frames differ from the label's video_frames")
    depth = sample.depth()
    if depth.shape != (K.height, K.width):
        problems.append(f"{where}: depth is {depth.shape}, image is {K.height}x{K.width}")
    # Pauses and keyframes.
    pauses = label["pauses"]
    if len(pauses) != len(label["targets"]) or len(label["keyframes"]) != len(pauses):
        problems.append(f"{where}: {len(pauses)} pauses, {len(label['keyframes'])} keyframes for "
                        f"{len(label['targets'])} targets")
    for (a, b), k in zip(pauses, label["keyframes"]):
        if not (0 <= a <= k < b <= F):
            problems.append(f"{where}: keyframe {k} outside its pause [{a}, {b})")
        elif np.abs(sample.landmarks_cam[a:b] - sample.landmarks_cam[a]).max() > 1e-6:
            problems.append(f"{where}: the hand moves during the pause [{a}, {b})")
    if [k for k, _ in sample.keyframes] != label["keyframes"]:
        problems.append(f"{where}: keyframe images at {[k for k, _ in sample.keyframes]}, label says {label['keyframes']}")
    else:
        try:
            images = sample.keyframe_images()
        except UserError as e:
            problems.append(f"{where}: {str(e).removeprefix(sample.where + ': ')}")
            images = []
        for (k, _), img in zip(sample.keyframes, images):
            if img.shape != (K.height, K.width, 3):
                problems.append(f"{where}: keyframe image {k} is {img.shape}, image is {K.height}x{K.width}")
            elif frames is not None:
                err = np.abs(img.astype(np.float32) - frames[k].astype(np.float32)).mean() if k < len(frames) else 1e9
                if err > 6.0:
                    problems.append(f"{where}: keyframe image {k} differs from video frame {k} (mean |diff| {err:.1f})")
    # Landmarks: pixels are the projections of the 3D points.
    uv = project(sample.landmarks_cam.astype(np.float64), K)
    finite = np.isfinite(uv).all(axis=-1)
    if np.any(np.abs(uv[finite] - sample.landmarks_px[finite]) > 0.05):
        problems.append(f"{where}: landmark pixels do not match their 3D points")
    # Targets (the reader has checked each pixel is in its box): the 3D point on the pixel's ray at
    # the scene depth, the index ray through it.
    try:
        answer = parse_answer(label["answer"])
    except ValueError as e:
        problems.append(f"{where}: answer does not parse ({e})")
        answer = []
    if len(answer) != len(label["targets"]):
        problems.append(f"{where}: answer names {len(answer)} targets, label has {len(label['targets'])}")
    for t, (a, _) in zip(label["targets"], pauses):
        u, v = t["pixel"]
        p = np.asarray(t["point"])
        pu, pv = project(p, K)
        if abs(pu - u) > 0.05 or abs(pv - v) > 0.05:
            problems.append(f"{where}: target {t['order']} point does not project to its pixel")
        iu, iv = int(round(u)), int(round(v))
        z = depth[iv, iu] if 0 <= iv < depth.shape[0] and 0 <= iu < depth.shape[1] else 0.0
        if z > 0 and abs(z - p[2]) > max(0.02 * p[2], 0.005) and label["depth_metric"]:
            problems.append(f"{where}: target {t['order']} depth {p[2]:.3f} vs scene depth {z:.3f}")
        if not 0 <= a < F:
            continue   # (said above: a pause outside the frames)
        lm = sample.landmarks_cam[a].astype(np.float64)
        err = angle_between(lm[LM.INDEX_TIP] - lm[LM.INDEX_MCP], p - lm[LM.INDEX_MCP])
        if err > 0.5:
            problems.append(f"{where}: index ray misses target {t['order']} by {err:.2f} deg at its pause")
    return problems


INCOMPLETE = ("the last `gesdata generate` into it stopped before its --n (the samples on disk are whole; "
              "run the same command again to finish)")


def incomplete(folder: str | Path) -> str:
    """Why a dataset's manifest says it is not complete: a run writing it now, or one that stopped."""
    from dataengine.generation import running_writer
    pid = running_writer(folder)
    if pid is None:
        return INCOMPLETE
    return (f"a `gesdata generate` is writing it now{f' (pid {pid})' if pid else ''}; the samples listed so far "
            "are whole")


def check(path: str | Path, progress: bool = False) -> list[str]:
    """All problems found in a dataset folder or shard; empty means it is sound."""
    p = dataset_path(path)
    problems = []
    if p.is_dir():
        manifest = read_manifest(p)
        scenes_by_split: dict[str, set] = {}
        listed = set()    # (read_manifest refuses a shard or a sample listed twice)
        for sh in manifest["shards"]:
            f = p / sh["file"]
            listed.add(sh["file"])
            if sh["count"] != len(sh["samples"]):
                problems.append(f"{f}: the manifest says {sh['count']} samples and lists {len(sh['samples'])}")
            if not f.exists():
                problems.append(f"{f}: listed in the manifest but missing")
                continue
            if not f.is_file():
                problems.append(f"{f}: listed in the manifest as a shard, but not a file")
                continue
            if f.stat().st_size != sh["bytes"]:
                problems.append(f"{f}: {f.stat().st_size} bytes, manifest says {sh['bytes']} (truncated?)")
            problems += _check_shard(f, sh, scenes_by_split, manifest)
        for f in sorted(p.glob("*.mcap*")):
            if f.name not in listed:
                problems.append(f"{f}: not in the manifest (unfinished or stray shard)")
        totals = split_totals(manifest["shards"])
        for split in sorted(set(totals) | set(manifest.get("splits", {}))):
            said, found = manifest.get("splits", {}).get(split), totals.get(split)
            if said != found:
                problems.append(f"{p}: the manifest's {split} split says {said}, its shards add up to {found}")
        if manifest.get("complete") is False:
            problems.append(f"{p}: incomplete: {incomplete(p)}")
        problems += _check_config(p, manifest)
        both = scenes_by_split.get("train", set()) & scenes_by_split.get("val", set())
        if both:
            problems.append(f"{p}: scenes in both train and val: {sorted(both)[:5]}")
    else:
        problems += _check_shard(p, None, {})
    return problems


def _check_config(p: Path, manifest: dict) -> list[str]:
    """The manifest's config must be settings and give the manifest's config hash (what a resumed
    run compares): an edited one says what the dataset was made with untruly."""
    if "config" not in manifest:
        return [f"{p}: the manifest holds no config (the settings the dataset was made with)"]
    from dataengine.config import GenConfig
    try:
        cfg = GenConfig.from_dict(manifest["config"])
    except UserError as e:
        return [f"{p / S.MANIFEST}: {e}"]
    if cfg.hash() != manifest["config_hash"]:
        return [f"{p / S.MANIFEST}: its config gives config hash {cfg.hash()}, not its {manifest['config_hash']} "
                "(edited since the dataset was made?)"]
    return []


def _check_shard(path: Path, entry: dict | None, scenes_by_split: dict, manifest: dict | None = None
                 ) -> list[str]:
    try:
        reader = ShardReader(path)
    except UserError as e:
        return [str(e)]
    why = crc_problem(path)
    problems = [] if why is None else [f"{path}: {why}"]
    with reader:
        if entry is not None and (why := shard_mismatch(reader, entry, manifest["config_hash"])) is not None:
            problems.append(f"{path}: {why}")
        if manifest is not None and str(reader.version) != str(manifest["version"]):
            problems.append(f"{path}: a format v{reader.version} shard in a v{manifest['version']} dataset")
        for i in reader.sample_indices:
            try:
                sample = reader.read_index(i)
            except UserError as e:
                problems.append(str(e))
                continue
            problems += [f"{path.name}: {msg}" for msg in check_sample(sample)]
            if sample.label["config_hash"] != reader.config_hash:
                problems.append(f"{path.name}: sample {i} was made with config {sample.label['config_hash']}, "
                                f"its shard with {reader.config_hash}")
            if entry is not None and sample.label["split"] != entry["split"]:
                problems.append(f"{path.name}: sample {i} is {sample.label['split']} in a {entry['split']} shard")
            scenes_by_split.setdefault(sample.label["split"], set()).add(sample.label["scene_id"])
    return problems


# --- pictures ----------------------------------------------------------------------------------

_COLOURS = [(255, 216, 25), (25, 230, 255), (255, 76, 230), (100, 255, 76)]


def draw_overlay(img: np.ndarray, label: dict, px: np.ndarray | None, vis: np.ndarray | None,
                 upto: int | None = None, colour: tuple[int, int, int] | None = None) -> np.ndarray:
    """Targets (boxes, pointed pixels, order) and the hand skeleton drawn on an RGB image.

    `colour` draws the whole skeleton in one colour, to tell a second skeleton from the first.
    """
    out = img.copy()
    s = max(1, round(out.shape[1] / 640))
    for t in label["targets"][:upto]:
        c = _COLOURS[t["order"] % len(_COLOURS)]
        x0, y0, x1, y1 = map(int, t["box"])
        cv2.rectangle(out, (x0, y0), (x1, y1), c, s)
        u, v = map(int, map(round, t["pixel"]))
        cv2.drawMarker(out, (u, v), c, cv2.MARKER_CROSS, 10 * s, 2 * s)
        put_text(out, f"{t['order'] + 1} {t['label']}", (x0, max(12, y0 - 4)), c, 0.45 * s, s)
    if px is not None:
        ok = np.isfinite(px).all(axis=1) & (np.abs(px) < 1e5).all(axis=1)
        for a, b in LM.EDGES:
            if ok[a] and ok[b]:
                cv2.line(out, tuple(map(int, px[a])), tuple(map(int, px[b])), colour or (60, 255, 100), s, cv2.LINE_AA)
        for i in range(LM.COUNT):
            if ok[i]:
                dot = colour or ((255, 40, 40) if vis is None or vis[i] else (150, 150, 150))
                cv2.circle(out, tuple(map(int, px[i])), 2 * s, dot, -1, cv2.LINE_AA)
    return out


def caption(img: np.ndarray, lines: list[str], above: bool = True) -> np.ndarray:
    """The lines in a black strip above the picture (`above`), so they never hide what is in it (a
    hand near the top-left corner was under its sheet tile's caption); else over its top-left
    corner, at the picture's own size (video frames)."""
    if above:
        out = np.zeros((img.shape[0] + 18 * len(lines) + 6, *img.shape[1:]), img.dtype)
        out[out.shape[0] - img.shape[0]:] = img
    else:
        out = img.copy()
    for j, text in enumerate(lines):
        put_label(out, text, (6, 18 + 18 * j), (255, 255, 255))
    return out


def put_label(img: np.ndarray, text: str, org: tuple[int, int], colour, scale: float = 0.45,
              thickness: int = 1) -> None:
    """Text on a dark box, readable on any background. (A thick dark copy under the text does
    not work: OpenCV 5 spaces thick text wider, so the two copies drift apart.)"""
    put_text(img, text, org, colour, scale, thickness, box=True)


# Fonts for text that OpenCV's Hershey fonts cannot draw (they have ASCII alone, and drew every
# other character as "?": "tasse ? caf?"), tried in turn for one that has all of a text's
# characters: names Pillow finds among the system's fonts (Linux, macOS, Windows), then the
# DejaVu Sans inside matplotlib (a dependency: Latin, Greek, Cyrillic), then Pillow's own.
UNICODE_FONTS = ("DejaVuSans.ttf", "NotoSans-Regular.ttf", "NotoSansCJK-Regular.ttc", "NotoSansCJKsc-Regular.otf",
                 "wqy-microhei.ttc", "Arial Unicode.ttf", "msyh.ttc", "arialuni.ttf", "Arial.ttf", "arial.ttf")


@functools.lru_cache(maxsize=32)
def _fonts(px: int) -> tuple:
    import importlib.util
    from PIL import ImageFont
    found = []
    mpl = importlib.util.find_spec("matplotlib")      # a dependency, with DejaVu Sans inside
    bundled = ()
    if mpl is not None and mpl.origin:
        bundled = (str(Path(mpl.origin).parent / "mpl-data" / "fonts" / "ttf" / "DejaVuSans.ttf"),)
    for name in (*UNICODE_FONTS, *bundled):
        try:
            found.append(ImageFont.truetype(name, px))
        except OSError:
            pass
    return (*found, ImageFont.load_default(px))    # Pillow's own, whatever the system has (ASCII and little more)


@functools.lru_cache(maxsize=4096)
def _glyph(font, ch: str) -> bytes:
    from PIL import Image, ImageDraw
    size = 2 * font.size
    img = Image.new("L", (size, size))
    ImageDraw.Draw(img).text((0, 0), ch, font=font, fill=255)
    return img.tobytes()


def _has_glyphs(font, text: str) -> bool:
    """Whether `font` draws each character of `text` as itself, not as its missing-glyph box."""
    missing = _glyph(font, "\U0010fffd")     # a private-use code point: no font draws it
    return all(ch.isspace() or _glyph(font, ch) != missing for ch in set(text))


def unicode_font(text: str, px: int):
    """The first font that has every character of `text` (else the first one found)."""
    fonts = _fonts(px)
    return next((f for f in fonts if _has_glyphs(f, text)), fonts[0])


def put_text(img: np.ndarray, text: str, org: tuple[int, int], colour, scale: float = 0.45,
             thickness: int = 1, box: bool = False) -> None:
    """Text with its baseline starting at `org` (as cv2.putText), on a dark box with `box`.
    ASCII is drawn by OpenCV; any other text by Pillow in a font that has its characters, its box
    as tall as OpenCV's (lines 18 px apart must not cover each other). Line breaks and other
    control characters are spaces: a label is one line. `img` is uint8; one that is not RGB(A)
    (a grey picture) is drawn by OpenCV alone."""
    text = " ".join(text.split())
    x, y = org
    if text.isascii() or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] not in (3, 4):
        (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
        if box:
            cv2.rectangle(img, (x - 2, y - h - 3), (x + w + 2, y + base), (0, 0, 0), -1)
        cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thickness, cv2.LINE_AA)
        return
    from PIL import Image, ImageDraw
    (_, h), base = cv2.getTextSize("Ag", cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)   # the ASCII box's height
    font = unicode_font(text, max(8, round(27 * scale)))    # about OpenCV's letter heights
    left, top, right, bottom = font.getbbox(text, anchor="ls")
    bx0, by0, bx1, by1 = x - 2, y - h - 3, x + max(right, 0) + 2, y + base
    x0, y0 = max(0, min(bx0, x + left)), max(0, min(by0, y + top))
    x1, y1 = min(img.shape[1], max(bx1, x + right) + 1), min(img.shape[0], max(by1, y + bottom) + 1)
    if x1 <= x0 or y1 <= y0:
        return
    patch = Image.fromarray(np.ascontiguousarray(img[y0:y1, x0:x1, :3]))
    draw = ImageDraw.Draw(patch)
    if box:
        draw.rectangle((bx0 - x0, by0 - y0, bx1 - x0, by1 - y0), fill=(0, 0, 0))
    fill = tuple(int(c) for c in np.broadcast_to(np.asarray(colour).ravel()[:3], 3))   # 255, (r, g, b) or RGBA
    draw.text((x - x0, y - y0), text, font=font, fill=fill, anchor="ls",
              stroke_width=max(0, thickness - 1))
    img[y0:y1, x0:x1, :3] = np.asarray(patch)


def contact_sheet(path: str | Path, out: str | Path, max_samples: int = 12, tile_width: int = 480,
                  columns: int = 4) -> Path:
    """One tile per keyframe of the first samples, with landmarks and targets drawn."""
    check_sheet(out, max_samples)
    ds = open_dataset(path)
    tiles = []
    try:
        for i in range(min(max_samples, len(ds))):
            s = ds[i]
            for j, ((k, _), img) in enumerate(zip(s.keyframes, s.keyframe_images())):
                tile = draw_overlay(img, s.label, s.landmarks_px[k], s.visible[k], upto=j + 1)
                h = round(tile.shape[0] * tile_width / tile.shape[1])
                tile = cv2.resize(tile, (tile_width, h), interpolation=cv2.INTER_AREA)
                tiles.append(caption(tile, [f"#{s.label['sample_index']} {s.label['task']} ({s.label['hand']['side']}) "
                                             f"pause {j + 1}/{len(s.keyframes)}", s.label["instruction"]]))
    finally:
        ds.close()
    if not tiles:
        raise UserError(f"{path}: no samples to draw")
    return write_png(out, tile_grid(tiles, columns))


def tile_grid(tiles: list[np.ndarray], columns: int) -> np.ndarray:
    """Images of one width in rows of `columns`, shorter ones padded below, the last row with black."""
    h = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, h - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[r:r + columns]) for r in range(0, len(tiles), columns)]
    return np.vstack(rows)


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
VIDEO_SUFFIXES = (".mp4", ".mkv", ".mov")


def image_path(out: str | Path) -> Path:
    """`out` if a picture can be written there; else one clear error, before any work is done."""
    out = Path(out)
    if out.is_dir():
        raise UserError(f"{out}: is a folder; give an image file name (.png)")
    if out.suffix.lower() not in IMAGE_SUFFIXES:
        raise UserError(f"{out}: give an image file name ending in .png (or .jpg), not {suffix_said(out)}")
    return writable_parent(out, "the picture")


def check_sheet(out: str | Path, max_samples: int) -> None:
    """A contact sheet's arguments, before anything is read."""
    if max_samples < 1:
        raise UserError(f"--max-samples must be at least 1, got {max_samples}")
    image_path(out)


def video_path(out: str | Path) -> Path:
    """`out` if a video can be written there; else one clear error, before any work is done."""
    out = Path(out)
    if out.is_dir():
        raise UserError(f"{out}: is a folder; give a video file name ({' or '.join(VIDEO_SUFFIXES)})")
    if out.suffix.lower() not in VIDEO_SUFFIXES:
        raise UserError(f"{out}: give a video file name ending in {' or '.join(VIDEO_SUFFIXES)}")
    return writable_parent(out, "the video")


def write_png(out: str | Path, rgb: np.ndarray) -> Path:
    out = image_path(out)
    try:
        fileio.write_image(out, np.ascontiguousarray(rgb[:, :, ::-1]))
    except OSError as e:   # a full disk says so (cv2.imwrite said nothing, and printed libpng's line)
        raise UserError(f"{out}: cannot write ({e.strerror})") from None
    return out


# --- Foxglove -----------------------------------------------------------------------------------

# Depth shown in the layout's depth panel: these percentiles of the valid depth inside the samples'
# target boxes (what is pointed at, on the table), each end then 100 mm further out and rounded
# to 100 mm. Over all pixels, a room behind the table (3-7 m) took most of the colour map.
LAYOUT_DEPTH_PERCENTILES = (1.0, 99.0)


def foxglove_layout(depth_range_mm: tuple[int, int], video: bool = True) -> dict:
    """A Foxglove layout (Layouts > Import from file) that opens a shard meaningfully: the video
    with the landmark and target annotations, the keyframes with the same annotations, the depth
    mapped over `depth_range_mm` (Foxglove's own defaults for 16-bit depth, 0-10,000 in older
    versions and 0-65,535 in those with colour modes, show a tabletop near black; a RawImage has
    no field for a range) and the label. Without `video` (a --no-video dataset, whose video topic
    is empty) the keyframes take the video's place. The panels' other settings take Foxglove's
    defaults (it merges a partial panel config with them)."""
    lo, hi = depth_range_mm
    annotated = {"calibrationTopic": S.CALIBRATION, "annotations": {S.ANNOTATIONS: {"visible": True}}}
    pictures = ({"direction": "column", "splitPercentage": 65, "first": "Image!video", "second": "Image!keyframes"}
                if video else "Image!keyframes")
    return {
        "configById": {
            **({"Image!video": {"imageMode": {"imageTopic": S.VIDEO, **annotated}}} if video else {}),
            "Image!keyframes": {"imageMode": {"imageTopic": S.KEYFRAMES, **annotated}},
            "Image!depth": {"imageMode": {"imageTopic": S.DEPTH, "calibrationTopic": S.CALIBRATION,
                                          "minValue": lo, "maxValue": hi,
                                          "colorMode": "colormap", "colorMap": "turbo"}},
            "RawMessages!label": {"topicPath": S.LABEL, "diffEnabled": False, "diffMethod": "custom",
                                  "diffTopicPath": "", "showFullMessageForDiff": False},
        },
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {"direction": "row", "splitPercentage": 62, "first": pictures,
                   "second": {"direction": "column", "splitPercentage": 45,
                              "first": "Image!depth", "second": "RawMessages!label"}},
    }


def layout_path(out: str | Path) -> Path:
    """`out` if a layout can be written there; else one clear error, before anything is read. A
    file already there is replaced only if it is a layout: `--layout DATA/manifest.json` replaced
    the dataset's manifest, and the dataset no longer read."""
    out = Path(out)
    if out.is_dir():
        raise UserError(f"{out}: is a folder; give a layout file name ending in .json")
    if out.suffix.lower() != ".json":
        raise UserError(f"{out}: give a layout file name ending in .json, not {suffix_said(out)}")
    only_replacing(out, _is_layout, "a Foxglove layout")
    return writable_parent(out, "the layout")


def _is_layout(path: Path) -> bool:
    doc = fileio.json_there(path)
    return isinstance(doc, dict) and isinstance(doc.get("configById"), dict)


def write_layout(path: str | Path, out: str | Path, max_samples: int = 12) -> tuple[Path, tuple[int, int]]:
    """The Foxglove layout for this dataset, its depth range from the target boxes of up to
    `max_samples` samples spread over it: (the file written, the range in millimetres)."""
    out = layout_path(out)
    ds = open_dataset(path, "to lay out")
    depth, video = [], False
    try:
        for i in np.unique(np.linspace(0, len(ds) - 1, min(max_samples, len(ds))).round().astype(int)):
            s = ds[int(i)]
            video = video or bool(s.video)
            for t in s.label["targets"]:
                x0, y0, x1, y1 = (int(round(v)) for v in t["box"])
                box = s.depth_mm[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)]
                depth.append(box[box > 0])
    finally:
        ds.close()
    depth = np.concatenate(depth) if depth else np.zeros(0, np.uint16)
    if not depth.size:
        raise UserError(f"{path}: its samples have no valid depth in their target boxes to lay out")
    lo, hi = np.percentile(depth, LAYOUT_DEPTH_PERCENTILES)
    lo, hi = max(int((lo - 100) // 100 * 100), 0), int(-(-(hi + 100) // 100) * 100)
    try:
        fileio.write_atomic(out, (json.dumps(foxglove_layout((lo, hi), video), indent=2) + "\n").encode())
    except OSError as e:
        raise UserError(f"{out}: cannot write ({e.strerror or e})") from None
    return out, (lo, hi)


def write_video(path: str | Path, out: str | Path, index: int = 0, overlay: bool = True) -> Path:
    """One sample as an MP4 (H.264) at its own frame rate, with landmarks and targets drawn."""
    import av
    out = video_path(out)
    ds = open_dataset(path, "to make a video of")
    try:
        if not 0 <= index < len(ds):
            raise UserError(f"{path}: --sample {index} is not a sample position here (0..{len(ds) - 1})")
        s = ds[index]
    finally:
        ds.close()
    if not s.video:
        raise UserError(f"{path}: sample {index} has no video (the dataset was made with --no-video); "
                        "--sheet draws its keyframes")
    frames = s.frames()
    # Written under a hidden name and renamed when whole: a Ctrl-C left a playable video of the
    # first 32 of 120 frames at `out`, a SIGTERM one of 48 bytes. (FFmpeg picks the container by
    # the name's extension, so the temporary name keeps it.)
    part = out.with_name(f".{out.stem}.{os.getpid()}.partial{out.suffix}")
    try:   # FFmpeg opens the file at the first packet: any write error can come until the end
        out.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(part), "w") as container:
            stream = container.add_stream("libx264", rate=s.label["fps"])
            stream.width, stream.height = frames[0].shape[1], frames[0].shape[0]
            stream.pix_fmt = "yuv420p"
            stream.options = {"x264-params": BT601_VUI}   # converted as the engine does, and said so
            for k, img in enumerate(frames):
                if overlay:
                    upto = sum(1 for a, _ in s.label["pauses"] if a <= k)
                    img = draw_overlay(img, s.label, s.landmarks_px[k], s.visible[k], upto=upto)
                    img = caption(img, [f"{s.label['instruction']}   frame {k}"], above=False)
                for packet in stream.encode(av.VideoFrame.from_ndarray(rgb_to_i420(img), format="yuv420p")):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)
        os.replace(part, out)
    except (OSError, ValueError, av.error.FFmpegError) as e:
        raise UserError(f"{out}: cannot write ({e})") from None
    finally:
        with contextlib.suppress(OSError):   # never leave a cut-off video behind (there may be none)
            part.unlink()
    return out


def format_summary(summary: dict) -> str:
    lines = [f"{summary['path']}: {summary['samples']} samples in {summary['shards']} shard(s), {summary['format']}",
             f"  splits: {json.dumps(summary['splits'])}   scenes: {summary['scenes']}",
             f"  tasks: {json.dumps(summary['tasks'])}",
             f"  frames: {summary['frames']} ({summary['mean_frames']:.1f} per sample at "
             f"{' / '.join(f'{r:g}' for r in summary['fps']) or '-'} fps)",
             f"  size: {summary['bytes'] / 1e6:.1f} MB ({summary['mb_per_sample']:.2f} MB per sample)"]
    if summary.get("config_hash"):
        lines.append(f"  config hash: {summary['config_hash']}")
    if summary.get("complete") is False:
        lines.append(f"  incomplete: {incomplete(dataset_path(summary['path']))}")
    return "\n".join(lines)
