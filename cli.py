"""Command-line shells over the Python API: `gesdata` (data engine) and `gestrain` (trainer).

Each command parses flags, calls one API function, and turns a user's mistake (`UserError`) into
one line on stderr and exit code 2; the work itself lives in dataengine/, sim/ and trainer/.
"""
from __future__ import annotations

import os
import signal
import sys


def _interrupted_while_starting(signum, frame):
    """Ctrl-C while this module imports (half a second: typer, rich, numpy) printed Python's
    KeyboardInterrupt traceback; once the commands are defined, `_user_errors` and the runs' own
    handling take over."""
    os.write(2, b"error: interrupted\n")   # at once: sys.stderr may not be flushed on this way out
    raise SystemExit(130)


# Only where Ctrl-C has its default meaning: a process started with it ignored keeps it ignored.
_STARTING = signal.getsignal(signal.SIGINT) is signal.default_int_handler
if _STARTING:
    signal.signal(signal.SIGINT, _interrupted_while_starting)

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import functools
import json
import logging
from pathlib import Path
from typing import List, Optional

import typer
import typer.core


def _flags_take_no_value():
    """typer 0.29 prints a type after every option, so a flag reads `--quiet <bool>` as if it took
    a value (`--quiet true` is refused). Flags show none; everything else keeps its type."""
    option = typer.core.TyperOption
    typed = getattr(option, "display_type_rich", None)
    if typed is not None:
        option.display_type_rich = lambda self, ctx: None if self.is_flag else typed(self, ctx)


_flags_take_no_value()


def _usage_errors_in_one_line():
    """A mistyped option (`--n 1e3`, a missing `--n`, an unknown flag) is one line, as every other
    mistake is, not typer's usage line, hint and a boxed panel of five or six lines."""
    import typer.rich_utils

    def one_line(e) -> None:
        if type(e).__name__ == "NoArgsIsHelpError":   # typer prints the help itself
            return
        ctx = getattr(e, "ctx", None)
        hint = f" (see `{ctx.command_path} --help`)" if ctx is not None else ""
        typer.echo(f"error: {' '.join(e.format_message().split())}{hint}", err=True)

    typer.rich_utils.rich_format_error = one_line


_usage_errors_in_one_line()

gesdata = typer.Typer(
    help="Gesture data engine: RGB-D table scenes -> pointing-gesture videos in MCAP shards.\n\n"
         "Typical use: `gesdata generate --n 16000 --out ./data` (built-in MuJoCo scenes) or "
         "`gesdata generate --scenes ./rgbd --n 16000 --out ./data` (your captures), then "
         "`gesdata inspect ./data --check --sheet sheet.png`.",
    no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False)
