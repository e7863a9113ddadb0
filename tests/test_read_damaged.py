"""Reading shards and manifests that no `gesdata generate` wrote: each is one line naming the file.

The shards here are written with the project's own ShardWriter, so their CRCs and indexes are
valid and only what one message says is wrong: what a hand edit, another tool or a bug would
leave, and what the CRC checks cannot see. Each case was found by an exploratory helper as a
KeyError, TypeError or IndexError in whichever reader met it first (inspect, --check, --sheet,
--video, realism, keyframes --eval, the trainer's cache), or as a silent wrong result.
"""
import fcntl
import json
import os
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from cli import gesdata
from cli_process import fails_if_it_blocks
from dataengine.errors import UserError
from dataengine.generation import LOCK, generate
from dataengine.inspect import check, summarize
from dataengine.shards import Dataset, ShardReader, ShardWriter
from schemas import shard as S
from test_cli import one_error_line
from test_generate import make_scenes, small_config

runner = CliRunner()


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    # Not "rgbd": scene ids hold the folder's name, and test_generate's split counts assume its
    # own fixture got "rgbd0".
    scenes = make_scenes(tmp_path_factory.mktemp("damaged-rgbd"))
    out = tmp_path_factory.mktemp("damaged-data")
    generate(4, out, scenes=scenes, workers=1, seed=5, config=small_config(), progress=False)
    return scenes, out


def rewritten(made, path, edit=None, config_hash=None, **replace):
    """The dataset's first sample written alone to `path`, with message bytes changed by
    `edit(topic, data) -> data` and Sample fields replaced by `replace`."""
    _, out = made
    with ShardReader(sorted(out.glob("*.mcap"))[0]) as r:
        s, h = r.read(0), r.config_hash
    for key, value in replace.items():
        setattr(s, key, value)
    w = ShardWriter(path, config_hash or h)
    if edit is not None:
        add = w._add
        w._add = lambda topic, t, data: add(topic, t, edit(topic, data))
    w.write(s)
    return w.close()


def label_edit(change):
    def edit(topic, data):
        if topic != S.LABEL:
            return data
        d = json.loads(data)
        change(d)
        return json.dumps(d).encode()
    return edit


def inspect_line(*args):
    result = runner.invoke(gesdata, ["inspect", *map(str, args)])
    return result.exit_code, one_error_line(result)


@pytest.mark.parametrize("change, problem", [
    (lambda d: d.pop("task"), "label does not match the schema: 'task' is a required property at its top"),
    (lambda d: d.update(fps="thirty"), "label does not match the schema: 'thirty' is not of type 'integer' at fps"),
    (lambda d: d["intrinsics"].pop("fy"), "'fy' is a required property at intrinsics"),
    (lambda d: d["targets"][0].update(pixel=["a", "b"]), "'a' is not of type 'number' at targets/0/pixel/0"),
    (lambda d: d.update(num_frames=-3), "-3 is less than the minimum of 1 at num_frames"),
    (lambda d: d.update(sample_index=d["sample_index"] + 7), "its label is sample "),
    (lambda d: d["intrinsics"].update(fx=float("nan")), "intrinsics or target boxes, pixels or points are not all "
                                                        "finite numbers"),     # JSON's NaN is a schema "number"
    (lambda d: d.update(num_frames=10 ** 12), "frames at 30 fps do not fill its time range"),   # a MemoryError
    (lambda d: d["targets"][0].update(pixel=[1e9, 10.0]), "has a pixel [1e+09, 10] outside its box"),  # trained on
    (lambda d: d["targets"][0].update(box=[-40.0, 0.0, 20.0, 30.0]), "is not inside the 480x270 image"),
    (lambda d: d["targets"][0]["point"].__setitem__(2, -0.5), "that is not in front of the camera"),
])
def test_a_label_no_reader_could_use_is_one_line_from_every_reader(made, tmp_path, change, problem):
    shard = rewritten(made, tmp_path / "bad.mcap", label_edit(change))
    code, line = inspect_line(shard)          # the summary reads labels alone
    assert code == 2 and line.startswith(f"error: {shard}: sample ") and problem in line, line
    with pytest.raises(UserError, match="^" + str(shard)):
        Dataset(shard)[0]
    with pytest.raises(UserError, match="^" + str(shard)):
        Dataset(shard).label(0)
    problems = check(shard)
    assert len(problems) == 1 and problem in problems[0], problems


def test_a_pixel_the_box_covers_in_part_reads(made, tmp_path):
    """Boxes run along pixel edges, pixels are OpenCV's: a box [479.7, .., 480, ..] covers part of
    pixel 479, where the engine puts its target (clipped to the image). The reader refused it."""
    def edge(d):
        t = d["targets"][0]
        W = d["intrinsics"]["width"]
        t["box"] = [W - 0.3, t["box"][1], W, t["box"][3]]
        t["pixel"] = [W - 1, t["pixel"][1]]
    shard = rewritten(made, tmp_path / "edge.mcap", label_edit(edge))
    label = Dataset(shard).label(0)
    assert label["targets"][0]["pixel"][0] == label["intrinsics"]["width"] - 1


