"""Dataset generation: scenes -> parallel workers -> shards and a manifest, resumable.

Sample `i` is made from scene `perm[(i // B) % S]` with seed `sample_seed(seed, i)` (B consecutive
samples share a scene so each worker's scene cache hits), so a dataset depends only on the scenes,
the config and the seed, never on the number of workers. Samples are written in index order;
shards rotate by size, one stream per split. The manifest is rewritten atomically whenever a
shard closes, so a killed run resumes from what is on disk: unfinished shards are removed and
their samples made again, and no sample is written twice.
"""
from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import hashlib
import itertools
import json
import logging
import multiprocessing as mp
import os
import pickle
import re
import shutil
import tempfile
import time
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dataengine import fileio
from dataengine.config import GenConfig
from dataengine.errors import SceneError, UserError, writable_folder
from dataengine.progress import GracefulInterrupt, ignore_interrupts, progress_bar
from dataengine.shards import ShardReader, ShardWriter, crc_problem, read_manifest, shard_mismatch, split_totals
from schemas import shard as S

log = logging.getLogger("gesdata")

DETECT_MODES = ("auto", "off")  # candidates for scenes without annotations: the tabletop detector, or none
DETECTED = "detected"          # the folder in a dataset that keeps the candidates generation detected


# --- scene sources -----------------------------------------------------------------------------

@dataclass(frozen=True)
class SimSceneRef:
    """A built-in MuJoCo tabletop, made on demand from its seed."""

    seed: int

    @property
    def scene_id(self) -> str:
        return f"sim-{self.seed:05d}"


def load_source(ref):
    """The Scene behind a reference (a real folder's SceneRef or a SimSceneRef)."""
    if isinstance(ref, SimSceneRef):
        from sim.tabletop import make_scene
        return make_scene(ref.seed)
    from dataengine.scenes import load_scene
    return load_scene(ref)


def scene_sources(scenes: str | Path | None, cfg: GenConfig, intrinsics=None, depth_scale=None,
                  validate: bool = True, *, detected: Path, detect: str = "auto") -> list:
    """The usable scenes: built-in ones, or those of a folder that load and have candidates.

    A scene's candidates are its candidates file, else its other annotations (LabelMe, instance
    masks), else, with `detect="auto"`, what the tabletop detector finds. Candidates that are not
    in the scene's own candidates file are written to `detected/<scene id>.boxes.json` and the
    scene's reference points there, so workers load them like any other. Each unusable scene is
    reported with one warning line; none usable is an error (the one reason itself when the folder
    has a single scene).
    """
    return _scene_sources(scenes, cfg, intrinsics, depth_scale, validate, detected=detected, detect=detect)[0]


def _scene_sources(scenes, cfg: GenConfig, intrinsics, depth_scale, validate: bool, *, detected: Path,
                   detect: str) -> tuple[list, int]:
    """`scene_sources` and how many scenes it skipped."""
    if detect not in DETECT_MODES:
        raise UserError(f"--detect must be one of {', '.join(DETECT_MODES)}, got {detect!r}")
    if scenes is None:
        return [SimSceneRef(j) for j in range(cfg.sim_scenes)], 0
    from dataengine.annotations import load_annotated
    from dataengine.scenes import (DETECTED_BY, candidates_source, discover, new_run, show_path, warn_once,
                                   write_candidates)
    from dataengine.targets import feasible_tasks, why_no_task
    from dataengine.detect import detect as find_candidates, pointable
    new_run()
    refs, problems = discover(scenes, intrinsics=intrinsics, depth_scale=depth_scale)
    usable = []
    fitted, unfit = set(), {}   # tasks some usable scene fits; why the first scene that did not fit one
    for ref in refs:
        if validate:
            try:
                scene, source = load_annotated(ref)
                maker = candidates_source(ref.boxes) if ref.boxes else None
                by_detector = (maker or "").startswith(DETECTED_BY)
                thinned = False
                if by_detector:   # written by `gesdata detect` (thin strips and all, before it left them out)
                    kept = pointable(scene.candidates, scene)
                    thinned, scene.candidates = len(kept) < len(scene.candidates), kept
                if not scene.candidates and ref.boxes and not by_detector:
                    # The scene's own candidates file left nothing (all its boxes dropped, each
                    # with its warning, or none listed): the detector's guesses took its place
                    # without a word.
                    raise SceneError(f"{show_path(ref.boxes)}: no usable candidate in it (none listed, or each dropped "
                                     "for the reason above); fix it, or remove it for --detect auto to find some")
                if not scene.candidates and detect == "auto":
                    scene.candidates = find_candidates(scene, "tabletop")
            except SceneError as e:
                problems.append(f"skipping scene {ref.scene_id}: {e}")
                continue
            if not scene.candidates:
                # (with --detect auto the detector found some or said why not, above)
                problems.append(f"skipping scene {ref.scene_id}: no candidate objects (add boxes.json, "
                                "or run `gesdata detect`, or leave --detect at auto)")
                continue
            fits = feasible_tasks(scene, cfg.tasks, cfg.target, table_places=cfg.target.table_spots)
            if not fits:
                problems.append(f"skipping scene {ref.scene_id}: its candidates fit none of the tasks: "
                                f"{why_no_task(scene, cfg.tasks, cfg.target, cfg.target.table_spots)}")
                continue
            for task in cfg.tasks:
                if task not in fits and task not in unfit:
                    unfit[task] = why_no_task(scene, (task,), cfg.target, cfg.target.table_spots)
            fitted.update(fits)
            if scene.width % 2 or scene.height % 2:
                warn_once(f"{show_path(ref.color)}: {scene.width}x{scene.height} is cut to {scene.width // 2 * 2}x"
                          f"{scene.height // 2 * 2} in the samples (H.264 needs an even frame size; cx, cy kept)")
            own_file = Path(ref.boxes) if ref.boxes else None
            if source is None or source != own_file or thinned:   # the scene's folder is left as it was
                path = detected / f"{ref.scene_id}.boxes.json"
                write_candidates(path, scene.candidates, maker if thinned else
                                 None if source is not None else f"{DETECTED_BY} (tabletop)")
                ref = dataclasses.replace(ref, boxes=str(path))
        usable.append(ref)
    if not usable and len(problems) == 1:   # one scene, one reason: that is the error (not "skipped")
        raise UserError(re.sub(r";(?: \S+)? skipped$", "", problems[0].removeprefix("skipping scene ")))
    for w in problems:
        log.warning(w)
    if problems:
        log.warning(f"{len(problems)} scene(s) skipped, {len(usable)} usable")
    if not usable:
        raise UserError(f"{scenes}: none of its {len(problems)} scenes is usable (the reasons are above)")
    # A task no scene fits (point_targets: [50, 60]) left the dataset without it, without a word.
    for task in cfg.tasks:
        if validate and task not in fitted:
            log.warning(f"task {task} fits none of the usable scenes, so the dataset will have none of it "
                        f"({unfit.get(task, 'no scene fits it')})")
    return usable, len(problems)


