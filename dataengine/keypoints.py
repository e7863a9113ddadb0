"""Hand pose from video, the paper's Pose(·): MediaPipe's hand landmarker, offline.

MediaPipe is the optional `[handpose]` extra (README) and is imported only when a function here
runs it. We use the legacy `mp.solutions.hands` graph because the 0.10.21 wheels ship its models
inside (the Tasks API needs a separately downloaded .task file, and runs must be offline). Video
mode tracks the hand from frame to frame (the palm detector runs only when the track is lost);
static mode runs the detector on every image.

MediaPipe and MuJoCo's EGL renderer share a process: the CPU graph opens no GL context (the wheel
only links its own copy of libEGL). Rendering, detecting and rendering again in one process gives
the same frames (tests/test_keypoints.py); importing MediaPipe before or after MuJoCo makes no
difference (tried both, with a second renderer opened after MediaPipe ran).

Handedness: MediaPipe labels a hand as if the image were mirrored (a selfie camera). Our cameras do
not mirror, so a `KeypointTrack` holds the person's actual hand: MediaPipe's label swapped, unless
the frames are mirrored.
"""
from __future__ import annotations

import bisect
import collections
import json
import re
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from dataengine import fileio
from dataengine.errors import UserError, quiet_native_stderr
from dataengine.scenes import warn_once
from schemas import landmarks as LM

FILE_FORMAT = "gesvla-keypoints"   # what `gesdata keypoints` writes
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
INSTALL_HINT = ("MediaPipe (the [handpose] extra) is not installed: run `make handpose`, or see the "
                "README section 'Installing the [handpose] extra'")


# Why frames of other sizes are refused: a track has one width and height (its file too).
ONE_SIZE = "(frames of one video share one size; run images of other sizes on their own)"


class HandNotFound(UserError):
    """MediaPipe found no hand where one was needed. Inside `generate`: skip the sample, count it."""


def is_keypoints_file(path: str | Path) -> bool:
    """Whether the file at `path` is a keypoints file (`KeypointTrack.save`'s), which a new one may replace."""
    doc = fileio.json_there(path)
    return isinstance(doc, dict) and doc.get("format") == FILE_FORMAT