def test_a_keyframe_that_is_no_jpeg_is_named_and_the_rest_is_still_checked(made, tmp_path):
    """cv2.imdecode gave None: 'NoneType' object is not subscriptable, in --check, --sheet,
    realism and the trainer's cache."""
    def edit(topic, data):
        if topic != S.KEYFRAMES:
            return data
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        img = CompressedImage()
        img.ParseFromString(data)
        img.data = b"not a jpeg"
        return img.SerializeToString()
    shard = rewritten(made, tmp_path / "kf.mcap", edit)
    s = Dataset(shard)[0]
    with pytest.raises(UserError, match=rf"^{shard}: sample \d+: its keyframe image \d+ is not a readable JPEG$"):
        s.keyframe_images()
    problems = check(shard)
    assert problems and all("is not a readable JPEG" in p for p in problems), problems
    code, line = inspect_line(shard, "--sheet", tmp_path / "sheet.png")
    assert code == 2 and "is not a readable JPEG" in line and not (tmp_path / "sheet.png").exists()
    with pytest.raises(ValueError, match="reduce must be 1, 2, 4 or 8, got 3"):
        Dataset(made[1])[0].keyframe_images(reduce=3)


def test_a_video_that_does_not_decode_is_one_line_for_video_and_check(made, tmp_path):
    s = Dataset(made[1])[0]
    broken = [(k, b"\x00\x00\x01" + bytes(range(7, 200))) for k, _ in s.video]
    shard = rewritten(made, tmp_path / "v.mcap", video=broken)
    code, line = inspect_line(shard, "--video", tmp_path / "v.mp4")
    assert code == 2 and line.startswith(f"error: {shard}: sample ") and "video does not decode" in line, line
    assert not (tmp_path / "v.mp4").exists()
    problems = check(shard)
    assert any("video does not decode" in p for p in problems), problems
    # Without video messages, a label that lists video frames is not blamed on --no-video.
    shard = rewritten(made, tmp_path / "none.mcap", video=[])
    problems = check(shard)
    assert any(f"has no video messages, though its label lists {len(s.video)} video frames" in p
               for p in problems), problems


def test_depth_of_another_encoding_and_landmarks_of_another_shape_are_refused(made, tmp_path):
    """A 32FC1 depth read as 16-bit gave depths of about 16 m; one landmark pixel was spread over
    all 21."""
    def depth_32f(topic, data):
        if topic != S.DEPTH:
            return data
        from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
        img = RawImage()
        img.ParseFromString(data)
        metres = np.frombuffer(img.data, "<u2").astype("<f4") / 1000
        img.encoding, img.step, img.data = "32FC1", 4 * img.width, metres.tobytes()
        return img.SerializeToString()

    def one_pixel(topic, data):
        if topic != S.LANDMARKS:
            return data
        d = json.loads(data)
        d["pixels"] = [[1.0, 2.0]]
        return json.dumps(d).encode()
    shard = rewritten(made, tmp_path / "d.mcap", depth_32f)
    with pytest.raises(UserError, match=r"its depth image is 32FC1 \d+x\d+ .*: not 16UC1 as the writer makes it\)$"):
        Dataset(shard)[0]
    shard = rewritten(made, tmp_path / "lm.mcap", one_pixel)
    with pytest.raises(UserError, match=r": its landmarks of frame 0 are not 21 pixels, points and visible flags$"):
        Dataset(shard)[0]


def test_sample_metadata_that_is_not_index_to_times_is_one_line(made, tmp_path):
    shard = rewritten(made, tmp_path / "m.mcap")
    with ShardReader(shard) as r:
        index = r.sample_indices[0]
    for meta in ({"zero": "1 2"}, {str(index): "abc def"}, {str(index): "1000000000"}, {str(index): "9 3"}):
        w = ShardWriter(tmp_path / "meta.mcap", "x")
        w._w.add_metadata(S.META_FORMAT, {"format": S.FORMAT, "version": str(S.VERSION), "config_hash": "x"})
        w._w.add_metadata(S.META_SAMPLES, meta)
        w._w.finish()
        w._f.close()
        os.replace(w.partial, w.path)
        code, line = inspect_line(w.path)
        assert code == 2 and line == (f"error: {w.path}: not a gesvla shard (its {S.META_SAMPLES} record does not "
                                      "map sample indices to 'start end' times)"), (meta, line)