def split_key(scene_id: str, group: str | None = None) -> str:
    """What decides a scene's split: its id, or with `group` (shard.split_group, a regular
    expression) the part of the id it matches (its first group, else the whole match), so takes
    of one capture share a split. An empty match is no match (it would make one group of all)."""
    if group is not None and (m := re.search(group, scene_id)):
        part = m.group(1) if m.re.groups and m.group(1) is not None else m.group(0)
        return part or scene_id
    return scene_id


def split_of(scene_id: str, val_fraction: float, group: str | None = None) -> str:
    """Stable by scene id (or group, `split_key`): adding scenes never moves one between splits."""
    h = int(hashlib.sha1(split_key(scene_id, group).encode()).hexdigest()[:8], 16) / 0xFFFFFFFF
    return "val" if h < val_fraction else "train"


def scene_splits(sources: list, val_fraction: float, group: str | None = None) -> list[str]:
    """Each scene's split. Scenes of one group (a single scene, or all takes of one capture under
    split_group) all train: a dataset with nothing to train on helps no one."""
    keys = [split_key(r.scene_id, group) for r in sources]
    if len(set(keys)) > 1:
        return [split_of(r.scene_id, val_fraction, group) for r in sources]
    if len(sources) > 1 and val_fraction > 0:
        log.warning(f"all {len(sources)} scenes are one split group ({keys[0]!r} under shard.split_group "
                    f"'{group}'), so none is held out for validation")
    return ["train"] * len(sources)


# --- workers -----------------------------------------------------------------------------------

_ENGINE = None
_SOURCES: list = []
_SPOOL = ""         # a pool worker's folder for the results it hands back (see `_work_spooled`)
_SCENE: dict = {}   # the scene of the block in hand (blocks arrive scene by scene)
_STOPPING = None    # set (.value 1) when the run stops on Ctrl-C or SIGTERM: a block in hand ends early

# Mesa's software rasteriser (llvmpipe) starts a thread per core in every process by default, and
# with LP_NUM_THREADS=1 still hands each frame to one thread of its own and waits. With 0 it
# rasterises in the calling thread: the same pixels, and a region render about 15 % faster than
# with 1 in a process alone on 2 cores (less with two workers, where the other fills the wait). A
# GPU driver ignores it.
LLVMPIPE_THREADS = "0"


def _init_worker(cfg: GenConfig, sources: list) -> None:
    global _ENGINE, _SOURCES
    os.environ.setdefault("LP_NUM_THREADS", LLVMPIPE_THREADS)
    from dataengine.worker import Engine
    if _ENGINE is None or _ENGINE.cfg != cfg:
        if _ENGINE is not None:
            _ENGINE.close()  # one GL context at a time: never let an old one be freed under a new one
        _ENGINE = Engine(cfg)
    _SOURCES = sources
    _SCENE.clear()
    _ENGINE.forget_scenes()


def _init_pool_worker(cfg: GenConfig, sources: list, started, spool: str, stopping) -> None:
    global _SPOOL, _STOPPING
    _SPOOL, _STOPPING = spool, stopping
    # Ctrl-C, and a SIGTERM sent to the whole group, are the parent's: it closes the shards.
    ignore_interrupts(stopping=stopping)
    from dataengine import scenes
    scenes.new_run(quiet=True)      # the parent has given each scene's warnings
    _init_worker(cfg, sources)
    with started.get_lock():        # the parent tells a worker that never started from one that died
        started.value += 1


def _load_cached(ref):
    if _SCENE.get("ref") != ref:
        _SCENE.clear()
        _SCENE.update(ref=ref, scene=load_source(ref))
    return _SCENE["scene"]


def _work(job: tuple[int, list[int], int, list[str]]):
    """Make the samples of one block (all from the same scene)."""
    from dataengine.worker import SampleFailure
    scene_pos, indices, seed, splits = job
    ref = _SOURCES[scene_pos]
    out = []
    try:
        scene = _load_cached(ref)
    except SceneError as e:
        # Scenes were read once before the run, so this is a file that changed since: name it.
        return [(i, SampleFailure(f"scene {ref.scene_id} could not be loaded: {e}")) for i in indices]
    from dataengine.worker import sample_seed
    for i, split in zip(indices, splits):
        if _STOPPING is not None and _STOPPING.value:   # the parent keeps no sample after a stop
            break
        try:
            out.append((i, _ENGINE.make_sample(scene, i, sample_seed(seed, i), split)))
        except SampleFailure as e:
            out.append((i, e))
    return out


