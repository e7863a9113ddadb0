"""The answer text y: the targets in pointing order, each with its image coordinates.

    pick red block (612, 334) ; place blue plate (880, 402)

One clause per target, `<verb> <label> (<u>, <v>)`, joined by " ; ". The verb says the target's
role in the task (pick an object, place on/at a place, point at anything); (u, v) is the pointed
pixel in the original image, rounded to whole pixels. The trainer's tokenizer turns the numbers into
coordinate-bin tokens; `parse_answer` reads the text form back (e.g. a model's decoded output).
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from schemas.scene import OBJECT, PLACE

VERBS = ("pick", "place", "point")
SEPARATOR = " ; "
_CLAUSE = re.compile(r"^\s*(pick|place|point)\s+(.+?)\s*\(\s*(-?\d+(?:\.\d+)?)\s*,\s*(-?\d+(?:\.\d+)?)\s*\)\s*$")


@dataclass(frozen=True)
class AnswerTarget:
    verb: str
    label: str
    u: float
    v: float


def format_answer(targets: list[AnswerTarget]) -> str:
    return SEPARATOR.join(f"{t.verb} {t.label} ({round(t.u)}, {round(t.v)})" for t in targets)


def parse_answer(text: str) -> list[AnswerTarget]:
    """Inverse of format_answer. Raises ValueError on a malformed clause."""
    out = []
    for clause in text.split(";"):
        if not clause.strip():
            continue
        m = _CLAUSE.match(clause)
        if not m:
            raise ValueError(f"malformed answer clause: {clause.strip()!r}")
        out.append(AnswerTarget(m.group(1), m.group(2), float(m.group(3)), float(m.group(4))))
    return out


VERB_ROLE = {"pick": OBJECT, "place": PLACE}


def assign(point: tuple[float, float], boxes: np.ndarray, roles: list[str] | None = None, verb: str = "point") -> int:
    """The candidate a pointed pixel names: smallest box containing it, else the nearest box.

    Only candidates of the role the clause's verb names take part (pick: objects, place: places,
    point: all): a cup standing on a plate has a smaller box inside the plate's, and "place" at
    a pixel of the plate must still name the plate.

    Boxes run along pixel edges (x1, y1 exclusive) and a point is in OpenCV's pixel coordinates
    (a pixel's centre is a whole number), so a box covers x0 - 0.5 <= u <= x1 - 0.5.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4) - 0.5
    role = VERB_ROLE.get(verb)
    eligible = np.ones(len(b), bool)
    if roles is not None and role is not None and role in roles:
        eligible = np.array([r == role for r in roles])
    u, v = point
    inside = eligible & (b[:, 0] <= u) & (u <= b[:, 2]) & (b[:, 1] <= v) & (v <= b[:, 3])
    if inside.any():
        area = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
        return int(np.argmin(np.where(inside, area, np.inf)))
    du = np.maximum(np.maximum(b[:, 0] - u, 0), u - b[:, 2])
    dv = np.maximum(np.maximum(b[:, 1] - v, 0), v - b[:, 3])
    return int(np.argmin(np.where(eligible, du ** 2 + dv ** 2, np.inf)))