def copy_of(made, tmp_path, name):
    copy = tmp_path / name
    shutil.copytree(made[1], copy)
    return copy


def edit_manifest(folder, change):
    m = json.loads((folder / S.MANIFEST).read_text())
    change(m)
    (folder / S.MANIFEST).write_text(json.dumps(m))


def test_check_finds_a_manifest_version_its_shards_do_not_have(made, tmp_path):
    folder = copy_of(made, tmp_path, "version")
    edit_manifest(folder, lambda m: m.update(version=1))
    problems = check(folder)
    assert problems and all(p.endswith(f"a format v{S.VERSION} shard in a v1 dataset") for p in problems), problems


@pytest.mark.parametrize("change, problem", [
    (lambda m: m.update(complete="no"), "complete 'no' is not true or false"),
    (lambda m: m["shards"][0].update(count=True), "its shard list is not a list of"),
    (lambda m: m["shards"][0].update(file="train\x00.mcap"), "is not a file name in the dataset folder"),
    (lambda m: m["shards"][0]["samples"].append(m["shards"][0]["samples"][0]), "is listed twice (in "),
])
def test_a_manifest_of_wrong_types_or_twice_listed_samples_is_refused(made, tmp_path, change, problem):
    folder = copy_of(made, tmp_path, "m")
    edit_manifest(folder, change)
    code, line = inspect_line(folder)
    assert code == 2 and line.startswith(f"error: {folder / S.MANIFEST}: not a gesdata manifest (") and problem in line


def test_a_manifest_or_shard_that_is_a_pipe_or_a_device_is_refused_not_read(made, tmp_path):
    """A FIFO blocked inspect forever; /dev/zero was read until memory ran out."""
    with fails_if_it_blocks():
        pipes_and_devices(made, tmp_path)


def pipes_and_devices(made, tmp_path):
    folder = copy_of(made, tmp_path, "fifo")
    (folder / S.MANIFEST).unlink()
    os.mkfifo(folder / S.MANIFEST)
    code, line = inspect_line(folder)
    assert code == 2 and line == (f"error: {folder / S.MANIFEST}: unreadable manifest (not a regular file (a pipe, "
                                  "socket or device))")
    (folder / S.MANIFEST).unlink()
    (folder / S.MANIFEST).symlink_to("/dev/zero")
    assert inspect_line(folder)[1].endswith("unreadable manifest (not a regular file (a pipe, socket or device))")
    shard = tmp_path / "pipe.mcap"
    os.mkfifo(shard)
    assert inspect_line(shard) == (2, f"error: {shard}: not a dataset folder or a shard (a pipe, socket or device)")
    with pytest.raises(UserError, match=r"pipe.mcap: cannot open \(not a regular file \(a pipe, socket or device\)\)$"):
        ShardReader(shard)


def test_a_shard_made_with_another_config_is_found_by_check_and_redone_on_resume(made, tmp_path):
    """Another dataset's shard copied in, with the manifest's byte count mended, passed --check:
    the shard's config hash was read and compared nowhere."""
    scenes, out = made
    folder = copy_of(made, tmp_path, "other")
    m = json.loads((folder / S.MANIFEST).read_text())
    entry = m["shards"][0]
    with ShardReader(folder / entry["file"]) as r:
        samples = [r.read(i) for i in range(len(r))]
    w = ShardWriter(folder / entry["file"], "0123456789abcdef")
    for s in samples:
        s.label["config_hash"] = "0123456789abcdef"
        w.write(s)
    w.close()
    edit_manifest(folder, lambda m: m["shards"][0].update(bytes=(folder / entry["file"]).stat().st_size))
    problems = check(folder)
    assert f"{folder / entry['file']}: made with config 0123456789abcdef, the dataset with {m['config_hash']}" \
        in problems, problems
    generate(4, folder, scenes=scenes, workers=1, seed=5, config=small_config(), progress=False)
    assert check(folder) == [] and sorted(os.listdir(folder)) == sorted(os.listdir(out))


def test_a_dataset_being_written_says_so_not_that_its_run_stopped(made, tmp_path):
    folder = copy_of(made, tmp_path, "live")
    edit_manifest(folder, lambda m: m.update(complete=False))
    assert "the last `gesdata generate` into it stopped" in runner.invoke(gesdata, ["inspect", str(folder)]).output
    with open(folder / LOCK, "w") as f:      # as a running generate holds it
        f.write("4242")
        f.flush()
        fcntl.flock(f, fcntl.LOCK_EX)
        out = runner.invoke(gesdata, ["inspect", str(folder)]).output
        problems = check(folder)
    assert "incomplete: a `gesdata generate` is writing it now (pid 4242); the samples listed so far are whole" in out
    assert any("a `gesdata generate` is writing it now (pid 4242)" in p for p in problems), problems
    assert summarize(folder)["complete"] is False
