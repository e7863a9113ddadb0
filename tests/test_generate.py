"""End-to-end generation on small synthetic scene folders: shards, manifest, determinism, resume."""
import hashlib
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import dataengine
from dataengine.config import GenConfig, load_config
from dataengine.errors import UserError
from dataengine.generation import generate, split_of
from dataengine.inspect import check
from dataengine.scenes import write_scene
from dataengine.shards import Dataset, ShardReader
from schemas.scene import OBJECT, PLACE
from cli_process import interrupt_cli
from shared_data import shared_path
from synthetic import table_scene

ROOT = Path(__file__).resolve().parents[1]


def make_scenes(folder: Path, n: int = 3, width: int = 480, height: int = 270) -> Path:
    layouts = [
        [("red block", OBJECT, (0.35, 0.6), (0.08, 0.12), 0.04), ("blue block", OBJECT, (0.62, 0.62), (0.08, 0.12), 0.04),
         ("green plate", PLACE, (0.5, 0.38), (0.18, 0.12), 0.01)],
        [("yellow block", OBJECT, (0.3, 0.5), (0.08, 0.12), 0.04), ("red block", OBJECT, (0.7, 0.55), (0.08, 0.12), 0.04),
         ("blue block", OBJECT, (0.5, 0.65), (0.08, 0.12), 0.04), ("green plate", PLACE, (0.45, 0.35), (0.18, 0.12), 0.01)],
    ]
    for j in range(n):
        scene = table_scene(width, height, tilt_deg=48 + 4 * j, objects=layouts[j % 2], seed=j, scene_id=f"s{j}")
        write_scene(scene, folder / f"scene{j}")
    return folder


def small_config(**shard) -> GenConfig:
    return load_config(None, samples_per_scene_block=2, shard=shard or {"val_fraction": 0.34})


def shard_digests(out: Path) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.glob("*.mcap"))}


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    return make_scenes(tmp_path_factory.mktemp("rgbd"))


@pytest.fixture(scope="module")
def dataset(scenes, tmp_path_factory):
    out = tmp_path_factory.mktemp("data")
    report = generate(8, out, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)
    return out, report


def test_the_summary_reads_labels_alone_and_says_the_dataset_s_own_format_version(dataset, tmp_path):
    import shutil
    from dataengine.inspect import summarize
    out, _ = dataset
    ds = Dataset(out)
    try:
        assert [ds.label(i) for i in range(len(ds))] == [ds[i].label for i in range(len(ds))]
    finally:
        ds.close()
    assert summarize(out)["format"] == "gesvla-shard v2" == summarize(ds.shard_paths[0])["format"]
    old = tmp_path / "v1"        # it said the reader's version, v2, of a v1 dataset
    shutil.copytree(out, old)
    manifest = json.loads((old / "manifest.json").read_text())
    (old / "manifest.json").write_text(json.dumps({**manifest, "version": 1}))
    assert summarize(old)["format"] == "gesvla-shard v1" and summarize(old)["samples"] == 8


def test_generate_writes_a_dataset_that_checks_clean(dataset):
    out, report = dataset
    assert report["samples"] == 8 and report["made_now"] == 8
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] and sum(sh["count"] for sh in manifest["shards"]) == 8
    assert check(out) == []


def test_the_report_splits_engine_time_into_render_encode_and_the_rest(dataset):
    """`make bench` prints where a rendered frame's time goes; the parts are measured, not derived."""
    _, report = dataset
    render, encode = report["render_ms_per_rendered_frame"], report["encode_ms_per_rendered_frame"]
    assert render > 0 and encode > 0
    assert render + encode < report["engine_ms_per_rendered_frame"]


def test_the_bench_projects_16000_samples_from_the_steady_rate_plus_the_start_up():
    from dataengine.bench import _steady
    # 32 samples in 12 s and 160 in 40 s: 128 samples in 28 s, after 5 s of start-up.
    f = _steady(160, 40.0, 32, 12.0)
    assert f["steady_samples_per_s"] == round(128 / 28, 2) and f["startup_s"] == 5.0
    assert f["projected_minutes_for_16000"] == round((5.0 + 16000 * 28 / 128) / 60, 1)
    assert _steady(160, 40.0, 0, None)["projected_minutes_for_16000"] == round(16000 * 40 / 160 / 60, 1)


def test_split_is_by_scene(dataset):
    out, _ = dataset
    by_split = {"train": set(), "val": set()}
    for split in by_split:
        ds = Dataset(out, split=split)
        for i in range(len(ds)):
            label = ds[i].label
            assert label["split"] == split
            by_split[split].add(label["scene_id"])
        ds.close()
    assert by_split["train"] and not (by_split["train"] & by_split["val"])
    for split, ids in by_split.items():
        assert all(split_of(s, 0.34) == split for s in ids)


def test_takes_of_one_capture_share_a_split_with_split_group():
    """ClearGrasp's opaque and transparent takes of one table are two scene ids: 000000153's went
    to train and to val. shard.split_group decides the split by the part of the id it matches."""
    from dataengine.errors import UserError
    ids = [f"cleargrasp/{n:09d}-{take}-img" for n in range(200) for take in ("opaque", "transparent")]
    apart = sum(split_of(a, 0.3) != split_of(b, 0.3) for a, b in zip(ids[::2], ids[1::2]))
    assert apart > 20                                      # by id alone, many captures straddle
    for group in (r"\d{9}", r"/(\d+)-"):
        splits = [split_of(s, 0.3, group) for s in ids]
        assert splits[::2] == splits[1::2] and 30 < splits.count("val") / 2 < 90
    assert split_of("no digits", 0.3, r"\d{9}") == split_of("no digits", 0.3)   # no match: the whole id
    # An empty match (\d* at the start of most ids) made one group of every scene: it is no match;
    # a pattern that can match nothing but does match here groups as any other.
    assert [split_of(s, 0.3, r"\d*") for s in ids] == [split_of(s, 0.3) for s in ids]
    splits = [split_of(s, 0.3, r"[^-]*") for s in ids]
    assert load_config(None, shard={"split_group": r"[^-]*"}).shard.split_group == r"[^-]*"
    assert splits[::2] == splits[1::2] and 30 < splits.count("val") / 2 < 90
    # The default leaves the config hash of datasets made before the setting as it was: the
    # hashes the code before it gave (the literals change with each setting added since, as
    # motion.max_reach).
    before = load_config(None).to_dict()
    del before["shard"]["split_group"]
    blob = json.dumps(before, sort_keys=True, separators=(",", ":")).encode()
    assert load_config(None).hash() == hashlib.sha256(blob).hexdigest()[:16] == "680dd6e61c0c2d6e"
    assert small_config().hash() == "713fdf77a26dc8a5"
    assert load_config(None, shard={"split_group": r"\d{9}"}).hash() != load_config(None).hash()


def test_scenes_of_one_split_group_all_train_and_the_run_says_none_is_held_out(caplog):
    """Two takes of one capture (or a group pattern every id shares) went all to val or all to
    train by chance, and an all-val dataset has nothing to train on."""
    import logging
    from types import SimpleNamespace
    from dataengine.generation import scene_splits
    takes = [SimpleNamespace(scene_id=f"cg/000000153-{t}-img") for t in ("opaque", "transparent")]
    assert split_of("cg/000000153-opaque-img", 0.99, r"\d{9}") == "val"
    with caplog.at_level(logging.WARNING, logger="gesdata"):
        assert scene_splits(takes, 0.99, r"\d{9}") == ["train", "train"]
    assert any("all 2 scenes are one split group ('000000153' under shard.split_group" in r.getMessage()
               for r in caplog.records)
    assert scene_splits(takes, 0.99) == [split_of(r.scene_id, 0.99) for r in takes]   # two groups by id
    other = takes + [SimpleNamespace(scene_id="cg/000000154-opaque-img")]
    assert scene_splits(other, 0.3, r"\d{9}") == [split_of(r.scene_id, 0.3, r"\d{9}") for r in other]


def test_read_by_index_matches_and_reads_only_its_chunks(dataset, monkeypatch):
    out, _ = dataset
    shard = sorted(out.glob("train-*.mcap"))[0]
    reader = ShardReader(shard)
    n = len(reader)
    last = reader.read(n - 1)
    assert last.label["sample_index"] == reader.sample_indices[-1]
    reader.close()

    read_bytes = []

    class Counting(io.FileIO):
        def readinto(self, b):
            k = super().readinto(b)
            read_bytes.append(k or 0)
            return k

    import dataengine.shards as shards_module
    monkeypatch.setattr(shards_module.fileio, "open_regular", lambda p: io.BufferedReader(Counting(p, "r")))
    reader = ShardReader(shard)
    summary_bytes = sum(read_bytes)
    assert summary_bytes > 0   # the reader reads through the counting file
    again = reader.read(n - 1)
    sample_bytes = sum(read_bytes) - summary_bytes
    reader.close()
    assert again.label == last.label
    size = shard.stat().st_size
    # One sample's chunks (plus read-ahead), never the file: with >= 3 samples that is well under it.
    assert n >= 3 and sample_bytes < size / n * 1.6 + 256 * 1024 and sample_bytes < 0.8 * size


def test_sample_content_is_consistent_on_read_back(dataset):
    out, _ = dataset
    s = dataengine.read_sample(out, 0)
    frames = s.frames()
    assert len(frames) == s.label["num_frames"]
    kf = s.keyframe_images()
    assert len(kf) == len(s.label["pauses"])
    assert s.depth().shape == frames[0].shape[:2]
    assert np.isfinite(s.landmarks_cam).all()


def test_same_seed_same_samples_whatever_the_worker_count(scenes, dataset, tmp_path):
    out1, _ = dataset
    out2 = tmp_path / "w2"
    generate(8, out2, scenes=scenes, workers=2, seed=3, config=small_config(), progress=False)
    assert shard_digests(out2) == shard_digests(out1)
    other = tmp_path / "seed4"
    generate(2, other, scenes=scenes, workers=1, seed=4, config=small_config(), progress=False)
    assert dataengine.read_sample(other, 0).label["answer"] != dataengine.read_sample(out1, 0).label["answer"] or \
        dataengine.read_sample(other, 0).label["seed"] != dataengine.read_sample(out1, 0).label["seed"]


