"""VLM_int, the intent model (paper, "Gesture-aware Dual-VLM Architecture").

    (y, K_int, V_int) = VLM_int(G, T)

A prefix LM in the way of PaliGemma. The prefix is, in order: the tokens of each keyframe image
g_i, one gesture token z_i^g = φ(h_i) per keyframe (h_i the 12-vector of schemas/gesture.py),
the ray tokens of each keyframe (the image sampled along h_i's index ray, see `RayEncoder`), and
the instruction T. The answer y (schemas/answer.py; coordinates as `<locNNNN>` bins of
schemas/tokens.py) follows. Attention is bidirectional over the prefix and causal over the
answer; the loss is teacher-forced cross-entropy on the answer tokens only:

    L_int = -1/M sum_i log P(a_i | a_<i, G, T)

(plus, when `depth_loss` > 0, an auxiliary loss on the scene depth under image and ray tokens,
a training signal only: inference is the same model without its depth head's output).

Positions speak one language throughout: image patches, gesture keypoints and coordinate bins
are all points of the model input in [0, 1], embedded through the same sin/cos features, so the
model can relate "where the finger points" to "where that patch is" to "which bin to write"
with dot products from the first step of training.

Backbones: "small" (below: a CNN over each keyframe and a pre-norm transformer, from scratch,
trainable on a CPU) or "paligemma" (trainer/intent/paligemma.py). Both see the same prefix,
mask and positions; VLM_int owns φ, the keyframe embeddings and decoding.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from dataengine.errors import UserError
from schemas import gesture as G
from schemas.answer import AnswerTarget, format_answer
from schemas.scene import Intrinsics
from schemas.tokens import CoordinateBins
from trainer.intent.configuration_intent import IntentConfig
from trainer.intent.processor_intent import IntentProcessor, letterbox
from trainer.tokenizer import AnswerGrammar, Tokenizer

KVCache = list  # one (keys, values) per layer, each (batch, kv_heads, tokens, head_dim)


class FourierFeatures(nn.Module):
    """γ(p) = [sin(2^k π p), cos(2^k π p)]_k for coordinates p in [0, 1] (fixed, not learned)."""

    def __init__(self, n_freqs: int):
        super().__init__()
        self.register_buffer("freqs", math.pi * 2.0 ** torch.arange(n_freqs), persistent=False)
        self.dim = 2 * n_freqs

    def forward(self, p: torch.Tensor) -> torch.Tensor:          # (...,) -> (..., 2F)
        a = p.unsqueeze(-1) * self.freqs
        return torch.cat([a.sin(), a.cos()], dim=-1)


# --- the prefix: image tokens, gesture tokens ---------------------------------------------------

class ConvStage(nn.Module):
    """Stride-2 conv, then a residual 3x3 conv; GroupNorm because CPU batches are small."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.down = nn.Sequential(nn.Conv2d(c_in, c_out, 3, 2, 1, bias=False), nn.GroupNorm(8, c_out), nn.GELU())
        self.res = nn.Sequential(nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False), nn.GroupNorm(8, c_out), nn.GELU())

    def forward(self, x):
        x = self.down(x)
        return x + self.res(x)


def quadratic(p: torch.Tensor) -> torch.Tensor:
    """[x, y, x², xy, y²] of centred coordinates (..., 2): with these in the keys, one attention
    head's score can be any 2D quadratic of the patch position, e.g. a ridge along the pointing
    ray that peaks at the distance the fingertip suggests."""
    x, y = (p - 0.5).unbind(-1)
    return torch.stack([x, y, x * x, x * y, y * y], dim=-1)


class ImageEncoder(nn.Module):
    """A small CNN over a keyframe -> a grid of tokens, each with its patch centre's position
    (γ of the centre and its quadratic terms, through one linear map)."""

    def __init__(self, cfg: IntentConfig, fourier: FourierFeatures):
        super().__init__()
        chans = (3, *cfg.cnn_channels)
        self.stages = nn.Sequential(*[ConvStage(a, b) for a, b in zip(chans[:-1], chans[1:])])
        self.fmap_channels = chans[-2]
        self.proj = nn.Linear(chans[-1], cfg.d_model)
        self.fourier = fourier
        self.pos = nn.Linear(2 * fourier.dim + 5, cfg.d_model)
        W, H = cfg.input_size
        s = cfg.patch_stride
        gy, gx = torch.meshgrid(torch.arange(math.ceil(H / s)), torch.arange(math.ceil(W / s)), indexing="ij")
        centres = torch.stack([(gx.flatten() + 0.5) * s / W, (gy.flatten() + 0.5) * s / H], dim=-1)
        self.register_buffer("centres", centres, persistent=False)      # (T, 2) in [0, 1]

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:   # (N, 3, H, W) in [-1, 1]
        """(tokens (N, T, d), the stride-s/2 feature map (N, C, H', W') that ray tokens sample)."""
        fmap = self.stages[:-1](images)
        f = self.stages[-1](fmap).flatten(2).transpose(1, 2)           # (N, T, C)
        pos = self.pos(torch.cat([self.fourier(self.centres).flatten(-2), quadratic(self.centres)], dim=-1))
        return self.proj(f) + pos, fmap