def _work_spooled(job) -> str:
    """`_work` in a pool worker, its results handed back as a file: the pool's pipe then carries
    only the file's name. A worker killed while it wrote a result of megabytes into the pipe left
    half a message there, and CPython's pool (3.11) waited on its other half for ever: the run hung
    instead of ending (1 kill in 3 of a 20 MB result here; once in a CI run). A message this short
    is written whole or not at all (a pipe writes up to PIPE_BUF bytes at once)."""
    fd, path = tempfile.mkstemp(suffix=".pickle", dir=_SPOOL)
    with os.fdopen(fd, "wb") as f:
        pickle.dump(_work(job), f, protocol=pickle.HIGHEST_PROTOCOL)
    return path


def _unspool(path: str) -> list:
    try:
        with open(path, "rb") as f:
            return pickle.load(f)
    finally:
        os.unlink(path)


def _spool_folder() -> str:
    """Where pool workers hand back results: memory-backed /dev/shm where there is one. Named by
    the run's process id, so a run killed outright (its folder left behind) is cleared by the next."""
    shm = Path("/dev/shm")
    base = shm if shm.is_dir() and os.access(shm, os.W_OK) else Path(tempfile.gettempdir())
    for old in base.glob("gesdata-spool-*"):
        try:
            os.kill(int(old.name.split("-")[2]), 0)
        except ProcessLookupError:
            shutil.rmtree(old, ignore_errors=True)
        except (ValueError, IndexError, OSError):   # not ours, or another user's live run
            pass
    return tempfile.mkdtemp(prefix=f"gesdata-spool-{os.getpid()}-", dir=base)


# --- the run -----------------------------------------------------------------------------------

def _on_disk(n: int) -> str:
    """ "1 sample is on disk", "2 samples are on disk" """
    return f"{n} sample is on disk" if n == 1 else f"{n} samples are on disk"


def _changed_scenes(there: list, now: list) -> str:
    """Which scene ids a refused resume found gone and new, for its message ("; gone: rgbd/a, ...;
    new: ...; a scene id starts with the --scenes folder's name, so a renamed folder changes all")."""
    there_ids, now_ids = set(there), set(now)
    gone, new = [s for s in there if s not in now_ids], [s for s in now if s not in there_ids]

    def some(ids: list) -> str:
        return ", ".join(ids[:3]) + (f" and {len(ids) - 3} more" if len(ids) > 3 else "")
    parts = ([f"gone: {some(gone)}"] if gone else []) + ([f"new: {some(new)}"] if new else [])
    if not parts:
        return "; the same scenes in another order"
    renamed = gone and new and {g.split("/", 1)[0] for g in gone} != {n.split("/", 1)[0] for n in new}
    return "; " + "; ".join(parts) + ("; a scene id starts with the --scenes folder's name, so a renamed or "
                                      "copied folder changes every id" if renamed else "")


def _sources_hash(sources: list) -> str:
    return hashlib.sha256("\n".join(r.scene_id for r in sources).encode()).hexdigest()[:16]


def _cameras_hash(sources: list) -> str:
    """What the scenes' pixels are read with besides their files: each real scene's intrinsics,
    depth_scale and whether its depth is metric (--intrinsics and --depth-scale change them, not
    the scene ids)."""
    doc = [[r.scene_id, getattr(r, "intrinsics", None), getattr(r, "depth_scale", None),
            getattr(r, "extra", {}).get("depth_metric", True)] for r in sources]
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _canonical(path: Path) -> bytes:
    """A candidates file's content, whatever its layout on disk (indents, key order)."""
    raw = path.read_bytes()
    try:
        return json.dumps(json.loads(raw), sort_keys=True).encode()
    except ValueError:
        return raw


SAMPLED = 4096   # bytes read from the start, middle and end of each image file


