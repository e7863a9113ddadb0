"""Candidates from the files people label scenes with: our candidates file (boxes.json), LabelMe
JSON, instance-mask PNGs with a labels file, and COCO instances JSON.

Where each is found for a scene (the layout rules are in schemas/SCENE_LAYOUT.md, "Annotations"):

| format | file |
|---|---|
| candidates file | `boxes.json` / `<scene stem>.boxes.json` (read by `load_scene`) |
| LabelMe | `<colour file stem>.json` beside the colour file, as LabelMe saves it |
| instance masks | `instances.png` / `<scene stem>.instances.png`, ids from `labels.json` in that folder |
| COCO | one file for a whole folder, given explicitly (`--annotations`), matched by `file_name` |

Every reader returns `Candidate`s with box, label, role (from the label unless stated), score 1
and a mask where the format has one; bad files raise `SceneError` naming the file.
"""
from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from dataengine.errors import SceneError
from dataengine.scenes import (SceneRef, check_label, fit_candidates, load_scene, read_document, read_image,
                               show_path, sidecar, validate)
from schemas.scene import Candidate, Scene, default_role

log = logging.getLogger("gesdata")

INSTANCES_FILE = "instances.png"
LABELS_FILE = "labels.json"
MAX_SIDE = 1 << 15    # pixels: the longest image side a LabelMe file may state (past any camera)


def load_annotated(ref: SceneRef, coco: "CocoIndex | None" = None) -> tuple[Scene, Path | None]:
    """`load_scene` with the candidates of the first annotation found in the order of the table
    above, and the file they came from (None: the scene has none)."""
    scene = load_scene(ref)
    if scene.candidates:
        return scene, Path(ref.boxes)
    labelme = Path(ref.color).with_suffix(".json")
    instances = sidecar(ref, INSTANCES_FILE)
    if labelme.is_file():
        found, source = read_labelme(labelme, (scene.height, scene.width)), labelme
    elif instances.is_file():
        labels = instances.parent / LABELS_FILE
        found, source = read_instance_mask(instances, labels if labels.is_file() else None), instances
    elif coco is not None:
        found, source = coco.candidates(ref), coco.path
    else:
        return scene, None
    scene.candidates = fit_candidates(found, scene.width, scene.height, source)
    return scene, source if scene.candidates else None


def read_object_mask(path, min_area: float = 0.0005) -> list[Candidate]:
    """The objects of a binary mask (ClearGrasp's `-mask.png`: its transparent objects): one per
    connected region of at least `min_area` of the image. Touching objects count as one, so it is
    ground truth for recall only (and only for the objects it covers)."""
    path = Path(path)
    img = read_image(path, cv2.IMREAD_UNCHANGED)
    mask = (img != 0) if img.ndim == 2 else (img != 0).any(axis=2)
    n, cc, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    return [_from_mask("masked object", cc == i) for i in range(1, n)
            if stats[i, cv2.CC_STAT_AREA] >= min_area * mask.size]


# ----------------------------------------------------------------------------------------------
# LabelMe


def read_labelme(path, image_size: tuple[int, int] | None = None) -> list[Candidate]:
    """A LabelMe file: polygons, rectangles and circles become candidates; shapes that share a
    `group_id` and a label are one object (LabelMe's convention for an object drawn in parts).
    `image_size` (height, width) is the image's, which the file's imageHeight/imageWidth must be."""
    path = Path(path)
    doc = read_document(path)
    if not isinstance(doc, dict) or not isinstance(doc.get("shapes"), list):
        raise SceneError(f"{show_path(path)}: not a LabelMe file (no \"shapes\" list)")
    try:
        size = (int(doc["imageHeight"]), int(doc["imageWidth"]))
    except (KeyError, TypeError, ValueError, OverflowError):
        raise SceneError(f"{show_path(path)}: LabelMe file without imageHeight/imageWidth") from None
    if image_size is not None and size != tuple(image_size):
        raise SceneError(f"{show_path(path)}: drawn on a {size[1]}x{size[0]} image (imageWidth, imageHeight), "
                         f"but the image is {image_size[1]}x{image_size[0]}")
    if not (0 < size[0] <= MAX_SIDE and 0 < size[1] <= MAX_SIDE):
        raise SceneError(f"{show_path(path)}: imageWidth x imageHeight {size[1]}x{size[0]} is no image size")
    objects: dict[tuple, np.ndarray] = {}
    for i, shape in enumerate(doc["shapes"]):
        where = f"{show_path(path)}: shapes[{i}]"
        if not isinstance(shape, dict):
            raise SceneError(f"{where}: a shape is an object with label, points and shape_type")
        group = shape.get("group_id")
        if group is not None and (isinstance(group, bool) or not isinstance(group, (int, str))):
            raise SceneError(f"{where}: group_id must be a whole number, a name or null, got {group!r}")
        kind = shape.get("shape_type") or "polygon"
        if kind not in ("polygon", "rectangle", "circle"):
            log.warning("%s: a %s is not an object outline; ignored", where, kind)
            continue
        label = shape.get("label")
        if not isinstance(label, str) or not label.strip():
            raise SceneError(f"{where}: no label")
        check_label(label, where)
        pts = _points(shape.get("points"), where, size)
        key = (label, group) if group is not None else (label, "shape", i)
        mask = objects.setdefault(key, np.zeros(size, np.uint8))
        if kind == "rectangle":
            (x0, y0), (x1, y1) = pts.min(0), pts.max(0)
            cv2.rectangle(mask, (round(x0), round(y0)), (round(x1) - 1, round(y1) - 1), 1, -1)
        elif kind == "circle":
            radius = float(np.linalg.norm(pts[1] - pts[0]))
            cv2.circle(mask, tuple(int(round(c)) for c in pts[0]), round(radius), 1, -1)
        else:
            cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], 1)
    return [c for (label, *_), mask in objects.items() if (c := _from_mask(label, mask > 0)) is not None]


