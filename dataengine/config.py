"""Generation settings: frozen dataclasses with defaults, overridable from a YAML/JSON file.

The config hash recorded in every label is the SHA-256 of the canonical JSON of the whole config,
so two datasets were made the same way exactly when their hashes agree.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

from dataengine import yamlfile
from dataengine.errors import UserError

TASKS = ("grab", "grab_and_move", "grab_sequence", "point")
# The most built-in scenes a run draws from, each one line of the manifest (10 million gave a
# 169 MB manifest and took 3.9 GB of memory for 2 samples; a billion ran out of memory).
MAX_SIM_SCENES = 100_000


@dataclass(frozen=True)
class TargetConfig:
    jitter: float = 0.25            # box-centre jitter, uniform within ±jitter × box size
    depth_window: int = 2           # robust depth: median over a (2r+1)² window
    depth_retries: int = 20         # resample the jitter this often when the pixel has no depth
    sequence_objects: tuple[int, int] = (2, 3)   # grab_sequence: objects before the place
    point_targets: tuple[int, int] = (1, 3)
    table_spots: bool = True        # a free spot on the table is the place when a scene has none


@dataclass(frozen=True)
class MotionConfig:
    """Pointing motion (paper: approach p_h = p_t - d(tau + k Delta), parabolic transfer)."""

    fps: int = 30
    tau: tuple[float, float] = (0.08, 0.22)            # fingertip-to-target distance at the pause (m)
    # Eye to fingertip at a pause at most (m), for a hand of scale 1 and scaled with it: an adult's
    # outstretched arm, pointing down at a table from the shoulder, puts the fingertip about
    # 0.75-0.8 m along the sight line. A target farther off is pointed at from there (its tau grows),
    # and an approach is shortened to fit within it: with no bound, 78 % of the keyframes on the
    # built-in scenes had the fingertip beyond 0.75 m from the eye, up to 1.15 m.
    max_reach: float = 0.78
    approach_length: tuple[float, float] = (0.12, 0.30)  # k Delta at the first frame (m); see max_reach
    approach_speed: tuple[float, float] = (0.35, 0.70)   # mean speed (m/s)
    transfer_speed: tuple[float, float] = (0.30, 0.60)
    duration_limits: tuple[float, float] = (0.35, 1.2)   # any single movement (s)
    pause: tuple[float, float] = (0.35, 0.80)             # s
    lift: bool = True                                     # parabolic lift during transfer
    lift_height: tuple[float, float] = (0.03, 0.10)      # h_max (m)
    # Where the person is: horizontal azimuth of the pointing origin around the targets, measured
    # in the table plane from the image's right (0°) toward the camera (90°), left (180°) and the
    # far side (270°). People stand beside the table, seen from the side by the camera (the
    # paper's right-side view); the camera's own side is left out: an arm from there fills the view.
    person_azimuth_deg: tuple[tuple[float, float], ...] = ((-50.0, 35.0), (145.0, 230.0))
    # Where the sight point is first drawn. The person then steps back along a sight line until the
    # drawn elbow is ELBOW_AHEAD before the eye (`Engine._plan`), so it ends farther and higher:
    # on the built-in scenes most plans step back, and the eye ends up to 0.85 m above the table.
    origin_distance: tuple[float, float] = (0.40, 0.75)  # horizontal, from the first target (m)
    origin_height: tuple[float, float] = (0.25, 0.50)    # above the table (m)
    roll_deg: tuple[float, float] = (-25.0, 60.0)        # wrist roll about the finger, + thumb up
    table_clearance: float = 0.012                        # hand must stay this far above the table
    min_camera_distance: float = 0.25   # every part of the hand and forearm (m)
    retries: int = 25


@dataclass(frozen=True)
class HandConfig:
    surface: str = "skin"       # "skin": smooth skinned mesh; "capsules": the bare primitives
    asset: str | None = None    # a rigged glTF hand (WebXR joint names) instead of the built-in one
    right_fraction: float = 0.7
    scale: tuple[float, float] = (0.85, 1.12)
    finger_length: tuple[float, float] = (0.92, 1.08)
    finger_width: tuple[float, float] = (0.88, 1.15)
    palm_width: tuple[float, float] = (0.92, 1.08)
    sleeve_probability: float = 0.75
    augment: bool = True        # False: one fixed hand appearance and shape (--no-hand-aug)


@dataclass(frozen=True)
class RenderConfig:
    video: bool = True          # False: keyframe images only (fast datasets for stage-1 training)
    video_codec: str = "h264"
    # x264 constant quantiser (lower = better, bigger). Constant QP skips CRF's per-frame
    # lookahead analysis: half the encode time of CRF 23 at the same PSNR (about 45 dB) here.
    qp: int = 21
    preset: str = "ultrafast"
    keyframe_jpeg_quality: int = 90
    feather: bool = True        # anti-aliased hand edges
    occlusion_margin: float = 0.005   # hand hidden where the scene is this much nearer (m)
    # Matching the camera (dataengine.composite.Look): optical blur (px), sensor noise estimated
    # from the scene, motion blur over this fraction of the frame time, contact shadow opacity.
    camera_blur: tuple[float, float] = (0.3, 0.8)
    match_noise: bool = True
    # A JPEG scene's own quality and chroma subsampling on the blocks the hand changes.
    match_compression: bool = True
    shutter: tuple[float, float] = (0.3, 0.7)
    shadow: tuple[float, float] = (0.15, 0.45)


@dataclass(frozen=True)
class ShardConfig:
    max_bytes: int = 256 * 1024 * 1024   # rotate shards at about this size
    val_fraction: float = 0.1            # of scenes, chosen by a stable hash of the scene id
    # A regular expression: scenes whose ids match it alike (its first group, else the whole
    # match) share a split, e.g. "\\d{9}" for ClearGrasp's opaque and transparent takes of one capture.
    split_group: str | None = None


@dataclass(frozen=True)
class GenConfig:
    tasks: tuple[str, ...] = TASKS
    # Where the label's 12-vectors come from (schemas/gesture.py): exact landmarks, landmarks with
    # detector-like noise, or MediaPipe run on the rendered keyframes (the paper's training data).
    keypoints: str = "gt"
    # With mediapipe: when it misses the hand on a keyframe, the sample draws a new gesture with
    # the same hand this many times in all before it is skipped. Skipping at once drops the hands
    # MediaPipe sees worst (dark skin, edge-on views) and skews the dataset's hands toward the rest.
    keypoint_attempts: int = 3
    # With mediapipe: 6 reads each keyframe's hand from six views of its crop and takes the median
    # (`keypoints.extract_keypoints`, three times the MediaPipe time); use the same at inference.
    keypoint_views: int = 1
    task_weights: tuple[float, ...] = (1.0, 2.0, 1.0, 1.0)
    sim_scenes: int = 300                # built-in scenes when no --scenes folder is given
    samples_per_scene_block: int = 16    # consecutive samples share a scene (worker cache)
    target: TargetConfig = field(default_factory=TargetConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    hand: HandConfig = field(default_factory=HandConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    shard: ShardConfig = field(default_factory=ShardConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str = "config") -> "GenConfig":
        """The config a `to_dict` (a manifest's "config") holds: defaults for what it leaves out,
        each value checked as a config file's is (not `validate`: its asset may be elsewhere)."""
        return _merge(cls(), d, where)

    def hash(self) -> str:
        d = self.to_dict()
        # Settings added after datasets were made leave the hash as it was while at their default,
        # so those datasets still resume.
        for section, key, default in ADDED_LATER:
            if d[section].get(key) == default:
                del d[section][key]
        blob = json.dumps(d, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def task_weight(self, task: str) -> float:
        return self.task_weights[TASKS.index(task)] if task in TASKS else 0.0


ADDED_LATER = (("shard", "split_group", None),)   # (section, setting, its default)


def _merge(obj, overrides: dict, where: str, path: str = ""):
    """A copy of dataclass `obj` with `overrides` applied, recursing into nested sections.
    Errors read "WHERE: section.key: problem"."""
    if not isinstance(overrides, dict):
        raise UserError(f"{where}: {path.rstrip('.') or 'settings'}: expected a mapping, "
                        f"got {type(overrides).__name__}")
    fields = {f.name: f for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in overrides.items():
        at = f"{where}: {path}{key}"
        if key not in fields:
            raise UserError(f"{at}: unknown setting (known{' in ' + path.rstrip('.') if path else ''}: "
                            f"{', '.join(sorted(fields))})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            changes[key] = _merge(current, value, where, f"{path}{key}.")
        elif isinstance(current, tuple):
            changes[key] = _list_like(current, value, at)
        elif isinstance(current, bool):
            if not isinstance(value, bool):
                raise UserError(f"{at}: expected true or false, got {value!r}")
            changes[key] = value
        elif isinstance(current, (int, float)):
            changes[key] = _number_like(current, value, at)
        elif current is None or isinstance(current, str):   # text, or a path that may be unset
            if not (isinstance(value, str) or (value is None and fields[key].type.endswith("None"))):
                raise UserError(f"{at}: expected text, got {value!r}")
            changes[key] = value
        else:
            changes[key] = value
    return dataclasses.replace(obj, **changes)


def _is_number(v) -> bool:
    """A finite number (YAML's .inf and .nan are floats that no setting can take; an integer too
    large for a float is no setting's either)."""
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _number_like(default: int | float, value, where: str) -> int | float:
    """`value` as the type of `default`: a finite number, and a whole one for a whole-number
    setting (29.97 for fps is refused, not cut to 29)."""
    if not _is_number(value):
        shown = repr(value) if len(repr(value)) <= 40 else repr(value)[:37] + "..."
        raise UserError(f"{where}: expected a finite number, got {shown}")
    if isinstance(default, int) and value != int(value):
        raise UserError(f"{where}: expected a whole number, got {value!r}")
    return type(default)(value)


def _list_like(default: tuple, value, where: str) -> tuple:
    """`value` as a tuple shaped like `default`: numbers where it has numbers (as many, and a
    range's low end first), text where it has text, pairs where it has pairs."""
    if not isinstance(value, (list, tuple)):
        raise UserError(f"{where}: expected a list, got {value!r}")
    if default and all(isinstance(d, tuple) for d in default):      # a list of ranges
        if not value:
            raise UserError(f"{where}: expected at least one [low, high] pair")
        return tuple(_list_like(default[0], v, f"{where}[{i}]") for i, v in enumerate(value))
    if default and all(isinstance(d, str) for d in default):         # a list of names
        if not all(isinstance(v, str) for v in value):
            raise UserError(f"{where}: expected a list of names, got {value!r}")
        return tuple(value)
    if len(value) != len(default) or not all(_is_number(v) for v in value):
        what = "[low, high] of finite numbers" if len(default) == 2 else f"a list of {len(default)} finite numbers"
        raise UserError(f"{where}: expected {what}, got {value!r}")
    out = tuple(_number_like(d, v, where) for d, v in zip(default, value))
    if len(out) == 2 and out[0] > out[1]:
        raise UserError(f"{where}: the low end {out[0]} is above the high end {out[1]}")
    return out


def load_config(path: str | Path | None = None, **overrides) -> GenConfig:
    """Defaults, then the file's settings (YAML or JSON), then keyword overrides."""
    cfg = GenConfig()
    if path is not None:
        p = Path(path)
        try:
            data = yamlfile.read_file(p)
            data = {} if data is None else data   # an empty file: the defaults
        except OSError as e:
            raise UserError(f"{p}: cannot read config ({e.strerror})") from None
        except UnicodeDecodeError:
            raise UserError(f"{p}: not a text file (a config is YAML or JSON)") from None
        except yamlfile.BadDocument as e:
            raise UserError(f"{p}: {e}") from None
        cfg = _absolute_asset(_merge(cfg, data, str(p)), p.parent)   # beside the file, as written there
        try:
            validate(cfg)
        except UserError as e:
            raise UserError(f"{p}: {e}") from None
    cfg = _absolute_asset(_merge(cfg, {k: v for k, v in overrides.items() if v is not None}, "options"), Path.cwd())
    # A task named twice (--tasks point --tasks point) is the task once: it gave another config
    # hash, so a resume with --tasks point was refused.
    cfg = dataclasses.replace(cfg, tasks=tuple(dict.fromkeys(cfg.tasks)))
    validate(cfg)
    return cfg


def _absolute_asset(cfg: GenConfig, base: Path) -> GenConfig:
    """A relative hand.asset taken from `base`, stored absolute: the same file then gives the same
    config hash however it was named (--hand-asset was made absolute, a config's path was not)."""
    asset = cfg.hand.asset
    if asset is None or not str(asset).strip() or Path(asset).is_absolute():   # '' is refused by validate
        return cfg
    return dataclasses.replace(cfg, hand=dataclasses.replace(cfg.hand, asset=str((base / asset).resolve())))


def validate(cfg: GenConfig) -> None:
    bad = [t for t in cfg.tasks if t not in TASKS]
    if bad:
        raise UserError(f"unknown task(s) {', '.join(bad)}; choose from {', '.join(TASKS)}")
    if not cfg.tasks:
        raise UserError("no tasks selected")
    if len(cfg.task_weights) != len(TASKS):
        raise UserError(f"task_weights needs {len(TASKS)} numbers, one per task in {TASKS}")
    if not 0 <= cfg.target.jitter < 0.5:
        raise UserError(f"target.jitter must be in [0, 0.5), got {cfg.target.jitter}")
    if not 0 <= cfg.shard.val_fraction < 1:
        raise UserError(f"shard.val_fraction must be in [0, 1), got {cfg.shard.val_fraction}")
    if cfg.shard.split_group is not None:
        try:
            re.compile(cfg.shard.split_group)
        except re.error as e:
            raise UserError(f"shard.split_group is not a regular expression ({e}): '{cfg.shard.split_group}'") from None
    from schemas.gesture import SOURCES
    if cfg.keypoints not in SOURCES:
        raise UserError(f"keypoints (--keypoints) must be one of {', '.join(SOURCES)}, got {cfg.keypoints!r}")
    if cfg.hand.asset is not None and not str(cfg.hand.asset).strip():   # it named the config's folder as the asset
        raise UserError("hand.asset is empty: give a glTF file (.glb or .gltf), or leave it out for the built-in hand")
    if cfg.hand.asset is not None:
        from dataengine.hand_asset import load_hand_asset
        load_hand_asset(cfg.hand.asset)  # one clear line now, not a failure in every worker
    if cfg.hand.surface not in ("skin", "capsules"):
        raise UserError(f"hand.surface must be skin or capsules, got {cfg.hand.surface!r}")
    from dataengine.keypoints import check_views
    check_views(cfg.keypoint_views, "keypoint_views")
    if cfg.keypoint_attempts < 1:
        raise UserError(f"keypoint_attempts must be at least 1, got {cfg.keypoint_attempts}")
    if cfg.motion.retries < 1:
        raise UserError(f"motion.retries must be at least 1, got {cfg.motion.retries}")
    if cfg.motion.fps <= 0:
        raise UserError(f"motion.fps must be positive, got {cfg.motion.fps}")
    if any(w < 0 for w in cfg.task_weights) or not any(cfg.task_weight(t) > 0 for t in cfg.tasks):
        raise UserError(f"task_weights must be >= 0 and give a selected task a weight above 0, got {cfg.task_weights}")
    if not 1 <= cfg.sim_scenes <= MAX_SIM_SCENES:
        raise UserError(f"sim_scenes (--sim-scenes) must be 1 to {MAX_SIM_SCENES:,} (each is listed in the manifest), "
                        f"got {cfg.sim_scenes}")
    _at_least(cfg, 1, "samples_per_scene_block", "target.depth_retries", "target.sequence_objects",
              "target.point_targets")
    _at_least(cfg, 0, "target.depth_window")
    _at_least(cfg, 0.0, "motion.tau", "motion.table_clearance", "motion.min_camera_distance", "motion.lift_height",
              "render.camera_blur")
    for key in ("render.shutter", "render.shadow"):   # fractions: of the frame time, an opacity
        if not all(0 <= v <= 1 for v in _get(cfg, key)):
            raise UserError(f"{key} must be in [0, 1], got {_get(cfg, key)}")
    _above(cfg, 0.0, "motion.approach_length", "motion.approach_speed", "motion.transfer_speed",
           "motion.duration_limits", "motion.pause", "motion.origin_distance", "hand.scale", "hand.finger_length",
           "hand.finger_width", "hand.palm_width")
    _above(cfg, 0.0, "motion.origin_height", "motion.min_camera_distance")
    # The drawn arm runs about 0.52 m behind the fingertip (at hand scale 1) and must end 10 cm in
    # front of the eye: with less reach than this no gesture fits, and every sample failed.
    _at_least(cfg, 0.7, "motion.max_reach")
    # Bounds past any camera, person or hand: a value in the wrong unit (centimetres for metres)
    # failed 500 sample indices later naming no setting, and fps 100000 or a 500-pixel camera
    # blur ran for many minutes without a sample.
    _at_most(cfg, 240, "motion.fps")
    _at_most(cfg, 10.0, "render.camera_blur", "motion.approach_speed", "motion.transfer_speed",
             "motion.duration_limits", "motion.pause")
    _at_most(cfg, 3.0, "motion.tau", "motion.max_reach", "motion.approach_length", "motion.origin_distance",
             "motion.origin_height", "motion.lift_height", "motion.min_camera_distance", "hand.scale",
             "hand.finger_length", "hand.finger_width", "hand.palm_width")
    _at_most(cfg, 0.5, "motion.table_clearance")
    # Draws a sample may take: with no bound, motion.retries 1e9 and a hand that fits nowhere ran
    # one sample for as long as it was let (a Ctrl-C waits for the sample in hand).
    _at_most(cfg, 1000, "motion.retries", "target.depth_retries", "keypoint_attempts")
    _at_most(cfg, 0.1, "render.occlusion_margin")       # metres: a hand 10 cm behind a surface is behind it
    _at_most(cfg, 50, "target.depth_window")            # pixels: a 101x101 median is no pixel's depth
    for key in ("hand.right_fraction", "hand.sleeve_probability"):
        if not 0 <= _get(cfg, key) <= 1:
            raise UserError(f"{key} must be in [0, 1], got {_get(cfg, key)}")
    r = cfg.render
    if r.video_codec != "h264":
        raise UserError(f"render.video_codec: only h264 is supported, got {r.video_codec!r}")
    if r.preset not in X264_PRESETS:
        raise UserError(f"render.preset must be one of {', '.join(X264_PRESETS)}, got {r.preset!r}")
    if not 0 <= r.qp <= 51:
        raise UserError(f"render.qp must be in 0..51 (x264's quantiser), got {r.qp}")
    if not 1 <= r.keyframe_jpeg_quality <= 100:
        raise UserError(f"render.keyframe_jpeg_quality must be in 1..100, got {r.keyframe_jpeg_quality}")
    if not r.occlusion_margin >= 0:
        raise UserError(f"render.occlusion_margin must be >= 0, got {r.occlusion_margin}")
    if cfg.shard.max_bytes <= 0:
        raise UserError(f"shard.max_bytes must be positive (a shard holds at least one sample), got {cfg.shard.max_bytes}")


X264_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow",
                "placebo")


def _get(cfg: GenConfig, key: str):
    obj = cfg
    for part in key.split("."):
        obj = getattr(obj, part)
    return obj


def _at_least(cfg: GenConfig, low, *keys: str) -> None:
    for key in keys:
        value = _get(cfg, key)
        if any(v < low for v in (value if isinstance(value, tuple) else (value,))):
            raise UserError(f"{key} must be at least {low}, got {value}")


def _at_most(cfg: GenConfig, high, *keys: str) -> None:
    for key in keys:
        value = _get(cfg, key)
        if any(not v <= high for v in (value if isinstance(value, tuple) else (value,))):
            raise UserError(f"{key} must be at most {high}, got {value}")


def _above(cfg: GenConfig, low, *keys: str) -> None:
    for key in keys:
        value = _get(cfg, key)
        if any(not v > low for v in (value if isinstance(value, tuple) else (value,))):
            raise UserError(f"{key} must be above {low}, got {value}")
