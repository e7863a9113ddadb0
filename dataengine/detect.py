"""Candidate objects for scenes that come without them (paper: "Target Selection and 3D
Grounding": candidates are detected first, then targets are sampled from them).

    scene, _ = load_annotated(ref)                  # a scene with its annotations, if any
    candidates = detect(scene)                      # those, else the no-weights `tabletop` detector
    candidates = detect(scene, "gdino", labels="block . plate . cup", weights="./grounding-dino-tiny")
    report = detect_folder("./my_captures")         # what `gesdata detect` runs
    counts = evaluate(candidates, truth)            # recall / precision at IoU >= 0.5

Methods (`METHODS`):
- `annotations`: the scene's own files (dataengine/annotations.py).
- `tabletop`: RGB-D alone, no learned weights (dataengine/tabletop_detector.py).
- `gdino`: GroundingDINO through transformers, from a local folder only (`pip install .[hf]`).
- `auto`: annotations where the scene has them, else gdino when weights are given, else tabletop.
"""
from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from dataengine.annotations import CocoIndex, load_annotated, read_object_mask
from dataengine.errors import SceneError, UserError, writable_folder
from dataengine.inspect import caption, put_label, tile_grid, write_png
from dataengine.progress import progress_bar
from dataengine.scenes import DETECTED_BY, candidates_source, discover, show_path, sidecar, write_candidates
from dataengine.tabletop_detector import TabletopConfig, tabletop
from schemas.scene import Candidate, Scene, default_role

log = logging.getLogger("gesdata")

METHODS = ("auto", "annotations", "tabletop", "gdino")
# What GroundingDINO looks for when no --labels are given: things on a table that people point at.
DEFAULT_PROMPT = "block . cup . mug . bowl . plate . bottle . can . box . fruit . toy"
OUT_FOLDER = ".detect"  # hidden, so that discover does not take overlays for scenes
# Pixels: the shorter side a detected box needs to be pointed at. Thinner ones were strips of table
# at a far edge or of another object's rim: on the shared uoc_demo and osd scenes 33 of 120 and 19
# of 89 tabletop boxes, and 21 of 80 generated samples pointed at one.
MIN_DETECTED_PX = 10
# Millimetres: the longer side a detected box needs at its depth (the median valid depth inside it).
# On transparent captures (cleargrasp_d435) the tabletop detector's boxes included flecks where the
# sensor saw an edge or a reflection of the glass, 27 of its 98 boxes under 25 mm and samples
# pointing at them; the built-in scenes' 298 boxes found of 299 objects all stay.
MIN_DETECTED_MM = 20.0


def pointable(candidates: list[Candidate], scene: Scene | None = None) -> list[Candidate]:
    """Candidates less those whose box is under MIN_DETECTED_PX on its shorter side, and, with the
    `scene`, under MIN_DETECTED_MM on its longer side at its depth (a box with no valid depth inside
    is kept: nothing says how big it is; so is every box of a scene whose depth is not metric)."""
    kept = [c for c in candidates if min(c.box[2] - c.box[0], c.box[3] - c.box[1]) >= MIN_DETECTED_PX]
    if scene is None or not scene.depth_metric:
        return kept
    return [c for c in kept if not _smaller_than(c, scene, MIN_DETECTED_MM / 1000)]


def _smaller_than(c: Candidate, scene: Scene, metres: float) -> bool:
    K, depth = scene.intrinsics, scene.depth
    x0, y0 = max(int(c.box[0]), 0), max(int(c.box[1]), 0)
    x1, y1 = min(int(np.ceil(c.box[2])), depth.shape[1]), min(int(np.ceil(c.box[3])), depth.shape[0])
    z = depth[y0:y1, x0:x1]
    z = z[z > 0]
    if not z.size:
        return False
    zm = float(np.median(z))
    return max((c.box[2] - c.box[0]) * zm / K.fx, (c.box[3] - c.box[1]) * zm / K.fy) < metres