class GestureEncoder(nn.Module):
    """φ (paper, "Gesture Embedding"): z_i^g = φ(h_i), an MLP from the 12-vector to one token.

    φ reads h_i with the points of its index ray at a few distances beyond the tip (the
    processor computes them from h_i and the camera), and γ of all these points' image
    positions, so that its output speaks the positional language of the image tokens and bins.
    """

    def __init__(self, cfg: IntentConfig, d_out: int, fourier: FourierFeatures):
        super().__init__()
        self.fourier = fourier
        n_points = len(G.KEYPOINTS) + len(cfg.ray_samples)
        n_in = 3 * n_points + 2 * n_points * fourier.dim
        self.mlp = nn.Sequential(nn.Linear(n_in, cfg.gesture_hidden), nn.GELU(),
                                 nn.Linear(cfg.gesture_hidden, cfg.gesture_hidden), nn.GELU(),
                                 nn.Linear(cfg.gesture_hidden, d_out))

    def forward(self, h: torch.Tensor) -> torch.Tensor:                 # (B, n, 3 points), normalised
        k = h.unflatten(-1, (-1, 3))
        xy01 = (k[..., :2] + 1) / 2                                     # back to [0, 1] of the input
        return self.mlp(torch.cat([h, self.fourier(xy01).flatten(-3)], dim=-1))


class RayEncoder(nn.Module):
    """Tokens at points along each keyframe's index ray, `ray_samples` metres beyond the tip.

    Each carries the image feature under the point (bilinear, from the image encoder's feature
    map), where the point is (γ and the quadratic terms) and how deep the ray is there. Where the
    ray meets the surface is where its depth reaches the surface's depth, so the answer is a choice
    among these tokens, and its coordinates are the chosen token's position. With `depth_input`
    a token also reads the measured surface depth under it, the ray's height over it (ray depth
    minus surface depth, which changes sign where the ray meets the surface) and whether the
    depth is known there; from RGB alone the model has to infer that crossing.
    """

    def __init__(self, cfg: IntentConfig, channels: int, d: int, fourier: FourierFeatures):
        super().__init__()
        self.fourier, self.n, self.depth_input = fourier, len(cfg.ray_samples), cfg.depth_input
        W, H = cfg.input_size
        self.register_buffer("half_pixel", torch.tensor([1.0 / W, 1.0 / H]), persistent=False)
        self.feat = nn.Linear(channels, d)
        self.pos = nn.Linear(2 * fourier.dim + 5 + 1 + 3 * cfg.depth_input, d)
        self.sample = nn.Parameter(torch.zeros(self.n, d))             # which distance along the ray

    def forward(self, fmap: torch.Tensor, gesture: torch.Tensor, surface: torch.Tensor | None = None,
                known: torch.Tensor | None = None) -> torch.Tensor:
        """fmap (B, n, C, h, w): each keyframe's feature map; gesture (B, n, 3 (4 + S)); with
        `depth_input`, surface (B, n, S) the normalised scene depth under each ray point and
        known (B, n, S) where it was measured -> (B, n S, d)."""
        B, n = gesture.shape[:2]
        pts = gesture.unflatten(-1, (-1, 3))[:, :, -self.n:]           # (B, n, S, 3), xy in [-1, 1]
        grid = (pts[..., :2] + self.half_pixel).flatten(0, 1).unsqueeze(2)   # pixel centres, grid_sample's way
        f = F.grid_sample(fmap.flatten(0, 1), grid, align_corners=False).squeeze(-1).transpose(1, 2)
        xy01 = (pts[..., :2] + 1) / 2
        where = [self.fourier(xy01).flatten(-2), quadratic(xy01), pts[..., 2:]]
        if self.depth_input:
            k = known.to(pts.dtype)
            z = surface.to(pts.dtype) * k
            where += [z[..., None], ((pts[..., 2] - z) * k)[..., None], k[..., None]]
        return (self.feat(f).unflatten(0, (B, n)) + self.pos(torch.cat(where, dim=-1)) + self.sample).flatten(1, 2)


