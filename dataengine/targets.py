"""Target selection and 3D grounding (paper: "Target Selection and 3D Grounding").

For each target of a task: pick a candidate of the right role, jitter its box centre to mimic
natural pointing deviation, and back-project the jittered pixel with a robust depth:
p = ((u - cx) z / fx, (v - cy) z / fy, z).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dataengine.geometry import backproject, robust_depth
from dataengine.tasks import VERB, task_roles
from schemas.answer import AnswerTarget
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
    depth_resamples: int            # how often the jitter was redrawn for want of depth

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
    """Box centre plus a uniform offset within ±jitter × box size; returns (pixel, fractions)."""
    x0, y0, x1, y1 = box
    fu, fv = rng.uniform(-jitter, jitter, size=2) if jitter > 0 else (0.0, 0.0)
    return ((x0 + x1) / 2 + fu * (x1 - x0), (y0 + y1) / 2 + fv * (y1 - y0)), (float(fu), float(fv))


def ground_target(scene: Scene, cand: Candidate, rng: np.random.Generator, cfg
                  ) -> tuple[tuple[float, float], tuple[float, float], np.ndarray, int]:
    """A jittered pixel on the candidate with valid depth, and its back-projected 3D point.

    A pixel without depth (a hole) or off the candidate's mask is redrawn, up to cfg.depth_retries
    times; the count of redraws is returned so the dataset can report how often it happened.
    """
    h, w = scene.depth.shape
    for attempt in range(cfg.depth_retries + 1):
        (u, v), frac = jittered_pixel(cand.box, cfg.jitter, rng)
        u, v = float(np.clip(u, 0, w - 1)), float(np.clip(v, 0, h - 1))
        if cand.mask is not None and not cand.mask[int(round(v)), int(round(u))]:
            continue
        z = robust_depth(scene.depth, u, v, cfg.depth_window)
        if z > 0:
            return (u, v), frac, backproject(u, v, z, scene.intrinsics), attempt
    raise TargetError(f"no valid depth on {cand.label!r} after {cfg.depth_retries} tries")


def select_targets(scene: Scene, task: str, rng: np.random.Generator, cfg) -> list[Target]:
    """The targets of one task, in pointing order (objects without repetition, then a place)."""
    roles = task_roles(task, rng, cfg.sequence_objects, cfg.point_targets)
    pools = {OBJECT: [i for i, c in enumerate(scene.candidates) if c.role == OBJECT],
             PLACE: [i for i, c in enumerate(scene.candidates) if c.role == PLACE],
             "any": list(range(len(scene.candidates)))}
    chosen: list[int] = []
    for role in roles:
        pool = [i for i in pools[role] if i not in chosen]
        if not pool:
            raise TargetError(f"task {task} needs another {role} candidate, scene has too few")
        chosen.append(pool[int(rng.integers(len(pool)))])
    targets = []
    for order, idx in enumerate(chosen):
        cand = scene.candidates[idx]
        pixel, frac, point, resamples = ground_target(scene, cand, rng, cfg)
        targets.append(Target(order, cand.role, VERB[task][cand.role], idx, cand.label, tuple(cand.box),
                              pixel, frac, point, resamples))
    return targets


def feasible_tasks(scene: Scene, tasks, cfg) -> list[str]:
    """Tasks this scene's candidates can supply (e.g. no place -> no grab_and_move)."""
    n_obj, n_place = len(scene.objects()), len(scene.places())
    ok = []
    for t in tasks:
        need_obj = {"grab": 1, "grab_and_move": 1, "grab_sequence": cfg.sequence_objects[0], "point": 0}[t]
        need_place = 1 if t in ("grab_and_move", "grab_sequence") else 0
        need_any = cfg.point_targets[0] if t == "point" else 0
        if n_obj >= need_obj and n_place >= need_place and len(scene.candidates) >= max(need_any, 1):
            ok.append(t)
    return ok
