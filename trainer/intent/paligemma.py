"""The PaliGemma backbone for VLM_int (paper, "Implementation Details": VLM_int is initialised
from PaliGemma), through transformers' classes and a local folder only (never a download).

SigLIP + projector encode each keyframe; Gemma runs the prefix LM with the same 4D mask (bool,
True = attend) and positions as the small backbone. Our token ids are mapped into Gemma's vocabulary
by a persistent `id_map` buffer, so a saved model needs neither the original folder nor its
tokenizer: coordinate bins go to PaliGemma's `<locNNNN>` tokens (1024 of them) and words to
their single Gemma token when the folder ships a tokenizer; without one (a test's random model)
words keep our ids and bins take the top of the vocabulary.
"""
from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from dataengine.errors import UserError
from schemas.tokens import MAX_BINS, loc_token
from trainer.intent.configuration_intent import IntentConfig
from trainer.tokenizer import SPECIALS, Tokenizer


def _check_folder(weights: str | Path) -> Path:
    p = Path(weights)
    if not (p / "config.json").exists():
        raise UserError(f"{p}: not a PaliGemma folder (no config.json); --weights takes a local folder")
    return p


def paligemma_config(weights: str | Path) -> dict:
    """The transformers config of a local PaliGemma folder, as a dict for IntentConfig."""
    from transformers import PaliGemmaConfig
    p = _check_folder(weights)
    try:
        cfg = PaliGemmaConfig.from_pretrained(p, local_files_only=True)
    except (OSError, ValueError, KeyError) as e:
        raise UserError(f"{p}: not a PaliGemma config ({e})") from None
    if cfg.model_type != "paligemma":
        raise UserError(f"{p}: a {cfg.model_type} model, not PaliGemma")
    return cfg.to_dict()


def input_size_of(paligemma: dict) -> tuple[int, int]:
    s = paligemma["vision_config"]["image_size"]
    return s, s


def _id_map(tok: Tokenizer, vocab_size: int, hf_tokenizer=None) -> torch.Tensor:
    """Our id -> Gemma id for every token of ours."""
    if hf_tokenizer is None:
        if vocab_size < tok.size:
            raise UserError(f"the PaliGemma vocabulary ({vocab_size}) is smaller than ours ({tok.size}) and the "
                            "folder has no tokenizer to map words with")
        return torch.tensor(list(range(tok.loc_base)) + [vocab_size - tok.num_bins + b for b in range(tok.num_bins)])
    specials = {"<pad>": hf_tokenizer.pad_token_id, "<bos>": hf_tokenizer.bos_token_id,
                "<eos>": hf_tokenizer.eos_token_id, "<unk>": hf_tokenizer.unk_token_id}
    ids, missing = [], []
    for t in tok.tokens:
        if t in specials:
            ids.append(specials[t])
            continue
        pieces = hf_tokenizer.encode(t if t in SPECIALS or not t.isalnum() else " " + t, add_special_tokens=False)
        if len(pieces) != 1:
            missing.append(t)
        ids.append(pieces[-1] if pieces else hf_tokenizer.unk_token_id)
    if missing:
        raise UserError(f"words that are not one PaliGemma token: {', '.join(missing[:10])}")
    for b in range(tok.num_bins):
        ids.append(hf_tokenizer.convert_tokens_to_ids(loc_token(min(MAX_BINS - 1, math.floor((b + 0.5) * MAX_BINS / tok.num_bins)))))
    return torch.tensor(ids)


class PaliGemmaBackbone(nn.Module):
    """`weights`: a local PaliGemma folder to start from; without it, a model of `cfg.paligemma`
    with random weights (which `IntentModel.from_pretrained` then overwrites)."""

    def __init__(self, cfg: IntentConfig, tok: Tokenizer, weights: str | Path | None = None):
        super().__init__()
        from transformers import PaliGemmaConfig, PaliGemmaForConditionalGeneration
        if weights is not None:
            p = _check_folder(weights)
            try:
                self.pg = PaliGemmaForConditionalGeneration.from_pretrained(p, local_files_only=True,
                                                                            attn_implementation="sdpa")
            except (OSError, ValueError) as e:
                raise UserError(f"{p}: cannot load PaliGemma weights ({e})") from None
        else:
            pg_cfg = PaliGemmaConfig.from_dict(cfg.paligemma)
            pg_cfg._attn_implementation = "sdpa"
            self.pg = PaliGemmaForConditionalGeneration(pg_cfg)
        text = self.pg.config.text_config
        self.d_model = text.hidden_size
        self.patch = self.pg.config.vision_config.patch_size
        self.fmap_channels = text.hidden_size
        hf_tok = None
        if weights is not None and any((Path(weights) / f).exists() for f in ("tokenizer.json", "tokenizer.model")):
            from transformers import AutoTokenizer
            hf_tok = AutoTokenizer.from_pretrained(weights, local_files_only=True)
        self.register_buffer("id_map", _id_map(tok, text.vocab_size, hf_tok))

    def embed_images(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(SigLIP + projector tokens (N, T, d), the same as a (N, d, g, g) map for ray tokens)."""
        tokens = self.pg.model.get_image_features(images).pooler_output
        g = int(round(tokens.shape[1] ** 0.5))
        return tokens, tokens.transpose(1, 2).unflatten(-1, (g, g))

    def embed_tokens(self, ids: torch.Tensor) -> torch.Tensor:
        return self.pg.model.language_model.embed_tokens(self.id_map[ids])

    def forward(self, x, pos, mask, cache=None):
        from transformers import DynamicCache
        if cache is None:
            cache = DynamicCache(config=self.pg.config.text_config)
        out = self.pg.model.language_model(inputs_embeds=x, attention_mask=mask, position_ids=pos, cache=cache,
                                           use_cache=True)
        return out.last_hidden_state, out.cache

    def logits(self, h: torch.Tensor) -> torch.Tensor:
        return F.linear(h, self.pg.lm_head.weight[self.id_map])

    @staticmethod
    def kv_pairs(cache) -> list:
        return [(layer.keys, layer.values) for layer in cache.layers]
