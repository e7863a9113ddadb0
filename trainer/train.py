"""Stage 1 training: VLM_int on the data engine's samples (paper, "Intent Reasoning Pre-training").

AdamW with linear warmup and cosine decay, an EMA of the weights, gradient clipping, seeds; CPU,
or CUDA with bf16 autocast where the GPU supports it; DDP when launched by `torchrun`. The run
folder follows LeRobot:

    OUT/checkpoints/<step>/pretrained_model/{config.json, tokenizer.json, model.safetensors}
    OUT/checkpoints/<step>/training_state/{state.pt, model.safetensors, training_step.json}
    OUT/checkpoints/last -> <step>
    OUT/train_config.json, OUT/log.jsonl, OUT/loss.png

`pretrained_model` holds the EMA weights (what inference should use); `training_state` the raw
weights, optimizer, schedule, RNG states and the data position, so `--resume` continues with the
very batches, augmentations and dropout masks an uninterrupted run would have used.
"""
from __future__ import annotations

import json
import logging
import math
import os
import random
import shutil
import time
from contextlib import nullcontext
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np
import torch

from dataengine.errors import Interrupted, UserError
from dataengine.progress import GracefulInterrupt, ignore_interrupts, progress_bar
from trainer.config import TrainConfig, build, check_device, to_dict
from trainer.data import IntentDataset, KeyframeCache, batches, collate, require_samples
from trainer.intent.configuration_intent import IntentConfig
from trainer.intent.modeling_intent import IntentModel
from trainer.tokenizer import Tokenizer

log = logging.getLogger("gesdata.train")


class TrainingDiverged(UserError):
    """The loss became NaN or infinite; the message names the last good checkpoint."""


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warmup to cfg.lr, then cosine decay to cfg.min_lr at cfg.steps."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1 + math.cos(math.pi * t))


class EMA:
    """θ_ema <- d θ_ema + (1 - d) θ, with d ramped up as min(decay, (1 + t) / (10 + t)) so the
    average is not dominated by the random initialisation early on."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        d = min(self.decay, (1 + step) / (10 + step))
        for k, v in model.state_dict().items():
            if v.dtype.is_floating_point:
                self.shadow[k].mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                self.shadow[k].copy_(v)


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """auto (this process's GPU, else the CPU), cpu, mps, cuda or cuda:N, if this machine has it."""
    check_device(name, "--device")
    if name == "auto":
        return torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"--device {name}: no CUDA device here")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise UserError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise UserError(f"--device {name}: no MPS device here")
    return dev


def _autocast(cfg: TrainConfig, device: torch.device):
    bf16 = cfg.precision == "bf16" or (cfg.precision == "auto" and device.type == "cuda"
                                       and torch.cuda.is_bf16_supported())
    return partial(torch.autocast, device.type, dtype=torch.bfloat16) if bf16 else nullcontext


def _rng_state() -> dict:
    st = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _set_rng_state(st: dict) -> None:
    random.setstate(st["python"])
    np.random.set_state(st["numpy"])
    torch.set_rng_state(st["torch"])
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def _build_tokenizer(cache: KeyframeCache, cfg: TrainConfig) -> Tokenizer:
    recs = [cache.records[i] for i in cache.split("train")]
    return Tokenizer.build([r["instruction"] for r in recs], [t["label"] for r in recs for t in r["targets"]],
                           cfg.model.num_bins)


def _model_config(cfg: TrainConfig) -> IntentConfig:
    """The model settings of a new run: from `init`, from the PaliGemma folder, or cfg.model."""
    if cfg.init:
        return IntentConfig.load(checkpoint_model_dir(cfg.init) / "config.json")
    if cfg.model.backbone == "paligemma":
        from trainer.intent.paligemma import input_size_of, paligemma_config
        if not cfg.weights:
            raise UserError("--backbone paligemma needs --weights DIR (a local PaliGemma folder)")
        pg = paligemma_config(cfg.weights)
        return replace(cfg.model, paligemma=pg, input_size=input_size_of(pg))
    return cfg.model


def _new_model(cfg: TrainConfig, tok: Tokenizer) -> IntentModel:
    """A fresh model of cfg.model: `init`'s weights, PaliGemma's `weights`, or random."""
    if cfg.init:
        return IntentModel.from_pretrained(checkpoint_model_dir(cfg.init)).train()
    if cfg.model.backbone == "paligemma":
        from trainer.intent.paligemma import PaliGemmaBackbone
        return IntentModel(cfg.model, tok, PaliGemmaBackbone(cfg.model, tok, weights=cfg.weights)).train()
    return IntentModel(cfg.model, tok).train()