# --- the small backbone: a pre-norm transformer with rotary positions -------------------------

def rotary(x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """RoPE over the last dim of (B, h, L, d) at positions (B, L)."""
    d = x.shape[-1]
    inv = 1.0 / (10000 ** (torch.arange(0, d, 2, device=x.device, dtype=torch.float32) / d))
    a = pos.unsqueeze(1).unsqueeze(-1).float() * inv                   # (B, 1, L, d/2)
    cos, sin = a.cos().to(x.dtype), a.sin().to(x.dtype)
    x1, x2 = x[..., 0::2], x[..., 1::2]
    return torch.stack([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1).flatten(-2)


class Attention(nn.Module):
    def __init__(self, cfg: IntentConfig):
        super().__init__()
        self.h = cfg.n_heads
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.out = nn.Linear(cfg.d_model, cfg.d_model)
        self.dropout = cfg.dropout

    def forward(self, x, pos, mask, past=None):
        q, k, v = self.qkv(x).unflatten(-1, (3, self.h, -1)).permute(2, 0, 3, 1, 4)
        q, k = rotary(q, pos), rotary(k, pos)
        if past is not None:
            k, v = torch.cat([past[0], k], dim=2), torch.cat([past[1], v], dim=2)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0)
        return self.out(y.transpose(1, 2).flatten(2)), (k, v)


class Block(nn.Module):
    def __init__(self, cfg: IntentConfig):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(cfg.d_model), nn.LayerNorm(cfg.d_model)
        self.attn = Attention(cfg)
        hidden = int(cfg.mlp_ratio * cfg.d_model)
        self.mlp = nn.Sequential(nn.Linear(cfg.d_model, hidden), nn.GELU(), nn.Linear(hidden, cfg.d_model),
                                 nn.Dropout(cfg.dropout))

    def forward(self, x, pos, mask, past=None):
        a, kv = self.attn(self.ln1(x), pos, mask, past)
        x = x + a
        return x + self.mlp(self.ln2(x)), kv


class SmallBackbone(nn.Module):
    """Word embeddings, loc-bin embeddings (γ of the bin centre plus a learned residual), the
    image encoder, the transformer, and an output head tied to the embeddings."""

    def __init__(self, cfg: IntentConfig, tok: Tokenizer, fourier: FourierFeatures):
        super().__init__()
        self.cfg, self.d_model, self.patch = cfg, cfg.d_model, cfg.patch_stride
        self.fmap_channels = cfg.cnn_channels[-2]
        self.words = nn.Embedding(tok.loc_base, cfg.d_model)
        self.fourier = fourier
        self.loc_proj = nn.Linear(fourier.dim, cfg.d_model)
        self.loc_residual = nn.Parameter(torch.zeros(cfg.num_bins, cfg.d_model))
        self.register_buffer("bin_centres", (torch.arange(cfg.num_bins) + 0.5) / cfg.num_bins, persistent=False)
        self.image_encoder = ImageEncoder(cfg, fourier)
        self.blocks = nn.ModuleList([Block(cfg) for _ in range(cfg.n_layers)])
        self.ln_f = nn.LayerNorm(cfg.d_model)
        self.apply(self._init)

    @staticmethod
    def _init(m):
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, std=0.02)
            if getattr(m, "bias", None) is not None:
                nn.init.zeros_(m.bias)

    def embedding_table(self) -> torch.Tensor:
        loc = self.loc_proj(self.fourier(self.bin_centres)) + self.loc_residual
        return torch.cat([self.words.weight, loc], dim=0)

    def embed_tokens(self, ids: torch.Tensor) -> torch.Tensor:
        return F.embedding(ids, self.embedding_table())

    def embed_images(self, images: torch.Tensor) -> torch.Tensor:
        return self.image_encoder(images)

    def forward(self, x, pos, mask, cache: KVCache | None = None) -> tuple[torch.Tensor, KVCache]:
        new = []
        for i, block in enumerate(self.blocks):
            x, kv = block(x, pos, mask, None if cache is None else cache[i])
            new.append(kv)
        return self.ln_f(x), new

    def logits(self, h: torch.Tensor) -> torch.Tensor:
        return h @ self.embedding_table().t()

    @staticmethod
    def kv_pairs(cache: KVCache) -> KVCache:
        return cache