def test_rerun_continues_to_n_without_duplicates(scenes, tmp_path):
    out = tmp_path / "grow"
    cfg = small_config()
    generate(3, out, scenes=scenes, workers=1, seed=3, config=cfg, progress=False)
    report = generate(8, out, scenes=scenes, workers=1, seed=3, config=cfg, progress=False)
    assert report["samples"] == 8 and report["made_now"] == 5
    ds = Dataset(out)
    indices = [ds[i].label["sample_index"] for i in range(len(ds))]
    assert len(indices) == len(set(indices)) == 8
    ds.close()
    assert check(out) == []


def test_check_finds_an_edited_or_missing_config_in_the_manifest(dataset, tmp_path):
    """jitter: "abc" in the manifest's config, or no config at all, passed --check."""
    import shutil
    out = tmp_path / "copy"
    shutil.copytree(dataset[0], out)
    path = out / "manifest.json"
    m = json.loads(path.read_text())
    for config, said in (({**m["config"], "target": {**m["config"]["target"], "jitter": "abc"}},
                          r"manifest.json: config: target.jitter: expected a finite number, got .abc."),
                         ({**m["config"], "target": {**m["config"]["target"], "jitter": 0.1}},
                          r"manifest.json: its config gives config hash \w+, not its \w+ \(edited since"),
                         (None, r"the manifest holds no config")):
        path.write_text(json.dumps({**m, "config": config} if config else {k: v for k, v in m.items() if k != "config"}))
        problems = check(out)
        assert len(problems) == 1 and re.search(said, problems[0]), problems


def test_the_api_takes_a_config_path_and_names_a_wrong_split(scenes, dataset, tmp_path):
    from dataengine.errors import UserError
    cfg = tmp_path / "gen.yaml"
    cfg.write_text("samples_per_scene_block: 2\nshard: {val_fraction: 0.34}\nrender: {video: false}\n")
    report = dataengine.generate(2, tmp_path / "out", scenes=scenes, workers=1, seed=3, config=str(cfg), progress=False)
    assert report["samples"] == 2
    with pytest.raises(UserError, match="config must be a GenConfig or a file path, got dict"):
        dataengine.generate(2, tmp_path / "out2", scenes=scenes, workers=1, config={"fps": 15}, progress=False)
    out, _ = dataset
    with pytest.raises(UserError, match="split must be train or val, got 'test'"):
        dataengine.read_sample(out, 0, split="test")
    val = sorted(out.glob("val-*.mcap"))[0]
    with pytest.raises(UserError, match=f"{val}: a val shard, not train"):
        dataengine.read_sample(val, 0, split="train")
    assert dataengine.read_sample(val, 0, split="val").label["split"] == "val"


def test_annotations_go_with_every_stored_picture_keyframes_too(dataset, scenes, tmp_path):
    """Keyframes sit in pauses, where the video stores no frame: they had no annotations, and a
    --no-video shard (keyframes only) had none at all."""
    from mcap.reader import make_reader
    from schemas import shard as S

    def times(shard):
        by = {}
        with open(shard, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages(topics=[S.VIDEO, S.KEYFRAMES, S.ANNOTATIONS]):
                by.setdefault(channel.topic, set()).add(message.log_time)
        return by

    out, _ = dataset
    no_video = tmp_path / "nv"
    generate(2, no_video, scenes=scenes, workers=1, seed=3,
             config=load_config(None, samples_per_scene_block=2, render={"video": False}), progress=False)
    for shard in [*sorted(out.glob("*.mcap")), *sorted(no_video.glob("*.mcap"))]:
        by = times(shard)
        assert by[S.KEYFRAMES] and by[S.ANNOTATIONS] == by.get(S.VIDEO, set()) | by[S.KEYFRAMES], shard


def test_annotations_sit_on_the_pixels_as_foxglove_counts_them(dataset):
    """Foxglove's annotation coordinates start at the top-left pixel's corner, a label's (OpenCV)
    at its centre: every landmark dot and target circle was drawn half a pixel up and left."""
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
    from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
    from mcap.reader import make_reader
    from schemas import shard as S

    out, _ = dataset
    shard = sorted(out.glob("*.mcap"))[0]
    landmarks, annotations, labels = {}, {}, []
    with open(shard, "rb") as f:
        for _, channel, m in make_reader(f).iter_messages(topics=[S.LANDMARKS, S.ANNOTATIONS, S.LABEL]):
            if channel.topic == S.LANDMARKS:
                landmarks[m.log_time] = np.array(json.loads(m.data)["pixels"])
            elif channel.topic == S.ANNOTATIONS:
                annotations[m.log_time] = ImageAnnotations.FromString(m.data)
            else:
                labels.append(json.loads(m.data))
    assert annotations
    for t, ann in annotations.items():
        label = [lb for lb in labels if lb["start_ns"] <= t <= lb["end_ns"]][0]
        dots = [p for p in ann.points if p.type == PointsAnnotation.POINTS][0]
        xy = np.array([(p.x, p.y) for p in dots.points])
        np.testing.assert_allclose(xy, landmarks[t] + 0.5, atol=0.006)   # the landmarks message rounds to 0.01
        circles = np.array([(c.position.x, c.position.y) for c in ann.circles])
        np.testing.assert_allclose(circles, np.array([tg["pixel"] for tg in label["targets"]]) + 0.5, atol=1e-9)


def test_the_depth_is_a_16uc1_raw_image_foxglove_can_colour_and_v1_png_depth_still_reads(dataset, tmp_path):
    """A 16-bit PNG CompressedImage is decoded by the browser to 8 bits in Foxglove (millimetres
    came out near black); a RawImage 16UC1 gets its depth colour maps. Shards of format v1 read on."""
    import cv2
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from mcap.reader import make_reader
    from dataengine.shards import _read_depth
    from schemas import shard as S
    out, _ = dataset
    shard = sorted(out.glob("*.mcap"))[0]
    with open(shard, "rb") as f:
        schema, _, message = next(make_reader(f).iter_messages(topics=[S.DEPTH]))
    assert schema.name == "foxglove.RawImage"
    img = RawImage()
    img.ParseFromString(message.data)
    sample = ShardReader(shard).read(0)
    assert (img.encoding, img.width, img.height, img.step) == ("16UC1", sample.intrinsics.width,
                                                               sample.intrinsics.height, 2 * sample.intrinsics.width)
    mm = np.frombuffer(img.data, "<u2").reshape(img.height, img.width)
    assert np.array_equal(mm, sample.depth_mm) and 0.3 < np.median(sample.depth()[sample.depth() > 0]) < 3
    v1 = CompressedImage(format="png", data=cv2.imencode(".png", mm)[1].tobytes())
    assert np.array_equal(_read_depth("foxglove.CompressedImage", v1.SerializeToString()), mm)


def foxglove_types(schema: dict, where: str = "") -> None:
    """What Foxglove's JSON Schema loader accepts (parseJsonSchema in the open-source foxglove/studio,
    which refuses the whole topic otherwise): objects that list their typed properties, arrays of
    typed scalars or of such objects; no type-less const or enum, no array without items, no array
    of arrays."""
    assert schema.get("type") == "object", f"{where}: {schema.get('type')!r} where an object is expected"
    assert isinstance(schema.get("properties"), dict), f"{where}: an object without properties"
    for name, sub in schema["properties"].items():
        at = f"{where}.{name}".lstrip(".")
        kind = sub.get("type")
        if kind == "object":
            foxglove_types(sub, at)
        elif kind == "array":
            assert isinstance(sub.get("items"), dict), f"{at}: an array without items"
            item = sub["items"].get("type")
            if item == "object":
                foxglove_types(sub["items"], at + "[]")
            else:
                assert item in ("boolean", "string", "number", "integer"), f"{at}: array item type {item!r}"
        else:
            assert kind in ("boolean", "string", "number", "integer"), f"{at}: type {kind!r}"


def test_the_json_channels_schemas_are_ones_foxglove_can_type(dataset):
    """Foxglove's loader refused /hand/landmarks ('Unsupported type "array" for array item pixels')
    and /sample/label (a type-less const, enums, an array without items, arrays of arrays), so both
    topics opened as errors. The channels now carry schemas it can type; the arrays of arrays are
    left out of them and named in their description, and the messages still hold them."""
    from mcap.reader import make_reader
    from dataengine.shards import LANDMARKS_SCHEMA, label_schema
    from schemas import shard as S
    out, _ = dataset
    with open(sorted(out.glob("*.mcap"))[0], "rb") as f:
        reader = make_reader(f)
        schemas = {c.topic: reader.get_summary().schemas[c.schema_id]
                   for c in reader.get_summary().channels.values()}
        messages = {topic: json.loads(m.data) for topic in (S.LANDMARKS, S.LABEL)
                    for _, _, m in [next(reader.iter_messages(topics=[topic]))]}
    for topic, full, untyped in ((S.LANDMARKS, LANDMARKS_SCHEMA, {"pixels", "points"}),
                                 (S.LABEL, label_schema(), {"pauses", "gesture.features"})):
        carried = json.loads(schemas[topic].data)
        assert schemas[topic].encoding == "jsonschema"
        foxglove_types(carried, topic)
        left = {p for p in untyped if p.split(".")[-1] not in
                (carried["properties"] if "." not in p else carried["properties"][p.split(".")[0]]["properties"])}
        assert left == untyped and all(p in carried["description"] for p in untyped)
        assert set(carried["properties"]) | {p for p in untyped if "." not in p} == set(full["properties"])
        assert all(p.split(".")[0] in messages[topic] for p in untyped)   # the messages keep them
    with pytest.raises(AssertionError, match="array item type 'array'"):
        foxglove_types(LANDMARKS_SCHEMA)          # the full schema is what Foxglove refused


def test_the_manifest_and_each_shard_reach_the_disk_before_their_names(scenes, tmp_path, monkeypatch):
    """The manifest was renamed into place unsynced, and no folder was synced after a rename: after
    a power cut, manifest.json could be empty or a closed shard gone (a closing note's list)."""
    import os
    synced, real = [], os.fsync

    def fsync(fd):
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)
    monkeypatch.setattr(os, "fsync", fsync)
    out = tmp_path / "ds"
    generate(2, out, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)
    files = [i for i, p in enumerate(synced) if re.fullmatch(r"\.manifest\.json\.\d+\.tmp|.*\.mcap\.partial",
                                                              Path(p).name)]
    assert {Path(synced[i]).name.split(".")[-1] for i in files} == {"tmp", "partial"}
    for i in files:   # each file's data, then the folder that holds its new name
        assert Path(synced[i]).parent == out and synced[i + 1] == str(out)


