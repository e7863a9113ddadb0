"""Real RGB-D scene ingestion: find the scenes in a folder (`discover`), read one (`load_scene`).

A user's captures will differ from every set we tried, so what is accepted is written down as
rules: folder layouts, file names, intrinsics dialects and depth encodings in
schemas/SCENE_LAYOUT.md, the candidates and intrinsics file formats in
schemas/scene_layout.schema.json. Whatever cannot be used is said in one line that names the file:
`discover` returns one warning per thing it skips, `load_scene` raises `SceneError`.

`write_scene` writes the generic layout, so exported sim scenes and real ones load the same way.
"""
from __future__ import annotations

import os

# OpenCV decodes EXR only when this is set before its first EXR read.
os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

import contextlib
import dataclasses
import io
import json
import logging
import math
import re
import unicodedata
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path

import cv2
import jsonschema
import numpy as np

from dataengine import fileio, yamlfile
from dataengine.composite import jpeg_settings
from dataengine.errors import SceneError, UserError, quiet_native_stderr
from dataengine.geometry import backproject_depth, on_plane
from schemas.scene import Candidate, Intrinsics, Scene, default_role

log = logging.getLogger("gesdata")

# A scene's warnings are given once per run: generation reads every scene before its workers do,
# so workers keep quiet and the parent says each warning only the first time.
_warned: set[str] = set()
_quiet = False


def warn_once(message: str) -> None:
    if not _quiet and message not in _warned:
        _warned.add(message)
        log.warning(message)


def new_run(quiet: bool = False) -> None:
    """Forget the warnings given so far; `quiet` for a worker whose parent reports them."""
    global _quiet
    _warned.clear()
    _quiet = quiet

COLOR_EXTS = (".png", ".jpg", ".jpeg")
DEPTH_EXTS = (".png", ".npy", ".exr", ".tif", ".tiff")
# A name part (between -, _ or .) that marks a file or folder as colour or depth.
COLOR_TOKENS = ("color", "colour", "rgb")
DEPTH_TOKENS = ("depth", "disparity")
EPISODE_COLOR, EPISODE_DEPTH = "right_rgb_frame_0", "depth_frame_0"
# Looked for in this order in each folder; the first one present is that folder's intrinsics.
INTRINSICS_FILES = ("intrinsics.json", "intrinsics.yaml", "intrinsics.yml", "camera_params.json",
                    "camera_intrinsics.yaml", "camera_intrinsics.yml", "camera_intrinsics.json")
# Intrinsics keys by the names the dialects give them; the first name present wins.
INTRINSICS_ALIASES = {
    "fx": ("fx",), "fy": ("fy",),
    "cx": ("cx", "x_offset", "ppx"), "cy": ("cy", "y_offset", "ppy"),
    "width": ("width", "img_width", "image_width", "xres"),
    "height": ("height", "img_height", "image_height", "yres"),
}
CAMERA_MATRIX_KEYS = ("K", "k", "camera_matrix")
MILLIMETRE = 0.001  # depth_scale of integer depth that states none
# Where a tabletop camera's depth lies: the median of a scene's valid depth, metres (the shared
# captures lie at 0.3-1.1 m, the built-in scenes at 0.6-0.9 m). Outside it the unit is wrong
# (millimetres read as metres, a depth_scale off by a power of ten, a RealSense D405's 0.1 mm or
# L515's 0.25 mm units read as millimetres: 7.6 and 3.0 m for a table 0.76 m away), and a hand
# within reach of the table would be a few dozen pixels: metric depth there is refused, relative
# depth is scaled to RELATIVE_DEPTH_MEDIAN. (Up to 10 m, a D405's depth read as millimetres made
# samples with a hand a few pixels big, which `inspect --check` passed.)
TABLE_DEPTH_RANGE = (0.1, 3.0)
RELATIVE_DEPTH_MEDIAN = 0.8
BOXES_FILE = "boxes.json"

_DELIMITER = re.compile(r"([-_.])")


@dataclass(frozen=True)
class SceneRef:
    """What to load for one scene, not the pixels: cheap to list, pickle and send to a worker."""

    scene_id: str          # stable, unique within the root, e.g. "uoc_demo/000003"
    layout: str            # "generic" | "episode" | "pairs" | "split"
    color: str             # absolute path
    depth: str             # absolute path
    intrinsics: dict       # fx, fy, cx, cy and, if stated, width, height (validated at load)
    intrinsics_file: str | None
    depth_scale: float | None   # units -> metres for integer depth; None = the default for the encoding
    boxes: str | None      # candidates file, if any
    # Optional facts: "mask" (a scene-wide mask image), "meta" (meta.json), "depth_metric" (False
    # when the intrinsics file says the depth is in relative units).
    extra: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------
# discover


def discover(root, *, intrinsics: Intrinsics | dict | None = None, depth_scale: float | None = None
             ) -> tuple[list[SceneRef], list[str]]:
    """All scenes under root (sorted by scene_id) and one warning line per thing skipped.

    `intrinsics` (fx, fy, cx, cy and optionally width, height) replaces every intrinsics file;
    `depth_scale` (metres per unit of integer depth) overrides the files' depth_scale. Raises
    `UserError` when root is not a folder or holds nothing that looks like a scene.
    """
    path = Path(root).expanduser()
    if not path.exists():
        raise UserError(f"{root}: no such folder")
    if not path.is_dir():
        raise UserError(f"{root}: not a folder")
    if intrinsics is not None:
        intrinsics = intrinsics.to_dict() if isinstance(intrinsics, Intrinsics) else dict(intrinsics)
        # Only the numbers can be checked here; the size is checked against each image at load.
        _make_intrinsics(intrinsics, intrinsics.get("width", 1), intrinsics.get("height", 1),
                         "intrinsics argument (--intrinsics)")
    if depth_scale is not None:
        _check_depth_scale(depth_scale, "depth_scale argument (--depth-scale)")
    found = _Discovery(path.resolve(), intrinsics, depth_scale)
    found.walk()
    if not found.refs and not found.warnings:
        raise UserError(f"{root}: no RGB-D scene found (colour + depth files in one of the "
                        "layouts of schemas/SCENE_LAYOUT.md)")
    return sorted(found.refs.values(), key=lambda r: r.scene_id), found.warnings


