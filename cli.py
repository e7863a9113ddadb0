"""Command-line shells over the Python API: `gesdata` (data engine) and `gestrain` (trainer).

Each command parses flags, calls one API function, and turns a user's mistake (`UserError`) into
one line on stderr and exit code 2; the work itself lives in dataengine/, sim/ and trainer/.
"""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import functools
import json
import logging
import sys
from pathlib import Path
from typing import List, Optional

import typer

gesdata = typer.Typer(
    help="Gesture data engine: RGB-D table scenes -> pointing-gesture videos in MCAP shards.\n\n"
         "Typical use: `gesdata generate --n 16000 --out ./data` (built-in MuJoCo scenes) or "
         "`gesdata generate --scenes ./rgbd --n 16000 --out ./data` (your captures), then "
         "`gesdata inspect ./data --check --sheet sheet.png`.",
    no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False)
gestrain = typer.Typer(
    help="GesVLA trainer: stage 1 intent model (VLM_int), stage 2 policy, evaluation.",
    no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False)


class _LineFormatter(logging.Formatter):
    def format(self, record):
        return f"{record.levelname.lower()}: {record.getMessage()}"


def _setup_logging(verbose: bool = False) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_LineFormatter())
    root = logging.getLogger("gesdata")
    root.handlers[:] = [handler]
    root.setLevel(logging.DEBUG if verbose else logging.INFO)
    root.propagate = False


