"""Stage-1 data over data-engine shards: a keyframe cache, a torch Dataset, batches, collation.

Decoding a 1280x720 JPEG costs more than a training step of the CPU model wants to spend on
data, so a one-off pass (parallel over shards) decodes every keyframe at a reduced size (JPEG's
own DCT scaling), letterboxes it into the model input and keeps it in a raw uint8 file (the
scene depth likewise, float16, for the auxiliary depth loss) beside a JSON list of what each sample needs (instruction, targets, candidates, gesture vectors). The
cache lives in the dataset folder under `.cache/`, keyed by the input size and the manifest, and
is rebuilt when either changes. Train/val come from the manifest's split by scene.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import torch

from dataengine.errors import UserError
from dataengine.progress import ignore_interrupts, progress_bar
from dataengine.shards import ShardReader, read_manifest
from schemas.answer import AnswerTarget
from schemas.scene import Intrinsics
from trainer.intent.processor_intent import Augment, IntentProcessor, letterbox
from trainer.keypoints import check_source, dataset_source, gesture_vectors

CACHE_VERSION = 2
_REDUCE = (8, 4, 2, 1)


def stage1_record(label: dict) -> dict:
    """What stage 1 reads from a label (schemas/sample_label.schema.json)."""
    return {"sample_index": label["sample_index"], "split": label["split"], "scene_id": label["scene_id"],
            "task": label["task"], "instruction": label["instruction"],
            "image_size": [label["image"]["width"], label["image"]["height"]], "intrinsics": label["intrinsics"],
            "targets": [{k: t[k] for k in ("verb", "label", "pixel", "box", "role", "candidate")} for t in label["targets"]],
            "candidates": [{k: c[k] for k in ("label", "box", "role")} for c in label.get("candidates", [])],
            "gesture": label["gesture"]["features"]}


def _reduce_for(image_size: tuple[int, int], input_size: tuple[int, int]) -> int:
    """The largest JPEG reduction that still leaves at least the model-input resolution."""
    w, h = image_size
    W, H = input_size
    return next(r for r in _REDUCE if w // r >= W and h // r >= H or r == 1)


def _cache_shard(args) -> tuple[list[dict], np.ndarray, np.ndarray]:
    path, indices, input_size = args
    records, images, depths = [], [], []
    with ShardReader(path) as reader:
        for i in indices:
            s = reader.read_index(i)
            rec = stage1_record(s.label)
            rec["shard"] = path.name
            if len(s.keyframes) != len(rec["gesture"]):
                raise UserError(f"{path}: sample {i} has {len(s.keyframes)} keyframe images and "
                                f"{len(rec['gesture'])} gesture vectors")
            for im in s.keyframe_images(_reduce_for(tuple(rec["image_size"]), input_size)):
                images.append(letterbox(im, input_size))
            depths.append(letterbox(s.depth(), input_size, cv2.INTER_NEAREST).astype(np.float16))
            records.append(rec)
    W, H = input_size
    return (records, np.stack(images) if images else np.zeros((0, H, W, 3), np.uint8),
            np.stack(depths) if depths else np.zeros((0, H, W), np.float16))


def _cache_key(manifest: dict, input_size: tuple[int, int]) -> str:
    shards = [(s["file"], s["bytes"], len(s["samples"])) for s in manifest["shards"]]
    blob = json.dumps([CACHE_VERSION, list(input_size), manifest.get("config_hash"), shards])
    return hashlib.sha1(blob.encode()).hexdigest()[:12]


class KeyframeCache:
    """All samples of a dataset folder: `records[i]` and its keyframes `images[offset[i]:offset[i]+n]`."""

    def __init__(self, folder: Path):
        meta = json.loads((folder / "records.json").read_text())
        self.folder = folder
        self.root, self.keypoint_source = folder.parent.parent, "gt"   # set by `open` from the manifest
        self.input_size = tuple(meta["input_size"])
        self.records: list[dict] = meta["records"]
        W, H = self.input_size
        self.images = np.zeros((0, H, W, 3), np.uint8) if meta["frames"] == 0 else np.memmap(
            folder / "images.u8", dtype=np.uint8, mode="r", shape=(meta["frames"], H, W, 3))
        self.offsets = np.cumsum([0] + [len(r["gesture"]) for r in self.records])
        self.depths = np.zeros((0, H, W), np.float16) if not self.records else np.memmap(
            folder / "depth.f16", dtype=np.float16, mode="r", shape=(len(self.records), H, W))

    @classmethod
    def open(cls, root: str | Path, input_size: tuple[int, int], workers: int = 2, progress: bool = True
             ) -> "KeyframeCache":
        """The cache of `root` at `input_size`, built first if missing or stale."""
        root = Path(root)
        if not root.exists():
            raise UserError(f"{root}: no such dataset folder")
        manifest = read_manifest(root)
        folder = root / ".cache" / f"stage1-{input_size[0]}x{input_size[1]}-{_cache_key(manifest, input_size)}"
        if not (folder / "records.json").exists():
            _build(root, manifest, folder, input_size, workers, progress)
        cache = cls(folder)
        cache.root, cache.keypoint_source = root, dataset_source(manifest)
        return cache

    def keyframes(self, i: int) -> np.ndarray:
        return self.images[self.offsets[i]:self.offsets[i + 1]]

    def depth(self, i: int) -> np.ndarray:
        """The scene depth (metres, 0 = missing), letterboxed like the keyframes."""
        return np.asarray(self.depths[i], dtype=np.float32)

    def split(self, split: str | None) -> list[int]:
        return [i for i, r in enumerate(self.records) if split is None or r["split"] == split]


def _build(root: Path, manifest: dict, folder: Path, input_size, workers: int, progress: bool) -> None:
    """Decode every shard's keyframes in parallel; write them in manifest order, as they come."""
    for sh in manifest["shards"]:
        if not (root / sh["file"]).exists():
            raise UserError(f"{root / sh['file']}: listed in the manifest but missing")
    jobs = [(root / sh["file"], sh["samples"][a:a + 64], tuple(input_size))
            for sh in manifest["shards"] for a in range(0, len(sh["samples"]), 64)]
    tmp = folder.with_name(folder.name + ".partial")
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        _fill(tmp, jobs, input_size, workers, progress)
    except BaseException:         # a damaged shard, Ctrl-C: no half-built cache is left behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    os.replace(tmp, folder)