class _Discovery:
    """One walk over root: each folder is tried as each layout, in the order SCENE_LAYOUT.md gives."""

    def __init__(self, root: Path, intrinsics: dict | None, depth_scale: float | None):
        self.root = root
        self.intrinsics = intrinsics
        self.depth_scale = depth_scale
        self.refs: dict[str, SceneRef] = {}
        self.warnings: list[str] = []
        self._nearest: dict[Path, Path | None] = {}
        self._cameras: dict[Path, tuple[dict, float | None, bool, float | None] | SceneError] = {}
        self._lonely: dict[Path, str] = {}   # colour / depth folders that paired with none

    def walk(self) -> None:
        # Linked folders are entered (a set assembled from links was skipped without a word), each
        # real folder once, so a link back up the tree cannot loop. A folder of the tree itself is
        # entered by its own path, never by a link to it, so its scene ids are those it had before
        # links were followed (a link that sorted first took them, and resuming was refused).
        tree = {os.path.realpath(self.root)}      # the tree's own folders, links not followed
        for folder, dirs, _ in os.walk(self.root):
            dirs[:] = [d for d in dirs if not d.startswith(".") and not os.path.islink(os.path.join(folder, d))]
            tree.update(os.path.realpath(os.path.join(folder, d)) for d in dirs)
        seen, linked = set(tree), set()          # linked: folders entered through a link
        for folder, dirs, files in os.walk(self.root, followlinks=True):
            through_link = folder in linked
            kept, visible = [], sorted(d for d in dirs if not d.startswith("."))
            for d in visible:
                path = os.path.join(folder, d)
                if not through_link and not os.path.islink(path):
                    kept.append(d)                     # a folder of the tree, by its own path
                elif (real := os.path.realpath(path)) not in seen:
                    seen.add(real)
                    linked.add(path)
                    kept.append(d)
            folder = Path(folder)
            files = sorted(f for f in files if not f.startswith("."))
            files = self._single_view(folder, files, "generic", COLOR_TOKENS, DEPTH_TOKENS)
            files = self._single_view(folder, files, "episode", (EPISODE_COLOR,), (EPISODE_DEPTH,))
            self._pairs(folder, files)
            # A colour or depth folder that is a link into the tree still pairs here (it is read
            # as this folder's), though the walk does not enter it.
            paired = self._split(folder, visible)
            dirs[:] = [d for d in kept if d not in paired]
        self._warn_lonely()

    def _single_view(self, folder: Path, files: list[str], layout: str,
                     color_stems: tuple[str, ...], depth_stems: tuple[str, ...]) -> list[str]:
        """generic / episode: the folder is one scene. Returns the files it did not take."""
        colors = [f for f in files if _stem(f).lower() in color_stems and _ext(f) in COLOR_EXTS]
        depths = [f for f in files if _stem(f).lower() in depth_stems and _ext(f) in DEPTH_EXTS]
        # color.tif, depth.jpg: named as a side but of a format not read for it
        unread = [f for f in files if (_stem(f).lower() in color_stems and _ext(f) not in COLOR_EXTS)
                  or (_stem(f).lower() in depth_stems and _ext(f) not in DEPTH_EXTS)]
        if colors or depths:
            if self._one_each(folder, colors, depths, unread):
                extra = {"meta": str(folder / "meta.json")} if (folder / "meta.json").is_file() else {}
                self._add(layout, self._scene_id(folder), folder / colors[0], folder / depths[0],
                          _sidecar(folder, "", BOXES_FILE), extra)
        return [f for f in files if f not in colors and f not in depths]

    def _pairs(self, folder: Path, files: list[str]) -> None:
        """pairs: NAME-color.png beside NAME-depth.png, the token in the same place of the name."""
        groups: dict[str, dict] = {}  # pairing key -> scene stem and the files of each kind
        for f in files:
            kind = _name_kind(_stem(f))
            if kind and _ext(f) in (COLOR_EXTS if kind[0] == "color" else DEPTH_EXTS):
                token, key, scene_stem = kind
                groups.setdefault(key, {"stem": scene_stem, "color": [], "depth": []})[token].append(f)
        masks = {m.group(1): f for f in files if _ext(f) == ".png"
                 and (m := re.fullmatch(r"(.+)[-_.]mask", _stem(f), re.IGNORECASE))}
        for group in groups.values():
            scene_stem, colors, depths = group["stem"], group["color"], group["depth"]
            if self._one_each(folder, colors, depths):
                mask = _mask_for(scene_stem, masks)
                extra = {"mask": str(folder / mask)} if mask else {}
                self._add("pairs", self._scene_id(folder, scene_stem), folder / colors[0],
                          folder / depths[0], _sidecar(folder, scene_stem, BOXES_FILE), extra)

    def _split(self, folder: Path, dirs: list[str]) -> set[str]:
        """split: a colour folder and a depth folder side by side, files paired by stem.

        Folders pair like file names (image_color with image_depth); failing that, the one colour
        folder left pairs with the one depth folder left (image_color with disparity). Returns
        the folders it paired, which the walk then leaves out; those left are noted, and warned
        about at the end of the walk when no scene came from them.
        """
        kinds = {d: _name_kind(d) for d in dirs}
        colors = [d for d in dirs if kinds[d] and kinds[d][0] == "color"]
        depths = [d for d in dirs if kinds[d] and kinds[d][0] == "depth"]
        pairs = []
        for c in colors:
            same = [d for d in depths if kinds[d][1] == kinds[c][1]]
            if len(same) == 1:
                pairs.append((c, same[0]))
        left_colors = [c for c in colors if c not in {p[0] for p in pairs}]
        left_depths = [d for d in depths if d not in {p[1] for p in pairs}]
        if len(left_colors) == 1 and len(left_depths) == 1:
            pairs.append((left_colors[0], left_depths[0]))
        paired = {name for pair in pairs for name in pair}
        for d in colors + depths:
            if d not in paired:
                self._lonely[folder / d] = kinds[d][0]
        for c, d in pairs:
            color_dir, depth_dir = folder / c, folder / d
            color_files = _by_stem(color_dir, COLOR_EXTS)
            depth_files = _by_stem(depth_dir, DEPTH_EXTS)
            for stem in sorted(color_files.keys() | depth_files.keys()):
                color_names = [f"{c}/{f}" for f in color_files.get(stem, [])]
                depth_names = [f"{d}/{f}" for f in depth_files.get(stem, [])]
                if self._one_each(folder, color_names, depth_names):
                    # The colour file's path, not the stem alone: pairs side by side share stems.
                    self._add("split", self._scene_id(color_dir, stem), folder / color_names[0],
                              folder / depth_names[0], _sidecar(color_dir, stem, BOXES_FILE), {})
        return paired

    def _warn_lonely(self) -> None:
        """A colour (or depth) folder that paired with no folder beside it and held no scene of
        its own: its files were passed over without a word."""
        for folder, kind in self._lonely.items():
            if any(Path(r.color).is_relative_to(folder) for r in self.refs.values()):
                continue
            shown = show_path(folder)
            if any(w.startswith((shown + "/", shown + ":")) for w in self.warnings):   # its files were named
                continue
            this, other = ("colour", "depth") if kind == "color" else ("depth", "colour")
            self.warnings.append(f"{shown}: a {this} folder with no {other} folder beside it "
                                 "to pair with (split layout: e.g. rgb/ beside depth/); skipped")

    def _one_each(self, folder: Path, colors: list[str], depths: list[str], unread: list[str] = ()) -> bool:
        """True for exactly one colour and one depth file; otherwise warns why the scene is skipped
        (naming `unread`, files named as the missing side in a format not read for it)."""
        if len(colors) == 1 and len(depths) == 1:
            return True
        def besides(side: str, exts: tuple[str, ...]) -> str:
            return (f" ({', '.join(unread)}: not a {side} format read here, which are {', '.join(exts)})"
                    if unread else "")
        if not depths:
            self.warnings.append(f"{show_path(folder / colors[0])}: no depth file to pair with"
                                 f"{besides('depth', DEPTH_EXTS)}; skipped")
        elif not colors:
            self.warnings.append(f"{show_path(folder / depths[0])}: no colour file to pair with"
                                 f"{besides('colour', COLOR_EXTS)}; skipped")
        else:
            self.warnings.append(f"{show_path(folder)}: several files for one scene "
                                 f"({', '.join(colors + depths)}); keep one of each; skipped")
        return False

    def _scene_id(self, folder: Path, stem: str = "") -> str:
        rel = folder.relative_to(self.root).as_posix()
        return "/".join([self.root.name] + ([rel] if rel != "." else []) + ([stem] if stem else []))

    def _add(self, layout: str, scene_id: str, color: Path, depth: Path, boxes: Path,
             extra: dict) -> None:
        if scene_id in self.refs:
            self.warnings.append(f"{show_path(color)}: scene id {scene_id} is already that of "
                                 f"{show_path(self.refs[scene_id].color)}; skipped")
            return
        intrinsics_file = None
        if self.intrinsics is not None:
            intrinsics, depth_scale, metric, skew = self.intrinsics, None, True, None
        else:
            intrinsics_file = self._nearest_intrinsics(color.parent)
            if intrinsics_file is None:
                self.warnings.append(
                    f"{show_path(color)}: no intrinsics file in its folder or above it up to "
                    f"{show_path(self.root)}; add intrinsics.json (fx, fy, cx, cy) or pass "
                    "--intrinsics fx,fy,cx,cy; skipped")
                return
            camera = self._camera(intrinsics_file)
            if isinstance(camera, SceneError):
                self.warnings.append(f"{camera}; {show_path(color)} skipped")
                return
            intrinsics, depth_scale, metric, skew = camera
        if skew is not None:   # refused at load where it matters; kept out of the camera's identity
            extra = {**extra, "skew": skew}
        if self.depth_scale is not None:
            depth_scale = self.depth_scale
        boxes = _any_case(boxes)
        if not boxes.is_file() and (boxes.exists() or boxes.is_symlink()):
            self.warnings.append(f"{show_path(boxes)}: not a file (a folder, or a link to nothing), so its scene's "
                                 f"candidates cannot be read; {show_path(color)} skipped")
            return
        self.refs[scene_id] = SceneRef(
            scene_id=scene_id, layout=layout, color=str(color), depth=str(depth),
            intrinsics=dict(intrinsics),
            intrinsics_file=str(intrinsics_file) if intrinsics_file else None,
            depth_scale=depth_scale, boxes=str(boxes) if boxes.is_file() else None,
            extra={**extra, **({} if metric else {"depth_metric": False})})

    def _nearest_intrinsics(self, folder: Path) -> Path | None:
        """The intrinsics file of folder, else of its nearest ancestor up to root. Several in one
        folder are read together, as one camera (the first in INTRINSICS_FILES had been used and
        the others ignored, silently, a depth_scale of theirs with them): where one cannot be
        read, or two give a value differently, every scene using them is skipped with that
        reason. The scenes name the first as their intrinsics file."""
        if folder not in self._nearest:
            found = [f for n in INTRINSICS_FILES if (f := _any_case(folder / n)).is_file()]
            here = found[0] if found else None
            if len(found) > 1:
                cameras = [self._camera(f) for f in found]
                self._cameras[here] = next((c for c in cameras if isinstance(c, SceneError)), None) \
                    or _one_camera(found, cameras)
            if here is None and folder != self.root:
                here = self._nearest_intrinsics(folder.parent)
            self._nearest[folder] = here
        return self._nearest[folder]

    def _camera(self, path: Path) -> tuple[dict, float | None, bool, float | None] | SceneError:
        """The intrinsics file read once per walk, or the error that every scene using it shares."""
        if path not in self._cameras:
            try:
                self._cameras[path] = _read_camera_file(path)
            except SceneError as e:
                self._cameras[path] = e
        return self._cameras[path]