def _sampled(path: Path) -> bytes:
    """An image file's size and three 4 KiB samples of its bytes: a depth .npy (or raw EXR) of
    one resolution always has one size, but another capture differs in its first rows."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        parts = []
        for at in sorted({0, max(size // 2 - SAMPLED // 2, 0), max(size - SAMPLED, 0)}):
            f.seek(at)
            parts.append(f.read(SAMPLED))
    return str(size).encode() + b"".join(parts)


def _scene_digests(sources: list) -> dict:
    """What each real scene's samples are drawn from besides its pixels' reading: its candidates
    file (its content, as read or as written under detected/) and samples of its image files
    (`_sampled`). A scene whose boxes were edited, or whose colour or depth image was replaced,
    since a dataset was started would mix two versions of it in one dataset. Samples, not whole
    images, so a large folder costs 24 KiB of reads a scene; the built-in scenes are made from
    their seed and have none."""
    digests = {}
    for r in sources:
        if isinstance(r, SimSceneRef):
            continue
        h = hashlib.sha256()
        for path, read in ((r.boxes, _canonical), (r.color, _sampled), (r.depth, _sampled),
                           (r.extra.get("mask"), _sampled)):
            h.update(read(Path(path)) + b"\0" if path else b"-")
        digests[r.scene_id] = h.hexdigest()[:12]
    return digests


def _as_started(cfg: GenConfig, before) -> GenConfig:
    """`cfg` with hand.asset spelled as the dataset's manifest spells it, where that is a relative
    path naming the same file from here: config files' assets are stored absolute since
    2026-12-17, and datasets made before (with the path as written, read from the working
    folder) resume as they would have then."""
    old = ((before or {}).get("hand") or {}).get("asset") if isinstance(before, dict) else None
    now = cfg.hand.asset
    if not isinstance(old, str) or now is None or old == now or Path(old).is_absolute():
        return cfg
    try:
        same = Path(old).resolve().samefile(now)
    except OSError:
        return cfg
    return dataclasses.replace(cfg, hand=dataclasses.replace(cfg.hand, asset=old)) if same else cfg


def _changed_settings(before, now: dict, most: int = 4) -> str:
    """'; changed: a, b.c' for the settings (dotted keys) that differ between two config dicts."""
    if not isinstance(before, dict):
        return ""
    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out
    a, b = flat(before), flat(json.loads(json.dumps(now)))   # lists as JSON gives them, as in the manifest
    keys = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
    if not keys:
        return ""
    return "; changed: " + ", ".join(keys[:most]) + (f" and {len(keys) - most} more" if len(keys) > most else "")


SAMPLER_WHAT = "sampler (how samples are drawn from their seeds and what the hand is like; see schemas/shard.py)"


def _refusal(out: Path, what: str, values: str) -> str:
    """Why a dataset is not resumed: it was made with another `what`."""
    return f"{out}: holds a dataset made with a different {what} ({values}); use a new --out to start another"


def _unmade(manifest: dict, done: set, start: int = 0):
    """The sample indices from `start` on that are neither on disk (`done`) nor failed."""
    failed = set(manifest.get("failed_indices", []))
    return (i for i in itertools.count(start) if i not in done and i not in failed)


class _Run:
    """Bookkeeping of one output folder: manifest, open shards, resume state."""

    def __init__(self, out: Path, cfg: GenConfig, seed: int, sources: list, scenes_arg, n: int | None = None):
        self.out, self.cfg, self.seed, self.sources, self.n = out, cfg, seed, sources, n
        self.manifest_path = out / S.MANIFEST
        self.writers: dict[str, ShardWriter] = {}
        self.open_first: dict[str, int] = {}
        self.digests = _scene_digests(sources)
        self.asset_digest = None
        if cfg.hand.asset is not None:   # only then: trimesh's imports swallow a Ctrl-C (`except BaseException`)
            from dataengine.hand_asset import content_digest
            self.asset_digest = content_digest(cfg.hand.asset)
        self.identity = {"config_hash": cfg.hash(), "seed": seed, "scenes_hash": _sources_hash(sources),
                         "cameras_hash": _cameras_hash(sources),
                         "scenes": str(scenes_arg) if scenes_arg is not None else "builtin:sim",
                         "format": S.FORMAT, "version": S.VERSION, "sampler": S.SAMPLER}
        if self.manifest_path.exists():
            self.manifest = self._resume()
        else:
            # A run writes its manifest before its first shard: shards without one are not a run
            # to resume (its manifest was removed); they were overwritten and left as strays.
            shards = [p.name for p in sorted(out.glob("*.mcap")) + sorted(out.glob("*.mcap.partial"))
                      if _is_shard(p)]   # a user's own .mcap is no stray
            if shards:
                raise UserError(f"{out}: holds {len(shards)} shard(s) ({', '.join(shards[:3])}"
                                f"{', ...' if len(shards) > 3 else ''}) but no {S.MANIFEST}, so no dataset to "
                                "resume; move them away (or put the manifest back), or use a new --out")
            self.manifest = {**self.identity, "config": cfg.to_dict(), "shards": [], "resume_from": 0,
                             "failures": 0, "failure_reasons": {}, "complete": False,
                             "splits": {}, "scene_ids": [r.scene_id for r in sources],
                             "scene_digests": self.digests, "hand_asset_digest": self.asset_digest}
        self.done = {i for sh in self.manifest["shards"] for i in sh["samples"]}
        self.count = {sp: sum(1 for sh in self.manifest["shards"] if sh["split"] == sp) for sp in ("train", "val")}

    def _whole(self, m: dict) -> bool:
        """Whether the manifest's shards already hold n samples, each shard there at its size: a
        run asked for no more makes nothing, so it may pass where another sampler began."""
        if self.n is None or sum(sh.get("count", 0) for sh in m.get("shards", [])) < self.n:
            return False
        return all((self.out / sh["file"]).is_file() and (self.out / sh["file"]).stat().st_size == sh["bytes"]
                   for sh in m["shards"])

    def _resume(self) -> dict:
        try:
            m = read_manifest(self.out)
        except UserError as e:
            raise UserError(f"{e}; use a new --out") from None
        self.cfg = _as_started(self.cfg, m.get("config"))
        self.identity["config_hash"] = self.cfg.hash()
        for key in ("config_hash", "seed", "scenes_hash", "cameras_hash", "version", "sampler"):
            if key == "cameras_hash" and key not in m:   # written since 2026-12; older datasets resume as before
                continue
            there = m.get(key, 1 if key == "sampler" else None)   # manifests of sampler 1 have no key
            if key == "sampler" and there != self.identity[key] and self._whole(m):
                continue     # another sampler's dataset, complete to n: read, never added to
            if there != self.identity[key]:
                what = {"cameras_hash": "scene intrinsics or depth scale (--intrinsics, --depth-scale or the scenes' files)",
                        "sampler": SAMPLER_WHAT}.get(key, key.replace("_", " "))
                changed = _changed_settings(m.get("config"), self.cfg.to_dict()) if key == "config_hash" else ""
                if key == "scenes_hash" and isinstance(m.get("scene_ids"), list):
                    changed = _changed_scenes(m["scene_ids"], [r.scene_id for r in self.sources])
                raise UserError(_refusal(self.out, what, f"{there} there, {self.identity[key]} now{changed}"))
        m["config"] = self.cfg.to_dict()   # the same settings (the hash says so), each one spelt out
        before = m.get("scene_digests")   # written since 2026-12-17; older datasets resume as before
        if isinstance(before, dict):
            changed = sorted(k for k in before if before[k] != self.digests.get(k))
            if changed:
                many = f" and {len(changed) - 1} more" if len(changed) > 1 else ""
                raise UserError(f"{self.out}: holds a dataset made from other versions of its scenes' files: "
                                f"the candidates file or an image of scene {changed[0]}{many} changed since; "
                                "use a new --out for the scenes as they are now (or put the old files back)")
        m["scene_digests"] = self.digests
        if m.get("hand_asset_digest", self.asset_digest) != self.asset_digest:
            raise UserError(f"{self.out}: holds a dataset made with another version of the hand asset "
                            f"{self.cfg.hand.asset}: its file changed since; use a new --out for the hand as it "
                            "is now (or put the old file back)")
        m["hand_asset_digest"] = self.asset_digest
        # What to repair is found first and done only once nothing refuses the run: a dataset of
        # another sampler with a damaged shard lost that shard, then was refused, and its
        # manifest still listed the shard, so every later inspect failed to open it.
        listed = {sh["file"] for sh in m["shards"]}
        strays = [(p, f"removing unfinished shard {p.name} (its samples will be made again)")
                  for p in sorted(self.out.glob("*.mcap.partial")) if _is_shard(p)]
        # Only names this engine gives its shards: any other .mcap (a user's recording) is not ours.
        strays += [(p, f"removing shard {p.name}: not in the manifest (a run stopped while closing it, or the "
                       "manifest was edited); its samples will be made again")
                   for p in sorted(self.out.glob("*.mcap")) if p.name not in listed and _is_shard(p)]
        kept, damaged = [], []
        for sh in m["shards"]:
            p = self.out / sh["file"]
            why = None
            if p.exists() and not p.is_file():
                raise UserError(f"{p}: listed in the manifest as a shard, but not a file; move it away and run "
                                "the same command again (its samples will be made again)")
            if not p.is_file():
                why = "missing"
            elif p.stat().st_size != sh["bytes"]:
                why = f"{p.stat().st_size} bytes, the manifest says {sh['bytes']}"
            else:
                try:
                    with ShardReader(p) as r:   # another dataset's shard copied over one of ours
                        why = shard_mismatch(r, sh, m["config_hash"])
                except UserError as e:
                    why = str(e).removeprefix(f"{p}: ")
            if why is None:
                why = crc_problem(p)     # a changed byte that kept the size
            if why is None:
                kept.append(sh)
            else:
                damaged.append((sh, why))
        if damaged and m.get("sampler", 1) != S.SAMPLER:
            sh, why = damaged[0]
            raise UserError(_refusal(self.out, SAMPLER_WHAT, f"{m.get('sampler', 1)} there, {S.SAMPLER} now; shard "
                                     f"{sh['file']} is missing or damaged ({why}), and its samples would be "
                                     "drawn the new way"))
        for p, line in strays:
            log.warning(line)
            p.unlink()
        for sh, why in damaged:
            log.warning(f"shard {sh['file']} is missing or damaged ({why}); its {sh['count']} samples "
                        "will be made again")
            (self.out / sh["file"]).unlink(missing_ok=True)
            m["resume_from"] = min(m["resume_from"], min(sh["samples"]))
        m["shards"] = kept
        m["complete"] = False
        # Resume at the first index neither on disk nor failed: the manifest's own resume_from is
        # past samples a dropped or edited entry lost (they were never made again: a gap in the
        # indices, filled from past the end).
        first_missing = next(_unmade(m, {i for sh in kept for i in sh["samples"]}))
        m["resume_from"] = min(m["resume_from"], first_missing)
        return m

    def holes(self) -> int:
        """Indices below the last one on disk that are neither on disk nor failed: samples of a
        shard found damaged (or dropped from the manifest) on resume, to make again whatever
        --n asks (a run asked for fewer than were there said "nothing to do" and left the gap)."""
        if not self.done:
            return 0
        last = max(self.done)
        return sum(1 for _ in itertools.takewhile(lambda i: i < last,
                                                  _unmade(self.manifest, self.done, self.manifest["resume_from"])))

    def shard_name(self, split: str) -> str:
        used = {sh["file"] for sh in self.manifest["shards"]}
        k = 0
        while f"{split}-{k:05d}.mcap" in used:
            k += 1
        return f"{split}-{k:05d}.mcap"

    def _cannot_write(self, e: OSError) -> UserError:
        """A full disk (or any failed write) is the user's to fix: one line, and resume after."""
        return UserError(f"{self.out}: cannot write the dataset ({e.strerror or e}); {self.on_disk()} samples are "
                         "on disk in closed shards. Make room and run the same command again to resume")

    @contextlib.contextmanager
    def _writing(self):
        try:
            yield
        except OSError as e:
            raise self._cannot_write(e) from None

    def write(self, split: str, sample) -> None:
        with self._writing():
            w = self.writers.get(split)
            if w is None:
                w = self.writers[split] = ShardWriter(self.out / self.shard_name(split), self.cfg.hash())
                self.open_first[split] = sample.label["sample_index"]
            w.write(sample)
        self.done.add(sample.label["sample_index"])

    def maybe_rotate(self, split: str, next_index: int) -> None:
        w = self.writers.get(split)
        if w is not None and w.size >= self.cfg.shard.max_bytes:
            self.close(split, next_index)

    def close(self, split: str, next_index: int) -> None:
        w = self.writers.pop(split)
        self.open_first.pop(split)
        try:
            path = w.close()
        except OSError as e:
            w.abort()
            raise self._cannot_write(e) from None
        self.manifest["shards"].append({"file": path.name, "split": split, "count": len(w.samples),
                                        "samples": [i for i, _, _ in w.samples], "bytes": path.stat().st_size})
        try:
            self._save(next_index)
        except OSError as e:   # not listed, so not kept: the next run removes the shard and redoes it
            self.manifest["shards"].pop()
            raise self._cannot_write(e) from None

    def save(self, next_index: int) -> None:
        with self._writing():
            self._save(next_index)

    def _save(self, next_index: int) -> None:
        # Everything before resume_from is on disk in a closed shard, or failed (deterministically).
        self.manifest["resume_from"] = min([next_index] + list(self.open_first.values()))
        self.manifest["splits"] = split_totals(self.manifest["shards"])
        fileio.write_atomic(self.manifest_path, json.dumps(self.manifest, indent=1).encode())   # or the old one stays

    def abort(self) -> None:
        for w in self.writers.values():
            w.abort()
        self.writers.clear()
        self.open_first.clear()

    def on_disk(self) -> int:
        """Samples in closed shards: what a resumed run keeps."""
        return sum(sh["count"] for sh in self.manifest["shards"])

    def stopped(self, note: str = "") -> str:
        """What an interrupted run tells the user."""
        return (f"interrupted; {_on_disk(self.on_disk())} in {self.out}{f' ({note})' if note else ''}. "
                "Run the same command again to resume")


