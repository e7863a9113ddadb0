"""Intent-reasoning evaluation (paper, Table "intent reasoning"): VLM_int beside the geometric
baseline on the same samples and the same keypoints.

A predicted point names the candidate whose box contains it (the smallest if several, the
nearest box if none). A sample is right when all its targets are, in order (accuracy); the
progress score is the fraction of its targets that are right. Figures are given overall, per task
and for scenes with at least `min_objects` candidates (the paper tests with >= 7).
"""
from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import torch

from dataengine.errors import UserError, writable_folder
from dataengine.inspect import caption, draw_overlay, put_label, tile_grid, write_png
from dataengine.progress import progress_bar
from dataengine.shards import ShardReader
from schemas.answer import assign
from schemas.scene import Intrinsics
from trainer.baseline import candidate_centres, pointed_candidate
from trainer.data import IntentDataset, KeyframeCache, batches, collate, require_samples
from trainer.intent.modeling_intent import IntentModel
from trainer.keypoints import gesture_vectors
from trainer.train import checkpoint_model_dir, resolve_device


def score(predicted: list[int], true: list[int]) -> tuple[bool, float]:
    """(all right in order and nothing extra, fraction of the true targets right)."""
    right = sum(1 for p, t in zip(predicted, true) if p == t)
    return right == len(true) == len(predicted), right / len(true)


def _summary(rows: list[dict], prefix: str) -> dict:
    return {"samples": len(rows),
            "accuracy": float(np.mean([r[f"{prefix}_correct"] for r in rows])) if rows else None,
            "progress": float(np.mean([r[f"{prefix}_progress"] for r in rows])) if rows else None}


def figures(rows: list[dict], min_objects: int) -> dict:
    """Accuracy and progress of model and baseline, overall / per task / crowded scenes."""
    groups: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        groups["all"].append(r)
        groups[f"task={r['task']}"].append(r)
        if r["objects"] >= min_objects:
            groups[f"objects>={min_objects}"].append(r)
            groups[f"objects>={min_objects},task={r['task']}"].append(r)
    out = {}
    for name in sorted(groups, key=lambda g: (g != "all", "task" in g, g)):
        g = groups[name]
        out[name] = {"model": _summary(g, "model"), "baseline": _summary(g, "baseline"),
                     "model_labels": float(np.mean([r["labels_correct"] for r in g]))}
    return out


def evaluate(ckpt: str | Path, data: str | Path, split: str = "val", keypoints: str | None = None,
             batch_size: int = 32, limit: int = 0, min_objects: int = 7, out: str | Path | None = None,
             sheet_failures: int = 16, device: str = "cpu", threads: int = 2, progress: bool = True,
             baseline: dict | None = None) -> dict:
    """Evaluate a checkpoint on a split of a dataset folder; writes `out`/{intent_eval.json,
    failures.png} when `out` is given. Returns the figures (and the per-sample rows).

    `baseline` keeps the geometric baseline's candidates per sample between calls on the same
    data (they do not depend on the model, and each needs the sample's depth from its shard)."""
    baseline = {} if baseline is None else baseline
    if split not in ("val", "train"):
        raise UserError(f"--split must be val or train, got {split!r}")
    if batch_size < 1:
        raise UserError(f"--batch-size must be at least 1, got {batch_size}")
    if limit < 0:
        raise UserError(f"--limit must be 0 (all) or more, got {limit}")
    if min_objects < 1:
        raise UserError(f"--min-objects must be at least 1, got {min_objects}")
    device = resolve_device(device)
    if out is not None:
        writable_folder(out, "cannot write the evaluation there")
    torch.set_num_threads(max(1, threads))
    model = IntentModel.from_pretrained(checkpoint_model_dir(ckpt), device=device)
    cache = KeyframeCache.open(data, tuple(model.config.input_size), progress=progress)
    ds = IntentDataset(cache, split, model.processor, None, keypoints=keypoints)
    require_samples(ds, data, split)
    if limit:
        ds.indices = ds.indices[:limit]
    order = batches(ds, batch_size, 0, 0, shuffle=False)
    readers: dict[str, ShardReader] = {}
    rows = []
    try:
        with progress_bar("samples", enabled=progress) as bar:
            task = bar.add_task(f"evaluating on {split}", total=sum(map(len, order)))
            for b in order:
                batch = {k: v.to(device) for k, v in collate([ds[j] for j in b], model.tokenizer.pad_id).items()}
                ids, _, _ = model.generate(batch)
                for j, seq in zip(b, ids.tolist()):
                    rec = ds.record(j)
                    key = (rec["shard"], rec["sample_index"])
                    if key not in baseline:
                        baseline[key] = _baseline_candidates(rec, readers, Path(data))
                    rows.append(_row(model, rec, seq, baseline[key]))
                bar.advance(task, len(b))
    finally:
        for r in readers.values():
            r.close()
    result = {"checkpoint": str(checkpoint_model_dir(ckpt)), "data": str(data), "split": split,
              "keypoints": ds.keypoints, "min_objects": min_objects, "figures": figures(rows, min_objects)}
    if out is not None:
        out = Path(out)
        (out / "intent_eval.json").write_text(json.dumps({**result, "samples": rows}, indent=1))
        fails = [r for r in rows if not r["model_correct"]][:sheet_failures]
        if fails:
            result["failures_png"] = str(failure_sheet(fails, Path(data), out / "failures.png"))
    result["samples"] = rows
    return result


def _baseline_candidates(rec: dict, readers: dict, root: Path) -> list[int]:
    """The geometric baseline's pick per target, from the sample's depth and gesture vectors."""
    if rec["shard"] not in readers:
        readers[rec["shard"]] = ShardReader(root / rec["shard"])
    depth = readers[rec["shard"]].read_index(rec["sample_index"]).depth()
    K = Intrinsics.from_dict(rec["intrinsics"])
    centres = candidate_centres(np.array([c["box"] for c in rec["candidates"]]), depth, K)
    return [pointed_candidate(h, centres, K) for h in gesture_vectors(rec)]