def sidecar(ref: SceneRef, name: str) -> Path:
    """Where a scene's file called `name` lives, whether or not it exists: beside the colour file,
    as `name` for a folder that is one scene (generic, episode) and as `<scene stem>.name` beside
    a colour/depth pair (pairs, split). `sidecar(ref, "boxes.json")` is its candidates file. A
    file there whose name differs only in case is the one (Boxes.json is read, so it is the file
    a detector must not write beside)."""
    stem = ref.scene_id.rsplit("/", 1)[-1] if ref.layout in ("pairs", "split") else ""
    return _any_case(_sidecar(Path(ref.color).parent, stem, name))


def _any_case(path: Path) -> Path:
    """`path`, or where it does not exist the one file in its folder whose name differs only in
    case (Boxes.json, INTRINSICS.JSON: colour and depth names match in any case too)."""
    if path.exists():
        return path
    try:
        same = [p for p in path.parent.iterdir() if p.name.lower() == path.name.lower()]
    except OSError:
        return path
    return same[0] if len(same) == 1 else path


def _sidecar(folder: Path, stem: str, name: str) -> Path:
    return folder / (f"{stem}.{name}" if stem else name)


def _one_camera(files: list[Path], cameras: list[tuple]) -> tuple | SceneError:
    """Several intrinsics files of one folder as one camera: each value any of them gives, where
    every file that gives it gives the same (to a millionth: 615.3699951171875 from a float32 dump
    is 615.37); else a SceneError naming the first value given differently and two of its files.
    The depth is metric unless a file says it is not."""
    merged: dict[str, tuple[object, str]] = {}            # key -> (value, the first file to give it)
    for f, (intrinsics, depth_scale, _, skew) in zip(files, cameras):
        for key, value in [*intrinsics.items(), ("depth_scale", depth_scale), ("skew", skew)]:
            if value is None:
                continue
            if key not in merged:
                merged[key] = (value, f.name)
            elif not math.isclose(float(merged[key][0]), float(value), rel_tol=1e-6):
                return SceneError(f"{show_path(f.parent)}: {merged[key][1]} and {f.name} give {key} differently "
                                  f"({merged[key][0]} and {value}); keep one")
    value = {k: v for k, (v, _) in merged.items()}
    intrinsics = {k: v for k, v in value.items() if k not in ("depth_scale", "skew")}
    return intrinsics, value.get("depth_scale"), all(c[2] for c in cameras), value.get("skew")