@dataclass
class KeypointTrack:
    """21 hand landmarks per frame (MediaPipe order), from MediaPipe or from a sample's exact hand.

    Frames without a hand have detected False and NaN landmarks, so frame indices always count
    the video's frames.
    """

    pixels: np.ndarray       # (F, 21, 2) float32, OpenCV pixels (u, v)
    rel_z: np.ndarray        # (F, 21) float32, MediaPipe's relative depth (wrist 0, image-width units); NaN for gt
    detected: np.ndarray     # (F,) bool
    handedness: np.ndarray   # (F,) "right" | "left" | "" : the person's hand
    score: np.ndarray        # (F,) float32, MediaPipe's handedness confidence (1 for gt, 0 without a hand)
    width: int
    height: int
    fps: float
    method: str              # "mediapipe" | "gt"
    origin: str = ""         # the file or sample it came from

    def __len__(self) -> int:
        return len(self.detected)

    @classmethod
    def from_sample(cls, sample) -> KeypointTrack:
        """The exact landmarks of a generated sample, every frame (hidden ones too: they are known)."""
        F = sample.label["num_frames"]
        K = sample.intrinsics
        return cls(sample.landmarks_px.astype(np.float32), np.full((F, LM.COUNT), np.nan, np.float32),
                   np.ones(F, bool), np.full(F, sample.label["hand"]["side"]), np.ones(F, np.float32),
                   K.width, K.height, float(sample.label["fps"]), "gt", f"sample {sample.label['sample_index']}")

    def to_dict(self) -> dict:
        def rows(a, nd):  # None where unknown (no hand; relative depth of exact landmarks)
            return [np.round(a[k].astype(np.float64), nd).tolist() if self.detected[k] and np.isfinite(a[k]).all()
                    else None for k in range(len(self))]
        return {"format": FILE_FORMAT, "version": 1, "method": self.method, "origin": self.origin,
                "width": self.width, "height": self.height, "fps": self.fps, "frames": len(self),
                "landmarks": list(LM.NAMES), "detected": self.detected.tolist(),
                "handedness": self.handedness.tolist(), "score": np.round(self.score.astype(np.float64), 4).tolist(),
                "pixels": rows(self.pixels, 2), "rel_z": rows(self.rel_z, 5)}

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        try:   # all or nothing: a full disk left half a file, and an earlier good one was lost
            fileio.write_atomic(path, json.dumps(self.to_dict(), separators=(",", ":")).encode())
        except OSError as e:
            raise UserError(f"{path}: cannot write ({e.strerror})") from None
        return path

    @classmethod
    def load(cls, path: str | Path) -> KeypointTrack:
        path = Path(path)
        try:
            d = json.loads(fileio.read_text(path))
            if d.get("format") != FILE_FORMAT:
                raise ValueError(f"format is {d.get('format')!r}, not {FILE_FORMAT!r}")
            if d.get("version") != 1:   # what to_dict writes; another is a file this code cannot read
                raise ValueError(f"version {d.get('version')!r}, not 1 (written by another gesdata?)")
            F = d["frames"]
            if not isinstance(F, int) or isinstance(F, bool) or F < 0:
                raise ValueError(f"frames is {F!r}, not a count")
            lengths = {k: len(d[k]) for k in ("detected", "handedness", "score", "pixels", "rel_z")}
            if any(n != F for n in lengths.values()):
                raise ValueError(f"{F} frames, but " + ", ".join(f"{n} {k}" for k, n in lengths.items() if n != F))
            if not all(isinstance(x, bool) for x in d["detected"]):
                raise ValueError("detected holds something other than true and false")
            if any(x and p is None for x, p in zip(d["detected"], d["pixels"])):
                raise ValueError("a frame marked detected has no pixels")
            fps = d["fps"]   # a number, as `frames` is a count: true had read as 1 fps, "30" as 30
            if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not MIN_FPS <= fps <= MAX_FPS:
                raise ValueError(f"fps {fps!r} is not a frame rate from {MIN_FPS:g} to {MAX_FPS:g}")
            for key in ("width", "height"):
                if not isinstance(d[key], int) or isinstance(d[key], bool) or d[key] < 1:
                    raise ValueError(f"{key} is {d[key]!r}, not a size in pixels")
            px = np.full((F, LM.COUNT, 2), np.nan, np.float32)
            z = np.full((F, LM.COUNT), np.nan, np.float32)
            for k in range(F):   # whole rows only: one landmark was spread over all 21 before
                for key, out, shape in (("pixels", px, (LM.COUNT, 2)), ("rel_z", z, (LM.COUNT,))):
                    if d[key][k] is None:
                        continue
                    with np.errstate(over="ignore"):     # 1e300 becomes inf, refused below
                        row = np.asarray(d[key][k], np.float32)
                    if row.shape != shape:
                        raise ValueError(f"frame {k}'s {key} has shape {list(row.shape)}, not {list(shape)} "
                                         f"({LM.COUNT} landmarks)")
                    if key == "pixels" and d["detected"][k] and not np.isfinite(row).all():   # NaN, 1e300
                        raise ValueError(f"frame {k} is marked detected but its pixels are not all numbers")
                    out[k] = row
            return cls(px, z, np.array(d["detected"], bool), np.array(d["handedness"]),
                       np.array(d["score"], np.float32), int(d["width"]), int(d["height"]), float(d["fps"]),
                       d["method"], d.get("origin", str(path)))
        except OSError as e:
            raise UserError(f"{path}: cannot read ({e.strerror})") from None
        except RecursionError:
            raise UserError(f"{path}: not a keypoints file written by `gesdata keypoints` (nested too deeply "
                            "to read)") from None
        except (ValueError, KeyError, TypeError, IndexError, AttributeError) as e:
            raise UserError(f"{path}: not a keypoints file written by `gesdata keypoints` ({e})") from None


