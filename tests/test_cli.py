"""The CLI on bad input: one clear line naming the file and the problem, a non-zero exit, no
traceback, and nothing half-written that looks valid."""
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

import dataengine
from cli import gesdata
from dataengine.scenes import write_scene
from cli_process import run_cli
from synthetic import table_scene
from test_generate import make_scenes

runner = CliRunner()


def run(*args):
    result = runner.invoke(gesdata, [str(a) for a in args])
    return result


def one_error_line(result) -> str:
    assert "Traceback" not in result.output and "Traceback" not in (result.stderr or "")
    errors = [l for l in result.stderr.splitlines() if l.startswith("error:")]
    assert len(errors) == 1, result.stderr
    return errors[0]


def good_scene(folder: Path, name="good") -> Path:
    write_scene(table_scene(320, 180, scene_id=name), folder / name)
    return folder / name


def generate_args(scenes, out, n=1):
    return ["generate", "--scenes", scenes, "--out", out, "--n", n, "--workers", 1, "--quiet"]


def test_help_explains_every_command():
    for cmd in ([], ["generate"], ["inspect"], ["scenes"], ["detect"]):
        result = run(*cmd, "--help")
        assert result.exit_code == 0 and "Usage" in result.output
    assert "--scenes" in run("generate", "--help").output


@pytest.mark.parametrize("n", [0, -3])
def test_n_must_be_positive(tmp_path, n):
    good_scene(tmp_path / "rgbd")
    result = run(*generate_args(tmp_path / "rgbd", tmp_path / "out", n))
    assert result.exit_code == 2 and "--n must be positive" in one_error_line(result)


def test_unwritable_output_is_named(tmp_path):
    good_scene(tmp_path / "rgbd")
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    result = run(*generate_args(tmp_path / "rgbd", blocker / "out"))
    assert result.exit_code == 2 and str(blocker / "out") in one_error_line(result)


def test_missing_scenes_folder_is_named(tmp_path):
    result = run(*generate_args(tmp_path / "nope", tmp_path / "out"))
    assert result.exit_code == 2 and "nope" in one_error_line(result)
    assert not (tmp_path / "out").exists()      # a refused run leaves no folder (nor a lock file) behind


def _only_bad_scene(tmp_path, spoil, *extra) -> tuple:
    folder = good_scene(tmp_path / "rgbd")
    spoil(folder)
    result = run(*generate_args(tmp_path / "rgbd", tmp_path / "out"), *extra)
    return result, folder


@pytest.mark.parametrize("case, spoil, expected, extra", [
    ("unreadable image", lambda f: (f / "color.png").write_bytes(b"\x89PNG garbage"), "color.png", ()),
    ("depth size differs", lambda f: cv2.imwrite(str(f / "depth.png"), np.full((90, 160), 700, np.uint16)), "depth",
     ()),
    ("no depth file", lambda f: (f / "depth.png").unlink(), "color.png: no depth file to pair with", ()),
    ("all-zero depth", lambda f: cv2.imwrite(str(f / "depth.png"), np.zeros((180, 320), np.uint16)), "depth.png", ()),
    ("NaN intrinsics", lambda f: (f / "intrinsics.json").write_text(
        json.dumps({**json.loads((f / "intrinsics.json").read_text()), "fx": float("nan")})), "intrinsics", ()),
    ("colour is a broken link", lambda f: ((f / "color.png").unlink(), (f / "color.png").symlink_to(f / "gone.png")),
     "color.png: cannot read", ()),
    ("no objects, detection off", lambda f: (f / "boxes.json").unlink(), "no candidate objects",
     ("--detect", "off")),
    # The user's own candidates file left none: the tabletop detector's guesses replaced it silently.
    ("no box of boxes.json left", lambda f: (f / "boxes.json").write_text("[]"),
     "boxes.json: no usable candidate in it", ()),
    ("a flat table, nothing on it", lambda f: ((f / "boxes.json").unlink(), cv2.imwrite(
        str(f / "depth.png"), (table_scene(320, 180, objects=[]).depth * 1000).astype(np.uint16))),
     "nothing stands above the table plane", ()),
])
def test_a_bad_only_scene_is_reported_and_fails(tmp_path, case, spoil, expected, extra):
    """One scene, one problem: the error line is that problem, naming the scene, not a pointer to
    warnings above it."""
    result, folder = _only_bad_scene(tmp_path, spoil, *extra)
    assert result.exit_code == 2
    line = one_error_line(result)
    assert expected in line and "good" in line and "skipped" not in line   # the run fails: nothing is skipped
    assert not [l for l in result.stderr.splitlines() if l.startswith("warning:")], result.stderr
    assert not list((tmp_path / "out").glob("*.mcap*"))   # nothing half-written


def test_a_folder_of_bad_scenes_gives_each_reason_and_fails(tmp_path):
    for name in ("a", "b"):
        (good_scene(tmp_path / "rgbd", name) / "color.png").write_bytes(b"broken")
    result = run(*generate_args(tmp_path / "rgbd", tmp_path / "out"))
    warnings = [l for l in result.stderr.splitlines() if l.startswith("warning: skipping scene")]
    assert result.exit_code == 2 and len(warnings) == 2, result.stderr
    assert "none of its 2 scenes is usable" in one_error_line(result)


def test_missing_intrinsics_skips_the_scene_with_advice(tmp_path):
    result, _ = _only_bad_scene(tmp_path, lambda f: (f / "intrinsics.json").unlink())
    assert result.exit_code == 2 and "--intrinsics" in result.stderr


def test_bad_scene_among_good_ones_is_skipped_with_a_count(tmp_path):
    scenes = make_scenes(tmp_path / "rgbd", n=2)
    (scenes / "scene1" / "color.png").write_bytes(b"broken")
    result = run(*generate_args(scenes, tmp_path / "out", n=2))
    assert result.exit_code == 0, result.output + result.stderr
    assert "scene1" in result.stderr and "1 scene(s) skipped, 1 usable" in result.stderr
    assert "2 samples" in result.output and "1 scene(s) were skipped" in result.output   # and again at the end


@pytest.mark.parametrize("n, verb", [(1, "was"), (3, "were")])
def test_the_skipped_sample_line_agrees_with_its_count(n, verb):
    """It read "1 sample index gave no sample and were skipped" (a uoc_demo run)."""
    from cli import _skipped_line
    line = _skipped_line({"failures": n, "failure_reasons": {"no valid gesture": n},
                          "failure_scenes": {"uoc_demo/000000": n}})
    noun = "sample index" if n == 1 else "sample indices"
    assert line == f"{n} {noun} gave no sample and {verb} skipped: no valid gesture ({n}); from scene(s) uoc_demo/000000 ({n})"


