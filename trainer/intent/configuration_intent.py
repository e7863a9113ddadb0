"""VLM_int's configuration: a frozen dataclass, saved as the checkpoint's config.json."""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from dataengine.errors import UserError
from schemas.tokens import DEFAULT_BINS

MODEL_TYPE = "gesvla-intent"
BACKBONES = ("small", "paligemma")


@dataclass(frozen=True)
class IntentConfig:
    backbone: str = "small"                 # "small": from scratch (below); "paligemma": transformers
    input_size: tuple[int, int] = (192, 112)  # model input (width, height); images are letterboxed into it
    num_bins: int = DEFAULT_BINS            # coordinate bins per axis (schemas/tokens.py)
    max_keyframes: int = 3                  # keyframe images per sample (K)
    max_targets: int = 4                    # gesture tokens per sample: one per keyframe
    gesture_tokens: bool = True             # the φ tokens; False is the paper's "w/o gesture MLP"
    gesture_hidden: int = 256               # φ's hidden width
    # Points of the index ray beyond the fingertip (metres): φ reads them, and each becomes a ray
    # token with the image feature under it. () = φ reads the 12-vector only.
    ray_samples: tuple[float, ...] = tuple(round(0.03 + 0.02 * i, 2) for i in range(16))
    ray_tokens: bool = True
    # Ray tokens also read the scene depth under their point (and how far the ray is above or
    # below it), so where the ray meets the surface is read, not guessed from RGB. The model then
    # needs the depth image at inference, as an RGB-D camera gives it.
    depth_input: bool = False
    depth_loss: float = 0.0                 # weight of the auxiliary per-patch scene-depth loss (0 = off)
    fourier_freqs: int = 8                  # sin/cos frequencies for positions in [0, 1]
    max_answer: int = 32                    # answer tokens, <bos> and <eos> included
    # small backbone
    d_model: int = 192
    n_layers: int = 4
    n_heads: int = 6
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    cnn_channels: tuple[int, ...] = (32, 64, 128, 192)   # one stride-2 stage each: stride 2**len
    # paligemma backbone: the transformers PaliGemmaConfig as a dict (filled from --weights)
    paligemma: dict = field(default_factory=dict)

    def __post_init__(self):
        """Messages start with the setting's name (`build` prefixes the file and "model.")."""
        if self.backbone not in BACKBONES:
            raise UserError(f"backbone {self.backbone!r}: known backbones are {', '.join(BACKBONES)}")
        whole = lambda v: isinstance(v, int) and not isinstance(v, bool)   # noqa: E731
        def number(v) -> bool:
            try:
                return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            except OverflowError:   # an int past a float's range
                return False
        for name in ("d_model", "n_layers", "n_heads", "gesture_hidden", "max_keyframes", "max_targets", "max_answer"):
            v = getattr(self, name)
            if not whole(v) or v < (3 if name == "max_answer" else 1):
                shown = "max_keyframes (--keyframes)" if name == "max_keyframes" else name
                raise UserError(f"{shown} must be a whole number >= {3 if name == 'max_answer' else 1}, got {v!r}")
        if not whole(self.fourier_freqs) or self.fourier_freqs < 0:
            raise UserError(f"fourier_freqs must be a whole number >= 0, got {self.fourier_freqs!r}")
        if not (isinstance(self.cnn_channels, tuple) and self.cnn_channels
                and all(whole(c) and c >= 1 for c in self.cnn_channels)):
            raise UserError(f"cnn_channels must be a list of whole numbers >= 1 (one per CNN stage), "
                            f"got {self.cnn_channels!r}")
        if not (isinstance(self.ray_samples, tuple) and all(number(r) and r >= 0 for r in self.ray_samples)):
            raise UserError(f"ray_samples must be a list of distances in metres >= 0 (or [] for none), "
                            f"got {self.ray_samples!r}")
        for name, ok, what in (("mlp_ratio", lambda v: v > 0, "above 0"), ("dropout", lambda v: 0 <= v < 1, "in [0, 1)"),
                               ("depth_loss", lambda v: v >= 0, ">= 0")):
            v = getattr(self, name)
            if not number(v) or not ok(v):
                raise UserError(f"{name} must be a number {what}, got {v!r}")
        if self.backbone == "small" and self.d_model % self.n_heads:
            raise UserError(f"d_model {self.d_model} is not a multiple of n_heads {self.n_heads}")
        if self.max_targets < self.max_keyframes:
            raise UserError(f"max_keyframes (--keyframes) {self.max_keyframes} is above max_targets "
                            f"{self.max_targets}: a keyframe is read per target")

    @property
    def patch_stride(self) -> int:
        return 2 ** len(self.cnn_channels)

    def to_dict(self) -> dict:
        return {"model_type": MODEL_TYPE, **dataclasses.asdict(self)}

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1))

    @classmethod
    def from_dict(cls, d: dict, where: str = "config") -> "IntentConfig":
        if d.get("model_type") != MODEL_TYPE:
            raise UserError(f"{where}: a {d.get('model_type') or 'unknown'!s} model, not a {MODEL_TYPE} checkpoint")
        names = {f.name for f in dataclasses.fields(cls)}
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in names}
        try:
            return cls(**kw)
        except UserError as e:
            raise UserError(f"{where}: {e}") from None

    @classmethod
    def load(cls, path: str | Path) -> "IntentConfig":
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise UserError(f"{path}: no config.json (not a checkpoint's pretrained_model folder)") from None
        except (OSError, json.JSONDecodeError) as e:
            raise UserError(f"{path}: unreadable ({e})") from None
        return cls.from_dict(d, str(path))