# --- MediaPipe ---------------------------------------------------------------------------------


def _solutions():
    try:
        from mediapipe.python.solutions import hands
    except ImportError:
        raise UserError(INSTALL_HINT) from None
    return hands


def require_mediapipe() -> None:
    """A UserError with the install hint unless MediaPipe imports."""
    _solutions()


def mediapipe_available() -> bool:
    try:
        require_mediapipe()
    except UserError:
        return False
    return True


@lru_cache(maxsize=4)
def _hands(static: bool, model_complexity: int, min_detection: float, min_tracking: float):
    """One MediaPipe graph per setting and process: building one costs ~0.3 s, `reset` a few ms.

    One hand: a pointing gesture is made with one, and a second would only add false detections.
    The graph starts its models in its own threads after the constructor returns, and they print
    as they start: a first image, blank, waits for that while the notices are silenced.
    """
    hands = _solutions()
    with quiet_native_stderr():
        graph = hands.Hands(static_image_mode=static, max_num_hands=1, model_complexity=model_complexity,
                            min_detection_confidence=min_detection, min_tracking_confidence=min_tracking)
        graph.process(_BLANK)
    return graph


_BLANK = np.zeros((64, 64, 3), np.uint8)


def _restart(graph) -> None:
    """A new video: no track carried over from the last one. `reset` restarts the graph, whose
    models print again as they start, after it returns (while a video's first frame decoded,
    `gesdata keypoints` printed two TFLite notices): a blank image waits for them, silenced,
    and being without a hand it starts no track either."""
    with quiet_native_stderr():
        graph.reset()
        graph.process(_BLANK)


_SWAP = {"Left": "right", "Right": "left"}
_SAME = {"Left": "left", "Right": "right"}


# Zoom tiles: none for a frame under MIN_TILE pixels on its short side (a hand in it is too small
# for MediaPipe whatever the zoom), at most MAX_TILES (a 4000x2 frame took 2001 passes a frame).
MIN_TILE, MAX_TILES = 64, 12


def zoom_boxes(width: int, height: int, last: np.ndarray | None = None) -> list[tuple[int, int, int]]:
    """Square crops (x0, y0, side) to look closer at when the whole frame shows no hand: around
    where the hand was last seen (three hand sizes, at least 160 px), then tiles of the short
    side across the frame (three for 16:9), overlapping; past 11:1, MAX_TILES with gaps between."""
    short = min(width, height)
    boxes = []
    if last is not None and np.isfinite(last).all():
        boxes.append(refine_box(width, height, last, centre=last.mean(axis=0)))
    if short < MIN_TILE:
        return boxes
    n = min(int(np.ceil(max(width, height) / short)) + 1, MAX_TILES) if width != height else 1
    for t in np.linspace(0, max(width, height) - short, n).round().astype(int):
        boxes.append((int(t), 0, short) if width >= height else (0, int(t), short))
    return boxes


def refine_box(width: int, height: int, hand: np.ndarray, centre=None) -> tuple[int, int, int]:
    """The square crop (x0, y0, side) to look again at a hand: three hand sizes (at least 160 px,
    at most the short side) around `centre` (default: the middle of its landmarks' box), inside
    the image. Also the first of the `zoom_boxes`, around the last hand seen."""
    side = int(np.clip(3 * LM.hand_size(hand), 160, min(width, height)))
    cx, cy = (hand.min(axis=0) + hand.max(axis=0)) / 2 if centre is None else centre
    return int(np.clip(cx - side / 2, 0, width - side)), int(np.clip(cy - side / 2, 0, height - side)), side


# More views of a hand's crop for `views=6` in `extract_keypoints` (mirrored?, degrees turned):
# mirrored, turned 12 degrees either way, and both. With the crop as read, six views.
EXTRA_VIEWS = ((True, 0.0), (False, 12.0), (False, -12.0), (True, 12.0), (True, -12.0))