def _row(model: IntentModel, rec: dict, seq: list[int], base_c: list[int]) -> dict:
    size = tuple(rec["image_size"])
    pred = model.tokenizer.decode_answer(seq, model.bins, size)
    boxes = np.array([c["box"] for c in rec["candidates"]])
    true = [t["candidate"] for t in rec["targets"]]
    roles = [c["role"] for c in rec["candidates"]]
    pred_c = [assign((p.u, p.v), boxes, roles, p.verb) for p in pred]
    ok, prog = score(pred_c, true)
    b_ok, b_prog = score(base_c, true)
    labels_ok = [(p.verb, p.label) for p in pred] == [(t["verb"], t["label"]) for t in rec["targets"]]
    return {"sample_index": rec["sample_index"], "shard": rec["shard"], "task": rec["task"],
            "objects": len(rec["candidates"]), "instruction": rec["instruction"],
            "predicted": [[p.verb, p.label, round(p.u, 1), round(p.v, 1)] for p in pred],
            "true": [[t["verb"], t["label"], *t["pixel"]] for t in rec["targets"]],
            "true_candidates": true, "model_candidates": pred_c, "baseline_candidates": base_c,
            "model_correct": ok, "model_progress": prog, "baseline_correct": b_ok, "baseline_progress": b_prog,
            "labels_correct": labels_ok}


def draw_prediction(image: np.ndarray, label: dict, predicted: list, landmarks=None, visible=None) -> np.ndarray:
    """True targets (boxes, crosses, via dataengine's overlay) and predicted points (red rings
    with their order and label)."""
    out = draw_overlay(image, label, landmarks, visible)
    s = max(1, round(out.shape[1] / 640))
    for j, (verb, lab, u, v) in enumerate(predicted):
        cv2.circle(out, (int(u), int(v)), 9 * s, (255, 30, 30), 2 * s, cv2.LINE_AA)
        put_label(out, f"{j + 1}: {verb} {lab}", (int(u) + 10 * s, int(v) + 4 * s), (255, 90, 90), 0.45 * s, s)
    return out


def failure_sheet(rows: list[dict], root: Path, out: Path, tile_width: int = 480, columns: int = 4) -> Path:
    """One tile per failed sample: its last keyframe, true targets and the model's points."""
    tiles = []
    for r in rows:
        with ShardReader(root / r["shard"]) as reader:
            s = reader.read_index(r["sample_index"])
        k = s.label["keyframes"][-1]
        img = draw_prediction(s.keyframe_images()[-1], s.label, r["predicted"], s.landmarks_px[k], s.visible[k])
        h = round(img.shape[0] * tile_width / img.shape[1])
        tile = cv2.resize(img, (tile_width, h), interpolation=cv2.INTER_AREA)
        tiles.append(caption(tile, [f"#{r['sample_index']} {r['task']} ({r['objects']} objects)",
                                    "true: " + " ; ".join(f"{v} {lab}" for v, lab, *_ in r["true"])]))
    if not tiles:
        raise UserError("no failures to draw")
    return write_png(out, tile_grid(tiles, columns))


def format_figures(result: dict) -> str:
    lines = [f"{'group':34s} {'n':>5s}  {'model acc':>9s} {'progress':>8s}  {'baseline acc':>12s} {'progress':>8s}"]
    for name, f in result["figures"].items():
        m, b = f["model"], f["baseline"]
        lines.append(f"{name:34s} {m['samples']:5d}  {100 * m['accuracy']:8.1f}% {100 * m['progress']:7.1f}%  "
                     f"{100 * b['accuracy']:11.1f}% {100 * b['progress']:7.1f}%")
    return "\n".join(lines)


def learning_curve(run: str | Path, data: str | Path, out: str | Path | None = None, **kw) -> dict:
    """Every checkpoint of a run, evaluated alike, against its training minutes
    (training_state/training_step.json); writes learning_curve.{json,png} to `out` (default: the run)."""
    from trainer.plots import learning_curve as plot
    run = Path(run)
    cks = sorted(p for p in (run / "checkpoints").glob("[0-9]*") if (p / "pretrained_model").is_dir())
    if not cks:
        raise UserError(f"{run}: no checkpoints (expected {run}/checkpoints/<step>/pretrained_model)")
    points, baseline = [], {}
    for ck in cks:
        st = json.loads((ck / "training_state" / "training_step.json").read_text())
        res = evaluate(ck, data, out=None, baseline=baseline, **kw)
        minutes = st["elapsed_s"] / 60
        for group, f in res["figures"].items():
            if group == "all" or "task" not in group:
                points.append({"series": f"model {group}", "step": st["step"], "minutes": minutes, **f["model"]})
                points.append({"series": f"baseline {group}", "step": st["step"], "minutes": minutes, **f["baseline"]})
    out = writable_folder(out or run, "cannot write the learning curve there")
    (out / "learning_curve.json").write_text(json.dumps(points, indent=1))
    return {"points": points, "png": str(plot(points, out / "learning_curve.png"))}


def format_curve(result: dict) -> str:
    lines = [f"{'series':30s} {'step':>6s} {'minutes':>8s} {'accuracy':>9s} {'progress':>9s}"]
    for p in result["points"]:
        lines.append(f"{p['series']:30s} {p['step']:6d} {p['minutes']:8.1f} {100 * p['accuracy']:8.1f}% "
                     f"{100 * p['progress']:8.1f}%")
    return "\n".join(lines + [f"learning curve: {result['png']}"])
