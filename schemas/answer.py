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