gestrain = typer.Typer(
    help="GesVLA trainer: the stage-1 intent model VLM_int (train, evaluate, predict). Stage 2, the policy, "
         "is not built yet.",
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


# The MUJOCO_GL values MuJoCo's Python bindings accept (mujoco/rendering/classic/gl_context.py):
# any other raises at `import mujoco`, which printed a traceback from wherever that came first.
_GL_BACKENDS = {"Linux": ("glx", "egl", "osmesa"), "Windows": ("wgl",), "Darwin": ("cgl",)}


def _require_gl_backend() -> None:
    """For the commands that render with MuJoCo (generate, scenes): an unknown MUJOCO_GL is one line."""
    import platform
    from dataengine.errors import UserError
    value = os.environ.get("MUJOCO_GL", "").lower().strip()
    valid = ("disable", "disabled", "off", "false", "0", "enable", "enabled", "on", "true", "1", "glfw", "") \
        + _GL_BACKENDS.get(platform.system(), ())
    if value not in valid:
        raise UserError(f"MUJOCO_GL={os.environ['MUJOCO_GL']!r} is not a MuJoCo rendering backend; use egl "
                        "(offscreen, no display needed), osmesa or glfw")


def _user_errors(fn):
    """Report UserError as one line and exit 2; everything else is a bug and keeps its traceback."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        _started()
        from dataengine.errors import UserError
        _setup_logging()
        try:
            return fn(*args, **kwargs)
        except UserError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(getattr(e, "exit_code", 2))
        except KeyboardInterrupt:    # Ctrl-C where a command has nothing to save: no traceback
            typer.echo("error: interrupted", err=True)
            raise typer.Exit(130)
    return wrapper


_INTRINSICS_HELP = "fx,fy,cx,cy (pixels) of the camera of every scene, in place of its intrinsics file, if any."


def _count(n: int, one: str, many: str | None = None) -> str:
    """ "1 sample", "2 samples" """
    return f"{n} {one if n == 1 else (many or one + 's')}"


def _skipped_line(report: dict) -> str:
    """The summary's line for the sample indices that gave no sample, with the commonest reasons."""
    from dataengine.generation import from_scenes, top_reasons
    n = report["failures"]
    return (f"{_count(n, 'sample index', 'sample indices')} gave no sample and {'was' if n == 1 else 'were'} "
            f"skipped: {top_reasons(report['failure_reasons'])}{from_scenes(report)}")


def _one_sided(report: dict) -> str | None:
    """A warning when every sample is validation: the split is by scene, and a small --n draws its
    samples from a few scenes (samples_per_scene_block each), which may all be held out; `gestrain`
    then finds nothing to train on (an audit: --n 2 --seed 5)."""
    splits = report.get("splits") or {}
    val = splits.get("val", {}).get("samples", 0)
    if val == 0 or splits.get("train", {}).get("samples", 0) > 0:
        return None
    return (f"warning: all {_count(val, 'sample')} are in the val split: the split is by scene, and each scene "
            "they came from was drawn for validation (shard.val_fraction); more scenes (a larger --n on the "
            "built-in ones, more folders in --scenes) or a lower shard.val_fraction give train samples")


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

_NO_ZOOM_HELP = "MediaPipe on the whole frame only, without looking closer at crops where it finds no hand."
_REFINE_HELP = ("Look again at a crop of three hand sizes around each hand found and keep those landmarks "
                "(a second MediaPipe pass per frame; sharper than the palm detector's box on the whole frame).")
_FPS_HELP = ("Frame rate of a folder of frames or an image (default 30), or of a raw stream such as .h264 or "
             ".mjpeg, which keeps no timestamps; a video in a container plays at its own rate.")
_VIEWS_HELP = ("1, or 6: read each hand found also mirrored, turned 12 degrees either way and both, and take "
               "each landmark's median (test-time augmentation: up to five more MediaPipe passes per frame).")


@gesdata.command()
@_user_errors
def generate(
    n: int = typer.Option(..., "--n", help="Number of samples to have in OUT when done."),
    out: Path = typer.Option(..., "--out", help="Dataset folder (shards + manifest.json). Re-running resumes."),
    scenes: Optional[Path] = typer.Option(None, "--scenes", help="Folder of RGB-D scenes (one per sub-folder or "
                                          "file pair; see README 'Scene folders'). Default: built-in MuJoCo tabletops."),
    workers: int = typer.Option(os.cpu_count() or 1, "--workers", help="Parallel worker processes "
                                "(0: one per CPU core)."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed (0 or more): same seed, scenes and config give the "
                             "same samples whatever the worker count."),
    tasks: Optional[List[str]] = typer.Option(None, "--tasks", metavar="TASK", help="Restrict to these tasks "
                                              "(repeatable): grab, grab_and_move, grab_sequence, point."),
    config: Optional[Path] = typer.Option(None, "--config", help="YAML/JSON file overriding generation settings "
                                          "(see dataengine/config.py for every setting)."),
    intrinsics: Optional[str] = typer.Option(None, "--intrinsics", help=_INTRINSICS_HELP),
    depth_scale: Optional[float] = typer.Option(None, "--depth-scale", help="Metres per depth unit for integer "
                                                "depth, in place of the intrinsics files' depth_scale (default 0.001 "
                                                "for 16-bit; 8-bit depth needs one)."),
    sim_scenes: Optional[int] = typer.Option(None, "--sim-scenes", help="How many built-in scenes to use "
                                             "(default 300, at most 100,000)."),
    detect: str = typer.Option("auto", "--detect", metavar="auto|off", help="auto: scenes without annotations "
                               "get the candidates the tabletop detector finds (kept in OUT/detected); off: they "
                               "are skipped."),
    no_jitter: bool = typer.Option(False, "--no-jitter", help="Point at exact box centres (ablation)."),
    no_hand_aug: bool = typer.Option(False, "--no-hand-aug", help="One fixed hand shape and appearance (ablation)."),
    hand_asset: Optional[Path] = typer.Option(None, "--hand-asset", help="A rigged glTF hand (.glb/.gltf, joints "
                                              "named as in the WebXR Hand Input spec) instead of the built-in hand."),
    keypoints: Optional[str] = typer.Option(None, "--keypoints", help="Source of the label's gesture vectors: gt "
                                            "(exact landmarks; the default, or the config's `keypoints`), gt+noise, "
                                            "or mediapipe (MediaPipe on the rendered keyframes; needs the \\[handpose] "
                                            "extra; where it misses the hand, the sample draws a new gesture with the "
                                            "same hand, up to keypoint_attempts times in all, then is skipped and "
                                            "counted)."),
    video: bool = typer.Option(True, "--video/--no-video", help="--no-video stores only the keyframe images "
                               "(several times faster; enough for stage-1 training on ground-truth pauses)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
):
    """Make (or continue) a dataset of pointing-gesture samples in MCAP shards."""
    _require_gl_backend()
    from dataengine.config import load_config
    from dataengine.generation import generate as run
    overrides = {"tasks": tuple(tasks) if tasks else None, "sim_scenes": sim_scenes, "keypoints": keypoints}
    if no_jitter:
        overrides["target"] = {"jitter": 0.0}
    hand = {}
    if no_hand_aug:
        hand["augment"] = False
    if hand_asset is not None:
        hand["asset"] = str(hand_asset.resolve())
    if hand:
        overrides["hand"] = hand
    if not video:
        overrides["render"] = {"video": False}
    cfg = load_config(config, **overrides)
    report = run(n, out, scenes=scenes, workers=workers, seed=seed, config=cfg, progress=not quiet,
                 intrinsics=_parse_intrinsics(intrinsics), depth_scale=depth_scale, detect=detect)
    typer.echo(f"{report['samples']} samples in {report['shards']} shard(s) in {report['out']} "
               f"({report['mb_per_sample']:.2f} MB/sample); made {report['made_now']} now in "
               f"{report['seconds']:.0f} s ({report['samples_per_s']:.2f} samples/s, "
               f"{report['rendered_frames_per_s']:.0f} rendered frames/s)")
    if report["failures"]:
        typer.echo(_skipped_line(report))
    if (split := _one_sided(report)) is not None:
        typer.echo(split)
    if report["keypoint_redraws"]:
        typer.echo(f"MediaPipe missed the hand on a keyframe {report['keypoint_redraws']} time(s); each time the "
                   "sample drew a new gesture with the same hand")
    if report["skipped_scenes"]:
        typer.echo(f"{report['skipped_scenes']} scene(s) were skipped (the warnings above say why)")
    if report["depth_resamples"]:
        typer.echo(f"a jittered target pixel was redrawn {report['depth_resamples']} time(s) (no depth there, off the "
                   "object, or inside a smaller box of another candidate)")


@gesdata.command()
@_user_errors
def inspect(
    ctx: typer.Context,
    path: Path = typer.Argument(..., help="A dataset folder or one .mcap shard."),
    check: bool = typer.Option(False, "--check", help="Decode everything and check labels against frames "
                               "(and that the run finished); list every problem and exit 1 if any."),
    sheet: Optional[Path] = typer.Option(None, "--sheet", help="Write a contact sheet PNG of keyframes with "
                                         "landmarks and targets drawn."),
    video: Optional[Path] = typer.Option(None, "--video", help="Write one sample as an MP4 with overlays."),
    sample: int = typer.Option(0, "--sample", help="Which sample --video shows (position in the dataset)."),
    max_samples: int = typer.Option(12, "--max-samples", help="How many samples the contact sheet shows."),
    layout: Optional[Path] = typer.Option(None, "--layout", help="Write a Foxglove layout (.json; Layouts > Import "
                                          "from file) for this dataset: the video and keyframes with their "
                                          "annotations, the depth over the dataset's own range, the label."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    motion: bool = typer.Option(False, "--motion", help="Also report how the hands move: fingertip speeds, "
                                "movement and pause durations, approach lengths, and at the pauses the fingertip's "
                                "and wrist's distance from the eye and tau (min / median / max; reads every sample)."),
):
    """Summarise a dataset; optionally check it, draw a contact sheet, render a video or write a Foxglove layout."""
    from dataengine import inspect as I
    from dataengine.errors import UserError
    given = {p: ctx.get_parameter_source(p).name != "DEFAULT" for p in ("sample", "max_samples")}
    if given["sample"] and video is None:   # also `--sample 0`: the option does nothing without --video
        raise UserError("--sample chooses the sample --video shows; add --video out.mp4")
    if given["max_samples"] and sheet is None:
        raise UserError("--max-samples is how many samples the contact sheet shows; add --sheet out.png")
    if sheet is not None:
        I.check_sheet(sheet, max_samples)
    if video is not None:
        I.video_path(video)
    if layout is not None:
        I.layout_path(layout)
    if check:   # first: a damaged dataset may not even summarise, and every problem is listed
        problems = I.check(path)
        for p in problems:
            typer.echo(f"problem: {p}", err=True)
        if problems:
            typer.echo(f"check failed: {len(problems)} problem(s)", err=True)
            raise typer.Exit(1)
    summary = I.summarize(path)
    if motion:
        summary["motion"] = I.motion_stats(path, progress=not as_json)
    typer.echo(json.dumps(summary, indent=1) if as_json else
               I.format_summary(summary) + ("\n" + I.format_motion(summary["motion"]) if motion else ""))
    # With --json, stdout is the JSON alone (these lines after it made it unparseable).
    if sheet is not None:
        typer.echo(f"contact sheet: {I.contact_sheet(path, sheet, max_samples=max_samples)}", err=as_json)
    if video is not None:
        typer.echo(f"video of sample {sample}: {I.write_video(path, video, sample)}", err=as_json)
    if layout is not None:
        written, (lo, hi) = I.write_layout(path, layout)
        typer.echo(f"Foxglove layout: {written} (depth shown over {lo}-{hi} mm)", err=as_json)
    if check:
        typer.echo(f"check passed: {_count(summary['samples'], 'sample')} decoded and consistent", err=as_json)


@gesdata.command()
@_user_errors
def scenes(
    n: int = typer.Option(..., "--n", help="How many built-in scenes to write."),
    out: Path = typer.Option(..., "--out", help="Folder to write them to, one generic-layout folder each."),
    seed: int = typer.Option(0, "--seed", help="Seed of the first scene; scene j uses seed + j."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace scene folders already in OUT (without it, "
                                   "or --keep-existing, an existing one is an error: it may hold your edits)."),
    keep_existing: bool = typer.Option(False, "--keep-existing", help="Keep scene folders already in OUT as they "
                                       "are and write the others (an export that was stopped continues)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
):
    """Write built-in MuJoCo tabletop scenes as RGB-D folders (colour, depth, intrinsics, boxes)."""
    _require_gl_backend()
    from sim.tabletop import export_scenes
    paths, kept = export_scenes(n, out, seed=seed, progress=not quiet, overwrite=overwrite,
                                keep_existing=keep_existing)
    # "wrote 4 scenes" when 3 of them were kept as they were (an audit)
    typer.echo(f"wrote {_count(len(paths) - kept, 'scene')} to {out}"
               + (f" and kept the {_count(kept, 'scene')} already there" if kept else ""))


@gesdata.command()
@_user_errors
def detect(
    scenes: Path = typer.Option(..., "--scenes", help="Folder of RGB-D scenes (see README 'Scene folders')."),
    method: str = typer.Option("auto", "--method", help="auto (annotations if a scene has them, else gdino "
                               "with --weights, else tabletop), annotations, tabletop (no weights) or gdino."),
    labels: Optional[str] = typer.Option(None, "--labels", help='What GroundingDINO looks for, e.g. '
                                         '"block . plate . cup".'),
    weights: Optional[Path] = typer.Option(None, "--weights", help="Local GroundingDINO folder (transformers "
                                           "format); nothing is downloaded."),
    annotations: Optional[Path] = typer.Option(None, "--annotations", help="A COCO instances JSON for the "
                                               "folder (matched to scenes by file_name)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Write candidates, overlays and the contact sheet "
                                       "here instead of beside the scenes (SCENES/.detect)."),
    evaluate: bool = typer.Option(False, "--eval", help="Score the detector against the scenes' annotations "
                                  "or masks (recall, precision at IoU >= 0.5); writes no candidates."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a scene's existing candidates file."),
    intrinsics: Optional[str] = typer.Option(None, "--intrinsics", help=_INTRINSICS_HELP),
    depth_scale: Optional[float] = typer.Option(None, "--depth-scale", help="Metres per depth unit for "
                                                "integer depth."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
):
    """Find candidate objects in scenes that come without them; draw them; optionally score them."""
    from dataengine.detect import detect_folder, format_report
    from dataengine.errors import UserError
    if labels is not None and (method in ("tabletop", "annotations") or (method == "auto" and weights is None)):
        raise UserError("--labels is the GroundingDINO prompt (with --weights); the tabletop detector names "
                        "objects by colour")
    if weights is not None and method in ("tabletop", "annotations"):
        raise UserError(f"--weights is GroundingDINO's; --method {method} does not use it")
    report = detect_folder(scenes, method, labels=labels, weights=weights, annotations=annotations, out=out,
                           evaluate_only=evaluate, overwrite=overwrite, intrinsics=_parse_intrinsics(intrinsics),
                           depth_scale=depth_scale, progress=not quiet)
    typer.echo(format_report(report))
    if not report.results:
        raise UserError(f"{scenes}: no scene gave candidates (see the warnings above)")
    if evaluate and not report.totals.truth:   # it passed with "recall": null and no word
        raise UserError(f"{scenes}: --eval found nothing to score against: no scene has annotations (boxes.json, "
                        "LabelMe, instance masks, --annotations) or an object mask")


# --- hand pose: keypoints, keyframes, realism, hand assets ------------------------------------

@gesdata.command()
@_user_errors
def keypoints(
    source: Path = typer.Argument(..., help="A video file, a folder of a video's frames (by name, 2.png before "
                                  "10.png), or an image."),
    out: Path = typer.Option(..., "--out", help="Where to write the keypoints (JSON)."),
    static: Optional[bool] = typer.Option(None, "--static/--video", help="Detect on every frame on its own, or track "
                                          "across frames. Default: track for videos and folders, static for an image."),
    no_zoom: bool = typer.Option(False, "--no-zoom", help=_NO_ZOOM_HELP),
    refine: Optional[bool] = typer.Option(None, "--refine/--no-refine", help=_REFINE_HELP + " Default: on in "
                                          "static mode, off when tracking (tracking already crops around the "
                                          "last frame's landmarks)."),
    views: int = typer.Option(1, "--views", help=_VIEWS_HELP),
    fps: Optional[float] = typer.Option(None, "--fps", help=_FPS_HELP),
):
    """Hand keypoints with MediaPipe (optional extra `handpose`): 21 landmarks per frame, handedness, score."""
    from dataengine.errors import UserError, only_replacing, suffix_said, writable_parent
    from dataengine.keypoints import IMAGE_SUFFIXES, is_keypoints_file, keypoints_from_path
    if out.is_dir():       # before MediaPipe spends its time on the video, not after
        raise UserError(f"{out}: is a folder; give a file name for the keypoints (.json)")
    if out.suffix.lower() != ".json":   # never the video, an image or a frame of the folder read
        raise UserError(f"{out}: give a file name ending in .json for the keypoints, not {suffix_said(out)}")
    only_replacing(out, is_keypoints_file, "a keypoints file")
    writable_parent(out, "the keypoints")
    track = keypoints_from_path(source, static=static, fps=fps, zoom=not no_zoom, refine=refine, views=views)
    track.save(out)
    one_image = source.is_file() and source.suffix.lower() in IMAGE_SUFFIXES    # a rate means nothing there
    typer.echo(f"{out}: {int(track.detected.sum())} of {len(track)} frame(s) with a hand "
               f"({track.width}x{track.height}{'' if one_image else f', {track.fps:g} fps'})")


@gesdata.command()
@_user_errors
def keyframes(
    ctx: typer.Context,
    source: Optional[Path] = typer.Argument(None, help="Keypoints from `gesdata keypoints` (.json), or a video or "
                                            "frame folder to run MediaPipe on."),
    evaluate: Optional[Path] = typer.Option(None, "--eval", help="Score against the ground-truth pauses of this "
                                            "dataset instead."),
    keypoint_source: str = typer.Option("gt", "--keypoints", help="With --eval: gt (exact landmarks) or mediapipe "
                                        "(MediaPipe on the decoded videos)."),
    max_keyframes: Optional[int] = typer.Option(None, "--max", help="At most this many keyframes (the number of "
                                                "targets; the longest pauses), at least 1. Default: one per pause "
                                                "found. With --eval: the sample's targets."),
    max_samples: Optional[int] = typer.Option(None, "--max-samples", help="With --eval: only the first N samples."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON (with --eval: every sample)."),
    no_zoom: bool = typer.Option(False, "--no-zoom", help=_NO_ZOOM_HELP),
    no_image_motion: bool = typer.Option(False, "--no-image-motion", help="Pauses from the keypoints alone, not "
                                         "also from frame differences where MediaPipe lost the hand (video input)."),
    fps: Optional[float] = typer.Option(None, "--fps", help=_FPS_HELP + " A keypoints file: its rate instead of "
                                        "the one it was written with (a frame folder's was 30 unless given)."),
):
    """Keyframes where the hand pauses (the paper's S), or their accuracy on a dataset with --eval."""
    from dataengine import keyframes as KF
    from dataengine.errors import UserError
    if evaluate is not None and source is not None:
        raise UserError(f"give keypoints or a video ({source}) or --eval DATASET, not both")
    KF.check_max_keyframes(max_keyframes)     # before MediaPipe spends its time on a video
    KF.check_keypoint_source(keypoint_source)  # used only with --eval, but a typo is a typo
    if evaluate is not None:
        # --max and --fps have nothing to act on there (the targets and the labels' rates set them)
        unused = [flag for flag, given in (("--max", max_keyframes is not None), ("--fps", fps is not None)) if given]
        if unused:
            raise UserError(f"{' and '.join(unused)} {'goes' if len(unused) == 1 else 'go'} with a keypoints file or "
                            "a video; with --eval each sample's targets and frame rate are used")
        report = KF.evaluate_keyframes(evaluate, keypoint_source, max_samples, zoom=not no_zoom,
                                       image_motion=not no_image_motion)
        sm = report["summary"]
        if as_json:
            typer.echo(json.dumps(report, indent=1))
            return
        fails = ", ".join(f"{k} {v}" for k, v in sm["failures"].items()) or "none"
        # The exact landmarks have a hand on every frame: how often MediaPipe found one is its figure.
        found = (f"; hand found on {100 * sm['detected_frames']:.1f} % of frames, MediaPipe "
                 f"{sm['mediapipe_ms_per_frame']} ms/frame" if keypoint_source == "mediapipe" else "")
        lo, hi = sm["fully_correct_ci95"]
        typer.echo(f"{evaluate}: {100 * sm['fully_correct']:.1f} % of {sm['samples']} samples fully correct with "
                   f"{keypoint_source} keypoints (95 % interval {100 * lo:.1f}-{100 * hi:.1f} %; failures: {fails}{found})")
        return
    if source is None:
        raise UserError("give keypoints (.json) or a video to select keyframes from, or --eval DATASET")
    # Given at all, the default's value too (`--keypoints gt` was let pass, as `inspect --sample 0` was not)
    only_eval = [flag for flag, name in (("--keypoints", "keypoint_source"), ("--max-samples", "max_samples"))
                 if ctx.get_parameter_source(name).name != "DEFAULT"]
    if only_eval:
        raise UserError(f"{' and '.join(only_eval)} {'goes' if len(only_eval) == 1 else 'go'} with --eval DATASET; "
                        f"{source} is read as it is")
    from dataengine.keypoints import KeypointTrack, check_fps, keypoints_from_path, read_frames
    check_fps(fps)
    is_track = source.suffix.lower() == ".json"
    track = KeypointTrack.load(source) if is_track else keypoints_from_path(source, fps=fps, zoom=not no_zoom)
    if is_track and fps is not None:
        track.fps = fps

    # A second, streaming pass over the video for its motion (see select_keyframes).
    video = None if is_track or no_image_motion else read_frames(source, fps)[0]
    pauses = KF.find_pauses(track, frames=video)
    frames = KF.keyframes_in(track, pauses, max_keyframes)
    if not frames and not track.detected.any() and video is None:
        raise UserError(f"{source}: no hand in any of its {len(track)} frame(s), so no pause to find")
    if not frames:
        raise UserError(f"{source}: the hand never pauses (no keyframe in {len(track)} frame(s))")
    typer.echo(json.dumps({"keyframes": frames, "pauses": pauses}) if as_json
               else f"{source}: keyframes {frames} (at {track.fps:g} fps)")


@gesdata.command()
@_user_errors
def realism(
    path: Path = typer.Argument(..., help="A dataset folder or one .mcap shard."),
    max_samples: Optional[int] = typer.Option(None, "--max-samples", help="Only the first N samples."),
    sheet: Optional[Path] = typer.Option(None, "--sheet", help="Write a contact sheet PNG of the worst keyframes "
                                         "(exact skeleton green, MediaPipe magenta)."),
    worst: Optional[int] = typer.Option(None, "--worst", help="How many keyframes the sheet shows (default 12)."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON (summary and every keyframe)."),
    no_zoom: bool = typer.Option(False, "--no-zoom", help=_NO_ZOOM_HELP),
    no_refine: bool = typer.Option(False, "--no-refine", help="Keep MediaPipe's first landmarks, without the "
                                   "second look at a crop around each hand found."),
    views: int = typer.Option(1, "--views", help=_VIEWS_HELP),
):
    """How real the rendered hand looks to MediaPipe: detection, landmark error, handedness."""
    from dataengine import realism as R
    from dataengine.errors import UserError
    if sheet is None and worst is not None:
        raise UserError("--worst goes with --sheet (how many keyframes the sheet shows)")
    worst = 12 if worst is None else worst
    if sheet is not None:
        R.check_sheet_args(sheet, worst)
    report = R.realism_score(path, max_samples, zoom=not no_zoom, refine=not no_refine, views=views)
    if as_json:
        rows = [{k: v for k, v in r.items() if k not in R.ARRAY_FIELDS} for r in report["keyframes"]]
        typer.echo(json.dumps({"summary": report["summary"], "keyframes": rows}, indent=1))
    else:
        typer.echo(R.format_report(report["summary"]))
    if sheet is not None:
        out = R.worst_sheet(path, report, sheet, count=worst)
        typer.echo(f"worst keyframes: {out}", err=as_json)


@gesdata.command("hand-asset")
@_user_errors
def hand_asset(path: Path = typer.Argument(..., help="A rigged glTF hand (.glb or .gltf), joints named as in WebXR.")):
    """Check a rigged glTF hand for `--hand-asset`: its WebXR joints, skin and bind pose."""
    from dataengine.hand_asset import describe, load_hand_asset
    typer.echo(describe(load_hand_asset(path)))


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


# What `stage1 --resume` takes besides the run folder: every other option would change the run.
RESUME_OPTIONS = ("out", "resume", "steps", "max_minutes", "quiet")


@gestrain.command()
@_user_errors
def stage1(
    ctx: typer.Context,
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
    max_minutes: Optional[float] = typer.Option(None, "--max-minutes", help="Stop and save after this long (0: no "
                                                "limit; the sim-cpu preset stops at 60)."),
    save_every: Optional[int] = typer.Option(None, "--save-every", help="Checkpoint every N steps."),
    val_every: Optional[int] = typer.Option(None, "--val-every", help="Held-out loss every N steps (0: never)."),
    tasks: Optional[List[str]] = typer.Option(None, "--tasks", metavar="TASK", help="Train on these tasks only "
                                              "(repeatable)."),
    backbone: Optional[str] = typer.Option(None, "--backbone", help="small (from scratch) or paligemma."),
    weights: Optional[Path] = typer.Option(None, "--weights", help="--backbone paligemma: a local PaliGemma folder."),
    init: Optional[Path] = typer.Option(None, "--init", help="Start from this checkpoint's weights."),
    input_size: Optional[str] = typer.Option(None, "--input-size", help="Model input WIDTHxHEIGHT."),
    keyframes: Optional[int] = typer.Option(None, "--keyframes", help="Keyframe images per sample (K)."),
    bins: Optional[int] = typer.Option(None, "--bins", help="Coordinate bins per axis (2..1024)."),
    no_gesture_mlp: bool = typer.Option(False, "--no-gesture-mlp", help="No φ gesture tokens (ablation)."),
    no_augment: bool = typer.Option(False, "--no-augment", help="No colour jitter, crop or translation (ablation)."),
    no_depth_input: bool = typer.Option(False, "--no-depth-input", help="Ray tokens read RGB only, not the scene "
                                        "depth under them (an RGB-only model; predict then needs no depth)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar; log lines only."),
):
    """Train the intent model VLM_int (stage 1) on data-engine shards."""
    from trainer import train as T
    from trainer.config import stage1_config
    from dataengine.errors import UserError
    if resume:
        # The run goes on as it was set up (same batches and schedule); only its end may move.
        T.require_run(Path(out))
        given = [p.opts[0] for p in ctx.command.params if p.name not in RESUME_OPTIONS
                 and ctx.get_parameter_source(p.name).name != "DEFAULT"]
        if given:
            raise UserError(f"--resume continues the run in {out} as it was set up; {', '.join(given)} cannot change "
                            "it (only --steps and --max-minutes can). Start a new run with --init to change them")
        result = T.resume(out, steps=steps, max_minutes=max_minutes, progress=not quiet)
    else:
        if data is None:
            raise UserError("--data is required for a new run")
        model = {"backbone": backbone, "input_size": _input_size(input_size), "max_keyframes": keyframes,
                 "num_bins": bins, "gesture_tokens": False if no_gesture_mlp else None,
                 "depth_input": False if no_depth_input else None}
        cfg = stage1_config(preset, config, data=str(data), out=str(out), steps=steps, batch_size=batch_size, lr=lr,
                            warmup=warmup, seed=seed, workers=workers, device=device, precision=precision,
                            max_minutes=max_minutes, save_every=save_every, val_every=val_every,
                            tasks=tuple(tasks) if tasks else None, weights=str(weights) if weights else None,
                            init=str(init) if init else None, augment=False if no_augment else None, model=model)
        result = T.train(cfg, progress=not quiet)
    if not result["main"]:   # under torchrun rank 0 saves and reports; the other ranks save nothing
        return
    limit = result.get("time_limit")
    stopped = (f" (stopped at its time limit, {limit:g} min: `gestrain stage1 --out {out} --resume --max-minutes M` "
               "goes on)") if limit else ""
    typer.echo(f"trained {result['steps']} steps in {result['minutes']:.1f} min{stopped}; checkpoint "
               f"{Path(result['out']) / 'checkpoints' / str(result['last_checkpoint'])}; loss curve "
               f"{Path(result['out']) / 'loss.png'}")


@gestrain.command("eval-intent")
@_user_errors
def eval_intent(
    ckpt: Path = typer.Option(..., "--ckpt", help="A run folder (its last checkpoint), a checkpoint folder or a "
                              "pretrained_model folder."),
    data: Path = typer.Option(..., "--data", help="Dataset folder to evaluate on."),
    split: str = typer.Option("val", "--split", help="val (held-out scenes) or train."),
    keypoints: Optional[str] = typer.Option(None, "--keypoints", help="Gesture keypoint source for model and "
                                            "baseline (default: the dataset's, from `generate --keypoints`); "
                                            "checked against the dataset."),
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
    depth: Optional[Path] = typer.Option(None, "--depth", help="With --frames: the scene depth at the keyframes' "
                                         "size (16-bit PNG mm, .npy or .exr m), for a model trained with depth input."),
    depth_scale: Optional[float] = typer.Option(None, "--depth-scale", help="With --depth: metres per unit of "
                                                "integer depth (default 0.001)."),
    keypoints: Optional[str] = typer.Option(None, "--keypoints", help="With --sample: the keypoint source you "
                                            "expect the sample to carry (checked; default: whatever it has)."),
    out: Path = typer.Option(Path("prediction.png"), "--out", help="PNG with predicted (red rings) and true targets."),
):
    """Print VLM_int's answer for one sample and draw it."""
    from trainer import predict as P
    if sample is not None:
        result = P.predict_sample(ckpt, sample, out, keypoints=keypoints)
    else:
        result = P.predict_frames(ckpt, frames, gesture, instruction, out, _parse_intrinsics(intrinsics), depth,
                                  depth_scale)
    typer.echo(f"instruction: {result['instruction']}")
    typer.echo(f"answer:      {result['answer']}")
    if result.get("true"):
        typer.echo(f"true:        {result['true']}")
    typer.echo(f"picture: {result['png']}")


def _refuse_empty_arguments(argv: list[str]) -> None:
    """An empty argument is most often an unset shell variable (`--out "$OUT"`); as a path it would
    silently mean the current folder, so it is refused before any command runs."""
    for i, arg in enumerate(argv):
        if arg.startswith("--") and arg.endswith("=") and len(arg) > 3:
            what = f"{arg[:-1]} has an empty value"
        elif arg == "":
            what = f"an empty argument after {argv[i - 1]}" if i > 0 else "the first argument is empty"
        else:
            continue
        typer.echo(f"error: {what} (an unset shell variable?)", err=True)
        raise SystemExit(2)


def _started() -> None:
    """Ctrl-C raises KeyboardInterrupt again (for a command's own handling, or an importer's)."""
    if _STARTING and signal.getsignal(signal.SIGINT) is _interrupted_while_starting:
        signal.signal(signal.SIGINT, signal.default_int_handler)


_started()   # imported as a module (tests, scripts): Ctrl-C is theirs


def _run(app) -> None:
    """The console scripts: the quiet exit on Ctrl-C lasts while typer builds the commands and
    parses the arguments (a tenth of a second more), until `_user_errors` takes over."""
    _refuse_empty_arguments(sys.argv[1:])
    if _STARTING:
        signal.signal(signal.SIGINT, _interrupted_while_starting)
    app()


def gesdata_main() -> None:
    _run(gesdata)


def gestrain_main() -> None:
    _run(gestrain)


if __name__ == "__main__":
    gesdata_main()