LOCK = ".gesdata.lock"


@contextlib.contextmanager
def _only_run_in(out: Path):
    """Hold OUT/.gesdata.lock for the run: a second run into the same folder would write the
    same shard files. Only the holder removes the file (when the run left nothing else), while it
    still holds it: a refused run removed a live run's lock, and a third run then wrote beside it."""
    path = out / LOCK
    while True:
        f = open(path, "a+")
        try:
            _lock_or_refuse(f)
        except BlockingIOError:
            f.seek(0)
            pid = f.read().strip()
            f.close()
            raise UserError(f"{out}: another gesdata generate is writing here{f' (pid {pid})' if pid else ''}; "
                            "wait for it or use another --out") from None
        with contextlib.suppress(FileNotFoundError):
            if os.stat(path).st_ino == os.fstat(f.fileno()).st_ino:
                break        # the file still there is the one locked (its last holder removes it)
        f.close()
    try:
        f.seek(0)
        f.truncate()
        f.write(str(os.getpid()))
        f.flush()
        yield
    finally:
        if os.listdir(out) == [LOCK]:     # a run refused before it wrote anything leaves nothing
            path.unlink(missing_ok=True)
        f.close()


def _lock_or_refuse(f) -> None:
    """The run's exclusive lock on `f`, or BlockingIOError when another run holds it. Tried for a
    moment: `running_writer` (inspect) holds a shared lock for microseconds to look."""
    for _ in range(20):
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            time.sleep(0.01)
    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)


