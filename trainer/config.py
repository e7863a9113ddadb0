"""Stage-1 training configuration: frozen dataclasses, named presets, a config file, flag overrides.

    cfg = stage1_config("sim-cpu", file="s1.yaml", data="data", out="runs/s1", steps=2000)

Precedence: preset < config file < explicit overrides (CLI flags). Model settings live under
`model:` in a file and in `IntentConfig`; everything else is `TrainConfig`.
"""
from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

from dataengine import yamlfile
from dataengine.errors import UserError
from trainer.intent.configuration_intent import IntentConfig
from trainer.intent.processor_intent import Augment


@dataclass(frozen=True)
class TrainConfig:
    data: str = ""
    out: str = ""
    model: IntentConfig = field(default_factory=IntentConfig)
    augment: Augment | None = field(default_factory=Augment)    # None: the paper's "w/o data augm."
    tasks: tuple[str, ...] | None = None        # train on these tasks only (default: all)
    train_samples: int = 0                      # train on the first N samples only (0: all); for overfit checks
    steps: int = 4000
    batch_size: int = 32                        # per process
    lr: float = 1e-3
    min_lr: float = 5e-5
    warmup: int = 200
    weight_decay: float = 0.05
    betas: tuple[float, float] = (0.9, 0.98)
    grad_clip: float = 1.0
    ema: float = 0.999                          # EMA decay of the weights; 0 turns EMA off
    seed: int = 0
    workers: int = 1                            # DataLoader worker processes
    cache_workers: int = 2                      # processes that decode keyframes into the cache
    threads: int = 2                            # torch CPU threads
    device: str = "auto"                        # auto | cpu | cuda | cuda:N
    precision: str = "auto"                     # auto (bf16 on CUDA where supported) | fp32 | bf16
    log_every: int = 20
    save_every: int = 500
    val_every: int = 500                        # val loss on `val_samples` held-out samples
    val_samples: int = 256
    max_minutes: float = 0.0                    # stop (and save) after this long; 0 = no limit
    init: str = ""                              # start from this pretrained_model's weights
    weights: str = ""                           # --backbone paligemma: a local PaliGemma folder


PRESETS: dict[str, dict] = {
    # An hour on 2 CPU cores (README, "Stage 1"): 192x112 inputs, stride-16 CNN, 4 layers of
    # width 192, ray tokens reading the scene depth, and the depth loss; about 1.8 s per step on
    # an idle machine.
    "sim-cpu": {"steps": 1900, "warmup": 150, "save_every": 190, "val_every": 190, "max_minutes": 60.0,
                "model": {"depth_loss": 1.0, "depth_input": True}},
    # A GPU: bigger model and batch, bf16.
    "sim-gpu": {"batch_size": 128, "lr": 1e-3, "steps": 20000, "workers": 8, "threads": 8,
                "model": {"input_size": (256, 144), "d_model": 384, "n_layers": 8, "n_heads": 6,
                          "cnn_channels": (48, 96, 192, 384), "depth_loss": 1.0, "depth_input": True}},
    # Seconds on a CPU: for tests and smoke runs.
    "tiny": {"batch_size": 8, "steps": 30, "warmup": 5, "lr": 3e-3, "ema": 0.0, "workers": 0, "log_every": 5,
             "save_every": 1000, "val_every": 0, "val_samples": 16,
             "model": {"input_size": (96, 56), "d_model": 64, "n_layers": 2, "n_heads": 2,
                       "gesture_hidden": 64, "cnn_channels": (16, 32, 64),
                       "ray_samples": tuple(round(0.03 + 0.04 * i, 2) for i in range(8))}},
}


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _tuples(d):
    if isinstance(d, dict):
        return {k: _tuples(v) for k, v in d.items()}
    return tuple(_tuples(x) for x in d) if isinstance(d, list) else d


def read_file(path: str | Path) -> dict:
    path = Path(path)
    try:
        d = yamlfile.read_file(path, suffix=".yaml" if path.suffix in (".yaml", ".yml") else ".json")
    except OSError as e:
        raise UserError(f"{path}: cannot read ({e.strerror})") from None
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a text file (a config is YAML or JSON)") from None
    except yamlfile.BadDocument as e:
        raise UserError(f"{path}: {e}") from None
    d = {} if d is None else d    # an empty YAML file: no settings ([] or 0 are no settings either)
    if not isinstance(d, dict):
        raise UserError(f"{path}: expected a mapping of settings")
    return d