def _points(points, where: str, size: tuple[int, int]) -> np.ndarray:
    """[x, y] pairs as (n, 2) float, at most 1.5 image sizes beyond the (height, width) image's
    edge: OpenCV draws in int32, and a point at 3e9 wrapped and hung fillPoly."""
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        pts = None
    if pts is None or pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2 or not np.isfinite(pts).all():
        raise SceneError(f"{where}: points must be a list of at least two [x, y] pairs")
    extent = np.array(size[::-1], np.float64)
    if (np.abs(pts - extent / 2) > 2 * extent).any():
        raise SceneError(f"{where}: points lie far outside the {size[1]}x{size[0]} image")
    return pts


# ----------------------------------------------------------------------------------------------
# instance masks


def read_instance_mask(path, labels=None) -> list[Candidate]:
    """One candidate per id of an instance-mask PNG (0 = background; 8- or 16-bit, one channel).

    `labels` is a labels file (`labels_file` in schemas/scene_layout.schema.json: id -> label,
    or id -> {label, role}); without one an object is called "object <id>". An id in the mask
    that the labels file does not name is an error, so a wrong mapping is not used silently.
    """
    path = Path(path)
    ids_img = read_image(path, cv2.IMREAD_UNCHANGED)
    if ids_img.ndim != 2 or ids_img.dtype.kind != "u":
        raise SceneError(f"{show_path(path)}: an instance mask must be one channel of integer ids "
                         f"(8- or 16-bit PNG), got {ids_img.dtype} with shape {ids_img.shape}")
    names = read_labels(labels) if labels is not None else {}
    ids = [int(i) for i in np.unique(ids_img) if i != 0]
    if labels is not None:
        unnamed = [i for i in ids if i not in names]
        if unnamed:
            raise SceneError(f"{show_path(path)}: ids {', '.join(map(str, unnamed))} have no label in "
                             f"{show_path(labels)}")
    out = []
    for i in ids:
        label, role = names.get(i, (f"object {i}", None))
        cand = _from_mask(label, ids_img == i, role)
        if cand is not None:
            out.append(cand)
    return out


def read_labels(path) -> dict[int, tuple[str, str | None]]:
    """A labels file: {"1": "red block", "2": {"label": "blue plate", "role": "place"}}."""
    path = Path(path)
    doc = read_document(path)
    validate(doc, "labels_file", path)
    out = {}
    for key, value in doc.items():
        label, role = (value, None) if isinstance(value, str) else (value["label"], value.get("role"))
        check_label(label, f"{show_path(path)}: id {key}")
        out[int(key)] = (label, role)
    return out


# ----------------------------------------------------------------------------------------------
# COCO


