"""Instructions: a phrasing that says a deictic word per target says as many as are pointed at."""
import re

import numpy as np
import pytest

from dataengine.tasks import LISTINGS, PHRASINGS, PHRASINGS_MANY, phrase


def deictic_words(text: str) -> int:
    return len(re.findall(r"\b(this|that)\b(?! order)", text))


@pytest.mark.parametrize("task, targets, pointed", [
    ("grab_sequence", 3, 2), ("grab_sequence", 4, 3), ("grab_sequence", 6, 5),   # the place is "there"
    ("point", 2, 2), ("point", 3, 3),
])
def test_a_listing_phrasing_names_each_target_once(task, targets, pointed):
    """"Take this, then this, and put them there." had been said of three objects, and "Look at
    this, and this." of three targets (an audit of the labels)."""
    rng = np.random.default_rng(0)
    said = {phrase(task, targets, rng) for _ in range(300)}
    listed = [text for text in said if not any(text == t for t in PHRASINGS[task] + PHRASINGS_MANY.get(task, ()))]
    assert len(listed) == sum(t in LISTINGS for t in PHRASINGS_MANY.get(task, PHRASINGS[task])), said
    for text in listed:
        assert deictic_words(text) == pointed, text
        assert "{" not in text


def test_a_single_target_is_said_in_the_singular():
    rng = np.random.default_rng(0)
    for _ in range(100):
        assert phrase("point", 1, rng) in PHRASINGS["point"]
        assert deictic_words(phrase("grab_and_move", 2, rng)) == 1
