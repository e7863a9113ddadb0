"""Keyframe selection S(·): one keyframe per pause of the hand, in order, from keypoints alone.

Synthetic tracks: a hand of 21 landmarks moves between image positions on minimum-jerk
profiles (as the engine's gestures do) and holds still at each for a known number of frames.
"""
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from cli import gesdata
from dataengine.errors import UserError
from dataengine.keyframes import evaluate_keyframes, find_pauses, score_keyframes, select_keyframes
from dataengine.keypoints import KeypointTrack
from dataengine.trajectory import min_jerk
from schemas import landmarks as LM
from test_cli import one_error_line

FPS = 30
HAND = np.array([[0, 0], [25, -15], [45, -30], [60, -45], [75, -55],            # wrist, thumb
                 [40, -80], [45, -115], [48, -135], [50, -155],                  # index, pointing
                 [20, -85], [22, -95], [25, -90], [27, -80],                     # curled fingers
                 [0, -85], [2, -95], [5, -90], [7, -80],
                 [-18, -78], [-16, -88], [-13, -84], [-11, -76]], float)          # size 155 px


def gesture_track(stops, pauses, moves, scale=1.0):
    """A hand moving from `stops[0] - (200, 0)` through each stop, holding still `pauses[i]` frames.

    Returns (track, true pauses as [start, end) frame ranges).
    """
    pos, truth = [], []
    here = np.asarray(stops[0], float) - (200, 0)
    for stop, hold, move in zip(stops, pauses, moves):
        stop = np.asarray(stop, float)
        s = min_jerk(np.arange(1, move + 1) / move)
        pos += list(here + s[:, None] * (stop - here))
        truth.append((len(pos) - 1, len(pos) - 1 + hold))   # the arrival frame is the first at rest
        pos += [stop] * (hold - 1)
        here = stop
    pos = np.array(pos)
    px = (pos[:, None, :] + HAND[None]) * scale
    F = len(px)
    track = KeypointTrack(px.astype(np.float32), np.zeros((F, LM.COUNT), np.float32), np.ones(F, bool),
                          np.full(F, "right"), np.ones(F, np.float32), int(1280 * scale), int(720 * scale), FPS, "gt")
    return track, truth


def in_order(keyframes, truth) -> bool:
    return len(keyframes) == len(truth) and all(a <= k < b for k, (a, b) in zip(keyframes, truth))


THREE = dict(stops=[(400, 500), (700, 420), (950, 520)], pauses=[14, 12, 18], moves=[20, 16, 18])


def test_one_keyframe_per_pause_in_order():
    track, truth = gesture_track(**THREE)
    keyframes = select_keyframes(track, 3)
    assert in_order(keyframes, truth)
    # Past the slow tails of stopping and starting: well inside each pause.
    assert all(a + 3 <= k < b - 3 for k, (a, b) in zip(keyframes, truth))