def build(d: dict, where: str = "settings") -> TrainConfig:
    """A TrainConfig from a nested dict; unknown keys are an error that names them."""
    d = _tuples(d)
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = set(d) - names
    if unknown:
        raise UserError(f"{where}: unknown setting(s) {', '.join(sorted(unknown))}; known: {', '.join(sorted(names))}")
    model_names = {f.name for f in dataclasses.fields(IntentConfig)}
    m = dict(d.get("model") or {})
    unknown = set(m) - model_names
    if unknown:
        raise UserError(f"{where}: unknown model setting(s) {', '.join(sorted(unknown))}")
    kw = dict(d)
    aug = d.get("augment", {})
    try:
        kw["model"] = IntentConfig(**m)
    except UserError as e:               # IntentConfig says which setting; this says where it was
        raise UserError(f"{where}: model.{e}") from None
    except TypeError as e:
        raise UserError(f"{where}: {e}") from None
    try:
        kw["augment"] = None if aug in (None, False) else Augment(**({} if aug is True else aug))
        cfg = TrainConfig(**kw)
    except TypeError as e:                 # e.g. `augment: {foo: 1}` or `augment: yes please`
        raise UserError(f"{where}: {e}") from None
    _validate(cfg, where)
    return cfg


def _validate(cfg: TrainConfig, where: str) -> None:
    from dataengine.config import TASKS
    for name in ("steps", "batch_size", "save_every", "log_every"):
        v = getattr(cfg, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise UserError(f"{where}: {name} must be a whole number >= 1, got {v!r}")
    for name in ("warmup", "val_every", "workers", "train_samples"):
        v = getattr(cfg, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            raise UserError(f"{where}: {name} must be a whole number >= 0, got {v!r}")
    for name, low, high in (("lr", 0.0, None), ("min_lr", None, None), ("weight_decay", None, None),
                            ("grad_clip", 0.0, None), ("max_minutes", None, None)):
        v = getattr(cfg, name)
        if not _number(v) or not math.isfinite(v) or (low is not None and v <= low) or v < 0:
            raise UserError(f"{where}: {name} must be a number {'above 0' if low is not None else '>= 0'}, got {v!r}")
    if not _number(cfg.ema) or not 0 <= cfg.ema < 1:
        raise UserError(f"{where}: ema must be in [0, 1), got {cfg.ema!r}")
    for name in ("threads", "val_samples"):
        v = getattr(cfg, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise UserError(f"{where}: {name} must be a whole number >= 1, got {v!r}")
    if cfg.precision not in PRECISIONS:
        raise UserError(f"{where}: precision must be one of {', '.join(PRECISIONS)}, got {cfg.precision!r}")
    check_device(cfg.device, f"{where}: device")
    m = cfg.model
    from schemas.tokens import MAX_BINS
    if not isinstance(m.num_bins, int) or not 2 <= m.num_bins <= MAX_BINS:
        raise UserError(f"{where}: num_bins (--bins) must be in 2..{MAX_BINS}, got {m.num_bins!r}")
    if m.backbone == "small":
        size = m.input_size
        if (len(size) != 2 or not all(isinstance(v, int) and v >= m.patch_stride for v in size)):
            raise UserError(f"{where}: input_size must be two whole numbers (width, height) of at least the "
                            f"CNN's stride {m.patch_stride}, got {size!r}")
    if cfg.tasks is not None:
        if not isinstance(cfg.tasks, (tuple, list)) or not all(isinstance(t, str) for t in cfg.tasks):
            raise UserError(f"{where}: tasks must be a list of task names, got {cfg.tasks!r}")
        unknown = [t for t in cfg.tasks if t not in TASKS]
        if unknown:
            raise UserError(f"{where}: unknown task(s) {', '.join(unknown)}; tasks: {', '.join(TASKS)}")


PRECISIONS = ("auto", "fp32", "bf16")


def check_device(device, where: str) -> None:
    if not isinstance(device, str) or not re.fullmatch(r"auto|cpu|mps|cuda(:\d+)?", device):
        raise UserError(f"{where} must be auto, cpu, mps, cuda or cuda:N, got {device!r}")


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def stage1_config(preset: str = "sim-cpu", file: str | Path | None = None, **overrides) -> TrainConfig:
    """Preset, then file, then overrides (a None override means "not given")."""
    if preset not in PRESETS:
        raise UserError(f"unknown preset {preset!r}; presets: {', '.join(PRESETS)}")
    d = PRESETS[preset]
    if file is not None:
        d = _merge(d, read_file(file))
        build(d, str(file))            # the file's own mistakes name the file
    over = {k: v for k, v in overrides.items() if v is not None and k != "model"}
    model_over = {k: v for k, v in (overrides.get("model") or {}).items() if v is not None}
    d = _merge(d, over)
    if model_over:
        d = _merge(d, {"model": model_over})
    return build(d, "options" if over or model_over else str(file) if file else f"preset {preset}")


def to_dict(cfg: TrainConfig) -> dict:
    return dataclasses.asdict(cfg)