# --- VLM_int ---------------------------------------------------------------------------------

@dataclass
class IntentOutput:
    logits: torch.Tensor                    # (B, A-1, V) at the answer positions
    loss: torch.Tensor                      # what training minimises
    answer_loss: torch.Tensor               # L_int: cross-entropy on answer tokens
    depth_loss: torch.Tensor | None = None  # auxiliary per-patch depth error (Huber), when on


@dataclass
class IntentPrediction:
    """One sample's answer: text, targets in original-image pixels, and the KV cache over the
    prefix and the answer, which stage 2's VLM_per attends to."""

    text: str
    targets: list[AnswerTarget]
    kv_cache: KVCache
    prefix_length: int


class IntentModel(nn.Module):
    def __init__(self, config: IntentConfig, tokenizer: Tokenizer, backbone: nn.Module | None = None):
        super().__init__()
        if tokenizer.num_bins != config.num_bins:
            raise UserError(f"tokenizer has {tokenizer.num_bins} bins, config {config.num_bins}")
        self.config, self.tokenizer = config, tokenizer
        self.bins = CoordinateBins(config.num_bins, tuple(config.input_size))
        self.processor = IntentProcessor(tokenizer, self.bins, config.max_keyframes, config.max_targets,
                                         tuple(config.ray_samples), config.depth_input)
        fourier = FourierFeatures(config.fourier_freqs)
        if backbone is None:
            if config.backbone == "paligemma":
                from trainer.intent.paligemma import PaliGemmaBackbone
                backbone = PaliGemmaBackbone(config, tokenizer)
            else:
                backbone = SmallBackbone(config, tokenizer, fourier)
        self.backbone = backbone
        d = backbone.d_model
        self.gesture_encoder = GestureEncoder(config, d, fourier) if config.gesture_tokens else None
        self.ray_encoder = RayEncoder(config, backbone.fmap_channels, d, fourier) \
            if config.gesture_tokens and config.ray_tokens and config.ray_samples else None
        # Which keyframe an image, gesture or ray token belongs to, and which target an answer
        # token describes. Distinct from the start (small, like token embeddings): with zeros,
        # the 3rd and 4th keyframes, rare in training, stayed confused with the others.
        self.keyframe = nn.Parameter(0.02 * torch.randn(config.max_targets, d))
        # Training only: the scene depth under each image token, from that token's output. The
        # answer needs where the ray meets the surface, and the surface's depth is what RGB
        # alone hides; dense depth targets teach it far faster than the sparse answer tokens.
        self.depth_head = nn.Linear(d, 1) if config.depth_loss > 0 else None

    # The prefix and its mask -----------------------------------------------------------------

    def embed_prefix(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, P, d) prefix embeddings and (B, P) validity; P = images + gestures + rays + instruction."""
        images = batch["images"]
        B, K = images.shape[:2]
        px = images.flatten(0, 1).float() / 127.5 - 1.0                # uint8 -> [-1, 1] (SigLIP's range)
        img, fmap = self.backbone.embed_images(px.to(self.keyframe.dtype))
        img = img.unflatten(0, (B, K)) + self.keyframe[batch["image_keyframe"]].unsqueeze(2)     # (B, K, T, d)
        parts = [img.flatten(1, 2)]
        valid = [torch.ones(B, img.shape[1] * img.shape[2], dtype=torch.bool, device=images.device)]
        if self.gesture_encoder is not None:
            g = batch["gesture"].to(self.keyframe.dtype)
            n = g.shape[1]
            parts.append(self.gesture_encoder(g) + self.keyframe[:n])
            valid.append(batch["gesture_mask"])
            if self.ray_encoder is not None:
                # A keyframe without an image of its own reads the nearest one that has one: the
                # scene is the same, only the hand moved.
                slot = (torch.arange(n, device=g.device)[None, :, None] - batch["image_keyframe"][:, None, :]).abs().argmin(-1)
                fm = fmap.unflatten(0, (B, K))[torch.arange(B, device=g.device)[:, None], slot]   # (B, n, C, h, w)
                # With depth_input the processor has refused any example without depth.
                surface, known = (batch["ray_depth"], batch["ray_depth_mask"]) if self.config.depth_input else (None, None)
                rays = self.ray_encoder(fm, g, surface, known) + self.keyframe[:n].repeat_interleave(self.ray_encoder.n, 0)
                parts.append(rays)
                valid.append(batch["gesture_mask"].repeat_interleave(self.ray_encoder.n, 1))
        parts.append(self.backbone.embed_tokens(batch["text"]))
        valid.append(batch["text_mask"])
        return torch.cat(parts, dim=1), torch.cat(valid, dim=1)

    @staticmethod
    def attention_mask(key_valid: torch.Tensor, prefix_len: int) -> torch.Tensor:
        """(B, 1, L, L) bool, True = may attend: bidirectional over the prefix, causal after it.

        A query attends to every valid key of the prefix and, past the prefix, to earlier answer
        tokens and itself; prefix queries never see the answer.
        """
        L = key_valid.shape[1]
        i = torch.arange(L, device=key_valid.device)
        allowed = (i[None, :] < prefix_len) | (i[None, :] <= i[:, None])
        return (allowed[None] & key_valid[:, None, :]).unsqueeze(1)

    @staticmethod
    def positions(valid: torch.Tensor) -> torch.Tensor:
        """Sequence positions that padding does not advance: a sample's answer starts right after
        its own prefix whatever the batch's padding."""
        return (valid.long().cumsum(1) - 1).clamp(min=0)

    def clause_index(self, inputs: torch.Tensor) -> torch.Tensor:
        """Which target the next token belongs to: the separators read so far."""
        return (inputs == self.tokenizer.sep_id).long().cumsum(1).clamp(max=self.config.max_targets - 1)

    def embed_answer(self, ids: torch.Tensor, clause: torch.Tensor) -> torch.Tensor:
        """Answer tokens carry the keyframe embedding of the target they describe, the one its
        image and gesture tokens carry, so clause i finds keyframe i's tokens by a dot product."""
        return self.backbone.embed_tokens(ids) + self.keyframe[clause]

    # Training ------------------------------------------------------------------------------

    def forward(self, batch: dict) -> IntentOutput:
        """Teacher forcing: logits at answer positions (B, A-1, V) and L_int, the cross-entropy
        on answer tokens only (plus `depth_loss` times the depth error when that is on)."""
        prefix, pvalid = self.embed_prefix(batch)
        ans = batch["answer"]
        x = torch.cat([prefix, self.embed_answer(ans[:, :-1], self.clause_index(ans[:, :-1]))], dim=1)
        valid = torch.cat([pvalid, batch["answer_mask"][:, :-1]], dim=1)
        P = prefix.shape[1]
        h, _ = self.backbone(x, self.positions(valid), self.attention_mask(valid, P))
        logits = self.backbone.logits(h[:, P:]).float()
        target = ans[:, 1:].masked_fill(~batch["answer_mask"][:, 1:], -100)
        answer_loss = F.cross_entropy(logits.flatten(0, 1), target.flatten(), ignore_index=-100)
        if self.depth_head is None or "depth" not in batch:
            return IntentOutput(logits, answer_loss, answer_loss)
        B, K = batch["images"].shape[:2]
        T = batch["depth"].shape[1]
        pred = [self.depth_head(h[:, :K * T]).float().view(B, K, T)[batch["depth_mask"][:, None].expand(B, K, T)]]
        true = [batch["depth"][:, None].expand(B, K, T)[batch["depth_mask"][:, None].expand(B, K, T)]]
        if self.ray_encoder is not None:
            n, S = batch["gesture"].shape[1], self.ray_encoder.n
            start = K * T + n                                              # ray tokens follow the gesture tokens
            pred.append(self.depth_head(h[:, start:start + n * S]).float().squeeze(-1)[batch["ray_depth_mask"].flatten(1)])
            true.append(batch["ray_depth"].flatten(1)[batch["ray_depth_mask"].flatten(1)])
        # Huber: the floor far behind the table is a few metres deep and must not outweigh it.
        depth_loss = F.smooth_l1_loss(torch.cat(pred), torch.cat(true), beta=0.5)
        return IntentOutput(logits, answer_loss + self.config.depth_loss * depth_loss, answer_loss, depth_loss)

    # Inference -----------------------------------------------------------------------------

    @torch.no_grad()
    def generate(self, batch: dict) -> tuple[torch.Tensor, KVCache, int]:
        """Greedy decoding that can only emit well-formed answers (`AnswerGrammar`).

        Returns the answer ids (B, A) after <bos>, the KV cache (prefix + answer) and the padded
        prefix length.
        """
        prefix, valid = self.embed_prefix(batch)
        B, P = valid.shape
        dev = valid.device
        h, cache = self.backbone(prefix, self.positions(valid), self.attention_mask(valid, P))
        n_prefix = valid.sum(1)
        grammar = AnswerGrammar(self.tokenizer, B, self.config.max_targets, device=dev)
        tok = torch.full((B,), self.tokenizer.bos_id, dtype=torch.long, device=dev)
        clause = torch.zeros(B, dtype=torch.long, device=dev)
        out = []
        for t in range(self.config.max_answer - 1):
            valid = torch.cat([valid, torch.ones(B, 1, dtype=torch.bool, device=dev)], dim=1)
            mask = valid[:, None, None, :]                               # a new token sees all valid keys
            clause = (clause + (tok == self.tokenizer.sep_id).long()).clamp(max=self.config.max_targets - 1)
            h, cache = self.backbone(self.embed_answer(tok[:, None], clause[:, None]), (n_prefix + t)[:, None], mask, cache)
            logits = self.backbone.logits(h[:, -1]).float().masked_fill(~grammar.mask(), float("-inf"))
            tok = logits.argmax(-1)
            out.append(tok)
            grammar.step(tok)
            if bool(grammar.done.all()):
                break
        return torch.stack(out, dim=1), self.backbone.kv_pairs(cache), P

    @torch.no_grad()
    def predict(self, keyframes: list[np.ndarray], gesture: np.ndarray, instruction: str,
                intrinsics: Intrinsics | None = None, depth: np.ndarray | None = None) -> IntentPrediction:
        """The answer for one sample: RGB keyframes (any size, one per gesture vector), their
        12-vectors (schemas/gesture.py, of the same image size), the instruction, the camera's
        intrinsics (a nominal pinhole when not given) and, for a model with `depth_input`, the
        scene depth (metres, 0 = missing) at the keyframes' size."""
        if len(keyframes) == 0:
            raise UserError("predict needs at least one keyframe")
        if intrinsics is not None and not isinstance(intrinsics, Intrinsics):
            raise TypeError(f"intrinsics must be a schemas.scene.Intrinsics, got {type(intrinsics).__name__} "
                            "(a label's dict: Intrinsics.from_dict(label['intrinsics']))")
        h, w = keyframes[0].shape[:2]
        images = np.stack([letterbox(np.asarray(k), self.bins.input_size) for k in keyframes])
        if depth is not None:
            if np.ndim(depth) != 2 or np.shape(depth) != (h, w):
                raise UserError(f"depth is {'x'.join(map(str, np.shape(depth)[::-1]))} pixels, the keyframes {w}x{h}")
            depth = letterbox(np.asarray(depth, dtype=np.float32), self.bins.input_size, cv2.INTER_NEAREST)
        from trainer.data import collate
        ex = self.processor.example(images, np.asarray(gesture, dtype=np.float32).reshape(-1, G.DIM), instruction, (w, h),
                                    intrinsics=intrinsics, depth=depth)
        dev = self.keyframe.device
        batch = {k: v.to(dev) for k, v in collate([ex], self.tokenizer.pad_id).items()}
        was = self.training
        self.eval()
        ids, cache, P = self.generate(batch)
        self.train(was)
        targets = self.tokenizer.decode_answer(ids[0].tolist(), self.bins, (w, h))
        return IntentPrediction(format_answer(targets), targets, cache, P)

    # Checkpoints ---------------------------------------------------------------------------

    def save_pretrained(self, folder: str | Path) -> Path:
        """config.json, tokenizer.json and model.safetensors (LeRobot's pretrained_model layout)."""
        from safetensors.torch import save_model
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self.config.save(folder / "config.json")
        self.tokenizer.save(folder / "tokenizer.json")
        save_model(self, str(folder / "model.safetensors"))
        return folder

    @classmethod
    def from_pretrained(cls, folder: str | Path, device: str | torch.device = "cpu") -> "IntentModel":
        from safetensors import SafetensorError
        from safetensors.torch import load_model
        folder = Path(folder)
        if (folder / "pretrained_model").is_dir():
            folder = folder / "pretrained_model"
        config = IntentConfig.load(folder / "config.json")
        try:
            tok = Tokenizer.load(folder / "tokenizer.json")
        except (OSError, ValueError, KeyError) as e:
            raise UserError(f"{folder / 'tokenizer.json'}: missing or unreadable ({e})") from None
        model = cls(config, tok)
        try:
            load_model(model, str(folder / "model.safetensors"), device=str(device))
        except (OSError, SafetensorError, RuntimeError) as e:
            raise UserError(f"{folder / 'model.safetensors'}: does not hold this model's weights ({e})") from None
        return model.to(device).eval()