def test_a_written_file_is_not_refused_where_its_folder_cannot_be_synced(tmp_path, monkeypatch):
    """The folder is synced after the rename: a folder one may write into but not read (-wx; any
    folder on Windows) raised EACCES there, and a sheet that was written was reported as "cannot
    write" (review). That stands now; an I/O error from the sync still raises."""
    import errno
    import os
    from dataengine import fileio
    real_open, real_fsync = os.open, os.fsync

    def no_folder(path, flags, *a):
        if os.path.isdir(path):
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return real_open(path, flags, *a)
    monkeypatch.setattr(os, "open", no_folder)
    fileio.write_atomic(tmp_path / "a.json", b"{}")
    assert (tmp_path / "a.json").read_bytes() == b"{}"
    monkeypatch.setattr(os, "open", real_open)

    def failing(fd):
        if os.path.isdir(os.readlink(f"/proc/self/fd/{fd}")):
            raise OSError(errno.EIO, "Input/output error")
        real_fsync(fd)
    monkeypatch.setattr(os, "fsync", failing)
    with pytest.raises(OSError, match="Input/output error"):
        fileio.write_atomic(tmp_path / "b.json", b"{}")


def test_each_channel_numbers_its_messages_in_the_shard(dataset):
    """Every message had MCAP sequence 0 (not numbered), so no tool could tell one missing from a
    topic. Each channel now counts 1, 2, 3, ... in file order (each shard from 1)."""
    from mcap.reader import make_reader
    out, _ = dataset
    for shard in sorted(out.glob("*.mcap")):
        with open(shard, "rb") as f:
            seqs: dict[int, list[int]] = {}
            for _, channel, m in make_reader(f).iter_messages(log_time_order=False):
                seqs.setdefault(channel.id, []).append(m.sequence)
        assert len(seqs) == 7
        for numbers in seqs.values():
            assert numbers == list(range(1, len(numbers) + 1))