def _user_errors(fn):
    """Report UserError as one line and exit 2; everything else is a bug and keeps its traceback."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from dataengine.errors import UserError
        _setup_logging()
        try:
            return fn(*args, **kwargs)
        except UserError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2)
    return wrapper


def _parse_intrinsics(text: str | None):
    if text is None:
        return None
    from dataengine.errors import UserError
    try:
        fx, fy, cx, cy = (float(x) for x in text.split(","))
    except ValueError:
        raise UserError(f"--intrinsics expects fx,fy,cx,cy (four numbers), got {text!r}") from None
    return {"fx": fx, "fy": fy, "cx": cx, "cy": cy}


# --- gesdata -----------------------------------------------------------------------------------

@gesdata.command()
@_user_errors
def generate(
    n: int = typer.Option(..., "--n", help="Number of samples to have in OUT when done."),
    out: Path = typer.Option(..., "--out", help="Dataset folder (shards + manifest.json). Re-running resumes."),
    scenes: Optional[Path] = typer.Option(None, "--scenes", help="Folder of RGB-D scenes (one per sub-folder or "
                                          "file pair; see README 'Scene folders'). Default: built-in MuJoCo tabletops."),
    workers: int = typer.Option(os.cpu_count() or 1, "--workers", help="Parallel worker processes."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed: same seed, scenes and config give the same samples "
                             "whatever the worker count."),
    tasks: Optional[List[str]] = typer.Option(None, "--tasks", help="Restrict to these tasks (repeatable): grab, "
                                              "grab_and_move, grab_sequence, point."),
    config: Optional[Path] = typer.Option(None, "--config", help="YAML/JSON file overriding generation settings "
                                          "(see dataengine/config.py for every setting)."),
    intrinsics: Optional[str] = typer.Option(None, "--intrinsics", help="fx,fy,cx,cy for scenes that ship none."),
    depth_scale: Optional[float] = typer.Option(None, "--depth-scale", help="Metres per depth unit for integer "
                                                "depth (default 0.001 for 16-bit; 8-bit depth needs one)."),
    sim_scenes: Optional[int] = typer.Option(None, "--sim-scenes", help="How many built-in scenes to use "
                                             "(default 300)."),
    no_jitter: bool = typer.Option(False, "--no-jitter", help="Point at exact box centres (ablation)."),
    no_hand_aug: bool = typer.Option(False, "--no-hand-aug", help="One fixed hand shape and appearance (ablation)."),
    video: bool = typer.Option(True, "--video/--no-video", help="--no-video stores only the keyframe images "
                               "(several times faster; enough for stage-1 training on ground-truth pauses)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
):
    """Make (or continue) a dataset of pointing-gesture samples in MCAP shards."""
    from dataengine.config import load_config
    from dataengine.generate import generate as run
    overrides = {"tasks": tuple(tasks) if tasks else None, "sim_scenes": sim_scenes}
    if no_jitter:
        overrides["target"] = {"jitter": 0.0}
    if no_hand_aug:
        overrides["hand"] = {"augment": False}
    if not video:
        overrides["render"] = {"video": False}
    cfg = load_config(config, **overrides)
    report = run(n, out, scenes=scenes, workers=workers, seed=seed, config=cfg, progress=not quiet,
                 intrinsics=_parse_intrinsics(intrinsics), depth_scale=depth_scale)
    typer.echo(f"{report['samples']} samples in {report['shards']} shard(s) in {report['out']} "
               f"({report['mb_per_sample']:.2f} MB/sample); made {report['made_now']} now in "
               f"{report['seconds']:.0f} s ({report['samples_per_s']:.2f} samples/s, "
               f"{report['rendered_frames_per_s']:.0f} rendered frames/s)")
    if report["failures"]:
        reasons = ", ".join(f"{k} ({v})" for k, v in sorted(report["failure_reasons"].items(), key=lambda kv: -kv[1])[:3])
        typer.echo(f"{report['failures']} sample indices gave no sample and were skipped: {reasons}")
    if report["depth_resamples"]:
        typer.echo(f"target depth was missing {report['depth_resamples']} time(s); the jitter was redrawn")


@gesdata.command()
@_user_errors
def inspect(
    path: Path = typer.Argument(..., help="A dataset folder or one .mcap shard."),
    check: bool = typer.Option(False, "--check", help="Decode everything and check labels against frames; "
                               "exit 1 on any problem."),
    sheet: Optional[Path] = typer.Option(None, "--sheet", help="Write a contact sheet PNG of keyframes with "
                                         "landmarks and targets drawn."),
    video: Optional[Path] = typer.Option(None, "--video", help="Write one sample as an MP4 with overlays."),
    sample: int = typer.Option(0, "--sample", help="Which sample --video shows (position in the dataset)."),
    max_samples: int = typer.Option(12, "--max-samples", help="How many samples the contact sheet shows."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
):
    """Summarise a dataset; optionally check it, draw a contact sheet, or render a video."""
    from dataengine import inspect as I
    summary = I.summarize(path)
    typer.echo(json.dumps(summary, indent=1) if as_json else I.format_summary(summary))
    if sheet is not None:
        typer.echo(f"contact sheet: {I.contact_sheet(path, sheet, max_samples=max_samples)}")
    if video is not None:
        typer.echo(f"video of sample {sample}: {I.write_video(path, video, sample)}")
    if check:
        problems = I.check(path)
        for p in problems:
            typer.echo(f"problem: {p}", err=True)
        if problems:
            typer.echo(f"check failed: {len(problems)} problem(s)", err=True)
            raise typer.Exit(1)
        typer.echo(f"check passed: {summary['samples']} samples decoded and consistent")


@gesdata.command()
@_user_errors
def scenes(
    n: int = typer.Option(..., "--n", help="How many built-in scenes to write."),
    out: Path = typer.Option(..., "--out", help="Folder to write them to, one generic-layout folder each."),
    seed: int = typer.Option(0, "--seed", help="Seed of the first scene; scene j uses seed + j."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
):
    """Write built-in MuJoCo tabletop scenes as RGB-D folders (colour, depth, intrinsics, boxes)."""
    from sim.tabletop import export_scenes
    paths = export_scenes(n, out, seed=seed, progress=not quiet)
    typer.echo(f"wrote {len(paths)} scenes to {out}")


# --- gestrain ----------------------------------------------------------------------------------

def _input_size(text: str | None):
    if text is None:
        return None
    from dataengine.errors import UserError
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--input-size expects WIDTHxHEIGHT, e.g. 192x112, got {text!r}") from None
    return (w, h)


@gestrain.command()
@_user_errors
def stage1(
    data: Optional[Path] = typer.Option(None, "--data", help="Dataset folder from `gesdata generate` (train/val "
                                        "by scene from its manifest)."),
    out: Path = typer.Option(..., "--out", help="Run folder: checkpoints/, log.jsonl, loss.png."),
    preset: str = typer.Option("sim-cpu", "--preset", help="Named settings: sim-cpu, sim-gpu, tiny."),
    config: Optional[Path] = typer.Option(None, "--config", help="YAML/JSON file over the preset "
                                          "(trainer/config.py names every setting; model ones under `model:`)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out exactly where it stopped."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Total optimizer steps."),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="Samples per step (per process)."),
    lr: Optional[float] = typer.Option(None, "--lr", help="Peak learning rate."),
    warmup: Optional[int] = typer.Option(None, "--warmup", help="Warmup steps."),
    seed: Optional[int] = typer.Option(None, "--seed"),
    workers: Optional[int] = typer.Option(None, "--workers", help="DataLoader worker processes."),
    device: Optional[str] = typer.Option(None, "--device", help="auto, cpu, cuda, cuda:N."),
    precision: Optional[str] = typer.Option(None, "--precision", help="auto (bf16 on CUDA), fp32, bf16."),
    max_minutes: Optional[float] = typer.Option(None, "--max-minutes", help="Stop and save after this long."),
    save_every: Optional[int] = typer.Option(None, "--save-every", help="Checkpoint every N steps."),
    val_every: Optional[int] = typer.Option(None, "--val-every", help="Held-out loss every N steps (0: never)."),
    tasks: Optional[List[str]] = typer.Option(None, "--tasks", help="Train on these tasks only (repeatable)."),
    backbone: Optional[str] = typer.Option(None, "--backbone", help="small (from scratch) or paligemma."),
    weights: Optional[Path] = typer.Option(None, "--weights", help="--backbone paligemma: a local PaliGemma folder."),
    init: Optional[Path] = typer.Option(None, "--init", help="Start from this checkpoint's weights."),
    input_size: Optional[str] = typer.Option(None, "--input-size", help="Model input WIDTHxHEIGHT."),
    keyframes: Optional[int] = typer.Option(None, "--keyframes", help="Keyframe images per sample (K)."),
    bins: Optional[int] = typer.Option(None, "--bins", help="Coordinate bins per axis (2..1024)."),
    no_gesture_mlp: bool = typer.Option(False, "--no-gesture-mlp", help="No φ gesture tokens (ablation)."),
    no_augment: bool = typer.Option(False, "--no-augment", help="No colour jitter, crop or translation (ablation)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar; log lines only."),
):
    """Train the intent model VLM_int (stage 1) on data-engine shards."""
    from trainer import train as T
    from trainer.config import stage1_config
    if resume:
        result = T.resume(out, steps=steps, max_minutes=max_minutes, progress=not quiet)
    else:
        from dataengine.errors import UserError
        if data is None:
            raise UserError("--data is required for a new run")
        model = {"backbone": backbone, "input_size": _input_size(input_size), "max_keyframes": keyframes,
                 "num_bins": bins, "gesture_tokens": False if no_gesture_mlp else None}
        cfg = stage1_config(preset, config, data=str(data), out=str(out), steps=steps, batch_size=batch_size, lr=lr,
                            warmup=warmup, seed=seed, workers=workers, device=device, precision=precision,
                            max_minutes=max_minutes, save_every=save_every, val_every=val_every,
                            tasks=tuple(tasks) if tasks else None, weights=str(weights) if weights else None,
                            init=str(init) if init else None, augment=False if no_augment else None, model=model)
        result = T.train(cfg, progress=not quiet)
    typer.echo(f"trained {result['steps']} steps in {result['minutes']:.1f} min; checkpoint "
               f"{Path(result['out']) / 'checkpoints' / str(result['last_checkpoint'])}; loss curve "
               f"{Path(result['out']) / 'loss.png'}")


@gestrain.command("eval-intent")
@_user_errors
def eval_intent(
    ckpt: Path = typer.Option(..., "--ckpt", help="A run folder (its last checkpoint), a checkpoint folder or a "
                              "pretrained_model folder."),
    data: Path = typer.Option(..., "--data", help="Dataset folder to evaluate on."),
    split: str = typer.Option("val", "--split", help="val (held-out scenes) or train."),
    keypoints: str = typer.Option("gt", "--keypoints", help="Gesture keypoint source for model and baseline: "
                                  "gt, gt+noise."),
    min_objects: int = typer.Option(7, "--min-objects", help="The crowded-scene group: at least this many "
                                    "candidates (the paper tests with 7)."),
    limit: int = typer.Option(0, "--limit", help="Evaluate the first N samples of the split only (0: all)."),
    batch_size: int = typer.Option(32, "--batch-size"),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for intent_eval.json and failures.png "
                                       "(default: CKPT/eval-<split>)."),
    all_checkpoints: bool = typer.Option(False, "--all-checkpoints", help="Evaluate every checkpoint of the run "
                                         "in --ckpt and draw accuracy against training minutes."),
    device: str = typer.Option("cpu", "--device"),
    as_json: bool = typer.Option(False, "--json", help="Print the figures as JSON."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
):
    """Intent accuracy and progress score of VLM_int beside the geometric baseline."""
    from trainer import evaluate as E
    if all_checkpoints:
        result = E.learning_curve(ckpt, data, split=split, keypoints=keypoints, min_objects=min_objects, limit=limit,
                                  batch_size=batch_size, out=out, device=device, progress=not quiet)
        typer.echo(json.dumps(result["points"], indent=1) if as_json else E.format_curve(result))
        return
    out = out or (ckpt if ckpt.is_dir() else ckpt.parent) / f"eval-{split}"
    result = E.evaluate(ckpt, data, split=split, keypoints=keypoints, batch_size=batch_size, limit=limit,
                        min_objects=min_objects, out=out, device=device, progress=not quiet)
    typer.echo(json.dumps(result["figures"], indent=1) if as_json else E.format_figures(result))
    typer.echo(f"figures and per-sample results: {out / 'intent_eval.json'}"
               + (f"; failures: {result['failures_png']}" if result.get("failures_png") else ""))


@gestrain.command()
@_user_errors
def predict(
    ckpt: Path = typer.Option(..., "--ckpt", help="A run, checkpoint or pretrained_model folder."),
    sample: Optional[str] = typer.Option(None, "--sample", help="SHARD:INDEX, a .mcap shard or dataset folder and "
                                         "the sample's position in it."),
    frames: Optional[Path] = typer.Option(None, "--frames", help="Instead of --sample: a folder of keyframe images "
                                          "(sorted by name)..."),
    gesture: Optional[Path] = typer.Option(None, "--gesture", help="...a JSON list of their 12-vectors "
                                           "(schemas/gesture.py)..."),
    instruction: Optional[str] = typer.Option(None, "--instruction", help="...and the instruction."),
    intrinsics: Optional[str] = typer.Option(None, "--intrinsics", help="With --frames: the camera's fx,fy,cx,cy "
                                             "(default: a nominal pinhole)."),
    keypoints: str = typer.Option("gt", "--keypoints", help="With --sample: gesture keypoint source."),
    out: Path = typer.Option(Path("prediction.png"), "--out", help="PNG with predicted (red rings) and true targets."),
):
    """Print VLM_int's answer for one sample and draw it."""
    from trainer import predict as P
    if sample is not None:
        result = P.predict_sample(ckpt, sample, out, keypoints=keypoints)
    else:
        result = P.predict_frames(ckpt, frames, gesture, instruction, out, _parse_intrinsics(intrinsics))
    typer.echo(f"instruction: {result['instruction']}")
    typer.echo(f"answer:      {result['answer']}")
    if result.get("true"):
        typer.echo(f"true:        {result['true']}")
    typer.echo(f"picture: {result['png']}")


def gesdata_main() -> None:
    gesdata()


def gestrain_main() -> None:
    gestrain()


if __name__ == "__main__":
    gesdata_main()