def detect(scene: Scene, method: str = "auto", *, labels: str | None = None, weights=None,
           config: TabletopConfig = TabletopConfig()) -> list[Candidate]:
    """The candidate objects of one scene by `method` (see the module docstring).

    `scene.candidates` are its annotations (`load_annotated` fills them in). Raises SceneError
    (one line; the caller names the scene) when the method finds nothing or cannot run on it.
    """
    method = resolve_method(method, bool(scene.candidates), weights)
    if method == "annotations":
        if not scene.candidates:
            raise SceneError("no annotations (boxes.json, LabelMe, instance masks "
                             "or a COCO entry)")
        return scene.candidates
    # A detector's boxes too thin to point at are left out (annotations are the user's own).
    if method == "tabletop":
        found = pointable(tabletop(scene, config), scene)
        if not found:
            raise SceneError(f"no object of {MIN_DETECTED_PX} px and {MIN_DETECTED_MM:g} mm or more found above "
                             "the table plane")
        return found
    found = grounding_dino(weights)(scene, labels or DEFAULT_PROMPT)
    kept = pointable(found, scene)
    if not kept:
        raise SceneError(f"GroundingDINO found none of {labels or DEFAULT_PROMPT!r}"
                         + (f" of {MIN_DETECTED_PX} px and {MIN_DETECTED_MM:g} mm or more" if found else ""))
    return kept


def resolve_method(method: str, annotated: bool, weights) -> str:
    """`auto` made concrete; a method that cannot run as asked is a UserError."""
    if method not in METHODS:
        raise UserError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
    if method == "auto":
        return "annotations" if annotated else ("gdino" if weights is not None else "tabletop")
    if method == "gdino" and weights is None:
        raise UserError("--method gdino needs --weights: a local GroundingDINO folder (config.json, "
                        "model.safetensors, the processor files); nothing is downloaded")
    return method


# ----------------------------------------------------------------------------------------------
# GroundingDINO


@lru_cache(maxsize=2)
def grounding_dino(weights) -> "GroundingDino":
    """The model of a weights folder, loaded once per process."""
    return GroundingDino(weights)


class GroundingDino:
    """GroundingDINO (transformers' GroundingDinoForObjectDetection and its processor) from a
    local folder; transformers is imported only here, so it stays an optional extra."""

    def __init__(self, weights, box_threshold: float = 0.35, text_threshold: float = 0.25,
                 nms_iou: float = 0.5):
        path = Path(weights)
        self.where = show_path(path)
        self.box_threshold, self.text_threshold, self.nms_iou = box_threshold, text_threshold, nms_iou
        try:
            model_type = json.loads((path / "config.json").read_text()).get("model_type", "")
        except (OSError, ValueError, AttributeError):
            model_type = None
        if model_type != "grounding-dino":
            found = ("no readable config.json" if model_type is None else "its config.json names no model_type"
                     if not model_type else f"its config.json has model_type {model_type!r}")
            raise UserError(f"{self.where}: not a GroundingDINO model folder ({found})")
        try:
            import torch
            from transformers import AutoProcessor, GroundingDinoForObjectDetection
        except ImportError:
            raise UserError("--method gdino needs transformers: pip install '.[hf]'") from None
        self.torch = torch
        try:
            self.processor = AutoProcessor.from_pretrained(path, local_files_only=True)
            self.model = GroundingDinoForObjectDetection.from_pretrained(path, local_files_only=True).eval()
        except Exception as e:  # a broken folder fails in library-specific ways (safetensors, tokenizers)
            reason = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise UserError(f"{self.where}: cannot load GroundingDINO from it ({reason})") from None

    def __call__(self, scene: Scene, prompt: str) -> list[Candidate]:
        """Boxes for the phrases of `prompt` ("block . plate . cup"), one label each, after
        class-agnostic non-maximum suppression (the model proposes one object several times)."""
        phrases = [p.strip().lower() for p in prompt.split(".") if p.strip()]
        if not phrases:
            raise UserError(f"--labels {prompt!r} names nothing; give phrases separated by ' . '")
        inputs = self.processor(images=scene.rgb, text=phrases, return_tensors="pt")
        with self.torch.no_grad():
            outputs = self.model(**inputs)
        result = self.processor.post_process_grounded_object_detection(
            outputs, inputs["input_ids"], threshold=self.box_threshold, text_threshold=self.text_threshold,
            target_sizes=[(scene.height, scene.width)])[0]
        boxes, scores, labels = [], [], []
        for box, score, text in zip(result["boxes"].tolist(), result["scores"].tolist(), result["text_labels"]):
            label = _nearest_phrase(text, phrases)
            x0, y0, x1, y1 = np.clip(box, 0, [scene.width, scene.height] * 2)
            if label and x1 > x0 and y1 > y0:
                boxes.append((x0, y0, x1, y1))
                scores.append(score)
                labels.append(label)
        keep = cv2.dnn.NMSBoxes([(x0, y0, x1 - x0, y1 - y0) for x0, y0, x1, y1 in boxes], scores,
                                self.box_threshold, self.nms_iou) if boxes else []
        return [Candidate(labels[i], tuple(float(b) for b in boxes[i]), default_role(labels[i]),
                          float(scores[i])) for i in sorted(np.ravel(keep), key=lambda i: -scores[i])]