def _read_camera_file(path: Path) -> tuple[dict, float | None, bool, float | None]:
    """An intrinsics file -> (intrinsics dict in our key names, depth_scale or None, depth_metric,
    the camera matrix's skew or None)."""
    doc = read_document(path)
    validate(doc, "intrinsics_file", path)
    intrinsics, skew = {}, None
    matrix = next((doc[k] for k in CAMERA_MATRIX_KEYS if k in doc), None)
    if matrix is not None:
        try:
            m = np.asarray(matrix["data"] if isinstance(matrix, dict) else matrix, float).reshape(3, 3)
        except OverflowError:
            raise SceneError(f"{show_path(path)}: an intrinsic is too large to be a number of pixels") from None
        _check_camera_matrix(m, path)
        intrinsics = {"fx": m[0, 0], "fy": m[1, 1], "cx": m[0, 2], "cy": m[1, 2]}
        if m[0, 1] != 0:   # checked against the image at load
            skew = float(m[0, 1])
    for key, names in INTRINSICS_ALIASES.items():
        name = next((n for n in names if n in doc), None)
        if name is not None:
            intrinsics[key] = doc[name]
    try:
        intrinsics = {k: (int(v) if k in ("width", "height") else float(v)) for k, v in intrinsics.items()}
    except OverflowError:   # a 400-digit integer, which float() cannot hold
        raise SceneError(f"{show_path(path)}: an intrinsic is too large to be a number of pixels") from None
    return intrinsics, doc.get("depth_scale"), doc.get("depth_metric", True), skew