def test_a_dataset_with_no_train_sample_says_so(tmp_path):
    """--n 2 --seed 5 on the built-in scenes drew both samples from one scene held out for
    validation, and said nothing; gestrain stage1 then found no train split (an audit)."""
    scenes = make_scenes(tmp_path / "rgbd", n=2)
    (tmp_path / "gen.yaml").write_text("shard: {val_fraction: 0.999}\nrender: {video: false}\n")   # both held out
    result = run(*generate_args(scenes, tmp_path / "out", n=2), "--config", tmp_path / "gen.yaml")
    assert result.exit_code == 0, result.output
    assert "warning: all 2 samples are in the val split: the split is by scene" in result.output
    assert "or a lower shard.val_fraction give train samples" in result.output
    from cli import _one_sided
    assert _one_sided({"splits": {"val": {"samples": 2}}}).startswith(
        "warning: all 2 samples are in the val split: the split is by scene")
    assert _one_sided({"splits": {"val": {"samples": 2}, "train": {"samples": 1}}}) is None
    assert _one_sided({"splits": {"train": {"samples": 3}}}) is None and _one_sided({"splits": {}}) is None


def test_samples_on_disk_are_counted_in_words():
    from dataengine.generation import _on_disk
    assert (_on_disk(1), _on_disk(2)) == ("1 sample is on disk", "2 samples are on disk")   # was "1 samples are"