def _nearest_phrase(text: str, phrases: list[str]) -> str | None:
    """The prompt phrase sharing most words with the text the model read off its tokens."""
    words = set(text.replace(".", " ").split())
    best = max(phrases, key=lambda p: len(words & set(p.split())))
    return best if words & set(best.split()) else None


# ----------------------------------------------------------------------------------------------
# a folder of scenes


@dataclass
class Counts:
    """Detections matched one-to-one to ground truth at box IoU >= 0.5, by object count.

    Precision needs ground truth that names every object; a mask of some objects (ClearGrasp's
    transparent ones) gives recall only, so its scenes add nothing to `found`.
    """

    truth: int = 0
    matched: int = 0
    found: int = 0           # detections in scenes whose ground truth is complete
    found_matched: int = 0

    @property
    def recall(self) -> float | None:
        return self.matched / self.truth if self.truth else None

    @property
    def precision(self) -> float | None:
        return self.found_matched / self.found if self.found else None

    def __add__(self, other: "Counts") -> "Counts":
        return Counts(*(a + b for a, b in zip(dataclasses.astuple(self), dataclasses.astuple(other))))


@dataclass
class SceneResult:
    scene_id: str
    method: str                     # what gave the candidates
    candidates: int
    written: str | None = None      # the candidates file, when one was written
    overlay: str | None = None
    counts: Counts | None = None    # --eval: against the scene's ground truth
    truth: str | None = None        # --eval: "annotations", "mask" (recall only) or None (none)


@dataclass
class FolderReport:
    out: Path
    results: list[SceneResult] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    sheet: Path | None = None

    @property
    def totals(self) -> Counts:
        return sum((r.counts for r in self.results if r.counts is not None), Counts())


def detect_folder(scenes, method: str = "auto", *, labels: str | None = None, weights=None,
                  annotations=None, out=None, evaluate_only: bool = False, overwrite: bool = False,
                  intrinsics=None, depth_scale=None, config: TabletopConfig = TabletopConfig(),
                  progress: bool = False) -> FolderReport:
    """Candidates for every scene under `scenes`, an overlay per scene and one contact sheet.

    Candidates are written where `discover` finds them (`boxes.json` / `<scene stem>.boxes.json`)
    or, with `out`, to `out/<scene id>.boxes.json`; a scene's own candidates file is never
    replaced unless `overwrite`. Overlays and the sheet go to `out` (default: `scenes/.detect`).
    With `evaluate_only` nothing is written beside the scenes (their files are the ground truth):
    the detector runs as if there were no annotations and is scored against them, or against the
    scene mask (recall only). A scene that cannot be used is skipped with one line.
    """
    if evaluate_only and method == "annotations":
        raise UserError("--eval scores a detector against the annotations; use --method tabletop, "
                        "gdino or auto")
    resolve_method(method, False, weights)  # a bad method or a missing --weights stops here
    refs, warnings = discover(scenes, intrinsics=intrinsics, depth_scale=depth_scale)
    report = FolderReport(Path(out) if out is not None else Path(scenes) / OUT_FOLDER, skipped=list(warnings))
    if weights is not None and method in ("gdino", "auto"):
        grounding_dino(weights)             # a folder that is no model is one error, not one per scene
    writable_folder(report.out, "cannot write the overlays there" + ("" if out is not None else "; pass --out"))
    coco = CocoIndex(annotations) if annotations is not None else None
    tiles = []
    with progress_bar("scenes", progress) as bar:
        task = bar.add_task("detecting", total=len(refs))
        for ref in refs:
            try:
                result, tile = _one_scene(ref, method, labels, weights, coco, out, evaluate_only,
                                          overwrite, config)
            except SceneError as e:
                report.skipped.append(f"skipping scene {ref.scene_id}: {e}")
            else:
                result.overlay = str(write_png(report.out / "overlays" / f"{_file_name(ref.scene_id)}.png", tile))
                report.results.append(result)
                tiles.append(caption(_thumbnail(tile, len(refs)), _caption(result)))
            bar.advance(task)
    for line in report.skipped:
        log.warning(line)
    if tiles:
        report.sheet = write_png(report.out / "sheet.png", tile_grid(tiles, _columns(len(tiles))))
    if evaluate_only:
        _write_eval(report)
    return report


