"""One prediction, printed and drawn: a sample of a shard (with its true targets) or a folder of
keyframes with their gesture vectors and an instruction."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from dataengine import fileio
from dataengine.errors import UserError
from dataengine.inspect import write_png
from dataengine.scenes import read_depth
from dataengine.shards import Dataset
from schemas import gesture as G
from schemas.scene import Intrinsics
from trainer.data import stage1_record
from trainer.evaluate import draw_prediction
from trainer.intent.modeling_intent import IntentModel
from trainer.keypoints import check_source, gesture_vectors
from trainer.train import checkpoint_model_dir


def _load(ckpt) -> IntentModel:
    return IntentModel.from_pretrained(checkpoint_model_dir(ckpt))


def predict_sample(ckpt, spec: str, out: str | Path, keypoints: str | None = None) -> dict:
    """`spec` = SHARD:INDEX: a shard file or dataset folder, and a sample position in it."""
    path, sep, index = spec.rpartition(":")
    if not sep or not index.isdigit():
        raise UserError(f"--sample expects SHARD:INDEX with INDEX 0 or more (e.g. data/val-00000.mcap:3), "
                        f"got {spec!r}")
    if not Path(path).exists():
        raise UserError(f"{path}: no such shard or dataset folder")
    model = _load(ckpt)
    ds = Dataset(path)
    try:
        s = ds[int(index)]
    except IndexError as e:
        raise UserError(f"{path}: {e}") from None
    finally:
        ds.close()
    check_source(keypoints, s.label["gesture"].get("source", "gt"), path)
    rec = stage1_record(s.label)
    images = s.keyframe_images()
    depth = s.depth() if model.config.depth_input else None
    pred = model.predict(images, gesture_vectors(rec), rec["instruction"], s.intrinsics, depth)
    k = s.label["keyframes"][-1]
    rows = [[t.verb, t.label, t.u, t.v] for t in pred.targets]
    png = write_png(out, draw_prediction(images[-1], s.label, rows, s.landmarks_px[k], s.visible[k]))
    return {"instruction": rec["instruction"], "answer": pred.text, "true": s.label["answer"], "png": str(png),
            "targets": rows}


def predict_frames(ckpt, frames: Path | None, gesture: Path | None, instruction: str | None, out,
                   intrinsics: dict | None = None, depth: Path | None = None,
                   depth_scale: float | None = None) -> dict:
    """Keyframe images (sorted by name), their 12-vectors (a JSON list), the instruction,
    optionally the camera's fx, fy, cx, cy (a nominal pinhole otherwise) and the scene depth
    (read as `gesdata` reads a scene's depth: 16-bit PNG millimetres, .npy or .exr metres), which
    a model trained with `depth_input` needs."""
    if frames is None or gesture is None or instruction is None:
        raise UserError("give --sample SHARD:INDEX, or all of --frames DIR, --gesture FILE and --instruction TEXT")
    files = sorted(p for p in Path(frames).glob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if not files:
        raise UserError(f"{frames}: no .png or .jpg keyframes")
    images = []
    for f in files:
        try:
            im = fileio.read_image(f, cv2.IMREAD_COLOR)
        except OSError as e:
            raise UserError(f"{f}: cannot read ({e.strerror})") from None
        except fileio.BadImage as e:
            raise UserError(f"{f}: {e}") from None
        images.append(im[:, :, ::-1])
    try:
        h = np.asarray(json.loads(fileio.read_text(gesture)), dtype=np.float32)
    except (OSError, ValueError) as e:
        raise UserError(f"{gesture}: not a JSON list of 12-vectors ({e})") from None
    if h.ndim != 2 or h.shape != (len(images), G.DIM):
        raise UserError(f"{gesture}: need {len(images)} vectors of {G.DIM} numbers (one per keyframe), got {h.shape}")
    K = None
    if intrinsics is not None:
        hgt, w = images[0].shape[:2]
        K = Intrinsics(**intrinsics, width=w, height=hgt)
    model = _load(ckpt)
    z = None
    if depth is not None:
        z, _ = read_depth(Path(depth), depth_scale)
        if z.shape != images[0].shape[:2]:
            raise UserError(f"{depth}: depth is {z.shape[1]}x{z.shape[0]}, the keyframes "
                            f"{images[0].shape[1]}x{images[0].shape[0]}")
    elif model.config.depth_input:
        raise UserError(f"{ckpt}: this model reads the scene depth; give --depth FILE")
    pred = model.predict(images, h, instruction, K, z)
    rows = [[t.verb, t.label, t.u, t.v] for t in pred.targets]
    png = write_png(out, draw_prediction(images[-1], {"targets": []}, rows))
    return {"instruction": instruction, "answer": pred.text, "png": str(png), "targets": rows}