def check_views(views: int, name: str = "--views") -> None:
    """The views `extract_keypoints` reads a hand from: 1, or 6 with `EXTRA_VIEWS`."""
    if views not in (1, 1 + len(EXTRA_VIEWS)):
        raise UserError(f"{name} must be 1 or {1 + len(EXTRA_VIEWS)}, got {views}")


def read_view(graph, img: np.ndarray, box: tuple[int, int, int], mirror: bool, degrees: float
              ) -> tuple[np.ndarray, np.ndarray] | None:
    """MediaPipe on the square crop `box` (x0, y0, side) of `img`, mirrored left to right and/or
    turned by `degrees` about its centre; the landmarks mapped back to frame pixels (21, 2) and
    MediaPipe's z in the crop's pixels (21,), or None without a hand.

    MediaPipe's normalised x times the width is a column index (pixel centres on integers, as in
    OpenCV), so mirroring maps x to side - 1 - x: with side - x, the mirrored view read 1.0-1.1 px
    right of the same hand unmirrored (median over 970 rendered keyframes, seeds 5 and 7).
    """
    x0, y0, s = box
    view = img[y0:y0 + s, x0:x0 + s]
    if mirror:
        view = view[:, ::-1]
    turn = cv2.getRotationMatrix2D((s / 2, s / 2), degrees, 1.0)
    view = (cv2.warpAffine(view, turn, (s, s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            if degrees else np.ascontiguousarray(view))
    with quiet_native_stderr():
        found = _first_hand(graph.process(view))
    if found is None:
        return None
    p = _frame_pixels(found[0], (0, 0, s, s))
    if degrees:
        back = cv2.invertAffineTransform(turn)
        p = p @ back[:, :2].T + back[:, 2]
    if mirror:
        p[:, 0] = s - 1 - p[:, 0]
    return p + (x0, y0), np.array([q.z for q in found[0]]) * s


def _frame_pixels(landmarks, box) -> np.ndarray:
    """MediaPipe's normalised landmarks of a crop box (x0, y0, w, h) as (21, 2) frame pixels."""
    x0, y0, bw, bh = box
    return np.array([(x0 + p.x * bw, y0 + p.y * bh) for p in landmarks], np.float64)


def _first_hand(result):
    return (result.multi_hand_landmarks[0].landmark, result.multi_handedness[0].classification[0]) \
        if result.multi_hand_landmarks else None


def extract_keypoints(frames: Iterable[np.ndarray | None], *, static: bool = False, fps: float = 30.0,
                      mirrored: bool = False, model_complexity: int = 1, min_detection: float = 0.5,
                      min_tracking: float = 0.5, zoom: bool = True, refine: bool | None = None,
                      views: int = 1, origin: str = "") -> KeypointTrack:
    """MediaPipe's 21 landmarks on each RGB frame (uint8, H x W x 3).

    Frames are consumed one at a time, so a long video never sits in memory. `None` stands for a
    frame that could not be decoded: it keeps its index and counts as no hand. Video mode
    (`static=False`) tracks the hand across frames; static mode treats each frame on its own.

    `zoom`: MediaPipe's palm detector sees the whole frame letterboxed to 192x192, where a hand at
    arm's length from a table camera is some 25 pixels and often missed. When the whole frame
    gives no hand, the detector looks again at square crops (`zoom_boxes`: in video mode around
    the last hand, then tiles of the short side), and the first crop with a hand gives the
    frame's landmarks.
    On 360 rendered keyframes (README, "Hand pose"): 69 % found without zoom, 91 % with.

    `refine`: the landmark model reads the hand from a box the palm detector drew on that same
    192x192 view, so a hand found on the whole frame gets a coarse box. Refining looks again at a
    crop of three hand sizes around the landmarks found (`refine_box`) and keeps what it finds
    there. It costs a second MediaPipe pass per detected frame. On by default in static mode; off
    by default in video mode, where tracking already draws the box from the last frame's landmarks
    (on 12 generated videos: 11.3 -> 10.9 px for twice the time).

    `views=6`: test-time augmentation, as pose estimators' "flip test" does. The crop of three
    hand sizes around the landmarks found is read five more times (`EXTRA_VIEWS`: mirrored,
    turned 12 degrees either way, and both), and each landmark is the median of the views that
    find the hand (the handedness stays the first view's). Each view is a MediaPipe pass, so a
    detected frame costs up to five more. 1 (the default): the landmarks as found.
    """
    check_views(views)
    hands = _hands(static, model_complexity, min_detection, min_tracking)
    refine = static if refine is None else refine
    closer = _hands(True, model_complexity, min_detection, min_tracking) if zoom or refine or views > 1 else None
    if not static:
        _restart(hands)
    names = _SAME if mirrored else _SWAP
    px, z, det, side, score = [], [], [], [], []
    width = height = None
    last = None
    for k, img in enumerate(frames):
        found = None
        if img is not None:
            if width is None:
                height, width = img.shape[:2]
            if img.ndim != 3 or img.shape[2] != 3:
                raise UserError(f"{origin or 'frames'}: frame {k} is not RGB (shape {img.shape})")
            if img.shape[:2] != (height, width):
                raise UserError(f"{origin or 'frames'}: frame {k} is {img.shape[1]}x{img.shape[0]} but the first "
                                f"is {width}x{height} {ONE_SIZE}")
            img = np.ascontiguousarray(img, dtype=np.uint8)
            with quiet_native_stderr():
                found = _first_hand(hands.process(img))
            box = (0, 0, width, height)
            if found is None and zoom:
                # Static: nothing from the image before, so an image reads the same whatever its neighbours.
                for x0, y0, s in zoom_boxes(width, height, None if static else last):
                    with quiet_native_stderr():
                        found = _first_hand(closer.process(np.ascontiguousarray(img[y0:y0 + s, x0:x0 + s])))
                    if found is not None:
                        box = (x0, y0, s, s)
                        break
            if found is not None and refine:
                rx0, ry0, s = refine_box(width, height, _frame_pixels(found[0], box))
                with quiet_native_stderr():
                    again = _first_hand(closer.process(np.ascontiguousarray(img[ry0:ry0 + s, rx0:rx0 + s])))
                if again is not None:
                    found, box = again, (rx0, ry0, s, s)
        if found is None:
            px.append(np.full((LM.COUNT, 2), np.nan))
            z.append(np.full(LM.COUNT, np.nan))
            det.append(False)
            side.append("")
            score.append(0.0)
            continue
        lm, cls = found
        last = _frame_pixels(lm, box)
        rel_z = np.array([p.z * box[2] for p in lm])      # MediaPipe's z is in units of its image's width
        if views > 1:
            around = refine_box(width, height, last)
            seen = [(last, rel_z)] + [v for v in (read_view(closer, img, around, m, d) for m, d in EXTRA_VIEWS)
                                      if v is not None]
            last = np.median([p for p, _ in seen], axis=0)
            rel_z = np.median([q for _, q in seen], axis=0)
        px.append(last)
        z.append(rel_z / width)
        det.append(True)
        side.append(names.get(cls.label, ""))
        score.append(cls.score)
    if width is None:
        raise UserError(f"{origin or 'frames'}: " + (f"none of its {len(det)} frames could be read" if det
                                                     else "has no frames"))
    return KeypointTrack(np.array(px, np.float32), np.array(z, np.float32), np.array(det, bool),
                         np.array(side, dtype="<U5"), np.array(score, np.float32), width, height, float(fps),
                         "mediapipe", origin)


# --- reading videos and frame folders ----------------------------------------------------------

def read_frames(path: str | Path, fps: float | None = None) -> tuple[Iterator[np.ndarray | None], float, bool]:
    """RGB frames of a video file, an image folder (in name order, numbers by value) or one image.

    Returns (frames, fps, is_video): a folder is a video's frames at `fps` (default 30); a single
    image is not a video (its `fps` only fills the field); a video has its own rate, whatever
    `fps` says, but for a raw stream (an .h264 file), which keeps no timestamps: there `fps` wins,
    then the rate its header gives, then FFmpeg's 25 with a warning. A frame that does not decode
    is yielded as None, so the rest of the video still counts; a file that cannot be opened at all
    is a `UserError`.
    """
    check_fps(fps)
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such file or folder")
    if path.is_dir():
        files = sorted((p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=_name_order)
        if not files:
            raise UserError(f"{path}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
        return _images(files), fps or 30.0, True
    if path.suffix.lower() in IMAGE_SUFFIXES:
        try:   # decoded once, here (it was decoded to check it, then again to be read)
            img = fileio.read_image(path, cv2.IMREAD_COLOR)
        except OSError as e:
            raise UserError(f"{path}: cannot read ({e.strerror})") from None
        except fileio.BadImage as e:
            raise UserError(f"{path}: {e}") from None
        return iter([img[:, :, ::-1]]), fps or 30.0, False
    frames, rate, raw, close = _video(path)   # warnings once, though `gesdata keyframes` reads a video twice
    if raw is not None and fps is not None:   # an encoder writes a rate into its header even when not told one
        rate = fps
    elif raw is not None and rate is None:
        rate = FFMPEG_DEFAULT_FPS
        warn_once(f"{path}: a raw {raw} stream keeps no timestamps and its header no frame rate: read at "
                  f"{rate:g} fps, FFmpeg's default; give --fps if it was filmed at another")
    elif fps is not None and fps != rate:
        warn_once(f"{path}: a video plays at its own rate, {rate:g} fps (--fps is for frame folders, images and "
                  "raw streams)")
    if not MIN_FPS <= rate <= MAX_FPS:   # what --fps may be, and a keypoints file's fps
        close()   # the generator never ran, so its `with container` would not close the file
        raise UserError(f"{path}: plays at {rate:g} fps; videos are read from {MIN_FPS:g} to {MAX_FPS:g} fps"
                        + (" (give --fps for a raw stream)" if raw is not None else ""))
    return frames, rate, True


MIN_FPS, MAX_FPS = 1.0, 1000.0   # a pause is 0.2 s or more: below 1 fps there is no motion to read


def check_fps(fps: float | None) -> None:
    """A frame rate given for frames that carry none: None (the default) or a camera's rate."""
    if fps is not None and not MIN_FPS <= fps <= MAX_FPS:   # NaN and inf fail too
        raise UserError(f"--fps must be a frame rate from {MIN_FPS:g} to {MAX_FPS:g}, got {fps:.12g}")


def _name_order(path: Path) -> tuple:
    """Numbers in a name compare by value, so ffmpeg's %d frames (1.png ... 10.png) keep their
    order; the name itself breaks ties (01.png, 1.png). Too small a need for the natsort package."""
    parts = re.split(r"(\d+)", path.name)
    return [int(t) if t.isdecimal() else t for t in parts], path.name


def _images(files: list[Path]) -> Iterator[np.ndarray | None]:
    first = None
    for f in files:
        try:
            img = fileio.read_image(f, cv2.IMREAD_COLOR)
        except (OSError, fileio.BadImage) as e:   # once, though `gesdata keyframes` reads a folder twice
            why = e.strerror if isinstance(e, OSError) else str(e)
            warn_once(f"{f}: {why}; counted as a frame without a hand")
            yield None
            continue
        first = first or (f, img.shape)
        if img.shape != first[1]:       # named here: `extract_keypoints` sees only arrays
            (h, w, _), (fh, fw, _) = img.shape, first[1]
            raise UserError(f"{f}: is {w}x{h} but the folder's first image {first[0].name} is {fw}x{fh} {ONE_SIZE}")
        yield img[:, :, ::-1]


REORDER_WINDOW = 16   # decoded frames held to tell display times from decode-order ones (H.264's DPB holds 16)
DAMAGED = object()    # in place of the frame a damaged packet did not give
AVFMT_NOTIMESTAMPS = 0x80   # FFmpeg's flag for the demuxers of bare streams (.h264, .hevc, .mjpeg, ...)
FFMPEG_DEFAULT_FPS = 25.0   # what FFmpeg assumes for such a stream whose header gives no rate


def _video(path: Path) -> tuple[Iterator[np.ndarray | None], float | None, str | None, Callable[[], None]]:
    """The frames of a video file, its rate, for a raw stream (no container, so no timestamps)
    its codec's name (else None), and what closes the file when the frames are not read; a raw
    stream's rate is its header's, None where it gives none."""
    import av
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: cannot decode as a video ({e})") from None
    if not container.streams.video:    # audio only, or nothing (an mp4 written without frames keeps no stream)
        has = " and ".join(sorted({s.type for s in container.streams}))
        container.close()
        raise UserError(f"{path}: has no video stream ({'only ' + has if has else 'no streams at all'})")
    stream = container.streams.video[0]
    if int(container.format.flags) & AVFMT_NOTIMESTAMPS:   # a raw stream: its header's rate, if it has one
        raw, header = stream.codec_context.name.upper(), stream.codec_context.framerate
        fps = float(header) if header else None
    else:
        raw, fps = None, float(stream.average_rate or stream.guessed_rate or 30)
    # Frame k is the k-th presentation time among the stream's packets: a damaged packet may raise,
    # or decode to nothing without a word (6 of 16 in a review helper's file), so counting decoded
    # frames slid every later one early; a packet keeps its timestamp whatever its data. Ranking
    # packets, not times at a guessed rate, keeps variable-rate video whole. Frames lost to damage
    # are None, in their place. A decoder gives frames in display order, so a decoded time that goes
    # back says the container's times are not display times (AVI's count packets in decode order,
    # which B-frames reorder, and x264 may start them late): frames go out REORDER_WINDOW behind
    # the decoder, so that such a time is seen before the frames it would misplace, and from then
    # on the file's frames are counted as they come, a damaged packet's None where it failed.

    def frames():
        bad, lost, k, untimed, ends = 0, 0, 0, 0, None
        times: list[int] = []    # the packets' pts so far, sorted (untimed: those with data and no pts)
        held: collections.deque = collections.deque()   # decoded frames (DAMAGED: a packet that failed)
        timed, last = True, None  # timed: whether the decoded frames' pts are display times

        def place(f):
            nonlocal k, lost
            if f is DAMAGED:      # ranking by times finds the gap it left; counting cannot
                if not timed:
                    yield None
                    k, lost = k + 1, lost + 1
                return
            at = bisect.bisect_left(times, f.pts) if timed and f.pts is not None else k
            while k < at:
                yield None
                k, lost = k + 1, lost + 1
            yield f.to_ndarray(format="rgb24")
            k += 1

        with container:
            for packet in container.demux(stream):
                # An edit list's cut-off packets come flagged discard: decoded for the frames
                # after them, never shown (a trim from mid-GOP read as 6 lost frames, then late).
                if packet.pts is not None and not packet.is_discard:
                    bisect.insort(times, packet.pts)
                    end = packet.pts + (packet.duration or 0)      # where the demuxer knows how long it shows
                    ends = end if ends is None else max(ends, end)
                elif packet.pts is None and packet.size:
                    untimed += 1
                try:
                    decoded = packet.decode()
                except av.error.FFmpegError:
                    bad += 1
                    decoded = [DAMAGED]
                for f in decoded:
                    if f is not DAMAGED and f.pts is None:    # a raw stream's: none to rank by
                        timed = False
                    elif f is not DAMAGED:
                        if last is not None and f.pts <= last:
                            timed = False
                        last = f.pts
                    held.append(f)
                    if len(held) > REORDER_WINDOW:
                        yield from place(held.popleft())
            while held:
                yield from place(held.popleft())
            # A file cut short lacks the last packets, which its container's index still counts
            # (an mp4 written with the index first): those frames are lost too, not absent. Not
            # past the stream's duration, which an edit list (a trim without re-encoding) shortens
            # while the index keeps counting every sample.
            in_file = len(times) + untimed
            dropped = max(in_file - k, 0) if not timed else 0   # silently, in a file counted as it comes
            listed, claim = in_file, ""
            if stream.frames and stream.duration and stream.time_base:
                listed = max(listed, min(stream.frames, round(float(stream.duration * stream.time_base) * fps)))
                claim = f"its container lists {listed} frames"
            elif times and stream.time_base and (lasts := _matroska_end(container, stream, fps)) is not None:
                # Matroska and WebM count no frames, but keep the track's length, which a cut file keeps
                # too. FFmpeg writes it as the time the track ends (a track from 0.5 s of 2.5 s: 2.5 s);
                # taken as that or as a length, whichever leaves less missing. The last packet shows
                # for its own duration where the demuxer gives one, else a frame time (so a complete
                # WebM whose last frame is held for more than 2.5 frame times still reads as cut short).
                tb = float(stream.time_base)
                shown_to = max(ends * tb, times[-1] * tb + 1 / fps)
                gap = lasts - max(shown_to, shown_to - times[0] * tb)
                if 1.5 / fps < gap <= MAX_MISSING_S:   # more than a frame's rounding; not a tag past belief
                    listed = in_file + round(gap * fps)
                    claim = f"its container says the video runs to {lasts:.2f} s (about {listed} frames)"
            while k < listed:
                yield None
                k, lost = k + 1, lost + 1
        if bad or lost:   # once, though `gesdata keyframes` reads a video twice (keypoints, image motion)
            short = f" (cut short? {claim}, {in_file} are in the file)" if listed > in_file else ""
            notes = []
            if not timed and bad:
                notes.append("the file keeps no display times (decode order), so frames near a damaged packet may "
                             "sit a few frames off")
            if dropped:
                notes.append(f"the {dropped} frame(s) the decoder dropped without an error are padded at the end: "
                             f"frames after the damage may sit up to {dropped} early")
            warn_once(f"{path}: {bad} damaged packet(s), {lost} frame(s) lost{short}; those count as frames "
                      f"without a hand, {'at the end' if 0 < dropped == lost else 'in their place'}"
                      + "".join(f"; {n}" for n in notes))
    return frames(), fps, raw, container.close


MAX_MISSING_S = 3600.0   # a cut file missing more than an hour after its last packet is not believed
_DURATION_TAG = re.compile(r"(\d+):([0-5]\d):([0-5]\d(?:\.\d+)?)")


def _matroska_end(container, stream, fps: float) -> float | None:
    """When a Matroska or WebM track ends, in seconds, from its DURATION tag ("HH:MM:SS.nnnnnnnnn",
    as FFmpeg and mkvmerge write it), or None: another container (a tag copied from a source file
    says nothing of this one), no such tag, one that does not read as a time, or one past the
    segment's own duration by more than a frame (a stale tag)."""
    if "matroska" not in container.format.name:
        return None
    m = _DURATION_TAG.fullmatch(str(stream.metadata.get("DURATION", "")).strip())
    if m is None:
        return None
    lasts = int(m[1]) * 3600 + int(m[2]) * 60 + float(m[3])
    segment = ((container.start_time or 0) + (container.duration or 0)) / 1e6   # microseconds
    return lasts if 0 < lasts <= segment + 1 / fps else None


def keypoints_from_path(path: str | Path, static: bool | None = None, fps: float | None = None, **options
                        ) -> KeypointTrack:
    """`extract_keypoints` on a video, a frame folder or an image; a file without any hand is an error.

    Video mode for videos and frame folders, static for a single image, unless `static` says.
    `fps`: a frame folder's rate (`read_frames`).
    """
    frames, fps, is_video = read_frames(path, fps)
    track = extract_keypoints(frames, static=not is_video if static is None else static, fps=fps,
                              origin=str(path), **options)
    if not track.detected.any():
        raise HandNotFound(f"{path}: MediaPipe finds no hand in any of its {len(track)} frame(s)")
    return track