def test_the_foxglove_layout_shows_the_shard_s_topics_and_depth_around_the_targets(dataset, tmp_path):
    """Foxglove maps 16-bit depth over 0-10 m by default: a tabletop at about a metre showed near
    black, and the README could only say which numbers to type in. The layout carries them, from
    the depth the samples point at."""
    from mcap.reader import make_reader
    from dataengine.errors import UserError
    from dataengine.inspect import write_layout
    from dataengine.shards import Dataset
    out, _ = dataset
    path, (lo, hi) = write_layout(out, tmp_path / "layout.json")
    layout = json.loads(path.read_text())
    panels = layout["configById"]

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])
    assert sorted(leaves(layout["layout"])) == sorted(panels)
    with open(sorted(out.glob("*.mcap"))[0], "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    named = {panels["RawMessages!label"]["topicPath"]}
    for panel in panels.values():
        mode = panel.get("imageMode", {})
        named |= {mode[k] for k in ("imageTopic", "calibrationTopic") if k in mode} | set(mode.get("annotations", {}))
    assert named == topics - {"/hand/landmarks"}
    depth = panels["Image!depth"]["imageMode"]
    assert (depth["minValue"], depth["maxValue"]) == (lo, hi) and lo % 100 == 0 and hi % 100 == 0
    ds = Dataset(out)
    boxes, full = [], []
    for i in range(len(ds)):
        s = ds[i]
        full.append(s.depth_mm[s.depth_mm > 0])
        for t in s.label["targets"]:
            x0, y0, x1, y1 = (max(int(round(v)), 0) for v in t["box"])
            boxes.append(s.depth_mm[y0:y1, x0:x1][s.depth_mm[y0:y1, x0:x1] > 0])
    ds.close()
    boxes, full = np.concatenate(boxes), np.concatenate(full)
    assert boxes.size and ((boxes >= lo) & (boxes <= hi)).all()            # every target's depth is in it,
    assert lo >= boxes.min() - 200 and hi <= boxes.max() + 200              # with at most 200 mm to spare,
    assert hi - lo < full.max() - full.min()                                # narrower than the whole picture's
    # A layout is replaced by the next; any other file there (the dataset's manifest) never is.
    assert write_layout(out, path)[0] == path
    manifest = (out / "manifest.json").read_bytes()
    with pytest.raises(UserError, match="manifest.json: exists and is not a Foxglove layout; give another name"):
        write_layout(out, out / "manifest.json")
    assert (out / "manifest.json").read_bytes() == manifest


def test_rerun_with_other_settings_is_refused(scenes, dataset):
    out, _ = dataset
    from dataengine.errors import UserError
    with pytest.raises(UserError, match="different seed"):
        generate(8, out, scenes=scenes, workers=1, seed=99, config=small_config(), progress=False)
    # The same scenes read with another depth scale or camera would mix two datasets in one folder.
    for other in ({"depth_scale": 0.002}, {"intrinsics": {"fx": 300.0, "fy": 300.0, "cx": 239.5, "cy": 134.5}}):
        with pytest.raises(UserError, match=r"different scene intrinsics or depth scale \(--intrinsics, --depth-scale"):
            generate(8, out, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False, **other)
    # Another config says which settings differ, not only that two hashes do.
    other = load_config(None, samples_per_scene_block=2, shard={"val_fraction": 0.34}, tasks=("grab",),
                        render={"video": False})
    with pytest.raises(UserError, match=r"different config hash \(\w+ there, \w+ now; changed: render.video, "
                                        r"tasks\); use a new --out"):
        generate(8, out, scenes=scenes, workers=1, seed=3, config=other, progress=False)


def test_a_resume_from_other_scenes_names_them(scenes, dataset, tmp_path):
    """It named two hashes; a renamed scenes folder changes every scene id, which it now says."""
    import shutil
    from dataengine.errors import UserError
    out, _ = dataset
    renamed = tmp_path / "rgbd2"
    shutil.copytree(scenes, renamed)
    with pytest.raises(UserError, match=r"different scenes hash \(\w+ there, \w+ now; gone: \S+/scene0, \S+/scene1, "
                                        r"\S+/scene2; new: rgbd2/scene0, rgbd2/scene1, rgbd2/scene2; a scene id starts "
                                        r"with the --scenes folder's name"):
        generate(8, out, scenes=renamed, workers=1, seed=3, config=small_config(), progress=False)
    fewer = tmp_path / "x" / scenes.name       # the same folder name, one scene less
    shutil.copytree(scenes, fewer)
    shutil.rmtree(fewer / "scene2")
    with pytest.raises(UserError, match=rf"now; gone: {scenes.name}/scene2\); use a new --out"):
        generate(8, out, scenes=fewer, workers=1, seed=3, config=small_config(), progress=False)


def test_a_resumed_run_removes_only_its_own_stray_shards(scenes, dataset, tmp_path):
    """Any .mcap in --out that the manifest did not list was removed, a user's own recording too."""
    import shutil
    out = tmp_path / "d"
    shutil.copytree(dataset[0], out)
    (out / "my-recording.mcap").write_bytes(b"not ours")
    (out / "train-00042.mcap").write_bytes(b"a shard a stopped run did not list")
    generate(8, out, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)
    assert (out / "my-recording.mcap").read_bytes() == b"not ours"
    assert not (out / "train-00042.mcap").exists()
    # nor is it a stray that keeps a new dataset out of the folder
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    (fresh / "my-recording.mcap").write_bytes(b"not ours")
    assert generate(2, fresh, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)["samples"] == 2
    assert (fresh / "my-recording.mcap").read_bytes() == b"not ours"


def test_a_dataset_begun_by_another_sampler_is_not_resumed(scenes, dataset, tmp_path):
    """A dataset begun before the hand and the jitter had streams of their own resumed, and its
    new samples were drawn another way under the same config hash (review)."""
    import shutil
    from dataengine.errors import UserError
    from schemas import shard as S
    out = tmp_path / "old"
    shutil.copytree(dataset[0], out)
    m = json.loads((out / S.MANIFEST).read_text())
    assert m["sampler"] == S.SAMPLER
    del m["sampler"]                                  # as the manifests of sampler 1 are
    (out / S.MANIFEST).write_text(json.dumps(m))
    before = shard_digests(out)
    with pytest.raises(UserError, match=r"different sampler \(how samples are drawn from their seeds.*\(1 there, "
                                        rf"{S.SAMPLER} now\); use a new --out"):
        generate(12, out, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)
    assert shard_digests(out) == before
    # Asked for no more than it holds, it is read and left as it is (a `make demo` folder of before).
    report = generate(8, out, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)
    assert report["made_now"] == 0 and shard_digests(out) == before
    assert "sampler" not in json.loads((out / S.MANIFEST).read_text())
    # With a damaged shard it is refused before anything is touched: the shard was removed first,
    # its samples could not be made again the old way, and the manifest still listed it.
    shard = sorted(out.glob("*.mcap"))[0]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    before = shard_digests(out)
    for n, why in ((8, rf"shard {shard.name} is missing or damaged"), (12, r"\(1 there, \d+ now\)")):
        with pytest.raises(UserError, match=rf"different sampler .*{why}"):
            generate(n, out, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)
        assert shard_digests(out) == before


def test_a_scene_whose_boxes_or_images_changed_since_the_dataset_began_is_not_mixed_in(tmp_path):
    """Resuming after boxes.json was edited (or an image replaced) would put two versions of a
    scene in one dataset under one config hash; the scene is named and nothing is written."""
    import json as _json
    from dataengine.errors import UserError
    import cv2
    scenes = make_scenes(tmp_path / "rgbd", n=2)
    png = scenes / "scene1" / "depth.png"    # as metres in .npy: every such file of one resolution has one size
    np.save(scenes / "scene1" / "depth.npy", cv2.imread(str(png), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000)
    png.unlink()
    out = tmp_path / "data"
    generate(2, out, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)
    assert set(_json.loads((out / "manifest.json").read_text())["scene_digests"]) == {"rgbd/scene0", "rgbd/scene1"}
    before = shard_digests(out)
    generate(2, out, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)  # as it was: fine
    boxes = scenes / "scene1" / "boxes.json"
    original = boxes.read_text()
    doc = _json.loads(original)
    boxes.write_text(_json.dumps(doc))   # the same boxes written another way: still the same scene
    generate(2, out, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)
    doc["candidates"][0]["box"][0] += 4
    boxes.write_text(_json.dumps(doc))
    with pytest.raises(UserError, match=r"data: holds a dataset made from other versions of its scenes' files: the "
                                        r"candidates file or an image of scene rgbd/scene1 changed since; use a new --out"):
        generate(4, out, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)
    assert shard_digests(out) == before
    boxes.write_text(original)
    color = (scenes / "scene0" / "color.png").read_bytes()
    (scenes / "scene0" / "color.png").write_bytes(color + b"\0")
    with pytest.raises(UserError, match=r"scene rgbd/scene0 changed since"):
        generate(4, out, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)
    (scenes / "scene0" / "color.png").write_bytes(color)
    # Another depth image of the same size is seen too.
    depth = np.load(scenes / "scene1" / "depth.npy")
    depth[depth.shape[0] // 2, depth.shape[1] // 2] += 0.01
    np.save(scenes / "scene1" / "depth.npy", depth)
    with pytest.raises(UserError, match=r"scene rgbd/scene1 changed since"):
        generate(4, out, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)
    assert shard_digests(out) == before


def test_a_hand_asset_file_changed_since_is_refused_and_a_relative_spelling_of_before_resumes(tmp_path, monkeypatch):
    """The config names the asset by path: another hand copied over the file was mixed in. And a
    dataset made before a config's relative hand.asset was stored absolute resumes."""
    import dataclasses
    import shutil
    from dataengine.errors import UserError
    hands = shared_path("hands", "webxr_generic_hand")
    monkeypatch.chdir(tmp_path)
    shutil.copy(hands / "right.glb", "hand.glb")
    Path("gen.yaml").write_text("hand: {asset: hand.glb}\nrender: {video: false}\nsamples_per_scene_block: 2\n")
    cfg = load_config("gen.yaml", sim_scenes=1)
    assert cfg.hand.asset == str(tmp_path / "hand.glb")
    as_before = dataclasses.replace(cfg, hand=dataclasses.replace(cfg.hand, asset="hand.glb"))
    generate(1, "ds", workers=1, seed=2, config=as_before, progress=False)
    generate(2, "ds", workers=1, seed=2, config=cfg, progress=False)
    ds = Dataset("ds")
    assert len(ds) == 2 and {ds.label(i)["config_hash"] for i in range(2)} == {as_before.hash()}
    ds.close()
    shutil.copy(hands / "left.glb", "hand.glb")
    with pytest.raises(UserError, match=r"ds: holds a dataset made with another version of the hand asset "
                                        r"hand.glb: its file changed since; use a new --out"):
        generate(3, "ds", workers=1, seed=2, config=cfg, progress=False)


def test_scenes_that_host_no_gesture_stop_the_run_with_the_reason(scenes, tmp_path, monkeypatch):
    """Every draw failing must end in one line that says why, counted by kind (no numbers), not
    an endless loop."""
    import dataengine.generation as generation
    from dataengine.errors import UserError
    from dataengine.worker import Engine
    monkeypatch.setattr(generation, "GIVE_UP_AFTER", 6)
    monkeypatch.setattr(Engine, "_plan", lambda self, prep, points, rng, near: (None, "pose"))
    with pytest.raises(UserError, match=r"last 6 sample indices gave no sample \(no valid gesture \(targets or "
                                        r"hand placement\) within the retries \(6\); from scene\(s\) "
                                        r"rgbd\d*/scene\d \(2\), rgbd\d*/scene\d \(2\), rgbd\d*/scene\d \(2\)\)"):
        generate(4, tmp_path, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)
    assert not list(tmp_path.glob("*.mcap")), "no shard may be left that looks valid"


def test_the_report_names_the_scene_whose_samples_were_skipped(scenes, tmp_path, monkeypatch):
    """Among good scenes, one that cannot host a gesture: the summary said "17 sample indices
    gave no sample" and named no scene."""
    from dataengine.generation import from_scenes
    from dataengine.worker import Engine
    plan = Engine._plan
    bad = sorted(p.name for p in scenes.iterdir())[1]
    monkeypatch.setattr(Engine, "_plan", lambda self, prep, points, rng, near: (None, "pose")
                        if prep.scene.scene_id.endswith("/" + bad) else plan(self, prep, points, rng, near))
    report = generate(6, tmp_path, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)
    assert report["samples"] == 6 and report["failures"] > 0
    (sid, count), = report["failure_scenes"].items()
    assert sid.endswith("/" + bad) and count == report["failures"]
    assert from_scenes(report) == f"; from scene(s) {sid} ({count})"
    assert json.loads((tmp_path / "manifest.json").read_text())["failure_scenes"] == {sid: count}
    # A dataset begun before scenes were counted: its earlier failures are not among them.
    assert from_scenes({"failures": count + 4, "failure_scenes": {sid: count}}) == \
        f"; {count} of them counted by scene, from scene(s) {sid} ({count})"


def _with_a_folder_for_a_shard(out: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A copy of the dataset whose first listed shard is a folder: (the copy, that folder)."""
    import shutil
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    shard = sorted(copy.glob("*.mcap"))[0]
    shard.unlink()
    shard.mkdir()
    return copy, shard


def test_a_resumed_run_whose_listed_shard_is_a_folder_says_so(dataset, scenes, tmp_path):
    """It raised IsADirectoryError from unlink (review of this change)."""
    from dataengine.errors import UserError
    copy, shard = _with_a_folder_for_a_shard(dataset[0], tmp_path)
    with pytest.raises(UserError, match=f"{shard}: listed in the manifest as a shard, but not a file; move it away"):
        generate(8, copy, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)
    assert shard.is_dir()


def _depth_in_sim_object(obj: dict, points: np.ndarray) -> np.ndarray:
    """How far (metres) each world point is inside a built-in scene's object, from its true shape
    (a block, or a cup's or plate's closed frustum, rim up); negative outside."""
    w, x, y, z = obj["pose"]["quat"]
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    local = (points - np.array(obj["pose"]["pos"])) @ R
    size = obj["size"]
    if obj["kind"] == "block":
        return np.min(np.array([size["x"], size["y"], size["z"]]) / 2 - np.abs(local), axis=1)
    h, rim, base = size["height"], size["radius"], size["base_radius"]
    radius = base + (rim - base) * np.clip((local[:, 2] + h / 2) / h, 0, 1)
    return np.minimum(h / 2 - np.abs(local[:, 2]), radius - np.hypot(local[:, 0], local[:, 1]))


def test_an_odd_sized_scene_s_boxes_are_cut_with_its_last_column():
    """H.264 drops an odd last column and row; a box to x1 = 481 of 481 stayed in labels that said
    the image was 480 wide, which the reader then refused (a review of the reader's box check)."""
    from dataengine.worker import _even_sized
    from schemas.scene import Candidate
    scene = table_scene(481, 271)
    scene.candidates.append(Candidate("red block", (442.0, 146.0, 481.0, 178.0), OBJECT, 1.0, None))
    scene.candidates.append(Candidate("blue block", (480.0, 10.0, 481.0, 20.0), OBJECT, 1.0, None))  # the last column alone
    even = _even_sized(scene)
    assert (even.intrinsics.width, even.intrinsics.height) == (480, 270)
    assert [c.box for c in even.candidates[-1:]] == [(442.0, 146.0, 480.0, 178.0)]
    assert len(even.candidates) == len(scene.candidates) - 1
    assert all(c.box[2] <= 480 and c.box[3] <= 270 for c in even.candidates)


def test_no_gesture_takes_the_hand_into_an_object():
    """Samples of dataset seed 3 on built-in scenes whose hands went into an object before the
    engine checked for it (a joint 8.8 to 19.4 mm inside a cup or block, by the objects' true
    shapes in the scene's metadata): each is now drawn with its hand outside every object, but for
    the 5 mm margin within which depth alone cannot tell behind from inside (README)."""
    from dataengine.generation import SimSceneRef, load_source
    from dataengine.worker import Engine, SampleFailure, sample_seed
    engine = Engine(load_config(None, render={"video": False}))
    made = 0
    try:
        for j, indices in ((1, (22,)), (6, (22,)), (8, (8, 10, 25))):
            scene = load_source(SimSceneRef(j))
            R, t = np.array(scene.meta["camera_pose"]["rotation"]), np.array(scene.meta["camera_pose"]["position"])
            for i in indices:
                try:
                    s = engine.make_sample(scene, i, sample_seed(3, i))
                except SampleFailure:
                    continue
                made += 1
                world = s.landmarks_cam.astype(np.float64).reshape(-1, 3) @ R.T + t
                deepest = max(float(_depth_in_sim_object(o, world).max()) for o in scene.meta["objects"])
                assert deepest <= engine.cfg.render.occlusion_margin, (j, i, deepest)
    finally:
        engine.close()
    assert made >= 4


def test_the_person_stands_back_far_enough_that_the_elbow_is_before_the_eye():
    """The person was placed from the first target alone: pointing at a nearer one, the wrist came
    as close as 4 cm to the eye (the pointing rays' origin), with the 30 cm forearm drawn behind
    it, in 29 % of keyframes on built-in scenes. The drawn arm's end now lies ELBOW_AHEAD in front
    of the eye along the sight line, so the wrist is a forearm and more from it. Nor does the
    fingertip pause farther from the eye than the arm reaches (it did in 78 % of keyframes, up to
    1.15 m), while the sight point stands back."""
    from dataengine.generation import SimSceneRef, load_source
    from dataengine.hand import FOREARM_LEN, LM
    from dataengine.worker import Engine, SampleFailure, sample_seed
    engine = Engine(load_config(None, render={"video": False}, tasks=("grab_and_move", "grab_sequence")))
    reach, far = [], 0
    try:
        for j in range(4):
            scene = load_source(SimSceneRef(j))
            for i in range(5):
                try:
                    s = engine.make_sample(scene, i, sample_seed(1, 10 * j + i))
                except SampleFailure:
                    continue
                origin = np.array(s.label["pointing"]["origin"])
                reach += [float(np.linalg.norm(s.landmarks_cam[k, 0] - origin)) for k in range(len(s.landmarks_cam))]
                arm = engine.cfg.motion.max_reach * s.label["hand"]["shape"]["scale"]
                tips = [float(np.linalg.norm(s.landmarks_cam[a, LM.INDEX_TIP] - origin)) for a, _ in s.label["pauses"]]
                assert max(tips) <= arm + 1e-3, (tips, arm)    # float32 landmarks, a rounded scale
                far += max(tips) > arm - 0.01
    finally:
        engine.close()
    assert len(reach) > 500 and min(reach) > FOREARM_LEN, min(reach)
    assert far >= 2, far     # the bound is reached: some targets are beyond an arm's reach


def test_a_hand_whose_reach_leaves_no_room_for_an_approach_names_the_settings():
    """hand.scale 0.5 with motion.max_reach 0.7 planned approaches of no length (a hand standing
    still, written without a word), and 0.33 at the default reach gave no gesture after 500
    indices, naming no setting."""
    from dataengine.generation import SimSceneRef, load_source
    from dataengine.worker import Engine, SampleFailure, sample_seed
    scene = load_source(SimSceneRef(0))
    for cfg in ({"hand": {"scale": (0.5, 0.5)}, "motion": {"max_reach": 0.7}}, {"hand": {"scale": (0.33, 0.33)}}):
        engine = Engine(load_config(None, render={"video": False}, **cfg))
        try:
            with pytest.raises(SampleFailure, match=r"an arm's reach of 0\.\d+ m \(motion.max_reach x hand scale") as e:
                engine.make_sample(scene, 0, sample_seed(0, 0))
            assert "raise motion.max_reach or the smallest hand.scale" in e.value.kind
        finally:
            engine.close()
    from dataengine.hand import LM
    engine = Engine(load_config(None, render={"video": False}, hand={"scale": (0.7, 0.7)}))
    try:
        s = engine.make_sample(scene, 0, sample_seed(0, 0))      # room enough: about 0.08 m
        tip = s.landmarks_cam[:, LM.INDEX_TIP]
        assert np.linalg.norm(tip[s.label["pauses"][0][0]] - tip[0]) > 0.03
    finally:
        engine.close()


def test_a_camera_that_always_sees_the_arm_end_says_so(scenes, tmp_path, monkeypatch):
    import dataengine.generation as generation
    from dataengine.errors import UserError
    from dataengine.worker import Engine
    monkeypatch.setattr(generation, "GIVE_UP_AFTER", 4)
    monkeypatch.setattr(Engine, "_arm_end_in_view", lambda self, prep, end=None: True)
    with pytest.raises(UserError, match=r"most refused because the drawn arm's end \(at the elbow\) would be in view"):
        generate(4, tmp_path, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)


def test_a_scene_that_stops_loading_during_the_run_is_named_in_the_summary(scenes, tmp_path, monkeypatch):
    """Scenes are read before the run; one whose files break afterwards is counted under its own
    name and reason, so the user knows which folder to look at."""
    import dataengine.generation as generation
    from dataengine.errors import SceneError, UserError

    def broken(ref):
        raise SceneError("color.png: cannot be decoded")
    monkeypatch.setattr(generation, "GIVE_UP_AFTER", 4)
    monkeypatch.setattr(generation, "_load_cached", broken)
    with pytest.raises(UserError, match=r"\(scene \S+/scene\d could not be loaded: color.png: cannot be decoded \(\d\)"):
        generate(4, tmp_path, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)


def test_resume_after_a_killed_run_gives_the_clean_result(scenes, tmp_path):
    n = 16
    shard = {"val_fraction": 0.34, "max_bytes": 200_000}  # several small shards: some close before the kill
    clean = tmp_path / "clean"
    generate(n, clean, scenes=scenes, workers=1, seed=5, config=small_config(**shard), progress=False)
    killed = tmp_path / "killed"
    code = (f"import sys; sys.path.insert(0, {str(ROOT)!r}); sys.path.insert(0, {str(ROOT / 'tests')!r})\n"
            "from test_generate import small_config\nfrom dataengine.generation import generate\n"
            f"generate({n}, {str(killed)!r}, scenes={str(scenes)!r}, workers=1, seed=5, "
            f"config=small_config(**{shard!r}), progress=False)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": str(ROOT)})
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        m = killed / "manifest.json"
        if m.exists() and json.loads(m.read_text())["shards"] and list(killed.glob("*.partial")):
            break
        time.sleep(0.01)
    assert proc.poll() is None, "the run finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert list(killed.glob("*.partial"))   # it died with a shard half-written
    report = generate(n, killed, scenes=scenes, workers=1, seed=5, config=small_config(**shard), progress=False)
    assert report["samples"] == n
    assert not list(killed.glob("*.partial"))
    assert shard_digests(killed) == shard_digests(clean)
    assert check(killed) == []


def _flip(path: Path, at: int, n: int = 16) -> None:
    """Change n bytes from `at` on, keeping the file's size."""
    data = bytearray(path.read_bytes())
    data[at:at + n] = bytes(b ^ 0x5A for b in data[at:at + n])
    path.write_bytes(bytes(data))


def _chunk_middle(path: Path) -> int:
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    return chunk.chunk_start_offset + chunk.chunk_length // 2


def test_resume_redoes_a_shard_whose_bytes_changed_and_size_did_not(scenes, dataset, tmp_path, caplog):
    """Opening a shard reads only its summary, so a resumed run kept a shard with bytes changed
    inside a chunk (same size) and the dataset failed `inspect --check` from then on."""
    import shutil
    out, _ = dataset
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    shard = sorted(copy.glob("train-*.mcap"))[0]
    _flip(shard, _chunk_middle(shard))
    assert check(copy)      # damaged, and check says so
    with caplog.at_level("WARNING"):
        report = generate(8, copy, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)
    assert report["samples"] == 8
    assert f"shard {shard.name} is missing or damaged (its data section's CRC does not match" in caplog.text, caplog.text
    assert shard_digests(copy) == shard_digests(out)
    assert check(copy) == []


def samples_of(folder: Path) -> dict:
    """Each sample's label (less where and when it sits in its shard) and video, by index."""
    ds = Dataset(folder)
    out = {}
    for i in range(len(ds)):
        s = ds[i]
        label = {k: v for k, v in s.label.items() if k not in ("start_ns", "end_ns")}
        out[s.label["sample_index"]] = (json.dumps(label, sort_keys=True), b"".join(p for _, p in s.video))
    ds.close()
    return out


def test_a_damaged_shard_is_made_again_when_n_asks_for_fewer_than_are_there(scenes, dataset, tmp_path, caplog):
    """The run warned that the shard's samples would be made again, then said "already holds 6
    samples (asked for 4); nothing to do" and marked the dataset complete with their gap."""
    import shutil
    out, _ = dataset
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    shard = sorted(copy.glob("train-*.mcap"))[0]
    _flip(shard, _chunk_middle(shard))
    with caplog.at_level("WARNING"):
        generate(4, copy, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)
    assert "more than the 4 asked for, but" in caplog.text and "are missing: making them again, for 8" in caplog.text
    assert check(copy) == [] and samples_of(copy) == samples_of(out)


def test_samples_a_manifest_lost_the_entry_of_are_made_again_not_skipped(scenes, dataset, tmp_path):
    """The manifest's resume_from was trusted: with a shard's entry gone (and the shard removed as
    a stray) its indices were never made again, and as many past the end were made instead."""
    import shutil
    out, _ = dataset
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    m = json.loads((copy / "manifest.json").read_text())
    first = min(m["shards"], key=lambda sh: min(sh["samples"]))
    m["shards"].remove(first)
    m["complete"] = False
    (copy / "manifest.json").write_text(json.dumps(m))
    generate(8, copy, scenes=scenes, workers=1, seed=3, config=small_config(), progress=False)
    assert check(copy) == [] and samples_of(copy) == samples_of(out)


def test_shards_without_a_manifest_are_refused_not_overwritten(scenes, dataset, tmp_path):
    """With its manifest deleted, a dataset's folder was taken for an empty one: its first shard
    was overwritten by another seed's samples and the others left as strays."""
    import shutil
    out, _ = dataset
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "manifest.json").unlink()
    before = shard_digests(copy)
    with pytest.raises(UserError, match=rf"^{copy}: holds {len(before)} shard\(s\) \(.*\) but no manifest.json, so no "
                                        r"dataset to resume; move them away \(or put the manifest back\), or use a new "
                                        r"--out$"):
        generate(2, copy, scenes=scenes, workers=1, seed=8, config=small_config(), progress=False)
    assert shard_digests(copy) == before


def test_a_run_without_a_hand_asset_does_not_import_trimesh():
    """trimesh wraps its imports in `except BaseException`, which swallowed a Ctrl-C sent while
    the run started: the run went on to the end and exited 0."""
    code = ("import sys, tempfile, pathlib; from dataengine.config import load_config; "
            "from dataengine.generation import _Run; "
            "_Run(pathlib.Path(tempfile.mkdtemp()), load_config(None), 0, [], None, 1); "
            "print('trimesh' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=Path(__file__).parents[1],
                         env={**os.environ, "MUJOCO_GL": "egl"})
    assert out.stdout.strip() == "False", out.stderr


def test_crc_problem_finds_a_changed_byte_in_the_data_or_the_summary(dataset, tmp_path):
    import shutil
    import struct
    from dataengine.shards import crc_problem
    out, _ = dataset
    shard = sorted(out.glob("*.mcap"))[0]
    assert crc_problem(shard) is None

    def damaged(name, at, n=1):
        copy = tmp_path / name
        shutil.copy(shard, copy)
        _flip(copy, at, n)
        return copy
    assert "data section's CRC does not match" in crc_problem(damaged("data.mcap", _chunk_middle(shard)))
    size = shard.stat().st_size
    summary_start = struct.unpack("<Q", shard.read_bytes()[size - 8 - 20:size - 8 - 12])[0]
    assert "summary's CRC does not match" in crc_problem(damaged("summary.mcap", (summary_start + size) // 2))
    assert "outside the file" in crc_problem(damaged("footer.mcap", size - 8 - 20 + 7))
    assert crc_problem(tmp_path / "absent.mcap").startswith("cannot be read")
    # A writer that computed no data-section CRC (0 in DataEnd, as in shards written before)
    # leaves nothing to compare the data with; the summary is still checked.
    old = tmp_path / "old.mcap"
    data = bytearray(shard.read_bytes())
    assert data[summary_start - 13] == 0x0F       # the DataEnd record ends where the summary starts
    data[summary_start - 4:summary_start] = bytes(4)
    old.write_bytes(bytes(data))
    _flip(old, _chunk_middle(old), n=1)
    assert crc_problem(old) is None


@pytest.mark.parametrize("cut_at_read", [1, 2, 3])
def test_a_shard_that_shrinks_while_its_crcs_are_read_says_so(dataset, tmp_path, cut_at_read):
    """Cut while its footer, its DataEnd record or its data is read: a reason, never a struct.error
    (a traceback from resume or check), and not "bytes changed" for a file that changed size."""
    import shutil
    from dataengine.shards import _crc_problem
    out, _ = dataset
    copy = tmp_path / "shrinking.mcap"
    shutil.copy(sorted(out.glob("*.mcap"))[0], copy)

    class Shrinking(io.FileIO):
        reads = 0

        def read(self, n=-1):
            self.reads += 1
            if self.reads == cut_at_read:
                os.truncate(self.name, 100)
            return super().read(n)
    with Shrinking(copy) as f:
        assert _crc_problem(f) == "changed size while being read"


def _samples_by_index(out: Path) -> dict:
    ds = Dataset(out)
    try:
        samples = [ds[i] for i in range(len(ds))]
    finally:
        ds.close()
    # A sample's time range is its place in its shard, which depends on where shards were closed.
    return {s.label["sample_index"]: (json.dumps({k: v for k, v in s.label.items() if k not in ("start_ns", "end_ns")},
                                                 sort_keys=True),
                                      hashlib.sha256(b"".join(j for _, j in s.keyframes)).hexdigest())
            for s in samples}


def test_ctrl_c_closes_the_shards_and_says_how_many_samples_are_kept(scenes, tmp_path):
    """The first Ctrl-C stops after the samples in hand and closes the open shards: what the
    message counts is on disk, whole, and the same command then finishes the same dataset."""
    n = 32                                  # enough that the run is still going when interrupted
    cfg = tmp_path / "gen.yaml"
    cfg.write_text("samples_per_scene_block: 2\nshard: {val_fraction: 0.34}\nrender: {video: false}\n")
    out = tmp_path / "stopped"
    code, err = interrupt_cli("gesdata", ["generate", "--n", n, "--out", out, "--scenes", scenes, "--seed", 5,
                                          "--workers", 2, "--config", cfg, "--quiet"],
                              ready=lambda: list(out.glob("*.partial")))
    assert code == 2 and "Traceback" not in err, err
    kept = int(re.search(r"interrupted; (\d+) samples? (?:is|are) on disk", err).group(1))
    manifest = json.loads((out / "manifest.json").read_text())
    assert kept > 0 and kept == sum(sh["count"] for sh in manifest["shards"]) and not manifest["complete"]
    # What is on disk is sound; the check says only that the run did not finish.
    assert not list(out.glob("*.partial")) and [p.split(": ", 1)[1][:10] for p in check(out)] == ["incomplete"]
    stopped = _samples_by_index(out)
    config = load_config(cfg)
    report = generate(n, out, scenes=scenes, workers=1, seed=5, config=config, progress=False)
    assert report["samples"] == n and check(out) == []
    clean = tmp_path / "clean"
    generate(n, clean, scenes=scenes, workers=1, seed=5, config=config, progress=False)
    resumed, expected = _samples_by_index(out), _samples_by_index(clean)
    assert resumed == expected and all(stopped[i] == expected[i] for i in stopped)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="worker lifetimes are checked through /proc")
@pytest.mark.parametrize("sig, group", [(signal.SIGTERM, False), (signal.SIGTERM, True), (signal.SIGKILL, False)])
def test_a_stopped_or_killed_run_leaves_no_worker_running(scenes, tmp_path, sig, group):
    """SIGTERM (kill, timeout, a scheduler) closes the shards as Ctrl-C does; after SIGKILL (or the
    OOM killer) the workers die with the parent. Both were left running as orphans (~550 MB each).
    A SIGTERM to the whole group, as `timeout` and schedulers send it, killed the workers too, and
    the run said a worker had died, "killed, or out of memory?" (a README walkthrough)."""
    from cli_process import alive
    cfg = tmp_path / "gen.yaml"
    cfg.write_text("samples_per_scene_block: 2\nshard: {val_fraction: 0.34}\nrender: {video: false}\n")
    out = tmp_path / "out"
    workers: list[int] = []
    code, err = interrupt_cli("gesdata", ["generate", "--n", 32, "--out", out, "--scenes", scenes, "--seed", 5,
                                          "--workers", 2, "--config", cfg, "--quiet"],
                              ready=lambda: list(out.glob("*.partial")), sig=sig, seen=workers, group=group)
    assert len(workers) == 2, workers
    if sig == signal.SIGTERM:
        assert code == 2 and "stopped by SIGTERM: closing the shards" in err and "interrupted; " in err, err
        assert "a worker process died" not in err and "Traceback" not in err, err
        assert not list(out.glob("*.partial"))
    else:
        assert code == -signal.SIGKILL
    deadline = time.time() + 20
    while time.time() < deadline and any(alive(p) for p in workers):
        time.sleep(0.1)
    assert not any(alive(p) for p in workers), [p for p in workers if alive(p)]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="worker processes are found through /proc")
def test_a_worker_that_dies_ends_the_run_with_its_shards_closed(scenes, tmp_path):
    """One worker killed (the OOM killer's way): the pool ends the others, and the run closes what
    it has and says so. When workers ignored SIGTERM, the pool's shutdown waited on them forever."""
    from cli_process import _command, _env, children, pool_workers
    cfg = tmp_path / "gen.yaml"
    cfg.write_text("samples_per_scene_block: 2\nshard: {val_fraction: 0.34}\nrender: {video: false}\n")
    out = tmp_path / "out"
    # Far more samples than are made before the kill: a short run could end first on a busy machine.
    args = ["generate", "--n", 2000, "--out", out, "--scenes", scenes, "--seed", 5, "--workers", 2, "--config", cfg,
            "--quiet"]
    proc = subprocess.Popen(_command("gesdata", args), stderr=subprocess.PIPE, text=True, env=_env())
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None and not list(out.glob("*.partial")):
            time.sleep(0.02)
        workers = pool_workers(children(proc.pid))
        assert proc.poll() is None and len(workers) == 2, workers
        os.kill(workers[0], signal.SIGKILL)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 2 and "Traceback" not in err, err
    assert "a worker process died: killed, or out of memory?" in err and re.search(r"samples? (is|are) on disk", err), err
    assert not list(out.glob("*.partial"))
    manifest = json.loads((out / "manifest.json").read_text())
    assert not manifest["complete"] and check(out) and all("incomplete" in p for p in check(out))


def test_a_script_without_a_main_guard_is_told_why_its_workers_ended(scenes, tmp_path):
    """Spawned workers import the calling script again; one that calls generate() at import time
    kills them before they start. The run says so instead of blaming the OOM killer."""
    from cli_process import _env
    script = tmp_path / "make_data.py"
    script.write_text("import dataengine\n"
                      f"dataengine.generate(4, {str(tmp_path / 'out')!r}, scenes={str(scenes)!r}, workers=2)\n")
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=180, env=_env())
    last = res.stderr.strip().splitlines()[-1]
    assert res.returncode != 0 and "ended while starting" in last, res.stderr
    assert 'if __name__ == "__main__":' in last and "out of memory" not in last, last
    assert not list((tmp_path / "out").glob("*.mcap"))


def test_a_second_run_into_the_same_folder_is_refused(scenes, tmp_path):
    from dataengine.errors import UserError
    from dataengine.generation import _only_run_in
    with _only_run_in(tmp_path):
        # Twice: a refused run removed the lock of the run still holding it, and the next got in.
        for _ in range(2):
            with pytest.raises(UserError, match="another gesdata generate is writing here"):
                generate(1, tmp_path, scenes=scenes, workers=1, config=small_config(), progress=False)
            assert os.listdir(tmp_path) == [".gesdata.lock"]
    assert not (tmp_path / "manifest.json").exists()
    assert not os.listdir(tmp_path)        # the holder, having written nothing, leaves nothing


def test_a_failure_redone_after_a_damaged_shard_is_counted_once(scenes, tmp_path, monkeypatch):
    """A damaged shard sends the run back to its first sample; an index that failed after that
    point fails again on the way, and was counted twice (manifest failures 2 for 1)."""
    from dataengine.worker import Engine, SampleFailure
    make = Engine.make_sample

    def failing(self, scene, index, seed, split="train"):
        if index == 5:
            raise SampleFailure(f"index {index} fails", kind="a test failure")
        return make(self, scene, index, seed, split)
    monkeypatch.setattr(Engine, "make_sample", failing)
    cfg = small_config(val_fraction=0.0, max_bytes=150_000)
    out = tmp_path / "out"
    generate(10, out, scenes=scenes, workers=1, seed=5, config=cfg, progress=False)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["failure_reasons"]["a test failure"] == 1
    first = min(manifest["shards"], key=lambda sh: min(sh["samples"]))
    assert min(first["samples"]) < 5, manifest["shards"]
    path = out / first["file"]
    path.write_bytes(path.read_bytes()[:1000])
    # Two more samples than before: the run goes back to 0, past the failures, to new indices.
    report = generate(12, out, scenes=scenes, workers=1, seed=5, config=cfg, progress=False)
    assert report["samples"] == 12
    assert report["failures"] == manifest["failures"] and report["failure_reasons"] == manifest["failure_reasons"]
    assert check(out) == []
    # Damaged again and redone at the same n, then extended: each sample is made once. Samples on
    # disk were made again and thrown away on the way back from the damaged shard, and by every
    # later run (the redoing run ended at the damaged shard's last sample: its resume point).
    made = []
    monkeypatch.setattr(Engine, "make_sample", lambda self, scene, index, *a, **k: made.append(index) or
                        failing(self, scene, index, *a, **k))
    on_disk = {i for sh in json.loads((out / "manifest.json").read_text())["shards"] for i in sh["samples"]}
    path.write_bytes(path.read_bytes()[:1000])
    generate(12, out, scenes=scenes, workers=1, seed=5, config=cfg, progress=False)
    assert sorted(made) == sorted(first["samples"]), (made, first)
    made.clear()
    generate(13, out, scenes=scenes, workers=1, seed=5, config=cfg, progress=False)
    assert made and not set(made) & on_disk and len(made) == len(set(made)), (made, on_disk)
    assert check(out) == []


def test_check_finds_a_manifest_that_lists_a_sample_twice_or_miscounts(dataset, tmp_path):
    """Two datasets merged by hand, or a count edited: the samples decode, but the dataset is not
    what its manifest says (check passed 12 samples for what were 10, indices 0 and 1 twice)."""
    import shutil
    out, _ = dataset
    assert check(out) == []

    def edited(name, edit):
        copy = tmp_path / name
        shutil.copytree(out, copy)
        m = json.loads((copy / "manifest.json").read_text())
        edit(copy, m)
        (copy / "manifest.json").write_text(json.dumps(m))
        return check(copy)

    def duplicate(copy, m):
        sh = dict(m["shards"][0], file="train-00099.mcap")
        shutil.copy(copy / m["shards"][0]["file"], copy / sh["file"])
        m["shards"].append(sh)
    # Listed twice, a sample was also counted, scored and trained on twice: every reader refuses it.
    first = json.loads((out / "manifest.json").read_text())["shards"][0]
    with pytest.raises(UserError, match=rf"twice/manifest.json: not a gesdata manifest \(sample {min(first['samples'])} "
                                        rf"is listed twice \(in {first['file']} and train-00099.mcap\)\)$"):
        edited("twice", duplicate)

    def shard_twice(copy, m):
        m["shards"].append(dict(m["shards"][0]))
    with pytest.raises(UserError, match=rf"not a gesdata manifest \(shard {first['file']} is listed twice\)$"):
        edited("shard-twice", shard_twice)
    problems = edited("count", lambda copy, m: m["shards"][0].update(count=7))
    assert any(f"the manifest says 7 samples and lists {first['count']}" in p for p in problems), problems
    problems = edited("split", lambda copy, m: m["splits"]["train"].update(samples=99))
    assert any("the manifest's train split says {'samples': 99" in p for p in problems), problems


def test_check_says_a_listed_shard_that_is_a_folder_is_not_a_file(dataset, tmp_path):
    """It said '4096 bytes, manifest says 470929 (truncated?)'."""
    copy, shard = _with_a_folder_for_a_shard(dataset[0], tmp_path)
    problems = check(copy)
    assert f"{shard}: listed in the manifest as a shard, but not a file" in problems, problems
    assert not any("truncated" in p for p in problems), problems


def test_check_finds_a_truncated_shard(dataset, tmp_path):
    out, _ = dataset
    shard = sorted(out.glob("*.mcap"))[0]
    broken = tmp_path / shard.name
    data = shard.read_bytes()
    broken.write_bytes(data[: len(data) // 2])
    problems = check(broken)
    assert len(problems) == 1 and "truncated" in problems[0] and str(broken) in problems[0]


def test_check_finds_a_shard_corrupted_inside_a_chunk(dataset, tmp_path):
    """Bytes changed inside a chunk (size and indexes intact) fail the file's data-section CRC and
    the chunk's: the samples are named."""
    from mcap.reader import make_reader
    out, _ = dataset
    shard = sorted(out.glob("*.mcap"))[0]
    with open(shard, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    data = bytearray(shard.read_bytes())
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle:middle + 64] = bytes(b ^ 0x5A for b in data[middle:middle + 64])
    broken = tmp_path / shard.name
    broken.write_bytes(bytes(data))
    problems = check(broken)
    assert problems[0] == f"{broken}: its data section's CRC does not match: bytes changed since it was written"
    assert problems[1:] and all("cannot be read" in p and str(broken) in p for p in problems[1:]), problems


def _blockiness(img: np.ndarray) -> float:
    """Mean grey step across the 8-pixel block edges of an image over the mean step elsewhere."""
    grey = img.astype(np.float32).mean(axis=2)
    steps = [np.abs(np.diff(grey, axis=a)).mean(axis=1 - a) for a in (1, 0)]
    edge = np.concatenate([d[7::8] for d in steps])
    inner = np.concatenate([np.delete(d, np.s_[7::8]) for d in steps])
    return float(edge.mean() / inner.mean())


def test_the_hand_in_a_jpeg_scene_is_compressed_as_the_scene_was(scenes, tmp_path):
    """Over a quality-25 JPEG scene the hand gets the scene's blocking; without matching it stays
    clean. The keyframes are compared with the same hand, gesture and everything else."""
    import shutil

    import cv2
    from dataengine.generation import load_source
    from dataengine.scenes import discover
    from dataengine.worker import Engine, sample_seed
    folder = tmp_path / "jpeg" / "s0"
    folder.parent.mkdir()
    shutil.copytree(scenes / "scene0", folder)
    colour = cv2.imread(str(folder / "color.png"))
    cv2.imwrite(str(folder / "color.jpg"), colour, [cv2.IMWRITE_JPEG_QUALITY, 25])
    (folder / "color.png").unlink()
    refs, _ = discover(folder.parent)
    scene = load_source(refs[0])
    assert scene.meta["jpeg"] == {"quality": 25, "subsampling": "4:2:0"}
    images = {}
    for match in (True, False):
        cfg = load_config(None, render={"video": False, "match_compression": match, "keyframe_jpeg_quality": 100})
        engine = Engine(cfg)
        try:
            sample = engine.make_sample(scene, 0, sample_seed(0, 0))
        finally:
            engine.close()
        images[match] = sample.keyframe_images()[0]
        uv = sample.landmarks_px[sample.keyframes[0][0]]
    x0, y0 = np.floor(uv.min(axis=0)).astype(int) // 8 * 8
    x1, y1 = np.ceil(uv.max(axis=0)).astype(int)
    hand = (slice(max(y0, 0), y1), slice(max(x0, 0), x1))
    # What the camera would have made of the clean composite: the whole frame at quality 25.
    ok, buf = cv2.imencode(".jpg", images[False], [cv2.IMWRITE_JPEG_QUALITY, 25])
    camera = _blockiness(cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)[hand])
    matched, clean = _blockiness(images[True][hand]), _blockiness(images[False][hand])
    assert matched > 1.3 * clean and abs(matched - camera) < 0.15 * camera, (matched, clean, camera)


def test_the_hand_on_a_greyscale_scene_is_grey(scenes, tmp_path):
    """A grey image got a skin-toned hand (and colour noise): a cue no real picture has."""
    import shutil

    import cv2
    from dataengine.generation import load_source
    from dataengine.scenes import discover
    from dataengine.worker import Engine, sample_seed
    folder = tmp_path / "grey" / "s0"
    shutil.copytree(scenes / "scene0", folder)
    cv2.imwrite(str(folder / "color.png"), cv2.imread(str(folder / "color.png"), cv2.IMREAD_GRAYSCALE))
    refs, _ = discover(folder.parent)
    engine = Engine(load_config(None))
    try:
        sample = engine.make_sample(load_source(refs[0]), 0, sample_seed(0, 0))
    finally:
        engine.close()
    from dataengine.video import decode_h264
    frames = decode_h264([p for _, p in sample.video])
    moving = [frames[k] for k in range(len(frames)) if k == 0 or not np.array_equal(frames[k], frames[k - 1])]
    assert len(moving) > 5
    for img in moving + sample.keyframe_images():
        spread = img.astype(int).max(axis=2) - img.astype(int).min(axis=2)
        assert spread.max() <= 3, spread.max()    # grey, but for the codecs' chroma rounding


def test_a_task_no_scene_fits_is_said_to_be_missing(scenes, tmp_path, caplog):
    """With point_targets [50, 60] point vanished from the dataset without a word (audit)."""
    import logging
    cfg = load_config(None, samples_per_scene_block=2, tasks=("grab", "point"), target={"point_targets": (50, 60)})
    with caplog.at_level(logging.WARNING, logger="gesdata"):
        generate(2, tmp_path / "out", scenes=scenes, workers=1, seed=0, config=cfg, progress=False)
    said = [r.getMessage() for r in caplog.records if "fits none of the usable scenes" in r.getMessage()]
    assert len(said) == 1 and said[0].startswith("task point fits none") and "point needs 50 candidate(s)" in said[0]


def test_builtin_sim_scenes_generate(tmp_path):
    report = generate(2, tmp_path / "sim", workers=1, seed=0, config=load_config(None, sim_scenes=2), progress=False)
    assert report["samples"] == 2
    s = dataengine.read_sample(tmp_path / "sim", 0)
    assert s.label["scene_id"].startswith("sim-") and s.label["image"] == {"width": 1280, "height": 720}
    assert check(tmp_path / "sim") == []


def test_a_run_makes_no_more_samples_than_it_keeps(tmp_path, monkeypatch):
    # Scene blocks hold 16 samples by default; a 3-sample run makes 3, not the whole block.
    from dataengine.worker import Engine
    made = []
    make = Engine.make_sample
    monkeypatch.setattr(Engine, "make_sample", lambda self, scene, i, *a, **k: made.append(i) or make(self, scene, i, *a, **k))
    cfg = load_config(None, sim_scenes=2, render={"video": False})
    assert cfg.samples_per_scene_block > 3
    report = generate(3, tmp_path / "out", workers=1, seed=0, config=cfg, progress=False)
    assert report["samples"] == 3 and len(made) == 3 + report["failures"]
    assert made == sorted(made) and made[0] == 0


def test_no_video_mode_stores_keyframes_that_match_the_video(scenes, dataset, tmp_path):
    out, _ = dataset
    cfg = load_config(None, samples_per_scene_block=2, shard={"val_fraction": 0.34}, render={"video": False})
    lite = tmp_path / "lite"
    generate(4, lite, scenes=scenes, workers=1, seed=3, config=cfg, progress=False)
    assert check(lite) == []
    for i in range(4):
        a, b = dataengine.read_sample(lite, i), dataengine.read_sample(out, i)
        assert a.label["answer"] == b.label["answer"] and a.label["pauses"] == b.label["pauses"]
        assert not a.video and a.label["video_frames"] == []
        assert np.array_equal(a.landmarks_px, b.landmarks_px)
        for x, y in zip(a.keyframe_images(), b.keyframe_images()):
            assert np.abs(x.astype(int) - y.astype(int)).mean() < 0.5


def test_a_scene_without_places_gets_table_spots_as_places(tmp_path):
    objects = [("red block", OBJECT, (0.35, 0.6), (0.08, 0.12), 0.04), ("blue block", OBJECT, (0.62, 0.62), (0.08, 0.12), 0.04)]
    write_scene(table_scene(480, 270, objects=objects, scene_id="noplace"), tmp_path / "rgbd" / "noplace")
    cfg = load_config(None, tasks=("grab_and_move",), samples_per_scene_block=2)
    generate(3, tmp_path / "out", scenes=tmp_path / "rgbd", workers=1, seed=1, config=cfg, progress=False)
    for i in range(3):
        label = dataengine.read_sample(tmp_path / "out", i).label
        place = label["targets"][-1]
        assert place["label"] == "table spot" and place["role"] == "place"
        assert label["candidates"][place["candidate"]]["label"] == "table spot"
        assert sum(c["label"] == "table spot" for c in label["candidates"]) == 1   # no leak between samples
        for c in label["candidates"][:2]:  # the spot is clear of the objects
            x0, y0, x1, y1 = c["box"]
            u, v = place["pixel"]
            assert not (x0 <= u <= x1 and y0 <= v <= y1)
    assert check(tmp_path / "out") == []


def test_keypoint_source_changes_only_the_gesture_vectors(scenes, dataset, tmp_path):
    out, _ = dataset
    cfg = load_config(None, samples_per_scene_block=2, shard={"val_fraction": 0.34}, keypoints="gt+noise")
    noisy = tmp_path / "noisy"
    generate(3, noisy, scenes=scenes, workers=1, seed=3, config=cfg, progress=False)
    for i in range(3):
        a, b = dataengine.read_sample(noisy, i).label, dataengine.read_sample(out, i).label
        assert a["gesture"]["source"] == "gt+noise" and b["gesture"]["source"] == "gt"
        assert a["answer"] == b["answer"] and a["pauses"] == b["pauses"]
        fa, fb = np.array(a["gesture"]["features"]), np.array(b["gesture"]["features"])
        assert fa.shape == fb.shape and not np.allclose(fa, fb)
        assert np.abs(fa - fb).max() < 0.1        # noise, not nonsense


def test_the_package_api_stays_a_function_after_its_module_is_imported():
    import dataengine
    import dataengine.generation  # noqa: F401  (binds the submodule's name on the package)
    assert dataengine.generate is generate and callable(dataengine.read_sample)


def test_a_scene_of_odd_size_loses_its_last_row_and_column(tmp_path):
    # H.264 needs even sizes: a 481x271 capture is cut to 480x270 with its intrinsics unchanged.
    objects = [("red block", OBJECT, (0.35, 0.6), (0.08, 0.12), 0.04), ("blue block", OBJECT, (0.62, 0.62), (0.08, 0.12), 0.04),
               ("green plate", PLACE, (0.5, 0.38), (0.18, 0.12), 0.01)]
    scene = table_scene(481, 271, objects=objects, scene_id="odd")
    write_scene(scene, tmp_path / "rgbd" / "odd")
    cfg = load_config(None, tasks=("grab_and_move",), samples_per_scene_block=2)
    generate(2, tmp_path / "out", scenes=tmp_path / "rgbd", workers=1, seed=1, config=cfg, progress=False)
    s = dataengine.read_sample(tmp_path / "out", 0)
    assert s.label["image"] == {"width": 480, "height": 270}
    assert s.label["intrinsics"]["cx"] == pytest.approx(scene.intrinsics.cx)
    assert s.keyframe_images()[0].shape == (270, 480, 3)
    assert check(tmp_path / "out") == []


def test_a_mediapipe_miss_redraws_the_gesture_with_the_same_hand(monkeypatch):
    """Skipping a sample MediaPipe misses would drop the hands it sees worst; the sample instead
    draws a new gesture with the same hand, keypoint_attempts times in all."""
    import dataengine.features as features
    from dataengine.keypoints import HandNotFound
    from dataengine.worker import Engine, SampleFailure
    real = features.gesture_features
    calls = []

    def misses_first(data, keyframes, source, rng, views=1):
        calls.append(data.label["pauses"])
        if len(calls) == 1:
            raise HandNotFound("no hand on keyframe(s) [12]")
        return real(data, keyframes, "gt", rng)

    scene = table_scene(480, 270)
    cfg = load_config(None, render={"video": False})
    engine = Engine(cfg)
    try:
        gt = engine.make_sample(scene, 0, 11)
        monkeypatch.setattr(features, "gesture_features", misses_first)
        engine.cfg = load_config(None, render={"video": False}, keypoints="mediapipe")
        redrawn = engine.make_sample(scene, 0, 11)
        calls.clear()
        engine.cfg = load_config(None, render={"video": False}, keypoints="mediapipe", keypoint_attempts=1)
        with pytest.raises(SampleFailure) as failed:
            engine.make_sample(scene, 0, 11)
    finally:
        engine.close()
    assert redrawn.label["hand"] == gt.label["hand"]                   # the same hand ...
    assert redrawn.label["stats"]["keypoint_redraws"] == 1 and gt.label["stats"]["keypoint_redraws"] == 0
    assert redrawn.label["pointing"] != gt.label["pointing"]           # ... pointing anew
    assert redrawn.label["gesture"]["source"] == "mediapipe" and len(redrawn.label["gesture"]["features"]) > 0
    assert redrawn.label["gesture"]["views"] == 1
    assert failed.value.kind.startswith("MediaPipe found no hand")


def test_a_sample_keeps_its_task_through_the_retries(monkeypatch):
    """Redrawing the task on each retry swapped the tasks that are hard to fit (grab_sequence)
    for easy ones: on uoc_demo grab_and_move fell to 6 of 40 samples at twice the others' weight.
    Retries of the targets and gestures, and MediaPipe's redraws, keep the sample's task."""
    import dataengine.features as features
    import dataengine.worker as worker
    from dataengine.keypoints import HandNotFound
    from dataengine.targets import TargetError
    real_targets, real_features = worker.select_targets, features.gesture_features
    asked, looked = [], []

    def fails_three_times(scene, task, rng, cfg, spot=None, jitter_rng=None):
        asked.append(task)
        if len(asked) % 4:
            raise TargetError("no candidate fits")
        return real_targets(scene, task, rng, cfg, spot=spot, jitter_rng=jitter_rng)

    def misses_first(data, keyframes, source, rng, views=1):
        looked.append(1)
        if len(looked) == 1:
            raise HandNotFound("no hand on keyframe(s) [12]")
        return real_features(data, keyframes, "gt", rng)

    monkeypatch.setattr(worker, "select_targets", fails_three_times)
    monkeypatch.setattr(features, "gesture_features", misses_first)
    engine = worker.Engine(load_config(None, render={"video": False}, tasks=("grab", "point"),
                                       keypoints="mediapipe"))
    try:
        for seed in range(4):
            asked.clear(), looked.clear()
            label = engine.make_sample(table_scene(480, 270), seed, seed).label
            assert label["stats"]["keypoint_redraws"] == 1 and len(asked) >= 8
            assert set(asked) == {label["task"]} and label["stats"]["target_failures"] >= 3
    finally:
        engine.close()


def test_the_ablations_change_only_what_they_switch_off():
    """--no-jitter and --no-hand-aug drew the task and targets from where the jitter and the hand
    had been drawn, so a seed's sample with the flag was another sample (3 of 51 and 0 of 58
    built-in samples alike). Where neither run refused a target or a placement, the two follow
    the same draws: the same task, instruction and targets, and the same hand or jitter."""
    from dataengine.worker import Engine, SampleFailure
    scenes = [table_scene(480, 270, tilt_deg=48 + 4 * j, seed=j, scene_id=f"s{j}") for j in range(3)]

    def labels(**over):
        engine = Engine(load_config(None, render={"video": False}, **over))
        out = {}
        try:
            for i in range(18):
                try:
                    out[i] = engine.make_sample(scenes[i % 3], i, 100 + i).label
                except SampleFailure:
                    pass
        finally:
            engine.close()
        return out

    def clean(label):
        return label["stats"]["target_failures"] == label["stats"]["placement_failures"] == 0

    def picks(label):
        return label["task"], label["instruction"], [t["candidate"] for t in label["targets"]]

    base, exact, fixed = labels(), labels(target={"jitter": 0.0}), labels(hand={"augment": False})
    for other, same in ((exact, lambda t: t["hand"]), (fixed, lambda t: [x["pixel"] for x in t["targets"]])):
        paired = [i for i in base if i in other and clean(base[i]) and clean(other[i])]
        assert len(paired) >= 4, paired
        for i in paired:
            assert picks(base[i]) == picks(other[i]), i
            assert same(base[i]) == same(other[i]), i
    for label in exact.values():
        for t in label["targets"]:
            x0, y0, x1, y1 = t["box"]
            centre = [(x0 + x1 - 1) / 2, (y0 + y1 - 1) / 2]   # a box's edges, OpenCV's pixel centres
            assert t["jitter"] == [0.0, 0.0] and np.allclose(t["pixel"], centre, atol=0.01)
    assert len({json.dumps(t["hand"], sort_keys=True) for t in fixed.values()}) == 1
    assert any(t["jitter"] != [0.0, 0.0] for label in base.values() for t in label["targets"])