def _check_camera_matrix(m: np.ndarray, path: Path) -> None:
    """A pinhole camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]. MATLAB's IntrinsicMatrix is
    its transpose, which read row by row gave cx = cy = 0 and every 3D point 20-40 cm off."""
    if not np.isfinite(m).all():
        return   # the focal lengths' own check names the value
    tiny = 1e-9 * max(1.0, float(np.abs(m).max()))   # a calibration's rounding, not a layout

    def zero(*xs) -> bool:
        return all(abs(x) <= tiny for x in xs)
    shown = "[" + ", ".join("[" + ", ".join(f"{x:.10g}" for x in row) + "]" for row in m) + "]"
    if zero(m[2, 0], m[2, 1], m[1, 0], m[2, 2] - 1):
        return
    if zero(m[0, 2], m[1, 2], m[0, 1], m[2, 2] - 1):
        hint = ("it is transposed (as MATLAB's IntrinsicMatrix is): the principal point belongs in the "
                "last column, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
    else:
        hint = "a pinhole camera matrix is [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"
    raise SceneError(f"{show_path(path)}: camera matrix {shown} is not a pinhole camera's: {hint}")


# A camera matrix's skew moves a pixel by s (v - cy) / fy, which the pinhole model here leaves out;
# up to this many pixels anywhere in the image it is ignored.
MAX_IGNORED_SKEW_PX = 0.5


def _check_skew(s: float, K: Intrinsics, where: str) -> None:
    worst = abs(s) * max(K.cy, K.height - 1 - K.cy) / K.fy
    if worst > MAX_IGNORED_SKEW_PX:
        raise SceneError(f"{where}: the camera matrix has skew {s:g}, which moves pixels by up to "
                         f"{worst:.2g} px; only cameras with no skew are supported (under "
                         f"{MAX_IGNORED_SKEW_PX:g} px is ignored)")


def _name_kind(stem: str) -> tuple[str, str, str] | None:
    """("color" or "depth", pairing key, scene stem) for a name with exactly one colour/depth token.

    The key is the name with the token replaced, so 000003-color and 000003-depth share one; the
    scene stem is the name without the token and the delimiter before it (after it when the
    token comes first): 000000080-opaque-rgb-img -> 000000080-opaque-img, rgb_0042 -> 0042.
    """
    parts = _DELIMITER.split(stem)  # tokens at even indices, delimiters between them
    hits = [(i, kind) for i in range(0, len(parts), 2)
            for kind, tokens in (("color", COLOR_TOKENS), ("depth", DEPTH_TOKENS))
            if parts[i].lower() in tokens]
    # "X_to_Y" is X registered to Y: realsense-ros's aligned_depth_to_color is a depth folder.
    if len(hits) == 2 and hits[0][1] != hits[1][1] and "to" in (p.lower() for p in parts[hits[0][0] + 1:hits[1][0]]):
        hits = hits[:1]
    if len(hits) != 1:
        return None
    i, kind = hits[0]
    key = "".join(parts[:i] + ["\0"] + parts[i + 1:])
    scene_stem = "".join(parts[:i - 1] + parts[i + 1:] if i else parts[2:])
    return kind, key, scene_stem


def _mask_for(scene_stem: str, masks: dict[str, str]) -> str | None:
    """The mask file PREFIX-mask.png whose PREFIX is the longest that starts scene_stem at a delimiter."""
    fits = [p for p in masks if scene_stem == p or re.match(re.escape(p) + "[-_.]", scene_stem)]
    return masks[max(fits, key=len)] if fits else None


def _by_stem(folder: Path, exts: tuple[str, ...]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for f in sorted(os.listdir(folder)):
        if not f.startswith(".") and _ext(f) in exts and (folder / f).is_file():
            out.setdefault(_stem(f), []).append(f)
    return out


# ----------------------------------------------------------------------------------------------
# load_scene


def load_scene(ref: SceneRef) -> Scene:
    """Read one scene's pixels, check them against each other, and build the `Scene`.

    Raises only `SceneError`, with one line naming the file and the problem, for bad input.
    """
    rgb = _read_color(Path(ref.color))
    height, width = rgb.shape[:2]
    if ref.depth_scale is not None:
        _check_depth_scale(ref.depth_scale, show_path(ref.intrinsics_file) if ref.intrinsics_file
                           else "depth_scale argument (--depth-scale)")
    depth, metric = read_depth(Path(ref.depth), ref.depth_scale, ref.extra.get("depth_metric", True))
    if depth.shape != (height, width):
        raise SceneError(f"{show_path(ref.depth)}: depth is {depth.shape[1]}x{depth.shape[0]} but "
                         f"{Path(ref.color).name} is {width}x{height}")
    where = show_path(ref.intrinsics_file) if ref.intrinsics_file else "intrinsics argument"
    intrinsics = _make_intrinsics(ref.intrinsics, width, height, where)
    _check_principal_point(intrinsics, where)
    _check_field_of_view(intrinsics, where)
    _check_skew(ref.extra.get("skew", 0.0), intrinsics, where)
    candidates = []
    if ref.boxes:
        candidates = fit_candidates(read_candidates(ref.boxes), width, height, Path(ref.boxes))
    meta = read_document(Path(ref.extra["meta"])) if "meta" in ref.extra else {}
    if not isinstance(meta, dict):
        raise SceneError(f"{show_path(ref.extra['meta'])}: expected a JSON object")
    if "mask" in ref.extra:
        meta["mask"] = ref.extra["mask"]
    if "table_plane" in meta:
        _check_table_plane(meta, depth, intrinsics, show_path(ref.extra["meta"]))
    # How the colour file was compressed (the hand is compressed the same: composite.match_compression).
    # Read from the file alone; a "jpeg" key in the scene's own meta.json is not trusted.
    meta.pop("jpeg", None)
    jpeg = jpeg_settings(ref.color)
    if jpeg is not None:
        meta["jpeg"] = jpeg.to_dict()
    return Scene(scene_id=ref.scene_id, rgb=rgb, depth=depth, intrinsics=intrinsics,
                 candidates=candidates, depth_metric=metric,
                 source=ref.color, meta=meta)


def _check_table_plane(meta: dict, depth: np.ndarray, K: Intrinsics, where: str) -> None:
    """Drop meta.json's table_plane, with a warning, unless it is a plane of unit normal and
    offset that a tenth of the valid depth lies on (`on_plane`, as `Engine.prepare` tests it):
    one written for other depth (another depth_scale, another frame) would put the hand's table
    where there is none. The engine then finds the plane in the depth itself."""
    plane = meta["table_plane"]
    try:
        n = np.asarray(plane["normal"], dtype=float)
        d = float(plane["offset"])
        ok = n.shape == (3,) and np.isfinite(n).all() and math.isfinite(d) and abs(np.linalg.norm(n) - 1) < 1e-3
    except (TypeError, KeyError, ValueError, OverflowError):
        ok = False
    if ok:
        pts, _ = backproject_depth(depth, K, stride=max(1, min(depth.shape) // 120))
        share = float(np.mean(on_plane(pts, n, d))) if len(pts) else 0.0
        if share >= 0.1:
            if d < 0:   # the same plane, its normal away from the camera: the engine's "up" is toward it
                meta["table_plane"] = {**plane, "normal": (-n).tolist(), "offset": -d}
            return
        why = f"only {share:.0%} of the depth lies on it"
    else:
        why = "it is not a unit normal and an offset"
    warn_once(f"{where}: table_plane ignored ({why}); the table is found in the depth instead")
    del meta["table_plane"]


def _read_color(path: Path) -> np.ndarray:
    """8-bit colour as RGB H×W×3: gray expanded, alpha dropped."""
    img = read_image(path, cv2.IMREAD_UNCHANGED)
    if img.dtype != np.uint8:
        raise SceneError(f"{show_path(path)}: colour is {img.dtype}, expected 8-bit")
    if img.ndim == 2 or img.shape[2] == 1:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)


MIN_VALID_DEPTH = 0.01   # of the pixels: with 5 valid pixels of 921,600 no gesture could be placed


def read_depth(path: Path, depth_scale: float | None, metric: bool = True) -> tuple[np.ndarray, bool]:
    """Depth as float32 with 0 = missing, and whether it is metric.

    Float depth is metres. Integer depth is units of depth_scale metres, millimetres when none is
    stated; 8-bit depth has no customary unit, so it needs a stated scale and counts as relative,
    as does any depth when `metric` is False (the intrinsics file's "depth_metric": false). Metric
    depth whose median lies outside TABLE_DEPTH_RANGE is refused, naming the likely unit; relative
    depth there is scaled to a median of RELATIVE_DEPTH_MEDIAN, with a warning.
    """
    ext = path.suffix.lower()
    if ext == ".npy":
        raw = _load_npy(path)
    elif ext == ".exr":
        raw = _read_exr_depth(path)
    else:
        raw = read_image(path, cv2.IMREAD_UNCHANGED)
    if raw.ndim == 3 and raw.shape[2] == 1:
        raw = raw[..., 0]
    if raw.ndim != 2:
        raise SceneError(f"{show_path(path)}: depth has shape {raw.shape}, expected one channel (H×W)")
    if raw.dtype.kind == "f":
        with np.errstate(over="ignore"):   # past float32's range: inf, then invalid (0) below
            depth = raw.astype(np.float32)
        unit = "(float depth is metres)" if metric else "(float, in relative units)"
    elif raw.dtype.kind in "ui":
        if raw.dtype.itemsize == 1:
            if depth_scale is None:
                raise SceneError(f"{show_path(path)}: depth is 8-bit, which has no standard unit; state "
                                 "depth_scale in the intrinsics file or pass --depth-scale, or save "
                                 "16-bit millimetres")
            warn_once(f"{show_path(path)}: depth is 8-bit, treated as relative units, not metric")
            metric = False
        depth = raw.astype(np.float32) * np.float32(depth_scale or MILLIMETRE)
        unit = (f"at depth_scale {depth_scale:g} m per unit" if depth_scale is not None
                else "in millimetres (integer depth with no depth_scale)")
    else:
        raise SceneError(f"{show_path(path)}: depth has unsupported type {raw.dtype}")
    depth[~np.isfinite(depth) | (depth < 0)] = 0
    valid = int(np.count_nonzero(depth))
    if not valid:
        raise SceneError(f"{show_path(path)}: depth has no valid pixel (all zero, negative or not finite)")
    if valid < MIN_VALID_DEPTH * depth.size:
        raise SceneError(f"{show_path(path)}: depth is valid on only {valid} of {depth.size} pixels "
                         f"({valid / depth.size:.2%}); a table scene's depth covers most of its image")
    median = float(np.median(depth[depth > 0]))
    lo, hi = TABLE_DEPTH_RANGE
    if not lo <= median <= hi:
        if metric:
            raise SceneError(f"{show_path(path)}: median depth {median:.3g} m {unit}, but a tabletop "
                             f"camera is {lo:g}-{hi:g} m from the table{_unit_hint(median, raw.dtype.kind == 'f', depth_scale)}")
        factor = RELATIVE_DEPTH_MEDIAN / median
        depth *= np.float32(factor)
        how = ("save it in metres (float) or millimetres (16-bit) to set the scale" if raw.dtype.kind == "f"
               else "state depth_scale in metres per unit to set the scale")
        warn_once(f"{show_path(path)}: relative depth with a median of {median:.3g}{' m' if raw.dtype.kind != 'f' else ''} "
                  f"{unit}, scaled by {factor:.3g} to a median of {RELATIVE_DEPTH_MEDIAN:g} m, a typical tabletop "
                  f"distance ({how})")
    return depth, metric


def _unit_hint(median: float, is_float: bool, depth_scale: float | None) -> str:
    """What a wrong unit's message suggests: the power of ten (1e-3..1e3) that puts the median
    nearest RELATIVE_DEPTH_MEDIAN inside TABLE_DEPTH_RANGE, as the depth_scale (or unit) to give."""
    lo, hi = TABLE_DEPTH_RANGE
    # Integer depth also in a quarter of the unit: RealSense L515's 0.25 mm read as millimetres.
    factors = [10.0 ** p for p in range(-3, 4) if p] + ([] if is_float else [0.25])
    fits = sorted((f for f in factors if lo <= median * f <= hi),
                  key=lambda f: abs(np.log(median * f / RELATIVE_DEPTH_MEDIAN)))
    if not fits:
        return ""
    f = fits[0]
    at = f"{median * f:.2g} m"
    if is_float:
        names = {1e-3: "millimetres", 1e-2: "centimetres"}
        return f" (in {names[f]}? saved as metres it would be {at})" if f in names else f" (x{f:g} would be {at})"
    scale = depth_scale or MILLIMETRE
    more = "".join(f"; {scale * g:.3g} at {median * g:.2g} m" for g in fits[1:2])
    return f" (depth_scale {scale * f:.3g} would put it at {at}{more})"


def _read_exr_depth(path: Path) -> np.ndarray:
    """Z of an OpenEXR file, else the one channel of a layered file's depth layer (its Z, or a
    layer or channel named depth), else Y, else R, else its first channel, via the OpenEXR library.

    OpenCV's pip wheels ship without an EXR codec, so the Academy's own bindings read it.
    """
    import OpenEXR
    try:
        # For a damaged file the library writes its own lines, on fd 2 (EXR_ERR_BAD_CHUNK_LEADER
        # ...) and through Python's sys.stdout (Warning: Exception raised reading pixel data),
        # before it raises: the error below says it.
        with quiet_native_stderr(), contextlib.redirect_stdout(io.StringIO()), OpenEXR.File(str(path)) as f:
            channels = {name: ch.pixels for name, ch in f.channels().items()}
    except Exception as e:  # the bindings raise plain RuntimeError/Exception for bad files
        why = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise SceneError(f"{show_path(path)}: cannot read as OpenEXR: damaged, cut short or not EXR ({why})") from None
    if "Z" in channels:
        return channels["Z"]
    # Layered files (Blender's ViewLayer.Combined.RGBA beside ViewLayer.Depth.Z): the depth
    # layer's channel; the first by name was the colour layer's, read as metres.
    deep = [n for n in channels if n.rsplit(".", 1)[-1] == "Z" or "depth" in n.lower()]
    if len(deep) > 1:   # Blender's own Depth pass, over others that name depth ("Denoising Depth")
        deep = [n for n in deep if "Depth" in n.split(".")[:-1] or n.split(".")[0] == "Depth"] or deep
    if len(deep) == 1:
        pixels = channels[deep[0]]
        return pixels[..., 0] if pixels.ndim == 3 else pixels
    layered = any("." in n for n in channels)
    if len(deep) > 1 or layered:
        which = "several" if deep else "no"
        raise SceneError(f"{show_path(path)}: {which} depth channels among the EXR's layers "
                         f"({', '.join(sorted(channels))}); expected one Z channel or one layer named depth")
    for name in ("Y", "R"):
        if name in channels:
            return channels[name]
    if "RGB" in channels or "RGBA" in channels:  # the bindings group R, G, B into one channel
        return channels.get("RGB", channels.get("RGBA"))[..., 0]
    first = channels[sorted(channels)[0]]
    return first[..., 0] if first.ndim == 3 else first


def _load_npy(path: Path) -> np.ndarray:
    try:
        raw = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise SceneError(f"{show_path(path)}: cannot read as .npy ({e})") from None
    if not isinstance(raw, np.ndarray):
        raise SceneError(f"{show_path(path)}: holds several arrays (.npz); expected one depth array")
    return raw


def read_image(path: Path, flags: int) -> np.ndarray:
    """An image as OpenCV decodes it. Colour is not rotated by EXIF: depth never is, and they must align."""
    try:
        return fileio.read_image(path, flags)
    except OSError as e:
        raise SceneError(f"{show_path(path)}: cannot read ({e.strerror})") from None
    except fileio.BadImage as e:
        raise SceneError(f"{show_path(path)}: {e}") from None


def _make_intrinsics(d: dict, width: int, height: int, where: str) -> Intrinsics:
    """`Intrinsics` for a width×height image from fx, fy, cx, cy (+ stated size); SceneError names `where`."""
    try:
        intrinsics = Intrinsics(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                                int(width), int(height))
    except KeyError as e:
        raise SceneError(f"{where}: no {e.args[0]} (give fx, fy, cx, cy)") from None
    except (TypeError, ValueError) as e:
        raise SceneError(f"{where}: {e}") from None
    stated = (d.get("width", width), d.get("height", height))
    if stated != (width, height):
        raise SceneError(f"{where}: intrinsics are for {stated[0]}x{stated[1]} images but the "
                         f"image is {width}x{height}")
    return intrinsics


def _check_principal_point(K: Intrinsics, where: str) -> None:
    if not (0 <= K.cx <= K.width and 0 <= K.cy <= K.height):
        raise SceneError(f"{where}: the principal point ({K.cx:g}, {K.cy:g}) lies outside the "
                         f"{K.width}x{K.height} image (intrinsics of another resolution?)")


FIELD_OF_VIEW_DEG = (1.0, 160.0)   # degrees across the image, either axis: wide of any pinhole RGB-D camera


def _check_field_of_view(K: Intrinsics, where: str) -> None:
    """Focal lengths in pixels that give a camera's field of view: one in metres or millimetres
    (fx 0.00193, 1.93) made samples with no visible hand, and fx 1e-300 stopped the whole run."""
    lo, hi = FIELD_OF_VIEW_DEG
    for axis, f, size in (("x", K.fx, K.width), ("y", K.fy, K.height)):
        fov = math.degrees(2 * math.atan(size / (2 * f)))
        if not lo <= fov <= hi:
            raise SceneError(f"{where}: f{axis} {f:g} gives a {fov:.3g} degree field of view across the "
                             f"{K.width}x{K.height} image, outside {lo:g}-{hi:g} (focal lengths are in pixels; "
                             "intrinsics of another resolution, or in mm?)")


def _check_depth_scale(depth_scale, where: str) -> None:
    if isinstance(depth_scale, bool) or not isinstance(depth_scale, (int, float)) or not (
            math.isfinite(depth_scale) and depth_scale > 0):
        raise SceneError(f"{where}: depth_scale must be a positive number, got {depth_scale!r}")


def fit_candidates(candidates: list[Candidate], width: int, height: int, boxes: Path
                    ) -> list[Candidate]:
    """Clip boxes to the image; drop, with a warning, those with nothing left inside it."""
    kept = []
    for i, c in enumerate(candidates):
        shown = "[" + ", ".join(f"{b:.12g}" for b in c.box) + "]"
        if c.box[2] < c.box[0] or c.box[3] < c.box[1]:
            warn_once(f"{show_path(boxes)}: candidate {i} ({c.label}) box {shown} has its far corner "
                      "before its near one (a box is [x0, y0, x1, y1] in pixels, not [x, y, width, height]); dropped")
            continue
        box = tuple(float(min(max(b, 0), limit))
                    for b, limit in zip(c.box, (width, height, width, height)))
        if box[2] <= box[0] or box[3] <= box[1]:
            warn_once(f"{show_path(boxes)}: candidate {i} ({c.label}) box {shown} is empty inside the "
                      f"{width}x{height} image; dropped")
            continue
        if c.mask is not None and c.mask.shape != (height, width):
            raise SceneError(f"{show_path(boxes)}: candidate {i} ({c.label}) mask is "
                             f"{c.mask.shape[1]}x{c.mask.shape[0]} but the image is {width}x{height}")
        if c.mask is not None and not c.mask[int(box[1]):math.ceil(box[3]), int(box[0]):math.ceil(box[2])].any():
            # A target is drawn on the object's mask inside its box: none could ever be.
            warn_once(f"{show_path(boxes)}: candidate {i} ({c.label}) mask has no pixel inside its box "
                      f"{shown}; dropped")
            continue
        kept.append(dataclasses.replace(c, box=box))
    return kept


# ----------------------------------------------------------------------------------------------
# candidates files


MAX_LABEL = 200   # characters: a name for an object, which the instruction and answer text repeat


# Unicode categories a label may not hold: control and format characters, line and paragraph
# separators (a newline would split the answer text). Spaces of any kind (a non-breaking one, as
# spreadsheets and web pages give) are text.
_NON_PRINTING = ("Cc", "Cf", "Cs", "Co", "Cn", "Zl", "Zp")


def check_label(label: str, where: str) -> None:
    """A label goes into the answer text, whose clauses ';' separates: SceneError where it cannot."""
    if ";" in label or any(unicodedata.category(ch) in _NON_PRINTING for ch in label):
        raise SceneError(f"{where} label {label!r} holds a ';' or a non-printing character (';' separates the "
                         "answer's clauses)")
    if not label.strip():
        raise SceneError(f"{where} label {label!r} is blank")
    if len(label) > MAX_LABEL:
        raise SceneError(f"{where} label {label[:40]!r}... is {len(label)} characters long, more than "
                         f"{MAX_LABEL} (a label names an object)")


def read_candidates(path) -> list[Candidate]:
    """A candidates file (boxes.json) validated against the schema; masks read as H×W bool."""
    path = Path(path)
    doc = read_document(path)
    validate(doc, "boxes_file", path)
    items = doc if isinstance(doc, list) else doc["candidates"]
    candidates = []
    for i, item in enumerate(items):
        try:
            finite = all(math.isfinite(b) for b in item["box"])
        except OverflowError:   # a 400-digit integer, which float() cannot hold
            finite = False
        if not finite:
            raise SceneError(f"{show_path(path)}: candidate {i} box {item['box']} is not finite")
        # The schema's range does not refuse NaN (json reads and writes it), which every sample's
        # label then carried as a bare NaN, not JSON.
        if "score" in item and not math.isfinite(item["score"]):
            raise SceneError(f"{show_path(path)}: candidate {i} score {item['score']} is not a number in [0, 1]")
        check_label(item["label"], f"{show_path(path)}: candidate {i}")
        mask = None
        if "mask" in item:
            mask_path = path.parent / item["mask"]
            img = read_image(mask_path, cv2.IMREAD_UNCHANGED)
            mask = (img != 0) if img.ndim == 2 else (img != 0).any(axis=2)
        candidates.append(Candidate(label=item["label"], box=tuple(float(b) for b in item["box"]),
                                    role=item.get("role", default_role(item["label"])),
                                    score=float(item.get("score", 1.0)), mask=mask))
    return candidates


DETECTED_BY = "gesdata detect"   # how a candidates file's "source" starts when a detector wrote it


def candidates_source(path) -> str | None:
    """A candidates file's "source" (who wrote it), None when it names none (annotations)."""
    doc = read_document(Path(path))
    return doc.get("source") if isinstance(doc, dict) else None


def write_candidates(path, candidates: list[Candidate], source: str | None = None) -> None:
    """Write a candidates file (and each mask as a PNG under masks/ beside it), each atomically.
    `source` says who made the candidates (`DETECTED_BY` for a detector), for `detect --eval`.

    A mask is masks/<i>.png for boxes.json and masks/<NAME>.<i>.png for NAME.boxes.json, so
    sidecar files in one folder do not overwrite each other's masks.
    """
    path = Path(path)
    prefix = "" if path.name == BOXES_FILE else path.name.removesuffix(".json").removesuffix(
        ".boxes") + "."
    items = []
    for i, c in enumerate(candidates):
        item = c.to_dict()
        if c.mask is not None:
            item["mask"] = f"masks/{prefix}{i}.png"
            fileio.write_image(path.parent / item["mask"], c.mask.astype(np.uint8) * 255)
        items.append(item)
    doc = {"version": 1, **({"source": source} if source else {}), "candidates": items}
    validate(doc, "boxes_file", path)  # what we write, we can read back
    fileio.write_atomic(path, _json(doc))


# ----------------------------------------------------------------------------------------------
# write_scene


def write_scene(scene: Scene, folder) -> Path:
    """Write `scene` as a generic-layout folder; every file goes to a temp name and is renamed.

    color.png, depth.png (uint16 millimetres, up to 65.535 m) or depth.npy (float32, when the depth
    is not metric), intrinsics.json, boxes.json (+ masks/), meta.json. The other depth file is
    removed, so a folder written twice holds one scene.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fileio.write_image(folder / "color.png", cv2.cvtColor(scene.rgb, cv2.COLOR_RGB2BGR))
    K = scene.intrinsics
    intrinsics = {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "width": scene.width,
                  "height": scene.height, "depth_scale": MILLIMETRE}
    if scene.depth_metric:
        mm = np.clip(np.round(scene.depth / MILLIMETRE), 0, np.iinfo(np.uint16).max)
        fileio.write_image(folder / "depth.png", mm.astype(np.uint16))
        (folder / "depth.npy").unlink(missing_ok=True)
    else:
        buffer = io.BytesIO()
        np.save(buffer, scene.depth.astype(np.float32))
        fileio.write_atomic(folder / "depth.npy", buffer.getvalue())
        (folder / "depth.png").unlink(missing_ok=True)
        intrinsics["depth_metric"] = False
    fileio.write_atomic(folder / "intrinsics.json", _json(intrinsics))
    write_candidates(folder / BOXES_FILE, scene.candidates)
    fileio.write_atomic(folder / "meta.json", _json(scene.meta))
    return folder


def _json(doc) -> bytes:
    def plain(o):  # numpy scalars and arrays, common in sim metadata
        if isinstance(o, (np.generic, np.ndarray)):
            return o.tolist()
        raise TypeError(f"{type(o).__name__} is not JSON-serialisable")
    return (json.dumps(doc, indent=2, default=plain) + "\n").encode()


# ----------------------------------------------------------------------------------------------
# files in general


class _CalibrationLoader(yamlfile.SafeLoader):
    """PyYAML's safe loader, also reading OpenCV's `cv2.FileStorage` YAML: its matrices are tagged
    `!!opencv-matrix` (a mapping of rows, cols, dt, data, as ROS calibration files hold untagged)."""


_CalibrationLoader.add_constructor("tag:yaml.org,2002:opencv-matrix",
                                   lambda loader, node: loader.construct_mapping(node, deep=True))


def read_document(path: Path):
    """A JSON or YAML file (by extension) as Python data; SceneError naming the file otherwise."""
    try:
        return yamlfile.read_file(path, _CalibrationLoader)
    except OSError as e:
        raise SceneError(f"{show_path(path)}: cannot read ({e.strerror})") from None
    except UnicodeDecodeError:
        raise SceneError(f"{show_path(path)}: not a text file (expected UTF-8 JSON or YAML)") from None
    except yamlfile.BadDocument as e:
        raise SceneError(f"{show_path(path)}: {e}") from None


@lru_cache(maxsize=None)
def _validator(definition: str) -> jsonschema.Draft202012Validator:
    schema = json.loads(resources.files("schemas").joinpath("scene_layout.schema.json").read_text())
    return jsonschema.Draft202012Validator({"$defs": schema["$defs"],
                                            "$ref": f"#/$defs/{definition}"})


def validate(doc, definition: str, path: Path) -> None:
    """Check doc against one definition of scene_layout.schema.json; SceneError at the first problem."""
    error = jsonschema.exceptions.best_match(_validator(definition).iter_errors(doc))
    if error is not None:
        # When no alternative fits, the alternatives' own description says what was expected.
        message = error.schema.get("description", error.message) if error.validator == "anyOf" \
            else error.message
        where = error.json_path.removeprefix("$").removeprefix(".")   # "$.fx" -> "fx"; the document itself: ""
        raise SceneError(f"{show_path(path)}: {f'{where}: ' if where else ''}{message}")


def show_path(path) -> str:
    """A path as the user would type it: relative to the working folder when inside it."""
    p = Path(path)
    try:   # abspath, not resolve: a link is named as the user named it, not by its target
        return Path(os.path.abspath(p)).relative_to(Path.cwd()).as_posix()
    except (ValueError, OSError):
        return str(p)


def _stem(name: str) -> str:
    return name[: -len(_ext(name))] if _ext(name) else name


def _ext(name: str) -> str:
    return os.path.splitext(name)[1].lower()
