"""Task types, their phrasings, and which candidates each one points at, in order.

Paper: "pick this up and put it there" style instructions whose deictic words ("this", "there")
only the gesture resolves. Every task has several phrasings; the answer names the targets.
"""
from __future__ import annotations

import numpy as np

from schemas.scene import OBJECT, PLACE

PHRASINGS = {
    "grab": (
        "Pick this up.",
        "Grab this one.",
        "Can you pick up this?",
        "Take this.",
        "Please hand me that one.",
        "Pick up that.",
    ),
    "grab_and_move": (
        "Pick this up and put it there.",
        "Move this over there.",
        "Put this one there.",
        "Take that and place it here.",
        "Grab this and put it over there.",
        "Could you move this to there?",
    ),
    # {objects}: a deictic word per object pointed at, as many as there are (see `phrase`).
    "grab_sequence": (
        "Pick up these in order and put them there.",
        "Take {objects}, and put them there.",
        "Grab these one by one and place them over there.",
        "First {objects}, all onto there.",
        "Move these there, in this order.",
    ),
    "point": (
        "Look at this.",
        "What is this?",
        "Check this out.",
        "See that one?",
    ),
}
# `point` at several targets reads in the plural.
PHRASINGS_MANY = {
    "point": (
        "Look at these.",
        "Look at {targets}.",
        "What are these?",
        "Check these out, in order.",
    ),
}
# The words a phrasing lists, one per target in pointing order (taken in turn), between them a
# separator and before the last another: "this, then this" had read as two objects of three.
LISTINGS = {
    "Take {objects}, and put them there.": (("this",), ", then ", ", then "),
    "First {objects}, all onto there.": (("this", "that"), ", then ", ", then "),
    "Look at {targets}.": (("this",), ", ", ", and "),
}

# The answer verb for a target of each role in each task.
VERB = {"grab": {OBJECT: "pick"}, "grab_and_move": {OBJECT: "pick", PLACE: "place"},
        "grab_sequence": {OBJECT: "pick", PLACE: "place"}, "point": {OBJECT: "point", PLACE: "point"}}


def task_roles(task: str, rng: np.random.Generator, sequence_objects=(2, 3), point_targets=(1, 3)
               ) -> list[str]:
    """The roles of the targets a task points at, in pointing order."""
    if task == "grab":
        return [OBJECT]
    if task == "grab_and_move":
        return [OBJECT, PLACE]
    if task == "grab_sequence":
        n = int(rng.integers(sequence_objects[0], sequence_objects[1] + 1))
        return [OBJECT] * n + [PLACE]
    if task == "point":
        n = int(rng.integers(point_targets[0], point_targets[1] + 1))
        return ["any"] * n
    raise ValueError(f"unknown task {task!r}")


def phrase(task: str, n_targets: int, rng: np.random.Generator) -> str:
    options = PHRASINGS_MANY[task] if n_targets > 1 and task in PHRASINGS_MANY else PHRASINGS[task]
    text = options[int(rng.integers(len(options)))]
    if text not in LISTINGS:
        return text
    words, sep, last = LISTINGS[text]
    n = n_targets - 1 if task == "grab_sequence" else n_targets   # its last target is the place
    said = [words[i % len(words)] for i in range(n)]
    listed = sep.join(said[:-1]) + last + said[-1] if n > 1 else said[0]
    return text.format(objects=listed, targets=listed)