def _one_scene(ref, method, labels, weights, coco, out, evaluate_only, overwrite, config
               ) -> tuple[SceneResult, np.ndarray]:
    if evaluate_only and ref.boxes and (candidates_source(ref.boxes) or "").startswith(DETECTED_BY):
        ref = dataclasses.replace(ref, boxes=None)   # a detector's own output is no ground truth
    scene, source = load_annotated(ref, coco)
    truth, kind = None, None
    if evaluate_only:
        truth, kind = (scene.candidates, "annotations") if scene.candidates else (None, None)
        if truth is None and "mask" in scene.meta:
            truth, kind = read_object_mask(scene.meta["mask"]), "mask"
        scene = dataclasses.replace(scene, candidates=[])
    used = resolve_method(method, bool(scene.candidates), weights)
    found = detect(scene, used, labels=labels, weights=weights, config=config)
    result = SceneResult(ref.scene_id, used, len(found), truth=kind)
    if truth is not None:
        result.counts = evaluate(found, truth, complete=kind == "annotations")
    if not evaluate_only:
        result.written = _write_found(ref, found, source if used == "annotations" else None, out, overwrite,
                                      None if used == "annotations" else f"{DETECTED_BY} ({used})")
    return result, draw_candidates(scene, found, truth)


def _write_found(ref, found: list[Candidate], source: Path | None, out, overwrite: bool,
                maker: str | None = None) -> str | None:
    """Write a scene's candidates where they belong (see detect_folder), saying which detector
    made them (`maker`); None when they are the annotations of that very file already."""
    dest = Path(out) / f"{ref.scene_id}.boxes.json" if out is not None else sidecar(ref, "boxes.json")
    if source == dest:
        return None
    if dest.exists() and out is None and not overwrite:
        raise SceneError(f"{show_path(dest)} exists (its annotations?); pass --overwrite to replace "
                         "it or --out to write elsewhere")
    try:
        write_candidates(dest, found, maker)
    except OSError as e:
        advice = "" if out is not None else "; pass --out"
        raise SceneError(f"{show_path(dest)}: cannot write ({e.strerror}){advice}") from None
    return str(dest)


def _file_name(scene_id: str) -> str:
    return scene_id.replace("/", "__")


def _caption(r: SceneResult) -> list[str]:
    line = f"{r.scene_id}: {r.candidates} by {r.method}"
    if r.counts is not None:
        line += f", {r.counts.matched}/{r.counts.truth} found"
    return [line]


def _columns(n: int) -> int:
    return max(1, min(20, int(np.ceil(np.sqrt(n * 0.75)))))