def test_a_cut_off_png_is_one_line_with_nothing_from_libpng(tmp_path):
    """libpng wrote its own 'PNG input buffer is incomplete' to fd 2 before the clear line (a
    subprocess: CliRunner does not see native writes)."""
    folder = good_scene(tmp_path / "rgbd")
    data = (folder / "color.png").read_bytes()
    (folder / "color.png").write_bytes(data[: len(data) // 2])
    result = run_cli("gesdata", generate_args(tmp_path / "rgbd", tmp_path / "out"))
    assert result.returncode == 2 and "libpng" not in result.stderr, result.stderr
    assert len(result.stderr.splitlines()) == 1 and "color.png: not a readable image" in result.stderr, result.stderr


def test_inspect_reads_a_folder_s_manifest_as_the_folder_and_says_its_frame_rate(tmp_path, monkeypatch):
    cfg = tmp_path / "gen.yaml"
    cfg.write_text("motion: {fps: 15}\n")
    scenes = make_scenes(tmp_path / "rgbd", n=1)
    assert run(*generate_args(scenes, tmp_path / "out", n=1), "--no-video", "--config", cfg).exit_code == 0
    result = run("inspect", tmp_path / "out" / "manifest.json")
    assert result.exit_code == 0 and "per sample at 15 fps)" in result.output, result.output
    assert run("inspect", tmp_path / "out" / "manifest.json", "--check").exit_code == 0
    import errno
    import os
    import dataengine.fileio
    sheet = tmp_path / "sheet.png"
    sheet.write_bytes(b"an earlier sheet")
    real_replace = os.replace

    def disk_full(src, dst):   # the temporary file is written; the disk fills before it is whole
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(dataengine.fileio.os, "replace", disk_full)
    result = run("inspect", tmp_path / "out", "--sheet", sheet)
    monkeypatch.setattr(dataengine.fileio.os, "replace", real_replace)
    assert result.exit_code == 2 and one_error_line(result) == f"error: {sheet}: cannot write (No space left on device)"
    assert sheet.read_bytes() == b"an earlier sheet" and sorted(p.name for p in tmp_path.iterdir()) == \
        ["gen.yaml", "out", "rgbd", "sheet.png"]   # the earlier file kept, no temporary file left


def test_a_scene_too_bare_for_the_tasks_says_what_it_lacks(tmp_path):
    from schemas.scene import OBJECT
    write_scene(table_scene(320, 180, scene_id="one", objects=[("red block", OBJECT, (0.5, 0.6), (0.08, 0.12), 0.04)]),
                tmp_path / "rgbd" / "one")
    result = run(*generate_args(tmp_path / "rgbd", tmp_path / "out"), "--tasks", "grab_sequence")
    assert result.exit_code == 2 and one_error_line(result).endswith(
        "its candidates fit none of the tasks: grab_sequence needs 2 object(s) and 1 place(s); the scene has "
        "1 object(s) and 0 place(s) (free table spots count as a place)"), result.stderr


def test_an_odd_sized_scene_is_cut_to_an_even_size_and_says_so(tmp_path):
    write_scene(table_scene(321, 181, scene_id="odd"), tmp_path / "rgbd" / "odd")
    result = run(*generate_args(tmp_path / "rgbd", tmp_path / "out"), "--no-video")
    assert result.exit_code == 0, result.stderr
    assert "color.png: 321x181 is cut to 320x180 in the samples (H.264 needs an even frame size" in result.stderr
    assert dataengine.read_sample(tmp_path / "out", 0).intrinsics.width == 320


def test_inspect_on_a_truncated_shard_is_one_line(tmp_path):
    scenes = make_scenes(tmp_path / "rgbd", n=1)
    assert run(*generate_args(scenes, tmp_path / "out", n=2)).exit_code == 0
    shard = next((tmp_path / "out").glob("*.mcap"))
    data = shard.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    result = run("inspect", cut)
    assert result.exit_code == 2 and "cut.mcap" in one_error_line(result) and "truncated" in result.stderr


@pytest.mark.parametrize("content, said", [
    (b"", "not a complete MCAP shard"), (b"\x89MCA", "not a complete MCAP shard"),
    (b"\x89MCAP0\r\n" + bytes(range(256)) * 4, "not a complete MCAP shard"),
    # Not MCAP at all: it said "truncated or corrupt: unpack requires a buffer of 8 bytes"
    (b"garbage", "not an MCAP file"), (b"some notes of mine\n" * 20, "not an MCAP file")])
def test_inspect_on_a_file_that_is_not_a_shard_is_one_line(tmp_path, content, said):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    result = run("inspect", bad)
    assert result.exit_code == 2 and f"bad.mcap: {said}" in one_error_line(result)
    result = run("inspect", bad, "--check")      # a problem the check found: listed, exit 1
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "problem: " in result.stderr and f"bad.mcap: {said}" in result.stderr


def test_inspect_check_exits_non_zero_on_a_damaged_dataset(tmp_path):
    scenes = make_scenes(tmp_path / "rgbd", n=1)
    out = tmp_path / "out"
    assert run(*generate_args(scenes, out, n=2)).exit_code == 0
    assert run("inspect", out, "--check").exit_code == 0
    shard = next(out.glob("*.mcap"))
    shard.write_bytes(shard.read_bytes()[:-100])
    result = run("inspect", out, "--check")
    assert result.exit_code != 0 and shard.name in (result.stderr + result.output)


def test_a_sheet_caption_sits_above_its_picture_and_hides_nothing_of_it():
    from dataengine.inspect import caption
    img = np.random.default_rng(0).integers(0, 256, (90, 160, 3), dtype=np.uint8)
    tile = caption(img, ["#3 grab_and_move (right) pause 1/2", "Pick this up and put it there."])
    assert tile.shape == (90 + 2 * 18 + 6, 160, 3) and np.array_equal(tile[-90:], img)
    frame = caption(img, ["Pick this up.   frame 4"], above=False)     # video frames keep their size
    assert frame.shape == img.shape and not np.array_equal(frame, img)


def test_labels_that_are_not_ascii_are_drawn_as_written_not_as_question_marks():
    """OpenCV's fonts have ASCII alone: "tasse à café" was drawn as "tasse ? caf?"."""
    import cv2
    from dataengine.inspect import _has_glyphs, put_label, unicode_font

    def drawn(text, background=0):
        img = np.full((40, 300, 3), background, np.uint8)
        put_label(img, text, (6, 24), (255, 255, 255))
        return img

    accented, marks = drawn("tasse à café"), drawn("tasse ? caf?")
    assert (accented.min(axis=2) > 128).sum() > 60 and not np.array_equal(accented, marks)
    # Drawn as letters, not as the boxes of a font without them (matplotlib's DejaVu has them).
    assert _has_glyphs(unicode_font("àéüß", 14), "àéüß")
    assert not np.array_equal(drawn("é"), drawn("\U0010fffd")) and not np.array_equal(drawn("é"), drawn("è"))
    assert not _has_glyphs(unicode_font("x", 14), "\U0010fffd")     # no font draws a private-use point
    # One line, as OpenCV draws it, and no bigger box: a second line must not cover the first.
    assert np.array_equal(drawn("tasse\nà café"), drawn("tasse à café"))
    def box_rows(text):
        return np.flatnonzero((drawn(text, background=128) == 0).all(axis=2).any(axis=1))

    assert np.array_equal(box_rows("Égypte"), box_rows("Egypte")) and len(box_rows("Egypte")) > 10
    grey = np.zeros((40, 300), np.uint8)                               # not RGB: OpenCV draws it
    put_label(grey, "café", (6, 24), (255, 255, 255))
    assert grey.max() == 255
    plain = np.zeros((40, 300, 3), np.uint8)                          # ASCII is OpenCV's, as before
    cv2.rectangle(plain, (4, 24 - cv2.getTextSize("cup", cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][1] - 3),
                  (6 + cv2.getTextSize("cup", cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0] + 2,
                   24 + cv2.getTextSize("cup", cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[1]), (0, 0, 0), -1)
    cv2.putText(plain, "cup", (6, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    assert np.array_equal(drawn("cup"), plain)


def test_inspect_writes_sheet_and_video(tmp_path):
    scenes = make_scenes(tmp_path / "rgbd", n=1)
    out = tmp_path / "out"
    assert run(*generate_args(scenes, out, n=2)).exit_code == 0
    result = run("inspect", out, "--sheet", tmp_path / "sheet.png", "--video", tmp_path / "v.mp4")
    assert result.exit_code == 0, result.stderr
    sheet = cv2.imread(str(tmp_path / "sheet.png"))
    assert sheet is not None and sheet.shape[0] > 100
    import av
    with av.open(str(tmp_path / "v.mp4")) as c:
        decoded = list(c.decode(video=0))
    import dataengine
    sample = dataengine.read_sample(out, 0)
    assert len(decoded) == sample.label["num_frames"]
    # The video says it is BT.601, limited range, as it was converted: untagged, a player takes
    # a 720p video for BT.709, colours off by up to 19 grey levels.
    BT601_TV = (6, 1)       # FFmpeg's AVCOL_SPC_SMPTE170M, AVCOL_RANGE_MPEG (untagged: 2, 0)
    assert (decoded[0].colorspace, decoded[0].color_range) == BT601_TV
    # ...and so does every sample's stream in the shards, and their header names the writer's version.
    from importlib.metadata import version
    from mcap.reader import make_reader
    cc = av.CodecContext.create("h264", "r")
    first = [f for _, p in sample.video[:2] for f in cc.decode(av.Packet(p))][0]
    assert (first.colorspace, first.color_range) == BT601_TV
    with open(sorted(out.glob("*.mcap"))[0], "rb") as f:
        library = make_reader(f).get_header().library      # the package's version: "unknown" uninstalled
        assert re.fullmatch(rf"gesvla-dataengine \S+; mcap {re.escape(version('mcap'))}", library), library


def test_inspect_motion_reports_how_the_hands_move(tmp_path):
    """The README's motion figures came from scripts of our own: `--motion` gives them for any dataset."""
    scenes = make_scenes(tmp_path / "rgbd", n=1)
    out = tmp_path / "out"
    assert run(*generate_args(scenes, out, n=3)).exit_code == 0
    result = run("inspect", out, "--motion", "--json")
    assert result.exit_code == 0, result.stderr
    m = json.loads(result.stdout)["motion"]
    import dataengine
    labels = [dataengine.read_sample(out, i).label for i in range(3)]
    taus = [t for label in labels for t in label["pointing"]["tau"]]
    assert m["samples"] == 3 and m["movements"] == sum(len(label["pauses"]) for label in labels)
    assert (m["tau_m"]["min"], m["tau_m"]["max"]) == (round(min(taus), 4), round(max(taus), 4))
    pauses = [(b - a) / label["fps"] for label in labels for a, b in label["pauses"]]
    assert m["pause_s"]["min"] == round(min(pauses), 4) and 0.35 <= m["pause_s"]["min"] <= m["pause_s"]["max"] <= 0.8
    assert 0 < m["approach_m"]["min"] and m["pause_wrist_to_eye_m"]["max"] < m["pause_fingertip_to_eye_m"]["max"]
    assert 0.1 < m["speed_m_s"]["median"] < 1.0 and m["movement_s"]["min"] >= 0.35
    text = run("inspect", out, "--motion")
    assert text.exit_code == 0 and f"motion of 3 samples, {m['movements']} movements" in text.output


def test_bad_config_file_is_named(tmp_path):
    good_scene(tmp_path / "rgbd")
    cfg = tmp_path / "gen.yaml"
    cfg.write_text("motion:\n  tau: fast\n")
    result = run(*generate_args(tmp_path / "rgbd", tmp_path / "out"), "--config", cfg)
    assert result.exit_code == 2 and "gen.yaml" in one_error_line(result) and "tau" in result.stderr
    cfg.write_text("nonsense_key: 1\n")
    result = run(*generate_args(tmp_path / "rgbd", tmp_path / "out"), "--config", cfg)
    assert result.exit_code == 2 and "nonsense_key" in one_error_line(result)


@pytest.mark.parametrize("text, expected", [
    (b"\xff\xfe\x00binary", "not a text file"),
    (b"motion: {pause: [0.4]}\n", "motion.pause: expected [low, high]"),
    (b"motion: {pause: [a, b]}\n", "motion.pause: expected [low, high]"),
    (b"motion: {pause: [0.9, 0.4]}\n", "motion.pause: the low end 0.9 is above the high end 0.4"),
    (b"motion: {person_azimuth_deg: [[10, 5]]}\n", "person_azimuth_deg[0]: the low end"),
    (b"hand: {asset: 5}\n", "hand.asset: expected text"),
    (b"hand: {right_fraction: 2}\n", "hand.right_fraction must be in [0, 1]"),
    (b"render: {preset: bogus}\n", "render.preset must be one of"),
    (b"render: {qp: 1000}\n", "render.qp must be in 0..51"),
    (b"render: {keyframe_jpeg_quality: 500}\n", "keyframe_jpeg_quality must be in 1..100"),
    (b"render: {video_codec: vp9}\n", "only h264"),
    (b"sim_scenes: 0\n", "sim_scenes (--sim-scenes) must be 1 to 100,000 (each is listed in the manifest), got 0"),
    (b"sim_scenes: 1000000000000000000\n", "sim_scenes (--sim-scenes) must be 1 to 100,000"),   # ran for minutes
    (b"samples_per_scene_block: 0\n", "samples_per_scene_block must be at least 1"),
    (b"task_weights: [0, 0, 0, 0]\n", "task_weights must be"),
    (b"shard: {max_bytes: 0}\n", "shard.max_bytes must be positive"),
    (b"keypoints: bogus\n", "keypoints (--keypoints) must be one of"),
    (b"keypoint_views: 2\n", "keypoint_views must be 1 or 6, got 2"),
    (b"tasks: [grab, 3]\n", "tasks: expected a list of names"),
    (b"motion: {retries: .inf}\n", "motion.retries: expected a finite number, got inf"),
    (b"motion: {retries: .nan}\n", "motion.retries: expected a finite number, got nan"),
    (b"motion: {tau: [.nan, 0.2]}\n", "motion.tau: expected [low, high] of finite numbers, got [nan, 0.2]"),
    (b"motion: {retries: 1" + b"0" * 400 + b"}\n", "motion.retries: expected a finite number, got 1000"),
    (b"motion: {fps: 29.97}\n", "motion.fps: expected a whole number, got 29.97"),
    (b"samples_per_scene_block: 0.5\n", "samples_per_scene_block: expected a whole number, got 0.5"),
    (b"shard: {split_group: '(unclosed'}\n", "shard.split_group is not a regular expression"),
    (b"render: {shadow: [5.0, 5.0]}\n", "render.shadow must be in [0, 1], got (5.0, 5.0)"),
    (b"render: {shutter: [0.5, 5.0]}\n", "render.shutter must be in [0, 1], got (0.5, 5.0)"),
    # No upper bound: fps 100000 and a 500-pixel blur ran for minutes without a sample; the rest
    # failed 500 sample indices later, naming the output folder and no setting.
    (b"motion: {fps: 100000}\n", "motion.fps must be at most 240, got 100000"),
    (b"render: {camera_blur: [500, 1000]}\n", "render.camera_blur must be at most 10.0"),
    (b"motion: {origin_height: [-0.5, -0.3]}\n", "motion.origin_height must be above 0.0"),
    (b"motion: {max_reach: 0.3}\n", "motion.max_reach must be at least 0.7, got 0.3"),   # every sample failed
    (b"motion: {table_clearance: 100}\n", "motion.table_clearance must be at most 0.5, got 100"),
    (b"hand: {scale: [50, 60]}\n", "hand.scale must be at most 3.0"),
    (b"motion: " + b"[" * 3000 + b"]" * 3000 + b"\n", "nested too deeply to read"),   # RecursionError
    (b"motion: {fps: [30\n", "not valid YAML (expected ',' or ']', but got '<stream end>' at line 2, column 1)"),
    # From an audit: each was taken without a word, or gave a traceback.
    (b"render: {qp: 20}\nmotion: {fps: 30}\nrender: {preset: fast}\n",
     "not valid YAML (the key 'render' appears twice at line 3, column 1)"),    # the first render: was dropped
    (b"motion: {retries: 1" + b"0" * 5000 + b"}\n", "Exceeds the limit (4300 digits)"),   # ValueError traceback
    (b"motion: {retries: 1000000000}\n", "motion.retries must be at most 1000"),   # ran one sample for ever
    (b"motion: {min_camera_distance: 0}\n", "motion.min_camera_distance must be above 0.0"),
    (b"render: {occlusion_margin: 100}\n", "render.occlusion_margin must be at most 0.1"),
    (b"target: {depth_window: 100000}\n", "target.depth_window must be at most 50"),
    (b"a: 1\n---\nb: 2\n", "holds 2 YAML documents (separated by `---`); keep one"),
    (b"hand: {asset: ''}\n", "hand.asset is empty: give a glTF file"),    # it named the config's folder
])
def test_each_bad_setting_in_a_config_file_is_one_line_naming_the_file(tmp_path, text, expected):
    cfg = tmp_path / "gen.yaml"
    cfg.write_bytes(text)
    out = tmp_path / "out"
    result = run("generate", "--n", 1, "--out", out, "--config", cfg, "--workers", 1, "--quiet")
    line = one_error_line(result)
    assert result.exit_code == 2 and line.startswith(f"error: {cfg}: ") and expected in line, line
    assert not out.exists()


def test_a_json_config_that_does_not_parse_is_reported_as_json_with_where(tmp_path):
    """Every config was read with the YAML parser, and a JSON file cut short was reported as "not
    valid YAML (while parsing a flow mapping)", with no line. What YAML reads of a .json file
    (a trailing comma, a comment) it still reads."""
    cfg = tmp_path / "gen.json"
    cfg.write_text('{"motion": {"fps": 30,}\n')
    result = run("generate", "--n", 1, "--out", tmp_path / "out", "--config", cfg, "--workers", 1, "--quiet")
    assert result.exit_code == 2 and one_error_line(result) == (
        f"error: {cfg}: not valid JSON (Expecting property name enclosed in double quotes at line 1, column 23)")
    from dataengine.config import load_config
    cfg.write_text('{"motion": {"fps": 31}}\n')
    assert load_config(cfg).motion.fps == 31
    cfg.write_text('# made by hand\n{"motion": {"fps": 32,}}\n')
    assert load_config(cfg).motion.fps == 32


def test_numbers_in_exponent_form_are_numbers_in_a_config_file(tmp_path):
    """PyYAML reads YAML 1.1, where 2e-1 is a string: jitter 2e-1 was refused as not a number."""
    from dataengine.config import load_config
    cfg = tmp_path / "gen.yaml"
    cfg.write_text("target: {jitter: 2e-1}\nmotion: {roll_deg: [-1e1, 3E+1], fps: 30, tau: [.05, +.2]}\n")
    loaded = load_config(cfg)
    assert loaded.target.jitter == 0.2 and loaded.motion.roll_deg == (-10.0, 30.0) and loaded.motion.fps == 30
    assert loaded.motion.tau == (0.05, 0.2)
    assert loaded.hash() == load_config(None, target={"jitter": 0.2},
                                        motion={"roll_deg": (-10.0, 30.0), "tau": (0.05, 0.2)}).hash()
    # and YAML 1.2's integers: 010 was read as octal 8
    cfg.write_text("render: {qp: 010}\nmotion: {fps: 0o36}\n")
    assert load_config(cfg).render.qp == 10 and load_config(cfg).motion.fps == 30


@pytest.mark.parametrize("flags, named", [(["--intrinsics", "100,100,10,10"], "--intrinsics"),
                                          (["--depth-scale", "5"], "--depth-scale"),
                                          (["--intrinsics", "100,100,10,10", "--depth-scale", "5"],
                                           "--intrinsics and --depth-scale")])
def test_camera_flags_without_scene_folders_are_refused_not_ignored(tmp_path, flags, named):
    out = tmp_path / "out"
    result = run("generate", "--n", 1, "--out", out, "--sim-scenes", 1, "--workers", 1, "--quiet", *flags)
    assert result.exit_code == 2 and one_error_line(result).startswith(
        f"error: {named} describe the camera of --scenes folders"), result.output
    assert not out.exists()


def test_keypoints_from_mediapipe_without_it_installed_is_refused_before_anything_is_made(tmp_path, monkeypatch):
    """The install hint came after a first sample had been drawn, leaving a 0-sample dataset."""
    from dataengine import keypoints
    from dataengine.errors import UserError

    def missing():
        raise UserError(keypoints.INSTALL_HINT)
    monkeypatch.setattr(keypoints, "_solutions", missing)
    out = tmp_path / "out"
    result = run("generate", "--n", 1, "--out", out, "--keypoints", "mediapipe", "--workers", 1, "--quiet")
    assert result.exit_code == 2 and one_error_line(result) == f"error: {keypoints.INSTALL_HINT}"
    assert not out.exists()


def test_the_keypoint_source_of_a_config_file_is_used_unless_the_flag_is_given(tmp_path):
    good_scene(tmp_path / "rgbd")
    cfg = tmp_path / "gen.yaml"
    cfg.write_text("keypoints: gt+noise\n")
    result = run(*generate_args(tmp_path / "rgbd", tmp_path / "out"), "--config", cfg)
    assert result.exit_code == 0, result.output
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["config"]["keypoints"] == "gt+noise"
    result = run(*generate_args(tmp_path / "rgbd", tmp_path / "out2"), "--config", cfg, "--keypoints", "gt")
    assert json.loads((tmp_path / "out2" / "manifest.json").read_text())["config"]["keypoints"] == "gt"


def test_scenes_keeps_scene_folders_that_are_already_there(tmp_path):
    assert run("scenes", "--n", 1, "--out", tmp_path, "--quiet").exit_code == 0
    boxes = tmp_path / "sim-00000" / "boxes.json"
    boxes.write_text('{"edited": true}')
    result = run("scenes", "--n", 2, "--out", tmp_path, "--quiet")
    assert result.exit_code == 2 and "sim-00000: already exists" in one_error_line(result)
    assert boxes.read_text() == '{"edited": true}' and not (tmp_path / "sim-00001").exists()
    # --keep-existing keeps it as it is and writes the others (a stopped export continues)
    result = run("scenes", "--n", 2, "--out", tmp_path, "--quiet", "--keep-existing")
    assert result.exit_code == 0 and "wrote 1 scene to" in result.output and "kept the 1 scene already there" in result.output
    assert boxes.read_text() == '{"edited": true}' and (tmp_path / "sim-00001" / "boxes.json").is_file()
    result = run("scenes", "--n", 1, "--out", tmp_path, "--quiet", "--keep-existing", "--overwrite")
    assert result.exit_code == 2 and "give one" in one_error_line(result)
    assert run("scenes", "--n", 1, "--out", tmp_path, "--quiet", "--overwrite").exit_code == 0
    assert "edited" not in boxes.read_text()
    # A mistyped --n of 20 digits tested each of its names first: minutes with nothing shown.
    (tmp_path / "sim-00007").mkdir()
    (tmp_path / "sim-7").mkdir()                 # not a name scenes writes
    result = run("scenes", "--n", 10 ** 20, "--seed", 5, "--out", tmp_path, "--quiet")
    assert result.exit_code == 2 and one_error_line(result) == (
        f"error: {tmp_path / 'sim-00007'}: already exists (1 of the {10 ** 20} scene folders do); pass "
        "--keep-existing to keep them and write the others, --overwrite to replace them, or choose another "
        "--out or --seed")


@pytest.mark.parametrize("command", ["generate", "scenes"])
def test_a_negative_seed_is_one_line(tmp_path, command):
    good_scene(tmp_path / "rgbd")
    args = generate_args(tmp_path / "rgbd", tmp_path / "out") if command == "generate" else \
        ["scenes", "--n", 1, "--out", tmp_path / "out", "--quiet"]
    result = run(*args, "--seed", -1)
    assert result.exit_code == 2 and "--seed must be 0 or more" in one_error_line(result)


@pytest.mark.parametrize("main, args, expected", [
    ("gesdata_main", ["generate", "--n", "1", "--out", ""], "an empty argument after --out"),
    ("gesdata_main", ["generate", "--n", "1", "--out="], "--out has an empty value"),
    ("gestrain_main", ["stage1", "--out", "", "--steps", "1"], "an empty argument after --out"),
])
def test_an_empty_argument_is_refused_rather_than_meaning_the_current_folder(tmp_path, monkeypatch, capsys,
                                                                           main, args, expected):
    import cli
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("sys.argv", [main.split("_")[0]] + args)
    with pytest.raises(SystemExit) as stop:
        getattr(cli, main)()
    assert stop.value.code == 2
    assert capsys.readouterr().err.strip() == f"error: {expected} (an unset shell variable?)"
    assert list(tmp_path.iterdir()) == []


def test_an_output_that_is_a_file_is_named_as_such(tmp_path):
    good_scene(tmp_path / "rgbd")
    blocker = tmp_path / "data"
    blocker.write_text("mine")
    result = run(*generate_args(tmp_path / "rgbd", blocker))
    assert result.exit_code == 2 and "is a file, not a dataset folder" in one_error_line(result)
    assert blocker.read_text() == "mine"


@pytest.fixture(scope="module")
def two_samples(tmp_path_factory):
    root = tmp_path_factory.mktemp("two")
    scenes = make_scenes(root / "rgbd", n=1)
    assert run(*generate_args(scenes, root / "out", n=2)).exit_code == 0
    return root / "out"


@pytest.mark.parametrize("args, expected", [
    (["--video", "{tmp}/v.mp4", "--sample", "99"], "--sample 99 is not a sample position here (0..1)"),
    (["--video", "{tmp}/v.mp4", "--sample", "-1"], "--sample -1 is not a sample position here"),
    (["--video", "{tmp}/noext"], "give a video file name ending in .mp4"),
    (["--video", "{tmp}"], "is a folder; give a video file name (.mp4"),
    (["--sample", "1"], "--sample chooses the sample --video shows"),
    (["--sheet", "{tmp}/sheet.txt"], "give an image file name ending in .png"),
    (["--sheet", "{tmp}"], "is a folder"),
    (["--sheet", "{tmp}/s.png", "--max-samples", "0"], "--max-samples must be at least 1"),
    (["--max-samples", "3"], "--max-samples is how many samples the contact sheet shows"),   # was ignored
    (["--max-samples", "12"], "--max-samples is how many samples the contact sheet shows"),  # the default's value too
    (["--sample", "0"], "--sample chooses the sample --video shows"),
    (["--layout", "{tmp}/layout.txt"], "give a layout file name ending in .json, not .txt"),
    (["--layout", "{tmp}/layout"], "ending in .json, not a name with no extension"),
    (["--layout", "{tmp}"], "is a folder; give a layout file name ending in .json"),
])
def test_inspect_outputs_with_bad_arguments_are_one_line(two_samples, tmp_path, args, expected):
    result = run("inspect", two_samples, *[a.format(tmp=tmp_path) for a in args])
    assert result.exit_code == 2 and expected in one_error_line(result)
    assert list(tmp_path.iterdir()) == []
    if "--sample" not in args:     # a bad output path is refused before the summary is printed
        assert result.stdout == ""


def test_inspect_writes_a_foxglove_layout_and_says_its_depth_range(two_samples, tmp_path):
    result = run("inspect", two_samples, "--layout", tmp_path / "fox.json")
    assert result.exit_code == 0, result.output
    lo, hi = map(int, re.search(r"Foxglove layout: .*fox\.json \(depth shown over (\d+)-(\d+) mm\)",
                                result.output).groups())
    depth = json.loads((tmp_path / "fox.json").read_text())["configById"]["Image!depth"]["imageMode"]
    assert (depth["minValue"], depth["maxValue"]) == (lo, hi)     # the line says what the file holds
    assert "Image!video" in json.loads((tmp_path / "fox.json").read_text())["configById"]
    result = run("inspect", two_samples, "--layout", two_samples / "manifest.json")
    assert result.exit_code == 2 and one_error_line(result).endswith(
        "manifest.json: exists and is not a Foxglove layout; give another name (it is never replaced)")
    assert result.stdout == ""                                   # refused before the summary


def test_a_no_video_dataset_s_layout_shows_the_keyframes_in_the_video_s_place(tmp_path):
    """Its largest panel was the video, whose topic a --no-video dataset leaves empty (review)."""
    scenes = make_scenes(tmp_path / "rgbd", n=1)
    assert run(*generate_args(scenes, tmp_path / "out", n=1), "--no-video").exit_code == 0
    assert run("inspect", tmp_path / "out", "--layout", tmp_path / "fox.json").exit_code == 0
    layout = json.loads((tmp_path / "fox.json").read_text())
    assert "Image!video" not in layout["configById"] and layout["layout"]["first"] == "Image!keyframes"


def test_a_folder_named_like_a_video_or_keypoints_under_a_file_is_one_line_before_any_work(two_samples, tmp_path):
    """--video into a folder called v.mp4 said 'give a video file name ending in .mp4', and
    keypoints --out under a file said so only after 5 s of MediaPipe."""
    (tmp_path / "v.mp4").mkdir()
    (tmp_path / "afile").write_text("x")
    result = run("inspect", two_samples, "--video", tmp_path / "v.mp4")
    assert result.exit_code == 2 and one_error_line(result).startswith(f"error: {tmp_path / 'v.mp4'}: is a folder")
    result = run("keypoints", tmp_path / "missing.mp4", "--out", tmp_path / "afile" / "k.json")
    assert result.exit_code == 2 and one_error_line(result).endswith(
        f"cannot write the keypoints there: {tmp_path / 'afile'} is a file, not a folder"), result.output


def _manifest(file="train-00000.mcap", split="train", samples=(0,), **fields) -> str:
    shard = {"file": file, "split": split, "samples": list(samples), "count": len(samples), "bytes": 10}
    return json.dumps({"format": "gesvla-shard", "version": 2, "config_hash": "a", "shards": [shard],
                       "resume_from": 1, **fields})


@pytest.mark.parametrize("text, expected", [("[1, 2]", "a JSON list, not an object"), ("{}", "no format"),
                                            ('{"format": "gesvla-shard", "version": 1, "config_hash": "a", '
                                             '"shards": [1]}', "shard list"),
                                            # another tool's manifest passed inspect --check
                                            (_manifest(format="other"), "format 'other', not 'gesvla-shard'"),
                                            (_manifest(failure_scenes=[1]), "failure_scenes is not an object"),
                                            # hand-edited fields: a traceback from the run's generator, a
                                            # shard read from outside the folder, a newer format read as this
                                            (_manifest(resume_from=-5), "resume_from -5 is not a whole number >= 0"),
                                            (_manifest(failed_indices=[1, "2"]), "failed_indices is not a list"),
                                            (_manifest(config="x"), "config is not an object"),
                                            (_manifest(version=99), "format version 99, newer than this gesdata's"),
                                            (_manifest(version="2"), "version '2' is no format version"),
                                            (_manifest(file="../other/train-00000.mcap"),
                                             "shard '../other/train-00000.mcap' is not a file name in the dataset"),
                                            (_manifest(samples=[0, -1]), "its samples whole numbers >= 0"),
                                            (_manifest(split="test"), "its split must be train or val")])
def test_a_manifest_of_the_wrong_shape_is_one_line_for_inspect_and_generate(tmp_path, text, expected):
    (tmp_path / "manifest.json").write_text(text)
    result = run("inspect", tmp_path)
    assert result.exit_code == 2 and "not a gesdata manifest" in one_error_line(result) and expected in result.stderr
    good_scene(tmp_path / "rgbd")
    result = run(*generate_args(tmp_path / "rgbd", tmp_path))
    assert result.exit_code == 2 and "not a gesdata manifest" in one_error_line(result)
    assert (tmp_path / "manifest.json").read_text() == text


def test_a_scene_warning_is_given_once_whatever_the_worker_count(tmp_path):
    folder = good_scene(tmp_path / "rgbd")
    depth = cv2.imread(str(folder / "depth.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(folder / "depth.png"), (depth // 8).astype(np.uint8))
    args = generate_args(tmp_path / "rgbd", tmp_path / "out", n=2)
    args[args.index("--workers") + 1] = 2
    # A subprocess: the workers' own stderr is the real file descriptor, which CliRunner does not see.
    result = run_cli("gesdata", args + ["--depth-scale", 0.008])
    assert result.returncode == 0, result.stderr
    assert result.stderr.count("depth is 8-bit, treated as relative units") == 1, result.stderr


def test_8bit_depth_at_any_stated_scale_gives_gestures(tmp_path):
    """At 1 m per unit the table is 100 m away: scaled to a tabletop's distance, with its
    meta.json plane (now off) dropped, the scene hosts gestures (no sample at all before)."""
    folder = good_scene(tmp_path / "rgbd")
    depth = cv2.imread(str(folder / "depth.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(folder / "depth.png"), (depth // 8).astype(np.uint8))
    result = run(*generate_args(tmp_path / "rgbd", tmp_path / "out", n=2), "--no-video", "--depth-scale", 1.0)
    assert result.exit_code == 0, result.stderr
    assert "to a median of 0.8 m" in result.stderr and "table_plane ignored" in result.stderr
    assert run("inspect", tmp_path / "out", "--check").exit_code == 0


def test_float_depth_in_millimetres_is_one_line_naming_the_file(tmp_path):
    folder = good_scene(tmp_path / "rgbd")
    depth = cv2.imread(str(folder / "depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
    np.save(folder / "depth.npy", depth)
    (folder / "depth.png").unlink()
    result = run(*generate_args(tmp_path / "rgbd", tmp_path / "out"))
    line = one_error_line(result)
    assert result.exit_code == 2 and "depth.npy: median depth" in line and "in millimetres?" in line, line
    assert not (tmp_path / "out" / "manifest.json").exists()


def test_the_video_tools_on_a_dataset_without_videos_say_so(tmp_path):
    scenes = make_scenes(tmp_path / "rgbd", n=1)
    assert run(*generate_args(scenes, tmp_path / "out", n=1), "--no-video").exit_code == 0
    result = run("inspect", tmp_path / "out", "--video", tmp_path / "v.mp4")
    assert result.exit_code == 2 and "made with --no-video); --sheet draws its keyframes" in one_error_line(result)
    assert not (tmp_path / "v.mp4").exists()
    # It said "sample 0 has no video (made with --no-video); use keyframe_images()": no folder, a Python hint.
    result = run("keyframes", "--eval", tmp_path / "out", "--keypoints", "mediapipe")
    assert result.exit_code == 2 and one_error_line(result) == (
        f"error: {tmp_path / 'out'}: sample 0 has no video (the dataset was made with --no-video); "
        "--eval with --keypoints mediapipe needs a dataset generated with video")


def test_a_bad_detect_mode_is_refused_with_the_built_in_scenes_too(tmp_path):
    result = run("generate", "--n", 1, "--out", tmp_path / "out", "--sim-scenes", 1, "--detect", "bogus", "--quiet")
    assert result.exit_code == 2 and "--detect must be one of auto, off" in one_error_line(result)


def test_ctrl_c_during_scene_export_is_one_line_and_leaves_only_whole_scenes(tmp_path):
    from cli_process import interrupt_cli
    out = tmp_path / "rgbd"
    code, err = interrupt_cli("gesdata", ["scenes", "--n", 200, "--out", out, "--quiet"],
                              ready=lambda: len(list(out.glob("sim-*"))) >= 2)
    last = err.strip().splitlines()[-1]
    assert code == 130 and "Traceback" not in err, err
    scenes = sorted(out.iterdir())
    assert 2 <= len(scenes) < 200 and all(p.name.startswith("sim-") for p in scenes)    # no .partial left
    assert all((p / "meta.json").exists() and (p / "boxes.json").exists() for p in scenes)
    # It said only "interrupted"; the count it gives is what is on disk, and it can be continued.
    assert last == (f"error: interrupted after {len(scenes)} of 200 scenes, each folder whole; the same command "
                    "with --keep-existing writes the others"), last


def test_a_manifest_that_lists_samples_its_shard_lacks_is_a_problem_not_a_traceback(two_samples, tmp_path):
    import shutil
    out = tmp_path / "out"
    shutil.copytree(two_samples, out)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["shards"][0]["samples"][0] = 99
    (out / "manifest.json").write_text(json.dumps(manifest))
    shard = manifest["shards"][0]["file"]
    result = run("inspect", out)
    assert result.exit_code == 2 and f"{shard}: holds no sample 99" in one_error_line(result)
    result = run("inspect", out, "--check")          # every problem listed, the check's own exit code
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert f"{shard}: holds samples the manifest does not list" in result.stderr
    assert "lacks samples it lists (99)" in result.stderr and "check failed" in result.stderr


def test_a_video_that_cannot_be_written_is_one_line(two_samples, tmp_path):
    (tmp_path / "a_file").write_text("")
    places = [tmp_path / "a_file" / "v.mp4"]      # its folder is a file
    if Path("/proc/self").exists():                # Linux: a folder that exists and takes no file
        places.append(Path("/proc/v.mp4"))
    for out in places:
        result = run("inspect", two_samples, "--video", out)
        line = one_error_line(result)                # refused before the video is made
        assert result.exit_code == 2 and (f"{out}: cannot write the video there: {out.parent} is a file" in line
                                          or f"{out.parent}: cannot write {out.name} here" in line), line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


@pytest.mark.parametrize("backend, expect", [
    ("bogus", "MUJOCO_GL='bogus' is not a MuJoCo rendering backend"),
    # glfw with no display: a "context" that MuJoCo's first GL call refuses
    ("glfw", "cannot make an offscreen OpenGL context with MUJOCO_GL='glfw'"),
])
def test_a_rendering_backend_that_cannot_render_is_one_line_before_anything_is_written(tmp_path, backend, expect):
    """They gave a traceback of 40-68 lines (from `import mujoco`, or a worker's initializer), after
    the run had written a manifest and lock: a folder that inspect called an unfinished dataset."""
    import subprocess
    from cli_process import _command, _env
    env = {k: v for k, v in _env().items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.update(MUJOCO_GL=backend, PYOPENGL_PLATFORM="")
    r = subprocess.run(_command("gesdata", ["generate", "--n", 1, "--out", tmp_path / "out", "--workers", 2,
                                            "--quiet"]), capture_output=True, text=True, timeout=300, env=env)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and expect in lines[0], r.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("args, expect", [
    (["generate", "--n", "1e3"], "error: Invalid value for '--n': Input should be a valid integer"),
    (["generate", "--out", "x"], "error: Missing option '--n'."),
    (["generate", "--n", "2", "--bogus"], "error: No such option: --bogus"),
])
def test_a_mistyped_command_line_is_one_line(args, expect):
    """typer printed a usage line, a hint and a boxed panel: five or six lines for one mistake."""
    from cli_process import run_cli
    r = run_cli("gesdata", args)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and r.stderr.startswith(expect), r.stderr
    assert "(see `gesdata generate --help`)" in r.stderr


def test_inspect_json_is_json_alone_on_stdout(two_samples, tmp_path):
    """The check's and the sheet's lines followed the JSON on stdout."""
    result = run("inspect", two_samples, "--json", "--check", "--sheet", tmp_path / "s.png")
    assert result.exit_code == 0 and json.loads(result.stdout)["samples"] == 2
    assert "check passed" in result.stderr and "contact sheet" in result.stderr


def test_a_video_stopped_halfway_leaves_nothing_at_its_path(two_samples, tmp_path, monkeypatch):
    """A Ctrl-C while `inspect --video` wrote left a playable video of its first frames (32 of 120)."""
    import dataengine.inspect as I
    real, calls = I.draw_overlay, []

    def stopped(*args, **kwargs):
        calls.append(1)
        if len(calls) == 5:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(I, "draw_overlay", stopped)
    with pytest.raises(KeyboardInterrupt):
        I.write_video(two_samples, tmp_path / "v.mp4")
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setattr(I, "draw_overlay", real)
    assert I.write_video(two_samples, tmp_path / "v.mp4") == tmp_path / "v.mp4"
    assert [p.name for p in tmp_path.iterdir()] == ["v.mp4"]


def test_a_full_disk_stops_generate_with_one_line_and_keeps_the_closed_shards(tmp_path, monkeypatch):
    import errno
    from dataengine.shards import ShardWriter
    real, calls = ShardWriter.write, []

    def fills_up(self, sample):
        calls.append(1)
        if len(calls) > 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, sample)

    monkeypatch.setattr(ShardWriter, "write", fills_up)
    scenes = make_scenes(tmp_path / "rgbd", n=1)
    out = tmp_path / "out"
    (tmp_path / "gen.yaml").write_text("shard: {max_bytes: 1}\nrender: {video: false}\n")   # a shard per sample
    result = run(*generate_args(scenes, out, n=4), "--config", tmp_path / "gen.yaml")
    line = one_error_line(result)
    assert result.exit_code == 2 and "cannot write the dataset (No space left on device)" in line
    assert "2 samples are on disk" in line and not list(out.glob("*.partial"))
    result = run("inspect", out, "--check")      # what is there is sound, and marked unfinished
    assert result.exit_code == 1 and "incomplete: the last `gesdata generate`" in result.stderr
    assert result.stderr.count("problem:") == 1


def test_a_resumed_run_stopped_before_its_first_shard_is_marked_unfinished(tmp_path, monkeypatch):
    """The manifest says the dataset is unfinished from the run's start, not from its first shard."""
    import errno
    from dataengine.shards import ShardWriter
    scenes = make_scenes(tmp_path / "rgbd", n=1)
    out = tmp_path / "out"
    assert run(*generate_args(scenes, out, n=2), "--no-video").exit_code == 0
    assert run("inspect", out, "--check").exit_code == 0

    def full(self, sample):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ShardWriter, "write", full)
    result = run(*generate_args(scenes, out, n=4), "--no-video")
    assert result.exit_code == 2 and "2 samples are on disk" in one_error_line(result)
    result = run("inspect", out, "--check")
    assert result.exit_code == 1 and "incomplete" in result.stderr


def test_a_full_disk_outside_the_shards_is_one_line(tmp_path, monkeypatch):
    """Candidates found for a scene without boxes are written too (OUT/detected)."""
    import errno
    import dataengine.scenes as scenes_module

    def full(path, candidates, source=None):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    folder = good_scene(tmp_path / "rgbd")
    (folder / "boxes.json").unlink()
    monkeypatch.setattr(scenes_module, "write_candidates", full)
    result = run(*generate_args(tmp_path / "rgbd", tmp_path / "out"))
    line = one_error_line(result)
    assert result.exit_code == 2 and "cannot write (No space left on device: " in line and "good.boxes.json" in line


def test_ctrl_c_while_the_cli_starts_is_one_line_not_a_traceback():
    """Ctrl-C in the half second the CLI module imports (typer, rich, numpy) printed Python's
    KeyboardInterrupt traceback. Here SIGINT arrives as `cli` imports typer."""
    import signal
    import subprocess
    import sys
    root = Path(__file__).resolve().parents[1]
    code = ("import builtins, os, signal\n"
            "real = builtins.__import__\n"
            "def hook(name, *a, **k):\n"
            "    if name == 'typer':\n"
            "        os.kill(os.getpid(), signal.SIGINT)\n"
            "    return real(name, *a, **k)\n"
            "builtins.__import__ = hook\n"
            "import cli\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root)
    assert out.returncode == 130 and out.stderr == "error: interrupted\n", out.stderr
    # Once imported, Ctrl-C means what it did; a process started with it ignored keeps it ignored.
    check = "import signal, cli; print(signal.getsignal(signal.SIGINT) is {})"
    for start, expect in (("signal.default_int_handler", "signal.default_int_handler"), ("signal.SIG_IGN", "signal.SIG_IGN")):
        code = f"import signal; signal.signal(signal.SIGINT, {start})\n" + check.format(expect)
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root)
        assert out.stdout.strip() == "True", (start, out.stdout, out.stderr)