def save_checkpoint(out: Path, step: int, model: IntentModel, ema: EMA | None, opt, state: dict) -> Path:
    """Write checkpoints/<step>/ and point `last` at it; the folder appears only once complete."""
    from safetensors.torch import save_model
    ck = out / "checkpoints"
    final = ck / f"{step:06d}"
    tmp = ck / f".{step:06d}.partial"
    ts = tmp / "training_state"
    ts.mkdir(parents=True, exist_ok=True)
    save_model(model, str(ts / "model.safetensors"))
    if ema is None:
        model.save_pretrained(tmp / "pretrained_model")
    else:
        raw = {k: v.clone() for k, v in model.state_dict().items()}
        model.load_state_dict(ema.shadow)
        try:                                  # the live model must get its own weights back
            model.save_pretrained(tmp / "pretrained_model")
        finally:
            model.load_state_dict(raw)
    torch.save({"optimizer": opt.state_dict(), "ema": None if ema is None else ema.shadow, "rng": _rng_state()},
               ts / "state.pt")
    (ts / "training_step.json").write_text(json.dumps(state, indent=1))
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    tmp_link = ck / ".last.tmp"
    tmp_link.unlink(missing_ok=True)
    tmp_link.symlink_to(final.name)
    os.replace(tmp_link, ck / "last")
    return final


def _write_loss_png(out: Path) -> None:
    from trainer.plots import loss_curves
    loss_curves(out / "log.jsonl", out / "loss.png")


def train(cfg: TrainConfig, progress: bool = True) -> dict:
    """A new stage-1 run in cfg.out. Returns the run's summary and per-step records."""
    if Path(cfg.out).exists() and not Path(cfg.out).is_dir():
        raise UserError(f"{cfg.out}: is a file, not a run folder")
    if (Path(cfg.out) / "checkpoints" / "last").exists():
        raise UserError(f"{cfg.out}: already holds a run; pass --resume to continue it or choose another --out")
    return _run(cfg, resume=False, progress=progress)


def require_run(out: Path) -> None:
    """A run folder `resume` can continue, else one line saying why not."""
    if not (out / "checkpoints" / "last").exists() or not (out / "train_config.json").exists():
        raise UserError(f"{out}: nothing to resume (no checkpoints/last or train_config.json)")


def resume(out: str | Path, steps: int | None = None, max_minutes: float | None = None,
           progress: bool = True) -> dict:
    """Continue the run in `out` from checkpoints/last with its saved settings (optionally a new
    total step count or time limit)."""
    out = Path(out)
    require_run(out)
    saved = json.loads((out / "train_config.json").read_text())
    over = {k: v for k, v in (("steps", steps), ("max_minutes", max_minutes)) if v is not None}
    return _run(build({**saved, **over, "out": str(out)}, str(out / "train_config.json")), resume=True,
                progress=progress)


def _worker_init(_, stopping=None) -> None:
    torch.set_num_threads(1)   # workers share the cores with the update
    # Ctrl-C, and a SIGTERM sent to the whole group (`timeout`, a scheduler), are the training
    # process's: it saves, then stops. A loader worker killed by it had raised in the update instead.
    ignore_interrupts(stopping=stopping)