def _thumbnail(img: np.ndarray, n: int) -> np.ndarray:
    """Tiles small enough that the whole folder fits one page (about 2560 pixels wide)."""
    width = min(img.shape[1], int(np.clip(2560 // _columns(n), 128, 640)))
    height = round(img.shape[0] * width / img.shape[1])
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)


def _write_eval(report: FolderReport) -> None:
    t = report.totals
    doc = {"iou": 0.5, "recall": t.recall, "precision": t.precision, **dataclasses.asdict(t),
           "scenes": [{"scene_id": r.scene_id, "method": r.method, "candidates": r.candidates,
                       "truth": r.truth, **(dataclasses.asdict(r.counts) if r.counts else {})}
                      for r in report.results], "skipped": report.skipped}
    try:
        report.out.mkdir(parents=True, exist_ok=True)
        (report.out / "eval.json").write_text(json.dumps(doc, indent=1) + "\n")
    except OSError as e:
        raise UserError(f"{show_path(report.out / 'eval.json')}: cannot write ({e.strerror})") from None


def format_report(report: FolderReport) -> str:
    """What `gesdata detect` prints: one line per scene, then the totals."""
    lines = []
    for r in report.results:
        line = f"{r.scene_id}: {r.candidates} candidate(s) by {r.method}"
        if r.counts is not None:
            c = r.counts
            line += f"; {c.matched}/{c.truth} of the {'annotated' if r.truth == 'annotations' else 'masked'} objects"
            if c.found:
                line += f", {c.found_matched}/{c.found} detections right"
        elif r.written:
            line += f" -> {show_path(r.written)}"
        lines.append(line)
    found = [r.candidates for r in report.results]
    if found:
        lines.append(f"{len(found)} scene(s), {sum(found)} candidates ({min(found)}-{max(found)} per scene, "
                     f"mean {np.mean(found):.1f})")
    t = report.totals
    if t.truth:
        lines.append(f"recall {t.recall:.1%} ({t.matched}/{t.truth})" + (
            f", precision {t.precision:.1%} ({t.found_matched}/{t.found})" if t.found else
            ", precision not measured (the ground truth covers only some objects)") + " at IoU >= 0.5")
    if report.skipped:
        lines.append(f"{len(report.skipped)} scene(s) skipped (see the warnings above)")
    if report.results:
        lines.append(f"overlays in {show_path(report.out / 'overlays')}" +
                     (f", contact sheet {show_path(report.sheet)}" if report.sheet else ""))
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# evaluation


def box_iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def evaluate(found: list[Candidate], truth: list[Candidate], iou: float = 0.5,
             complete: bool = True) -> Counts:
    """Greedy one-to-one matching, best box IoU first (as VOC and COCO match). `complete`: the
    truth names every object, so unmatched detections are false ones."""
    pairs = sorted(((box_iou(f.box, t.box), i, j) for i, f in enumerate(found)
                    for j, t in enumerate(truth)), reverse=True)
    used_f, used_t = set(), set()
    for value, i, j in pairs:
        if value < iou:
            break
        if i not in used_f and j not in used_t:
            used_f.add(i)
            used_t.add(j)
    n = len(used_t)
    return Counts(len(truth), n, len(found) if complete else 0, n if complete else 0)


# ----------------------------------------------------------------------------------------------
# pictures

_TINTS = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
          (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128), (170, 110, 40)]


def draw_candidates(scene: Scene, candidates: list[Candidate], truth: list[Candidate] | None = None
                    ) -> np.ndarray:
    """The scene's colour image with each candidate's mask tinted, its box, label and score;
    ground-truth boxes (for --eval) in thin white."""
    out = scene.rgb.astype(np.float32)
    s = max(1, round(scene.width / 640))
    for i, c in enumerate(candidates):
        if c.mask is not None:
            out[c.mask] = 0.5 * out[c.mask] + 0.5 * np.array(_TINTS[i % len(_TINTS)], np.float32)
    out = out.astype(np.uint8)
    for t in truth or []:
        x0, y0, x1, y1 = map(int, t.box)
        cv2.rectangle(out, (x0, y0), (x1 - 1, y1 - 1), (255, 255, 255), s, cv2.LINE_AA)
    for i, c in enumerate(candidates):
        tint = _TINTS[i % len(_TINTS)]
        x0, y0, x1, y1 = map(int, c.box)
        cv2.rectangle(out, (x0, y0), (x1 - 1, y1 - 1), tint, 2 * s, cv2.LINE_AA)
        put_label(out, f"{c.label} {c.score:.2f}", (x0, max(14 * s, y0 - 4 * s)), tint, 0.45 * s, s)
    return out