def _fill(tmp: Path, jobs: list, input_size, workers: int, progress: bool) -> None:
    records, frames = [], 0
    with progress_bar("samples", enabled=progress) as bar, open(tmp / "images.u8", "wb") as f, \
            open(tmp / "depth.f16", "wb") as fd:
        task = bar.add_task(f"caching keyframes at {input_size[0]}x{input_size[1]}",
                            total=sum(len(j[1]) for j in jobs))
        with ProcessPoolExecutor(max(1, workers), initializer=ignore_interrupts) as pool:
            for recs, ims, depths in pool.map(_cache_shard, jobs):
                f.write(ims.tobytes())
                fd.write(depths.tobytes())
                records += recs
                frames += len(ims)
                bar.advance(task, len(recs))
    (tmp / "records.json").write_text(json.dumps({"version": CACHE_VERSION, "input_size": list(input_size),
                                                  "frames": frames, "records": records}))


def answer_targets(record: dict) -> list[AnswerTarget]:
    return [AnswerTarget(t["verb"], t["label"], *t["pixel"]) for t in record["targets"]]


class IntentDataset(torch.utils.data.Dataset):
    """Model examples of one split. Augmentation draws from a generator seeded by (seed, epoch,
    sample), so an example is the same whichever worker makes it, and a resumed run sees the same
    data as an uninterrupted one."""

    def __init__(self, cache: KeyframeCache, split: str | None, processor: IntentProcessor,
                 augment: Augment | None = None, seed: int = 0, tasks: tuple[str, ...] | None = None,
                 keypoints: str | None = None, depth_patch: int = 0):
        self.cache, self.processor, self.augment, self.seed = cache, processor, augment, seed
        self.keypoints = check_source(keypoints, cache.keypoint_source, cache.root)
        self.depth_patch = depth_patch
        self.indices = [i for i in cache.split(split) if tasks is None or cache.records[i]["task"] in tasks]
        self.epoch = 0
        too_many = [i for i in self.indices if len(cache.records[i]["gesture"]) > processor.max_targets]
        if too_many:
            raise UserError(f"{len(too_many)} samples have more than max_targets={processor.max_targets} "
                            "targets; raise it")

    def __len__(self) -> int:
        return len(self.indices)

    def record(self, j: int) -> dict:
        return self.cache.records[self.indices[j]]

    def num_images(self, j: int) -> int:
        return min(len(self.record(j)["gesture"]), self.processor.max_keyframes)

    def __getitem__(self, j: int) -> dict:
        i = self.indices[j]
        rec = self.cache.records[i]
        rng = np.random.default_rng([self.seed, self.epoch, i]) if self.augment is not None else None
        ex = self.processor.example(np.asarray(self.cache.keyframes(i)), gesture_vectors(rec),
                                    rec["instruction"], tuple(rec["image_size"]), answer_targets(rec), rng,
                                    self.augment, Intrinsics.from_dict(rec["intrinsics"]),
                                    self.cache.depth(i) if self.depth_patch or self.processor.depth_input else None,
                                    self.depth_patch)
        ex["index"] = j
        return ex


