"""Text tokens plus coordinate-bin tokens, and the grammar that keeps decoded answers well formed.

Word-level on purpose: the instructions and target labels of a dataset use a few hundred words,
so one token per word keeps sequences short (an answer is about six tokens per target), which is
what makes a from-scratch model trainable on a CPU. The vocabulary is built from a training set
and saved with the model. Coordinates use the `<locNNNN>` bins of `schemas/tokens.py`.

An answer `pick red block (612, 334) ; place blue plate (880, 402)` becomes
    pick <loc0122> <loc0118> red block ; place <loc0176> <loc0142> blue plate <eos>
Coordinates come before the label, as in PaliGemma's detection answers: the label is then read
off the image where the coordinates point, and the coordinates follow from the gesture alone,
instead of both having to find the target at once.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from schemas.answer import SEPARATOR, VERBS, AnswerTarget
from schemas.tokens import CoordinateBins, loc_token

PAD, BOS, EOS, UNK, SEP = "<pad>", "<bos>", "<eos>", "<unk>", SEPARATOR.strip()
SPECIALS = (PAD, BOS, EOS, UNK, SEP)
_WORD = re.compile(r"[a-z0-9]+(?:'[a-z]+)?|[^\sa-z0-9]")


def words(text: str) -> list[str]:
    return _WORD.findall(text.lower())


@dataclass
class Tokenizer:
    """ids: SPECIALS, then the verbs, then `vocab` words, then one `<locNNNN>` per bin."""

    vocab: tuple[str, ...]          # instruction and label words (not verbs, not specials)
    label_words: tuple[str, ...]    # the words that may appear in a target's label
    num_bins: int

    def __post_init__(self):
        self.tokens = list(SPECIALS) + list(VERBS) + [w for w in self.vocab if w not in VERBS and w not in SPECIALS]
        self.ids = {t: i for i, t in enumerate(self.tokens)}
        self.loc_base = len(self.tokens)
        self.size = self.loc_base + self.num_bins
        self.pad_id, self.bos_id, self.eos_id, self.unk_id, self.sep_id = (self.ids[t] for t in SPECIALS)
        self.verb_ids = [self.ids[v] for v in VERBS]
        self.label_ids = [self.ids[w] for w in self.label_words if w in self.ids and w not in VERBS]

    @classmethod
    def build(cls, instructions, labels, num_bins: int) -> "Tokenizer":
        """The vocabulary of a training set: every word of its instructions and target labels."""
        label_words = sorted({w for lab in labels for w in words(lab)} - set(VERBS) - set(SPECIALS))
        vocab = sorted({w for t in instructions for w in words(t)} | set(label_words))
        return cls(tuple(vocab), tuple(label_words), num_bins)

    def token(self, i: int) -> str:
        return loc_token(i - self.loc_base) if i >= self.loc_base else self.tokens[i]

    def is_loc(self, i: int) -> bool:
        return i >= self.loc_base

    def encode_text(self, text: str) -> list[int]:
        return [self.ids.get(w, self.unk_id) for w in words(text)]

    def encode_answer(self, targets: list[AnswerTarget], bins: CoordinateBins, model_xy: np.ndarray) -> list[int]:
        """<bos> clause ; clause ... <eos>; `model_xy` (n, 2) are the targets in model-input pixels."""
        out = [self.bos_id]
        for j, (t, b) in enumerate(zip(targets, bins.model_to_bins(model_xy))):
            if j:
                out.append(self.sep_id)
            out += [self.ids[t.verb], self.loc_base + int(b[0]), self.loc_base + int(b[1])] + self.encode_text(t.label)
        return out + [self.eos_id]

    def decode_answer(self, ids, bins: CoordinateBins, image_size: tuple[int, int]) -> list[AnswerTarget]:
        """Token ids (after <bos>) to targets in original-image pixels; stops at <eos>.

        Well-formed input is what `AnswerGrammar` lets a decoder emit; a clause cut short (no
        second coordinate) is dropped.
        """
        targets, clause = [], []

        def close():
            verb = self.tokens[clause[0]] if clause and clause[0] in self.verb_ids else None
            locs = [i - self.loc_base for i in clause[1:3] if self.is_loc(i)]
            if verb is not None and len(locs) == 2:
                u, v = bins.to_pixels(np.array(locs), image_size)
                label = " ".join(self.tokens[i] for i in clause[3:] if not self.is_loc(i))
                targets.append(AnswerTarget(verb, label, float(u), float(v)))

        for i in [int(i) for i in ids]:
            if i in (self.eos_id, self.pad_id):
                break
            if i == self.sep_id:
                close()
                clause = []
            elif i != self.bos_id:
                clause.append(i)
        close()
        return targets

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps({"vocab": list(self.vocab), "label_words": list(self.label_words),
                                          "num_bins": self.num_bins}, indent=1))

    @classmethod
    def load(cls, path: str | Path) -> "Tokenizer":
        d = json.loads(Path(path).read_text())
        return cls(tuple(d["vocab"]), tuple(d["label_words"]), int(d["num_bins"]))


class AnswerGrammar:
    """Which token may come next so that the answer parses: `verb loc loc label+ (; ...)* <eos>`.

    Tracks one state per sequence of a batch; `mask()` gives the allowed next tokens, `step(ids)`
    advances. Labels are 1..max_label_words label words; at most max_targets clauses.
    """

    VERB, X, Y, LABEL1, LABEL_OR_END, DONE = range(6)

    def __init__(self, tok: Tokenizer, batch: int, max_targets: int, max_label_words: int = 4,
                 device: torch.device | str = "cpu"):
        self.tok, self.max_targets, self.max_label_words = tok, max_targets, max_label_words
        V = tok.size
        m = torch.zeros(6, V, dtype=torch.bool)
        m[self.VERB, tok.verb_ids] = True
        m[self.X, tok.loc_base:] = True
        m[self.Y, tok.loc_base:] = True
        m[self.LABEL1, tok.label_ids] = True
        m[self.LABEL_OR_END, tok.label_ids] = True
        m[self.LABEL_OR_END, [tok.sep_id, tok.eos_id]] = True
        m[self.DONE, tok.pad_id] = True
        self._masks = m.to(device)
        self.state = torch.full((batch,), self.VERB, dtype=torch.long, device=device)
        self.label_len = torch.zeros(batch, dtype=torch.long, device=device)
        self.clauses = torch.zeros(batch, dtype=torch.long, device=device)

    @property
    def done(self) -> torch.Tensor:
        return self.state == self.DONE

    def mask(self) -> torch.Tensor:
        m = self._masks[self.state].clone()
        end = self.state == self.LABEL_OR_END
        m[end & (self.label_len >= self.max_label_words), :] = False        # label full: end the clause
        m[end & (self.label_len >= self.max_label_words), self.tok.eos_id] = True
        m[end & (self.label_len >= self.max_label_words) & (self.clauses + 1 < self.max_targets), self.tok.sep_id] = True
        m[end & (self.clauses + 1 >= self.max_targets), self.tok.sep_id] = False   # the last clause allowed
        return m

    def step(self, ids: torch.Tensor) -> None:
        t, s = self.tok, self.state
        new = s.clone()
        new[s == self.VERB] = self.X
        new[s == self.X] = self.Y
        new[s == self.Y] = self.LABEL1
        new[s == self.LABEL1] = self.LABEL_OR_END
        new[(s == self.LABEL_OR_END) & (ids == t.sep_id)] = self.VERB
        new[(s == self.LABEL_OR_END) & (ids == t.eos_id)] = self.DONE
        word = (s == self.LABEL1) | ((s == self.LABEL_OR_END) & (ids != t.sep_id) & (ids != t.eos_id))
        self.label_len = torch.where(s == self.VERB, 0, self.label_len + word.long())
        self.clauses = self.clauses + ((s == self.LABEL_OR_END) & (ids == t.sep_id)).long()
        self.state = new