def _run(cfg: TrainConfig, resume: bool, progress: bool) -> dict:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local_rank = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    out = Path(cfg.out)
    last = out / "checkpoints" / "last"
    torch.set_num_threads(max(1, cfg.threads))
    device = resolve_device(cfg.device, local_rank)
    if world > 1:
        backend = "nccl" if device.type == "cuda" else "gloo"
        torch.distributed.init_process_group(backend)
        if device.type == "cuda":
            torch.cuda.set_device(device)
    main = rank == 0

    if not resume:
        cfg = replace(cfg, model=_model_config(cfg))
    if world > 1 and not main:
        torch.distributed.barrier()          # rank 0 builds the cache first; the others then read it
    cache = KeyframeCache.open(cfg.data, tuple(cfg.model.input_size), cfg.cache_workers, progress and main)
    if world > 1 and main:
        torch.distributed.barrier()
    if resume:
        tok = Tokenizer.load(last / "pretrained_model" / "tokenizer.json")
    elif cfg.init:
        tok = Tokenizer.load(checkpoint_model_dir(cfg.init) / "tokenizer.json")
    else:
        tok = _build_tokenizer(cache, cfg)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    model = (IntentModel(cfg.model, tok).train() if resume else _new_model(cfg, tok)).to(device)
    train_set = IntentDataset(cache, "train", model.processor, cfg.augment, cfg.seed, cfg.tasks,
                              depth_patch=model.backbone.patch if cfg.model.depth_loss > 0 else 0)
    if cfg.train_samples:
        train_set.indices = train_set.indices[:cfg.train_samples]
    require_samples(train_set, cfg.data, "train")
    val_set = IntentDataset(cache, "val", model.processor, None, cfg.seed, cfg.tasks)
    val_batches = batches(val_set, cfg.batch_size, cfg.seed, 0, shuffle=False)
    if cfg.val_samples:
        keep = set(np.random.default_rng(cfg.seed).permutation(len(val_set))[:cfg.val_samples].tolist())
        val_batches = [b for b in ([j for j in b if j in keep] for b in val_batches) if b]
    if cfg.val_every and not val_batches and main:
        log.warning(f"{cfg.data}: no val samples{' of the selected tasks' if cfg.tasks else ''}, so no validation "
                    "loss is computed (a dataset of one scene, or one split group, is all train)")

    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (no_decay if p.ndim < 2 or "norm" in name or name.endswith("keyframe") else decay).append(p)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr, betas=cfg.betas,
                            fused=device.type == "cuda")
    ema = EMA(model, cfg.ema) if cfg.ema > 0 else None
    step, epoch, position, elapsed = 0, 0, 0, 0.0
    if resume:
        from safetensors.torch import load_model
        st = json.loads((last / "training_state" / "training_step.json").read_text())
        step, epoch, position, elapsed = st["step"], st["epoch"], st["position"], st["elapsed_s"]
        load_model(model, str(last / "training_state" / "model.safetensors"), device=str(device))
        state = torch.load(last / "training_state" / "state.pt", map_location=device, weights_only=False)
        opt.load_state_dict(state["optimizer"])
        if ema is not None:
            ema.shadow = state["ema"]
        _set_rng_state(state["rng"])
    if main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "train_config.json").write_text(json.dumps(to_dict(cfg), indent=1))
    net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None) \
        if world > 1 else model
    autocast = _autocast(cfg, device)
    collate_fn = partial(collate, pad_id=tok.pad_id)

    def val_loss() -> float:
        model.eval()
        total, n = 0.0, 0
        with torch.no_grad(), autocast():
            for b in val_batches:
                batch = {k: v.to(device) for k, v in collate_fn([val_set[j] for j in b]).items()}
                total += model(batch).answer_loss.item() * len(b)
                n += len(b)
        model.train()
        return total / max(n, 1)

    if resume and cfg.max_minutes and elapsed >= cfg.max_minutes * 60 and step < cfg.steps:
        raise UserError(f"{out}: the run stopped at its time limit ({cfg.max_minutes:g} min, step {step}); "
                        f"pass a larger --max-minutes to continue it")
    history, last_good = [], last.resolve().name if resume else None
    if main and resume and (out / "log.jsonl").exists():
        # Steps after the checkpoint (a crash between saves) are run again: drop their old rows.
        rows = (out / "log.jsonl").read_text().splitlines()
        (out / "log.jsonl").write_text("".join(r + "\n" for r in rows if r.strip() and json.loads(r)["step"] <= step))
    logf = open(out / "log.jsonl", "a") if main else None
    start_time = time.time() - elapsed
    done = False
    # Alone, a first Ctrl-C ends the run after this step with a checkpoint, as --max-minutes does
    # (under torchrun the launcher owns the signals).
    stopping = torch.multiprocessing.Value("b", 0)
    interrupt = GracefulInterrupt("saving a checkpoint after this step", "stop at once without saving",
                                  shared=stopping)
    try:
        with progress_bar("steps", enabled=progress and main) as bar, (interrupt if world == 1 else nullcontext()):
            task = bar.add_task("stage 1", total=cfg.steps, completed=step, resumed_from=step)
            while not done and step < cfg.steps:
                train_set.epoch = epoch
                epoch_batches = batches(train_set, cfg.batch_size, cfg.seed, epoch, rank=rank, world=world)
                if not epoch_batches:
                    raise UserError(f"{cfg.data}: {len(train_set)} training samples make no batch of "
                                    f"{cfg.batch_size} for each of {world} process(es); lower --batch-size")
                # The loader gets its own generator: drawing worker seeds from the global one would
                # shift the dropout masks of a resumed run.
                loader = torch.utils.data.DataLoader(train_set, batch_sampler=epoch_batches[position:],
                                                     num_workers=cfg.workers, collate_fn=collate_fn,
                                                     worker_init_fn=partial(_worker_init, stopping=stopping),
                                                     generator=torch.Generator().manual_seed(cfg.seed + epoch))
                t_data = time.time()
                for batch in loader:
                    batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
                    t0 = time.time()
                    lr = lr_at(step, cfg)
                    for g in opt.param_groups:
                        g["lr"] = lr
                    with autocast():
                        output = net(batch)
                    loss = output.loss
                    finite = torch.isfinite(loss.detach()).float()
                    if world > 1:                    # every rank stops together, none waits forever
                        torch.distributed.all_reduce(finite, op=torch.distributed.ReduceOp.MIN)
                    if not finite:
                        where = f"checkpoints/{last_good}" if last_good else "none (no checkpoint was saved yet)"
                        raise TrainingDiverged(f"loss became {loss.item()} at step {step + 1}; stopped. Last good "
                                               f"checkpoint: {where}. Lower --lr or raise --warmup.")
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    grad = float(torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip))
                    opt.step()
                    if ema is not None:
                        ema.update(model, step)
                    step += 1
                    position += 1
                    rec = {"step": step, "loss": loss.item(), "answer_loss": output.answer_loss.item(), "lr": lr, "grad_norm": grad, "data_s": t0 - t_data,
                           "update_s": time.time() - t0, "elapsed_s": time.time() - start_time, "epoch": epoch}
                    if output.depth_loss is not None:
                        rec["depth_loss"] = output.depth_loss.item()
                    history.append(rec)
                    out_of_time = bool(cfg.max_minutes) and rec["elapsed_s"] >= cfg.max_minutes * 60
                    if world > 1:                    # rank 0's clock decides, so all ranks stop at one step
                        flag = torch.tensor([float(out_of_time)], device=device)
                        torch.distributed.broadcast(flag, src=0)
                        out_of_time = bool(flag.item())
                    done = step >= cfg.steps or out_of_time or interrupt.asked
                    if main:
                        bar.advance(task)
                        if cfg.val_every and step % cfg.val_every == 0 and val_batches:
                            rec["val_loss"] = val_loss()
                        logf.write(json.dumps(rec) + "\n")
                        logf.flush()
                        if step % cfg.log_every == 0 or step == 1 or "val_loss" in rec:
                            line = (f"step {step}/{cfg.steps} | loss {rec['loss']:.4f}"
                                    + (f" (answer {rec['answer_loss']:.4f}, depth {rec['depth_loss']:.4f})"
                                       if "depth_loss" in rec else "") + f" | lr {lr:.2e} | "
                                    f"grad {grad:.2f} | data {rec['data_s']:.3f} s | update {rec['update_s']:.3f} s"
                                    f" | {rec['elapsed_s'] / 60:.1f} min"
                                    + (f" | val loss {rec['val_loss']:.4f}" if "val_loss" in rec else ""))
                            bar.console.print(line) if progress else log.info(line)
                        if step % cfg.save_every == 0 or done:
                            state = {"step": step, "epoch": epoch, "position": position,
                                     "elapsed_s": time.time() - start_time, "loss": rec["loss"]}
                            last_good = save_checkpoint(out, step, model, ema, opt, state).name
                            _write_loss_png(out)
                    if done:
                        break
                    t_data = time.time()
                else:
                    epoch, position = epoch + 1, 0
    except KeyboardInterrupt:
        # A second Ctrl-C (or signal) stops at once: say which checkpoint a resume starts from,
        # which may be the one the first asked for, saved just before.
        last = out / "checkpoints" / "last"
        kept = "no checkpoint was saved"
        if last.exists():
            ck = last.resolve()
            kept = (f"checkpoint {ck} (step {int(ck.name)}) is kept; "
                    f"`gestrain stage1 --out {out} --resume` continues from it")
        raise Interrupted(f"stopped at once at step {step} of {cfg.steps}: {kept}") from None
    finally:
        if logf:
            logf.close()
        if world > 1:
            torch.distributed.destroy_process_group()
    if interrupt.asked:
        raise UserError(f"interrupted at step {step} of {cfg.steps}; checkpoint {out / 'checkpoints' / str(last_good)} "
                        f"saved. `gestrain stage1 --out {out} --resume` continues")
    return {"out": str(out), "steps": step, "minutes": (time.time() - start_time) / 60,
            "last_checkpoint": last_good, "history": history, "main": main,
            "time_limit": cfg.max_minutes if step < cfg.steps else None}


def checkpoint_model_dir(path: str | Path) -> Path:
    """A run folder, a checkpoint folder or a pretrained_model folder -> the pretrained_model folder."""
    p = Path(path)
    for cand in (p / "checkpoints" / "last" / "pretrained_model", p / "pretrained_model", p):
        if (cand / "config.json").exists():
            return cand
    raise UserError(f"{p}: no checkpoint here (expected pretrained_model/config.json, a checkpoint folder or a run)")