def batches(dataset: IntentDataset, batch_size: int, seed: int, epoch: int, shuffle: bool = True,
            rank: int = 0, world: int = 1) -> list[list[int]]:
    """The batches of one epoch: samples grouped by how many keyframe images they have (so a
    batch needs no image padding), shuffled by (seed, epoch), dealt round-robin to DDP ranks."""
    rng = np.random.default_rng([seed, epoch])
    groups: dict[int, list[int]] = {}
    for j in range(len(dataset)):
        groups.setdefault(dataset.num_images(j), []).append(j)
    out = []
    for k in sorted(groups):
        idx = np.array(groups[k])
        if shuffle:
            idx = idx[rng.permutation(len(idx))]
        out += [idx[a:a + batch_size].tolist() for a in range(0, len(idx), batch_size)]
    if shuffle:
        out = [out[p] for p in rng.permutation(len(out))]
    n = len(out) // world * world if world > 1 else len(out)   # equal counts keep DDP in step
    return out[rank:n:world]


def collate(examples: list[dict], pad_id: int) -> dict:
    """Pad to the batch: gesture tokens, instruction and answer tokens get masks; images have the
    same count in a batch (see `batches`)."""
    def pad(key, value=0):
        L = max(len(e[key]) for e in examples)
        first = np.asarray(examples[0][key])
        out = np.full((len(examples), L, *first.shape[1:]), value, dtype=first.dtype)
        mask = np.zeros((len(examples), L), bool)
        for b, e in enumerate(examples):
            out[b, :len(e[key])] = e[key]
            mask[b, :len(e[key])] = True
        return torch.from_numpy(out), torch.from_numpy(mask)

    k = {len(e["images"]) for e in examples}
    if len(k) != 1:
        raise ValueError(f"a batch mixes {sorted(k)} keyframe images per sample")
    batch = {"images": torch.from_numpy(np.stack([e["images"] for e in examples])),
             "image_keyframe": torch.from_numpy(np.stack([e["image_keyframe"] for e in examples]))}
    batch["gesture"], batch["gesture_mask"] = pad("gesture")
    if "depth" in examples[0]:
        batch["depth"] = torch.from_numpy(np.stack([e["depth"] for e in examples]))
        batch["depth_mask"] = torch.from_numpy(np.stack([e["depth_mask"] for e in examples]))
    if "ray_depth" in examples[0]:
        batch["ray_depth"], _ = pad("ray_depth")
        batch["ray_depth_mask"], _ = pad("ray_depth_mask")
    batch["text"], batch["text_mask"] = pad("text", pad_id)
    if "answer" in examples[0]:
        batch["answer"], batch["answer_mask"] = pad("answer", pad_id)
    batch["index"] = torch.tensor([e.get("index", -1) for e in examples])
    return batch


def require_samples(dataset: IntentDataset, root, split: str) -> None:
    """An empty split is the user's to fix (wrong folder, or no held-out scenes)."""
    if len(dataset) == 0:
        raise UserError(f"{root}: the {split!r} split has no samples"
                        + (" (the dataset has no held-out scenes: generate more scenes or a larger --n)"
                           if split == "val" else ""))