def test_jittery_keypoints_and_a_glitch_still_give_one_keyframe_per_pause():
    track, truth = gesture_track(**THREE)
    rng = np.random.default_rng(0)
    track.pixels += rng.normal(0, 0.02 * 155, track.pixels.shape).astype(np.float32)   # 2 % of the hand
    a, b = truth[1]
    track.pixels[(a + b) // 2] += 50    # one frame where the detector jumps a third of a hand
    assert in_order(select_keyframes(track, 3), truth)


def test_missed_detections_inside_a_pause_and_in_motion_are_bridged():
    track, truth = gesture_track(**THREE)
    a, b = truth[0]
    mid = (a + b - 1) // 2
    for k in (mid, mid + 1, truth[1][0] - 5):       # two at the pause's middle, one while moving
        track.detected[k] = False
        track.pixels[k] = np.nan
    keyframes = select_keyframes(track, 3)
    assert in_order(keyframes, truth)
    assert all(track.detected[k] for k in keyframes)   # the keyframe is a frame with a hand
    assert all(a + 3 <= k < b - 3 for k, (a, b) in zip(keyframes, truth))   # not half a split pause


def test_a_pause_the_detector_never_saw_is_not_invented():
    track, truth = gesture_track(**THREE)
    a, b = truth[1]
    track.detected[a - 4:b + 4] = False              # longer than max_gap_s: unknown, not still
    track.pixels[a - 4:b + 4] = np.nan
    assert in_order(select_keyframes(track, 3), [truth[0], truth[2]])


def video_of(track, seed=0):
    """Frames of a still, textured scene with the track's hand drawn as its bones (a camera that
    does not move: only the hand changes pixels), with a little sensor noise on every frame."""
    import cv2
    rng = np.random.default_rng(seed)
    scene = cv2.GaussianBlur(rng.integers(60, 200, (track.height, track.width, 3), dtype=np.uint8), (0, 0), 3)
    frames, width = [], max(2, 14 * track.width // 1280)
    for k in range(len(track)):
        f = scene.copy()
        p = np.nan_to_num(track.pixels[k]).astype(int)   # the hand is drawn whether or not detected
        for a, b in LM.EDGES:
            cv2.line(f, tuple(int(x) for x in p[a]), tuple(int(x) for x in p[b]), (230, 180, 150), width)
        noise = rng.integers(-3, 4, f.shape, dtype=np.int16)
        frames.append(np.clip(f + noise, 0, 255).astype(np.uint8))
    return frames


def test_frames_find_a_pause_the_detector_never_saw():
    from dataengine.keyframes import image_speed
    track, truth = gesture_track(**THREE, scale=0.5)
    frames = video_of(track)
    a, b = truth[1]
    track.detected[a - 4:b + 4] = False              # as in the test above: lost for the whole pause
    track.pixels[a - 4:b + 4] = np.nan
    assert in_order(select_keyframes(track, 3), [truth[0], truth[2]])      # keypoints alone miss it
    keyframes = select_keyframes(track, 3, frames=frames)
    assert in_order(keyframes, truth)
    assert a + 2 <= keyframes[1] < b - 2             # the found pause's middle, not a slow tail
    speed = image_speed(frames, track)               # the frames' own speed: ~0 at rest, high in motion
    assert np.nanmax(speed[a + 2:b - 2]) < 0.35 and np.nanmedian(speed[truth[0][1] + 3:a - 3]) > 1.0
    # A generator of frames works too (a long video is never held whole), a wrong count does not.
    assert select_keyframes(track, 3, frames=iter(frames)) == keyframes
    with pytest.raises(ValueError, match="frames for a track of"):
        image_speed(frames[:-1], track)


def test_frames_that_do_not_change_overrule_landmark_jitter_on_a_still_hand():
    track, truth = gesture_track(**THREE, scale=0.5)
    frames = video_of(track)
    a, b = truth[0]
    # A detector whose landmarks sway by a tenth of a hand at 2 Hz while the hand holds still
    # (as MediaPipe's tracker can on a frozen frame): too smooth for the median to remove.
    t = np.arange(b - a) / FPS
    track.pixels[a:b, :, 0] += (0.1 * 0.5 * 155 * np.sin(2 * np.pi * 2 * t))[:, None].astype(np.float32)
    assert not in_order(select_keyframes(track, 3), truth)
    assert in_order(select_keyframes(track, 3, frames=frames), truth)


def test_without_any_detection_the_frames_alone_find_the_pauses():
    track, truth = gesture_track(**THREE, scale=0.5)
    frames = video_of(track)
    track.detected[:] = False
    track.pixels[:] = np.nan
    assert select_keyframes(track, 3) == []
    assert in_order(select_keyframes(track, 3, frames=frames), truth)   # at a nominal hand size


def test_a_hand_that_never_pauses_gives_no_keyframe():
    t = np.arange(90) / FPS
    centre = np.stack([640 + 250 * np.cos(2 * t), 360 + 150 * np.sin(2 * t)], axis=1)   # ~2 hand sizes / s
    px = centre[:, None, :] + HAND[None]
    track = KeypointTrack(px.astype(np.float32), np.zeros((90, 21), np.float32), np.ones(90, bool),
                          np.full(90, "left"), np.ones(90, np.float32), 1280, 720, FPS, "gt")
    assert select_keyframes(track, 3) == []


def test_more_pauses_than_asked_keeps_the_longest_in_time_order():
    track, truth = gesture_track(stops=[(400, 500), (700, 420), (950, 520)], pauses=[10, 25, 15], moves=[20, 16, 18])
    keyframes = select_keyframes(track, 2)
    assert in_order(keyframes, truth[1:])


def test_thresholds_are_in_hand_sizes_so_resolution_does_not_matter():
    small, truth = gesture_track(**THREE, scale=0.5)
    large, _ = gesture_track(**THREE, scale=2.0)
    assert select_keyframes(small, 3) == select_keyframes(large, 3)
    assert in_order(select_keyframes(small, 3), truth)


def test_stops_shorter_than_min_pause_are_not_pauses():
    track, truth = gesture_track(stops=[(400, 500), (700, 420)], pauses=[3, 15], moves=[20, 16])
    assert len(find_pauses(track)) == 1 and in_order(select_keyframes(track), truth[1:])


@pytest.mark.parametrize("keyframes, expected", [
    ([5, 20], "ok"), ([5], "too few"), ([5, 20, 30], "too many"), ([20, 5], "outside its pause"), ([5, 12], "outside its pause"),
])
def test_score_needs_each_keyframe_in_its_own_targets_pause(keyframes, expected):
    assert score_keyframes(keyframes, [[0, 10], [15, 25]]) == expected


def test_the_rate_of_correct_samples_comes_with_its_95_percent_interval():
    """100 of 100 correct does not show a 98 % goal met: the interval reaches down to 96.3 %.
    Samples of one scene are not draws of their own: failures that share scenes widen it, and it
    is never narrower than Wilson's over independent samples."""
    from dataengine.intervals import bootstrap_picks, clusters_of, rate_interval, wilson_interval
    assert np.allclose(wilson_interval(100, 100), (0.963, 1.0), atol=5e-4)
    assert np.allclose(wilson_interval(0, 100), (0.0, 0.037), atol=5e-4)
    assert np.allclose(wilson_interval(50, 100), (0.4038, 0.5962), atol=5e-4)
    assert np.allclose(wilson_interval(97, 100), (0.9154, 0.9897), atol=5e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    rows = [{"scene": f"s{i // 4}", "ok": i >= 12} for i in range(120)]          # 12 failures in 3 scenes
    bunched = clusters_of(rows, lambda r: r["scene"], lambda r: r["ok"])
    spread = clusters_of([dict(r, ok=i % 10 != 0) for i, r in enumerate(rows)], lambda r: r["scene"], lambda r: r["ok"])
    b, p = rate_interval(bunched, bootstrap_picks(30)), rate_interval(spread, bootstrap_picks(30))
    plain = wilson_interval(108, 120)
    assert b[1] - b[0] > p[1] - p[0] >= plain[1] - plain[0] - 1e-9 and b[0] < plain[0]
    assert rate_interval(clusters_of([{"scene": None, "ok": True}] * 100, lambda r: r["scene"], lambda r: r["ok"]),
                         bootstrap_picks(100)) == wilson_interval(100, 100)
    assert rate_interval([], []) == (0.0, 1.0)


def test_exact_landmarks_of_generated_samples_give_their_labelled_pauses(small_dataset):
    report = evaluate_keyframes(small_dataset, "gt")
    assert report["summary"]["samples"] == 6
    assert report["summary"]["fully_correct"] == 1.0, report["samples"]


runner = CliRunner()


def test_keyframes_eval_command_reports_the_accuracy(small_dataset):
    result = runner.invoke(gesdata, ["keyframes", "--eval", str(small_dataset), "--keypoints", "gt"])
    assert result.exit_code == 0, result.output
    assert "100.0 % of 6 samples fully correct with gt keypoints (95 % interval 61.0-100.0 %" in result.output
    assert "hand found on" not in result.output        # the exact landmarks are on every frame
    bad = runner.invoke(gesdata, ["keyframes", "--eval", str(small_dataset), "--keypoints", "openpose"])
    assert bad.exit_code == 2 and "--keypoints must be one of gt, mediapipe" in one_error_line(bad)


def empty_dataset(small_dataset, folder):
    """A dataset whose run stopped before its first sample: a manifest and no shard."""
    manifest = json.loads((small_dataset / "manifest.json").read_text())
    folder.mkdir()
    (folder / "manifest.json").write_text(json.dumps({**manifest, "shards": [], "splits": {}, "complete": False}))
    return folder


@pytest.mark.parametrize("command", [["keyframes", "--eval"], ["keyframes", "--json", "--eval"], ["realism"],
                                     ["realism", "--sheet", "{tmp}/worst.png"], ["inspect", "--video", "{tmp}/v.mp4"]])
def test_scoring_or_showing_a_dataset_with_no_samples_is_one_line(small_dataset, tmp_path, command):
    """keyframes --eval failed with a TypeError, realism --sheet with max() of an empty sequence,
    and realism alone printed a report of "None px"."""
    empty = empty_dataset(small_dataset, tmp_path / "empty")
    args = [a.format(tmp=tmp_path) for a in command]
    args = args + [str(empty)] if command[0] != "inspect" else [args[0], str(empty), *args[1:]]
    result = runner.invoke(gesdata, args)
    line = one_error_line(result)
    assert result.exit_code == 2 and line.startswith(f"error: {empty}: the dataset has no samples to "), line
    assert line.endswith("(its run ended before the first was written)"), line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"]


def test_keyframes_of_a_keypoints_file_and_a_hand_that_never_pauses(tmp_path):
    track, truth = gesture_track(**THREE)
    track.save(tmp_path / "kp.json")
    result = runner.invoke(gesdata, ["keyframes", str(tmp_path / "kp.json"), "--json"])
    assert result.exit_code == 0 and in_order(json.loads(result.output)["keyframes"], truth)
    track.pixels += np.arange(len(track))[:, None, None] * 8.0    # always drifting: never still
    track.save(tmp_path / "drift.json")
    result = runner.invoke(gesdata, ["keyframes", str(tmp_path / "drift.json")])
    assert result.exit_code == 2
    assert one_error_line(result) == (f"error: {tmp_path / 'drift.json'}: the hand never pauses "
                                      f"(no keyframe in {len(track)} frame(s))")


def test_eval_flags_without_eval_are_refused_not_ignored(tmp_path):
    track, _ = gesture_track(**THREE)
    track.save(tmp_path / "kp.json")
    result = runner.invoke(gesdata, ["keyframes", str(tmp_path / "kp.json"), "--keypoints", "mediapipe",
                                     "--max-samples", "3"])
    assert result.exit_code == 2 and one_error_line(result) == (
        f"error: --keypoints and --max-samples go with --eval DATASET; {tmp_path / 'kp.json'} is read as it is")
    result = runner.invoke(gesdata, ["keyframes", str(tmp_path / "kp.json"), "--keypoints", "gt"])   # the default's value
    assert result.exit_code == 2 and one_error_line(result) == (
        f"error: --keypoints goes with --eval DATASET; {tmp_path / 'kp.json'} is read as it is")


def test_flags_for_one_track_are_refused_with_eval_not_ignored(tmp_path):
    """`--eval DATASET --fps 0` ran, the invalid --fps never looked at, and so did --max 3."""
    result = runner.invoke(gesdata, ["keyframes", "--eval", str(tmp_path), "--fps", "0", "--max", "3"])
    assert result.exit_code == 2 and one_error_line(result) == (
        "error: --max and --fps go with a keypoints file or a video; with --eval each sample's targets and frame "
        "rate are used")


def test_a_keypoints_file_with_no_hand_says_so_not_that_the_hand_never_pauses(tmp_path):
    track, _ = gesture_track(**THREE)
    d = track.to_dict()
    d["detected"] = [False] * len(track)
    d["pixels"] = [None] * len(track)
    path = tmp_path / "kp.json"
    path.write_text(json.dumps(d))
    result = runner.invoke(gesdata, ["keyframes", str(path)])
    assert result.exit_code == 2
    assert one_error_line(result) == f"error: {path}: no hand in any of its {len(track)} frame(s), so no pause to find"


@pytest.mark.parametrize("edit, reason", [
    (lambda d: d.update(detected=["no"] * d["frames"]), "detected holds something other than true and false"),
    (lambda d: d["pixels"].__setitem__(3, None), "a frame marked detected has no pixels"),
    # one landmark was spread over all 21, a NaN read as a hand: another answer, exit 0
    (lambda d: d["pixels"].__setitem__(3, [[1, 2]]), "frame 3's pixels has shape [1, 2], not [21, 2] (21 landmarks)"),
    (lambda d: d["pixels"][3][0].__setitem__(0, float("nan")), "frame 3 is marked detected but its pixels are not all numbers"),
    (lambda d: d.update(width=-1), "width is -1, not a size in pixels"),
    (lambda d: d.update(version=99), "version 99, not 1 (written by another gesdata?)"),
    (lambda d: d["pixels"][3][0].__setitem__(0, 1e300), "frame 3 is marked detected but its pixels are not all numbers")])
def test_a_keypoints_file_whose_detections_are_not_booleans_with_pixels_is_one_line(tmp_path, edit, reason):
    """"detected": ["no", ...] was read as a hand on every frame."""
    track, _ = gesture_track(**THREE)
    d = track.to_dict()
    edit(d)
    path = tmp_path / "kp.json"
    path.write_text(json.dumps(d))
    line = one_error_line(runner.invoke(gesdata, ["keyframes", str(path)]))
    assert line == f"error: {path}: not a keypoints file written by `gesdata keypoints` ({reason})", line


@pytest.mark.parametrize("n", [0, -1])
def test_asking_for_fewer_than_one_keyframe_is_one_line(tmp_path, n):
    """--max 0 said the hand never pauses, and --max -1 quietly dropped the last keyframe."""
    track, _ = gesture_track(**THREE)
    track.save(tmp_path / "kp.json")
    result = runner.invoke(gesdata, ["keyframes", str(tmp_path / "kp.json"), "--max", str(n)])
    assert result.exit_code == 2 and one_error_line(result) == f"error: --max must be at least 1, got {n}"
    with pytest.raises(UserError, match=f"at least 1, got {n}"):
        select_keyframes(track, n)


def test_fps_gives_a_keypoints_file_its_rate(tmp_path):
    """A file written from a frame folder at the assumed 30 fps, really 60: its first stop of 8
    frames lasts 0.13 s, shorter than a pause."""
    track, truth = gesture_track(stops=[(400, 500), (700, 420)], pauses=[8, 20], moves=[20, 16])
    track.save(tmp_path / "kp.json")
    for fps, expected in ((30, truth), (60, truth[1:])):
        result = runner.invoke(gesdata, ["keyframes", str(tmp_path / "kp.json"), "--fps", str(fps), "--json"])
        assert result.exit_code == 0 and in_order(json.loads(result.output)["keyframes"], expected), result.output


def test_an_unknown_keypoint_source_is_one_line_without_eval_too(tmp_path):
    """Without --eval, --keypoints bogus was ignored and the keyframes printed."""
    track, _ = gesture_track(**THREE)
    track.save(tmp_path / "kp.json")
    result = runner.invoke(gesdata, ["keyframes", str(tmp_path / "kp.json"), "--keypoints", "bogus"])
    assert result.exit_code == 2
    assert one_error_line(result) == "error: --keypoints must be one of gt, mediapipe, got 'bogus'"


@pytest.mark.parametrize("content", ['[1, 2]', '{"format": "gesvla-keypoints", "frames": 3}', "not json",
                                     '{"format": "gesvla-keypoints", "frames": 3, "fps": Infinity}'])
def test_a_file_that_is_no_keypoints_file_is_one_line(tmp_path, content):
    path = tmp_path / "kp.json"
    path.write_text(content)
    result = runner.invoke(gesdata, ["keyframes", str(path)])
    assert result.exit_code == 2 and f"{path}: not a keypoints file" in one_error_line(result)


@pytest.mark.parametrize("key", ["detected", "handedness", "score", "pixels", "rel_z"])
def test_a_keypoints_file_whose_lists_disagree_with_its_frame_count_is_one_line(tmp_path, key):
    track, _ = gesture_track(**THREE)
    d = track.to_dict()
    d[key] = d[key][:10]
    path = tmp_path / "kp.json"
    path.write_text(json.dumps(d))
    result = runner.invoke(gesdata, ["keyframes", str(path)])
    line = one_error_line(result)
    assert result.exit_code == 2 and f"{path}: not a keypoints file" in line and f"10 {key}" in line, line


@pytest.mark.parametrize("args, expected", [
    (["--max-samples", "0"], "--max-samples must be at least 1, got 0"),
    (["kp.json"], "not both"),
])
def test_keyframes_eval_with_bad_arguments_is_one_line(small_dataset, args, expected):
    result = runner.invoke(gesdata, ["keyframes", "--eval", str(small_dataset), *args])
    assert result.exit_code == 2 and expected in one_error_line(result)