class CocoIndex:
    """A COCO instances file, its images matched to scenes by `file_name`.

    A scene matches an image whose file_name is the end of its colour file's path (so
    "image_color/test42.png" and "test42.png" both match .../image_color/test42.png); a bare
    name that several scenes end in matches none of them (it is said once).
    """

    def __init__(self, path):
        self.path = Path(path)
        doc = read_document(self.path)
        where = show_path(self.path)
        if not isinstance(doc, dict) or not all(isinstance(doc.get(k), list)
                                                for k in ("images", "annotations", "categories")):
            raise SceneError(f"{where}: not a COCO instances file (needs images, annotations and "
                             "categories lists)")
        try:
            self.categories = {int(c["id"]): str(c["name"]) for c in doc["categories"]}
        except (KeyError, TypeError, ValueError) as e:
            lacks = f"lacks {e}" if isinstance(e, KeyError) else "is not {id, name}"
            raise SceneError(f"{where}: a category entry {lacks} (categories need id, name)") from None
        self.images: dict[int, tuple[tuple, tuple[int, int]]] = {}
        for i, im in enumerate(doc["images"]):
            try:
                entry = (Path(im["file_name"]).parts, (int(im["height"]), int(im["width"])))
                key = im["id"]
            except (KeyError, TypeError, ValueError) as e:
                lacks = f"lacks {e}" if isinstance(e, KeyError) else "is not {id, file_name, width, height}"
                raise SceneError(f"{where}: images[{i}] {lacks} (images need id, file_name, width, height)") from None
            if not _whole(key):
                raise SceneError(f"{where}: images[{i}] has id {key!r}, not a whole number")
            if key in self.images:
                raise SceneError(f"{where}: images[{i}] has id {key}, which an image before it has too")
            self.images[key] = entry
        self.annotations: dict[int, list[dict]] = {}
        for i, a in enumerate(doc["annotations"]):
            if not isinstance(a, dict) or not {"image_id", "category_id", "bbox"} <= a.keys():
                raise SceneError(f"{where}: annotations[{i}] needs image_id, category_id and bbox")
            if not _whole(a["category_id"]) or a["category_id"] not in self.categories:
                raise SceneError(f"{where}: annotations[{i}] has category_id {a['category_id']!r}, which "
                                 "no category names")
            if not _whole(a["image_id"]) or a["image_id"] not in self.images:
                raise SceneError(f"{where}: annotations[{i}] has image_id {a['image_id']!r}, which no "
                                 "image has")
            box = a["bbox"]
            if not (isinstance(box, list) and len(box) == 4 and all(_number(b) for b in box)):
                raise SceneError(f"{where}: annotations[{i}] has bbox {box!r}, not [x, y, width, height]")
            self.annotations.setdefault(a["image_id"], []).append(a)

    def candidates(self, ref: SceneRef) -> list[Candidate]:
        parts = Path(ref.color).parts
        hits = [i for i, (name, _) in self.images.items() if parts[-len(name):] == name]
        if len(hits) > 1:
            log.warning("%s: %d images match %s; give file_name with its folder", show_path(self.path),
                        len(hits), show_path(ref.color))
            return []
        if not hits:
            return []
        _, size = self.images[hits[0]]
        out = []
        for a in self.annotations.get(hits[0], []):
            if a.get("iscrowd"):
                continue  # a crowd region is many objects, none of them a target
            where = f"{show_path(self.path)}: annotation {a.get('id', '?')}"
            label = self.categories[a["category_id"]]
            check_label(label, f"{where} (category {a['category_id']})")
            mask = _coco_mask(a.get("segmentation"), size, where)
            if mask is not None:
                cand = _from_mask(label, mask)
            else:
                x, y, w, h = (float(b) for b in a["bbox"])
                cand = Candidate(label, (x, y, x + w, y + h), default_role(label)) if w > 0 and h > 0 else None
            if cand is not None:
                out.append(cand)
            else:
                log.warning("%s: its %s is empty; dropped", where, "mask" if mask is not None else "bbox")
        return out


def _whole(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)


def _coco_mask(segmentation, size: tuple[int, int], where: str) -> np.ndarray | None:
    """A COCO segmentation (polygons, run-length encoded, or a list of either) as a bool mask;
    None when absent."""
    if not segmentation:
        return None
    parts = segmentation if isinstance(segmentation, list) else [segmentation]
    mask = np.zeros(size, bool)
    polygons = np.zeros(size, np.uint8)     # every polygon drawn on one canvas
    for part in parts:
        if isinstance(part, dict):
            mask |= _rle_mask(part, size, where)
            continue
        if not isinstance(part, list) or len(part) % 2:
            raise SceneError(f"{where}: a segmentation polygon is a flat list [x1, y1, x2, y2, ...] of "
                             f"x, y pairs, got {str(part)[:40]}")
        pts = _points([part[k:k + 2] for k in range(0, len(part), 2)], where, size)
        cv2.fillPoly(polygons, [np.round(pts).astype(np.int32)], 1)
    return mask | (polygons > 0)


def _rle_mask(rle: dict, size: tuple[int, int], where: str) -> np.ndarray:
    h, w = size
    counts = rle.get("counts")
    if isinstance(counts, str):
        counts = _rle_string(counts)
    if not (isinstance(counts, list) and all(_whole(c) and c >= 0 for c in counts) and sum(counts) == h * w):
        raise SceneError(f"{where}: segmentation is neither polygons nor an RLE of a {w}x{h} image")
    values = np.repeat(np.arange(len(counts)) % 2, counts).astype(bool)
    return values.reshape(w, h).T  # RLE runs go down the columns


def _rle_string(text: str) -> list[int]:
    """Decode COCO's compressed RLE string (pycocotools' rleFrString; pycocotools is not a
    dependency for these few lines): 5 bits per character, continued while bit 6 is set, runs
    after the second stored as differences from the run two back."""
    counts, i = [], 0
    while i < len(text):
        x, k, more = 0, 0, True
        while more:
            c = ord(text[i]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            i, k = i + 1, k + 1
            if not more and c & 0x10:
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


# ----------------------------------------------------------------------------------------------


def _from_mask(label: str, mask: np.ndarray, role: str | None = None) -> Candidate | None:
    """A candidate of the mask's box, its role from the label unless one is given."""
    return Candidate.from_mask(label, mask, role or default_role(label))