def running_writer(out: str | Path) -> str | None:
    """Whether a `gesdata generate` is writing into `out` now (it holds OUT/.gesdata.lock): its
    pid as text ("" when it wrote none yet), or None."""
    try:
        f = fileio.open_regular(Path(out) / LOCK)
    except OSError:
        return None
    with f:
        try:
            fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return f.read(32).decode(errors="replace").strip()
        except OSError:
            return None
        fcntl.flock(f, fcntl.LOCK_UN)
        return None


# This many sample indices failing in a row means the scenes cannot host what the config asks for:
# stop and say why rather than draw for ever. Far above what a usable set gives (a few in a row).
GIVE_UP_AFTER = 500


def generate(n: int, out: str | Path, scenes: str | Path | None = None, workers: int | None = None,
             seed: int = 0, config: GenConfig | str | Path | None = None, progress: bool = True,
             intrinsics=None, depth_scale=None, detect: str = "auto") -> dict:
    """Make a dataset of n samples in `out` (or continue one there). Returns a report dict.
    `config`: a `GenConfig` (`load_config`), or the path of a YAML/JSON file as --config takes."""
    if isinstance(config, (str, Path)):
        from dataengine.config import load_config
        config = load_config(config)
    elif config is not None and not isinstance(config, GenConfig):
        raise UserError(f"config must be a GenConfig or a file path, got {type(config).__name__}")
    cfg = config or GenConfig()
    if n <= 0:
        raise UserError(f"--n must be positive, got {n}")
    if seed < 0:
        raise UserError(f"--seed must be 0 or more, got {seed}")
    workers = workers or os.cpu_count() or 1
    if workers < 1:
        raise UserError(f"--workers must be at least 1 (or 0 for one per CPU core), got {workers}")
    if workers > MAX_WORKERS:   # 2**70 overflowed in the pool; each worker holds about 550 MB
        raise UserError(f"--workers must be at most {MAX_WORKERS}, got {workers}")
    if workers > (os.cpu_count() or 1):
        log.warning(f"--workers {workers} on {os.cpu_count()} CPU cores: more workers than cores only share them "
                    "(each holds about 550 MB)")
    if scenes is None and (intrinsics is not None or depth_scale is not None):
        flags = " and ".join(f for f, v in (("--intrinsics", intrinsics), ("--depth-scale", depth_scale)) if v is not None)
        raise UserError(f"{flags} describe the camera of --scenes folders; the built-in scenes have their own "
                        "exact camera (give --scenes DIR, or leave the flag out)")
    if cfg.keypoints == "mediapipe":   # here, not in every worker after a first sample was drawn
        from dataengine.keypoints import require_mediapipe
        require_mediapipe()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: is a file, not a dataset folder")
    created = not out.exists()
    writable_folder(out, "output folder is not writable")
    try:
        with _only_run_in(out):
            return _generate(n, out, scenes, workers, seed, cfg, progress, intrinsics, depth_scale, detect)
    except OSError as e:
        if e.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        # Anywhere else (the lock, detected candidates): what is on disk stays valid.
        raise UserError(f"{out}: cannot write ({e.strerror}{f': {e.filename}' if e.filename else ''}); make room "
                        "and run the same command again") from None
    finally:
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()


