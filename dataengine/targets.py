"""Target selection and 3D grounding (paper: "Target Selection and 3D Grounding").

For each target of a task: pick a candidate of the right role, jitter its box centre to mimic
natural pointing deviation, and back-project the jittered pixel with a robust depth:
p = ((u - cx) z / fx, (v - cy) z / fy, z).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dataengine.geometry import backproject, project, robust_depth
from dataengine.tasks import VERB, task_roles
from schemas.answer import AnswerTarget, assign
from schemas.scene import OBJECT, PLACE, Candidate, Scene


class TargetError(Exception):
    """The scene cannot supply the targets this task needs (the worker tries another task)."""


@dataclass
class Target:
    order: int
    role: str                       # OBJECT or PLACE (the candidate's role)
    verb: str                       # answer verb: pick / place / point
    candidate: int                  # index into scene.candidates
    label: str
    box: tuple[float, float, float, float]
    pixel: tuple[float, float]      # jittered pixel (u, v)
    jitter: tuple[float, float]     # (du, dv) as fractions of the box size
    point: np.ndarray               # 3D target in the camera frame
    depth_resamples: int            # how often the jitter was redrawn (no depth, off the mask, ambiguous)

    def to_dict(self) -> dict:
        return {"order": self.order, "role": self.role, "verb": self.verb, "candidate": self.candidate,
                "label": self.label, "box": [round(float(b), 2) for b in self.box],
                "pixel": [round(float(c), 2) for c in self.pixel],
                "jitter": [round(float(j), 4) for j in self.jitter],
                "point": [round(float(c), 5) for c in self.point],
                "depth_resamples": self.depth_resamples}

    def answer(self) -> AnswerTarget:
        return AnswerTarget(self.verb, self.label, *self.pixel)


def jittered_pixel(box, jitter: float, rng: np.random.Generator) -> tuple[tuple[float, float], tuple[float, float]]:
    """Box centre plus a uniform offset within ±jitter × box size; returns (pixel, fractions).

    A box runs along pixel edges (one round pixel (u, v) alone is [u, v, u+1, v+1]) and a pixel is
    OpenCV's (the top-left pixel's centre is (0, 0)): the centre of [x0, x1] is pixel (x0+x1)/2 - 0.5."""
    x0, y0, x1, y1 = box
    fu, fv = rng.uniform(-jitter, jitter, size=2) if jitter > 0 else (0.0, 0.0)
    return (((x0 + x1 - 1) / 2 + fu * (x1 - x0), (y0 + y1 - 1) / 2 + fv * (y1 - y0)),
            (float(fu), float(fv)))


def ground_target(scene: Scene, cand: Candidate, rng: np.random.Generator, cfg, index: int | None = None,
                  verb: str = "point") -> tuple[tuple[float, float], tuple[float, float], np.ndarray, int]:
    """A jittered pixel on the candidate with valid depth, and its back-projected 3D point.

    A pixel without depth (a hole), off the candidate's mask, or (given the candidate's `index`
    and the clause's `verb`) one that `schemas.answer.assign` would give to another candidate (a
    plate's pixel inside the box of the cup on it) is redrawn, up to cfg.depth_retries times; the
    count of redraws is returned so the dataset can report how often it happened.
    """
    h, w = scene.depth.shape
    boxes = np.array([c.box for c in scene.candidates], dtype=np.float64) if index is not None else None
    roles = [c.role for c in scene.candidates] if index is not None else None
    for attempt in range(cfg.depth_retries + 1):
        (u, v), frac = jittered_pixel(cand.box, cfg.jitter, rng)
        u, v = float(np.clip(u, 0, w - 1)), float(np.clip(v, 0, h - 1))
        if cand.mask is not None and not cand.mask[int(round(v)), int(round(u))]:
            continue
        if boxes is not None and assign((u, v), boxes, roles, verb) != index:
            continue
        z = robust_depth(scene.depth, u, v, cfg.depth_window)
        if z > 0:
            return (u, v), frac, backproject(u, v, z, scene.intrinsics), attempt
    raise TargetError(f"no pixel of {cand.label!r} with valid depth that names it alone after "
                      f"{cfg.depth_retries} tries")


TABLE_SPOT = "table spot"


def table_spot(scene: Scene, table: np.ndarray, up: np.ndarray, rng: np.random.Generator,
               size: float = 0.08) -> Candidate | None:
    """A free place on the table near the objects, as a candidate whose box is the image of a
    `size` x `size` metre square on the table: "put it there" needs no plate to point at."""
    H, W = table.shape
    free = table.copy()
    boxes = np.array([c.box for c in scene.candidates]) if scene.candidates else np.zeros((0, 4))
    for x0, y0, x1, y1 in boxes:
        free[max(0, int(y0) - 15): int(y1) + 15, max(0, int(x0) - 15): int(x1) + 15] = False
    if len(boxes):  # near the objects: within their joint extent, grown by a third
        x0, y0 = boxes[:, 0].min(), boxes[:, 1].min()
        x1, y1 = boxes[:, 2].max(), boxes[:, 3].max()
        gx, gy = (x1 - x0) / 3, (y1 - y0) / 3
        near = np.zeros_like(free)
        near[max(0, int(y0 - gy)): int(y1 + gy), max(0, int(x0 - gx)): int(x1 + gx)] = True
        free &= near
    vs, us = np.nonzero(free[::4, ::4])
    if not len(vs):
        return None
    j = int(rng.integers(len(vs)))
    u, v = float(us[j] * 4), float(vs[j] * 4)
    p = backproject(u, v, float(scene.depth[int(v), int(u)]), scene.intrinsics)
    e1 = np.cross(up, [0.0, 0.0, 1.0])
    if np.linalg.norm(e1) < 1e-6:          # a camera looking straight down the table normal
        e1 = np.cross(up, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    corners = np.array([p + a * e1 + b * e2 for a in (-size / 2, size / 2) for b in (-size / 2, size / 2)])
    uv = project(corners, scene.intrinsics) + 0.5     # OpenCV pixels to pixel edges, as boxes are
    box = (max(0.0, uv[:, 0].min()), max(0.0, uv[:, 1].min()), min(W, uv[:, 0].max()), min(H, uv[:, 1].max()))
    mask = np.zeros((H, W), bool)
    mask[int(box[1]):int(np.ceil(box[3])), int(box[0]):int(np.ceil(box[2]))] = True
    return Candidate(TABLE_SPOT, box, PLACE, 1.0, mask & table)


def select_targets(scene: Scene, task: str, rng: np.random.Generator, cfg, spot=None,
                   jitter_rng: np.random.Generator | None = None) -> list[Target]:
    """The targets of one task, in pointing order (objects without repetition, then a place).

    The jitter is drawn from `jitter_rng` (default `rng`): a stream of its own leaves the choice
    of targets, and all that `rng` draws after it, the same whatever the jitter and its redraws.

    `spot` makes a free table place (see `table_spot`) when the scene has no place candidate;
    it is appended to scene.candidates for the sample so that it has an index like the others.
    """
    jitter_rng = rng if jitter_rng is None else jitter_rng
    roles = task_roles(task, rng, cfg.sequence_objects, cfg.point_targets)
    pools = {OBJECT: [i for i, c in enumerate(scene.candidates) if c.role == OBJECT],
             PLACE: [i for i, c in enumerate(scene.candidates) if c.role == PLACE],
             "any": list(range(len(scene.candidates)))}
    chosen: list[int] = []
    for role in roles:
        pool = [i for i in pools[role] if i not in chosen]
        if not pool and role == PLACE and spot is not None:
            cand = spot(rng)
            if cand is not None:
                scene.candidates.append(cand)
                pool = [len(scene.candidates) - 1]
        if not pool:
            raise TargetError(f"task {task} needs another {role} candidate, scene has too few")
        chosen.append(pool[int(rng.integers(len(pool)))])
    targets = []
    for order, idx in enumerate(chosen):
        cand = scene.candidates[idx]
        pixel, frac, point, resamples = ground_target(scene, cand, jitter_rng, cfg, idx, VERB[task][cand.role])
        targets.append(Target(order, cand.role, VERB[task][cand.role], idx, cand.label, tuple(cand.box),
                              pixel, frac, point, resamples))
    return targets


def task_needs(task: str, cfg) -> tuple[int, int, int]:
    """(objects, places, candidates of any role) a task needs at least (`cfg` a TargetConfig)."""
    need_obj = {"grab": 1, "grab_and_move": 1, "grab_sequence": cfg.sequence_objects[0], "point": 0}[task]
    need_place = 1 if task in ("grab_and_move", "grab_sequence") else 0
    return need_obj, need_place, max(cfg.point_targets[0] if task == "point" else 0, 1)


def feasible_tasks(scene: Scene, tasks, cfg, table_places: bool = False) -> list[str]:
    """Tasks this scene's candidates can supply (e.g. no place -> no grab_and_move, unless free
    table spots may serve as places)."""
    n_obj, n_place = len(scene.objects()), len(scene.places()) + (1 if table_places else 0)
    return [t for t in tasks if all(have >= need for have, need in
                                    zip((n_obj, n_place, len(scene.candidates)), task_needs(t, cfg)))]


def why_no_task(scene: Scene, tasks, cfg, table_places: bool = False) -> str:
    """What the scene lacks for each of `tasks`, e.g. "grab_sequence needs 2 objects and 1 place"."""
    n_obj, n_place = len(scene.objects()), len(scene.places())
    wants = []
    for t in tasks:
        obj, place, any_ = task_needs(t, cfg)
        parts = [f"{obj} object(s)" if obj else "", f"{place} place(s)" if place else "",
                 f"{any_} candidate(s)" if t == "point" else ""]
        wants.append(f"{t} needs {' and '.join(x for x in parts if x)}")
    spots = " (free table spots count as a place)" if table_places else ""
    return (f"{'; '.join(wants)}; the scene has {n_obj} object(s) and {n_place} place(s){spots}")