MAX_WORKERS = 512

# The names `_Run.shard_name` gives shards (`.partial` while written): the only .mcap files a
# resumed run removes from its folder.
_SHARD_NAME = re.compile(r"(?:train|val)-\d{5,}\.mcap(?:\.partial)?")


def _is_shard(path: Path) -> bool:
    """Whether a file has a name `_Run.shard_name` gives (whole or `.partial`)."""
    return _SHARD_NAME.fullmatch(path.name) is not None


def _generate(n, out, scenes, workers, seed, cfg, progress, intrinsics, depth_scale, detect) -> dict:
    global _STOPPING    # in-process (workers=1), `_work` reads the stop from here
    from dataengine.render import gl_context
    gl_context().free()   # a backend that cannot render is one line, before anything is written
    sources, skipped_scenes = _scene_sources(scenes, cfg, intrinsics, depth_scale, True, detect=detect,
                                             detected=out / DETECTED)
    splits = scene_splits(sources, cfg.shard.val_fraction, cfg.shard.split_group)
    run = _Run(out, cfg, seed, sources, scenes, n)
    cfg = run.cfg    # as the dataset spells it, when resuming one (`_as_started`)
    written = len(run.done)
    if (holes := run.holes()) and written + holes > n:   # (below n, the run makes them again as it goes)
        log.warning(f"{out}: holds {written} samples, more than the {n} asked for, but {holes} below its last "
                    f"are missing: making them again, for {written + holes}")
        n = written + holes
    if written < n and run.manifest.get("sampler", 1) != S.SAMPLER:    # a shard failed its index check
        raise UserError(_refusal(out, SAMPLER_WHAT, f"{run.manifest.get('sampler', 1)} there, {S.SAMPLER} now; "
                                                    f"{n - written} more samples would be drawn the new way"))
    if written >= n:
        log.info(f"{out}: already holds {written} samples (asked for {n}); nothing to do")
        run.manifest["complete"] = True
        run.save(run.manifest["resume_from"])
        return _report(run, 0, 0.0, {}, skipped_scenes)

    run.save(run.manifest["resume_from"])   # on disk as unfinished until the run says otherwise
    B = cfg.samples_per_scene_block
    perm = np.random.default_rng(seed).permutation(len(sources))
    start = run.manifest["resume_from"]
    cursor = start            # the next sample index to hand out

    def scene_pos(index: int) -> int:
        """The source sample `index` is made from: block k of B samples is scene perm[k]."""
        return int(perm[(index // B) % len(sources)])

    def next_job(size: int):
        """Up to `size` indices not yet on disk from the cursor on, inside one block (block k is
        scene perm[k]). A block is one job while more samples are needed than it holds; near the
        end, jobs hold only what is still needed, spread over the workers, so no worker makes
        samples the run then throws away (a 1-sample run made a whole block of 16 before; a run
        after a damaged shard was redone made every later sample on disk again)."""
        nonlocal cursor
        indices = []
        while not indices:
            block = cursor // B
            while cursor < (block + 1) * B and len(indices) < size:
                if cursor not in run.done:
                    indices.append(cursor)
                cursor += 1
        pos = scene_pos(indices[0])
        return pos, indices, seed, [splits[pos]] * len(indices)

    stats = {"frames": 0, "rendered_frames": 0, "time_hand_render": 0.0, "time_encode": 0.0, "time_total": 0.0,
             "depth_resamples": 0, "keypoint_redraws": 0, "region_pixels": 0.0, "bytes": 0}
    made = 0
    failed_in_a_row = 0
    t0 = time.perf_counter()
    bar = progress_bar("samples", progress)
    pool = spool = None
    if workers > 1:
        ctx = mp.get_context("spawn")
        started = ctx.Value("i", 0)     # workers whose engine is built
        stopping = ctx.Value("b", 0)
        spool = _spool_folder()
        pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_pool_worker,
                                   initargs=(cfg, sources, started, spool, stopping))
    else:
        stopping = _STOPPING = mp.Value("b", 0, lock=False)
        _init_worker(cfg, sources)
    pending: deque = deque()      # (job or its future, how many new samples it can give)
    in_flight = 0                 # new samples the pending jobs can give, all told
    next_index = start
    gave_up = None
    broken = False        # a worker died (killed, out of memory): the samples written are whole
    interrupt = GracefulInterrupt("closing the shards", "stop at once and drop the open ones", shared=stopping)
    try:
        with bar, interrupt:
            # The first samples come with the first whole scene block, after the workers start.
            task = bar.add_task("starting", total=n, completed=written, resumed_from=written)
            while written < n and not interrupt.asked and gave_up is None:
                while not broken and len(pending) < max(2, 2 * workers) and (need := n - written - in_flight) > 0:
                    job = next_job(min(need, -(-(n - written) // workers)))
                    new = sum(i not in run.done for i in job[1])
                    try:
                        pending.append((pool.submit(_work_spooled, job) if pool else job, new))
                    except BrokenProcessPool:
                        broken = True
                    in_flight += new
                if broken:
                    break
                head, new = pending.popleft()
                in_flight -= new
                try:
                    results = _unspool(head.result()) if pool else _work(head)
                except BrokenProcessPool:   # a later submit would raise it too: stop here
                    broken = True
                    break
                for index, res in results:
                    if interrupt.asked:
                        break
                    next_index = index + 1
                    if index in run.done:
                        continue
                    if isinstance(res, Exception):  # a SampleFailure: counted by kind, once per index
                        reasons = run.manifest["failure_reasons"]
                        # An index redone after a damaged shard (resume_from went back) fails again.
                        failed = run.manifest.setdefault("failed_indices", [])
                        if index not in failed:
                            failed.append(index)
                            run.manifest["failures"] += 1
                            reasons[res.kind] = reasons.get(res.kind, 0) + 1
                            by_scene = run.manifest.setdefault("failure_scenes", {})
                            sid = sources[scene_pos(index)].scene_id
                            by_scene[sid] = by_scene.get(sid, 0) + 1
                        log.debug(str(res))
                        failed_in_a_row += 1
                        if failed_in_a_row >= GIVE_UP_AFTER:
                            gave_up = (f"{out}: the last {failed_in_a_row} sample indices gave no sample "
                                       f"({top_reasons(reasons)}{from_scenes(run.manifest)}); these scenes "
                                       "cannot host the gestures this config asks for")
                            break
                        continue
                    failed_in_a_row = 0
                    split = res.label["split"]
                    run.write(split, res)
                    written += 1
                    made += 1
                    for k in ("frames", "rendered_frames", "time_hand_render", "time_encode", "time_total",
                              "depth_resamples", "keypoint_redraws"):
                        stats[k] += res.stats.get(k, 0)
                    stats["region_pixels"] += res.stats.get("mean_region_pixels", 0) * res.stats.get("rendered_frames", 0)
                    run.maybe_rotate(split, next_index)
                    # frames/s is in the report: the bar fits 80 columns
                    bar.update(task, completed=written, description="generating")
                    if written >= n:
                        break
            # Every sample written is whole: close the shards even when stopping early.
            for split in list(run.writers):
                run.close(split, next_index)
            run.manifest["complete"] = written >= n
            run.save(next_index)
    except KeyboardInterrupt:
        run.abort()
        raise UserError(run.stopped("the open shards were dropped")) from None
    except BaseException:
        run.abort()
        raise
    finally:
        if pool is not None:
            for f, _ in pending:
                f.cancel()
            pool.shutdown(wait=True, cancel_futures=True)
            shutil.rmtree(spool, ignore_errors=True)   # results of jobs cancelled or never read
    if broken and interrupt.asked:
        # The signal reached the workers too: in their first second, before they could take it as
        # the parent's (a SIGTERM to the whole group), or a second one.
        raise UserError(run.stopped())
    if broken and started.value == 0:
        # Before any engine was built: most often a script that calls generate() at import time,
        # which each spawned worker runs again, or an engine that cannot start (its error is above).
        raise UserError(run.stopped(
            "the worker processes ended while starting, before any made a sample; their own error is "
            "printed above. A script that calls dataengine.generate must call it under "
            "`if __name__ == \"__main__\":`, since workers are spawned and import the script again"))
    if broken:
        raise UserError(run.stopped("a worker process died: killed, or out of memory? Fewer --workers use less"))
    if gave_up is not None:
        raise UserError(f"{gave_up}. {_on_disk(run.on_disk())}")
    if interrupt.asked:
        raise UserError(run.stopped())
    elapsed = time.perf_counter() - t0
    return _report(run, made, elapsed, stats, skipped_scenes)


def top_reasons(reasons: dict, k: int = 3) -> str:
    """The k commonest reasons samples were skipped (or scenes they came from), with their
    counts, and how many others there were."""
    top = sorted(reasons.items(), key=lambda rc: -rc[1])
    more = f" and {len(top) - k} more" if len(top) > k else ""
    return ", ".join(f"{r} ({c})" for r, c in top[:k]) + more


def from_scenes(manifest: dict) -> str:
    """"; from scene(s) a (12), b (3)": where the skipped samples came from (a dataset begun
    before 2026-12-18 did not count that, so its earlier failures are not among them)."""
    counts = manifest.get("failure_scenes")
    if not counts:
        return ""
    counted = sum(counts.values())
    which = "" if counted == manifest.get("failures") else f" {counted} of them counted by scene,"
    return f";{which} from scene(s) {top_reasons(counts)}"


def _report(run: _Run, made: int, elapsed: float, stats: dict, skipped_scenes: int = 0) -> dict:
    m = run.manifest
    total = sum(sh["count"] for sh in m["shards"])
    size = sum(sh["bytes"] for sh in m["shards"])
    rendered = stats.get("rendered_frames", 0)
    return {
        "out": str(run.out), "samples": total, "made_now": made, "shards": len(m["shards"]),
        "splits": m["splits"], "bytes": size, "mb_per_sample": size / max(total, 1) / 1e6,
        "failures": m["failures"], "failure_reasons": m["failure_reasons"],
        "failure_scenes": m.get("failure_scenes", {}),
        "seconds": elapsed, "samples_per_s": made / elapsed if elapsed else 0.0,
        "rendered_frames": rendered, "frames": stats.get("frames", 0),
        "rendered_frames_per_s": rendered / elapsed if elapsed else 0.0,
        "engine_ms_per_rendered_frame": 1000 * stats.get("time_total", 0) / max(rendered, 1),
        "render_ms_per_rendered_frame": 1000 * stats.get("time_hand_render", 0) / max(rendered, 1),
        "encode_ms_per_rendered_frame": 1000 * stats.get("time_encode", 0) / max(rendered, 1),
        "mean_region_pixels": stats.get("region_pixels", 0) / max(rendered, 1),
        "depth_resamples": stats.get("depth_resamples", 0),
        "keypoint_redraws": stats.get("keypoint_redraws", 0),
        "skipped_scenes": skipped_scenes,
    }
