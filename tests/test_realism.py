"""The realism score: MediaPipe's landmarks on rendered keyframes against the engine's exact ones."""
import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from cli import gesdata
from dataengine.keypoints import KeypointTrack
from dataengine.realism import _intervals, _record, _summary, format_report, worst_keyframes
from schemas import landmarks as LM
from shared_data import needs_mediapipe
from test_cli import one_error_line

GT = np.stack([np.linspace(100, 300, 21), np.linspace(200, 250, 21)], axis=1)   # a hand 200 px wide


def detections(pixels, sides, size=(1280, 720)) -> KeypointTrack:
    n = len(pixels)
    found = np.array([p is not None for p in pixels])
    px = np.array([np.full((21, 2), np.nan) if p is None else p for p in pixels], np.float32)
    return KeypointTrack(px, np.zeros((n, 21), np.float32), found, np.array(sides), found.astype(np.float32),
                         *size, 30.0, "mediapipe")


def test_errors_are_pixels_and_hand_sizes_against_the_exact_landmarks():
    track = detections([GT + (3.0, 4.0), None, GT + (6.0, 8.0)], ["right", "", "left"])
    records = [_record(0, 10, 5 + j, "right", GT, track, j) for j in range(3)]
    assert records[0]["error_px"] == 5.0 and records[0]["error_frac"] == 5.0 / 200
    palm = np.hypot(*(GT[LM.MIDDLE_MCP] - GT[LM.WRIST]))            # 92.8 px
    assert records[0]["error_palm"] == round(5.0 / palm, 4) and records[2]["error_palm"] == round(10.0 / palm, 4)
    assert records[0]["handedness_ok"] and not records[2]["handedness_ok"]
    assert not records[1]["detected"] and "error_px" not in records[1]
    summary = _summary(records, 0.3, "data")
    assert summary["detection_rate"] == round(2 / 3, 4)
    assert summary["median_error_px"] == 7.5 and summary["median_error_px_at_1280x720"] == 7.5
    assert summary["handedness_agreement"] == 0.5
    assert abs(summary["mean_error_palm"] - 7.5 / palm) < 1e-4
    assert not summary["meets_goals"]                 # 67 % detected is under the 90 % goal


def test_each_keyframe_s_error_is_scaled_to_1280x720_by_its_own_image():
    """A dataset of two image sizes: the goal's figure scales each keyframe by its own diagonal
    (it took the last sample's size for all: here 10 and 20 px, not 5 and 10)."""
    small = _record(0, 0, 0, "right", GT / 2, detections([GT / 2 + (3.0, 4.0)], ["right"], (640, 360)), 0)
    full = [_record(1, 1, j, "right", GT, detections([GT + (3.0, 4.0)] * 2, ["right"] * 2), j) for j in (0, 1)]
    for records in ([small, *full], [*full, small]):
        summary = _summary(records, 0.1, "data")
        assert summary["median_error_px"] == 5.0 and summary["median_error_px_at_1280x720"] == 5.0
        assert set(summary["image"].split(", ")) == {"640x360", "1280x720"}
    assert _summary([small], 0.1, "data")["median_error_px_at_1280x720"] == 10.0


def test_detection_is_given_by_quarter_of_skin_tone_darkest_first():
    found = [False, False, True, False, True, False, True, True]
    lum = [0.2, 0.1, 0.3, 0.25, 0.5, 0.6, 0.9, 0.8]
    track = detections([GT if f else None for f in found], ["right" if f else "" for f in found])
    records = [dict(_record(0, 0, j, "right", GT, track, j), skin_luminance=lum[j]) for j in range(8)]
    assert _summary(records, 0.1, "data")["detection_by_skin_quarter"] == [0.0, 0.5, 0.5, 1.0]
    assert _summary(records[:7], 0.1, "data")["detection_by_skin_quarter"] is None


def test_landmarks_outside_the_image_do_not_count():
    gt = GT.copy()
    gt[LM.INDEX_TIP] = (1300.0, 240.0)               # the fingertip left the picture
    mp = gt.copy()
    mp[LM.INDEX_TIP] = (1270.0, 240.0)               # MediaPipe clamps it inside: not an error we score
    rec = _record(0, 0, 0, "right", gt, detections([mp], ["right"]), 0)
    assert rec["error_px"] == 0.0 and rec["gesture_error_px"] > 0


def test_the_summary_says_which_landmarks_err_and_in_which_direction():
    # MediaPipe reads every landmark 2 px high, and the middle fingertip 10 px short as well;
    # the ring tip is outside the picture in one keyframe, where it does not count.
    a, b = GT + (0.0, -2.0), GT + (0.0, -2.0)
    a[LM.FINGERS["middle"][3]] += (-10.0, 0.0)
    b[LM.FINGERS["middle"][3]] += (-6.0, 0.0)
    gt_b = GT.copy()
    gt_b[16] = (1400.0, 240.0)
    b[16] = gt_b[16] + (50.0, 0.0)
    track = detections([a, b, None], ["right", "right", ""])
    records = [_record(0, 0, 0, "right", GT, track, 0), _record(0, 0, 1, "right", gt_b, track, 1),
               _record(0, 0, 2, "right", GT, track, 2)]
    summary = _summary(records, 0.1, "data")
    by = summary["median_error_px_by_landmark"]
    assert by[LM.WRIST] == 2.0 and by[16] == 2.0
    assert by[12] == round(float(np.median([np.hypot(10, 2), np.hypot(6, 2)])), 2)
    n = 21 + 20                                       # landmarks in the picture over both keyframes
    assert summary["mean_offset_px"] == [round(-16.0 / n, 2), -2.0]
    report = format_report(summary)
    assert f"middle 2.0 2.0 2.0 {by[12]:.1f} |" in report and "dy -2.00 px" in report
    assert _summary(records[2:], 0.1, "data")["median_error_px_by_landmark"] is None


def test_the_bias_by_landmark_is_in_the_hand_s_own_frame_whatever_its_turn_or_side():
    """A rendered landmark MediaPipe puts elsewhere on every view shows as one signed offset along
    or across the hand (the 'labelled hand is short' question: is the wrist label too near the
    knuckles?), where image-frame offsets cancel between views."""
    hand = np.zeros((21, 2))
    hand[LM.MIDDLE_MCP], hand[LM.INDEX_MCP] = (0.0, -90.0), (-25.0, -85.0)   # palm size 90 px
    hand[LM.FINGERS["index"][3]] = (-30.0, -160.0)
    shift = np.zeros((21, 2))
    shift[LM.WRIST] = (0.0, 9.0)                       # 0.1 palm sizes back toward the forearm
    shift[LM.FINGERS["index"][3]] = (-4.5, 0.0)        # 0.05 toward the index side
    records = []
    for turn in (0.0, 90.0, 200.0):
        for mirror in (1.0, -1.0):                     # a left hand, or the palm seen from the other side
            c, s_ = np.cos(np.radians(turn)), np.sin(np.radians(turn))
            M = np.array([[c, -s_], [s_, c]]) @ np.diag([mirror, 1.0])
            gt = hand @ M.T + (640.0, 360.0)
            track = detections([gt + shift @ M.T], ["right"])
            records.append(_record(0, 0, len(records), "right", gt, track, 0))
    summary = _summary(records, 0.1, "data")
    bias = summary["median_offset_palm_by_landmark"]
    assert bias[LM.WRIST] == [-0.1, 0.0] and bias[LM.FINGERS["index"][3]] == [0.0, 0.05]
    assert bias[LM.MIDDLE_MCP] == [0.0, 0.0]
    report = format_report(summary)
    assert "along the hand (wrist to middle knuckle), palm sizes: -0.10 | thumb" in report
    assert "across it (toward the index knuckle), palm sizes: +0.00 | thumb" in report and " +0.05 |" in report


def test_errors_at_another_resolution_are_scaled_to_1280x720():
    track = detections([GT + (3.0, 4.0)], ["right"], (640, 360))
    summary = _summary([_record(0, 0, 0, "right", GT, track, 0)], 0.1, "data")
    assert summary["median_error_px"] == 5.0 and summary["median_error_px_at_1280x720"] == 10.0


def test_the_goals_figures_come_with_95_percent_intervals_over_resampled_scenes():
    """Two sets of 200 samples gave medians 0.3-0.5 px apart: the report says how far another set
    could land. A scene's samples (and a sample's keyframes) are not draws of their own, so they
    are resampled together; the rate's interval is Wilson's over as many keyframes as the spread
    between scenes leaves, so a rate of 0 or 1 has one too, not a width of 0 (review)."""
    def rec(position, error, detected=True, scene=None):
        return {"position": position, "detected": detected, "error_px": error if detected else None,
                "error_px_at_1280x720": error if detected else None, "scene": scene}

    pairs = [rec(i // 2, 4.0 + 0.2 * (i // 2), detected=i % 10 != 9) for i in range(60)]    # 30 samples
    ci = _intervals(pairs)
    lo, hi = ci["median_error_px_at_1280x720_ci95"]
    assert 4.0 <= lo < float(np.median([r["error_px"] for r in pairs if r["detected"]])) < hi <= 9.8
    d_lo, d_hi = ci["detection_rate_ci95"]
    assert d_lo < 0.9 < d_hi <= 1.0
    assert _intervals(pairs) == ci                                           # the same every run
    apart = _intervals([dict(r, position=i) for i, r in enumerate(pairs)])   # as if 60 samples
    a_lo, a_hi = apart["median_error_px_at_1280x720_ci95"]
    assert a_hi - a_lo < hi - lo
    # 40 samples of 10 scenes, the error set by the scene: as wide as 10 draws, not 40.
    by_scene = [rec(i, 4.0 + 0.5 * (i % 10), scene=f"s{i % 10}") for i in range(40)]
    own = [dict(r, scene=None) for r in by_scene]
    s_lo, s_hi = _intervals(by_scene)["median_error_px_at_1280x720_ci95"]
    o_lo, o_hi = _intervals(own)["median_error_px_at_1280x720_ci95"]
    assert s_hi - s_lo > o_hi - o_lo
    assert _intervals(pairs[:18]) == {"detection_rate_ci95": None, "median_error_px_at_1280x720_ci95": None}
    assert _intervals(by_scene[:9] * 3)["detection_rate_ci95"] is None      # 27 samples of 9 scenes
    # No jump between all found and one missed (a percentile interval went from [1, 1] to [0.996, 1]).
    every = [rec(i, 5.0, scene=f"s{i // 16}") for i in range(800)]
    one_miss = [rec(0, 5.0, detected=False, scene="s0"), *every[1:]]
    (lo_all, hi_all), (lo_one, hi_one) = (_intervals(x)["detection_rate_ci95"] for x in (every, one_miss))
    assert hi_all == 1.0 and 0.99 < lo_all < 1.0 and abs(lo_all - lo_one) < 0.005 and hi_one < 1.0
    # Misses bunched in a few scenes widen the interval against the same misses spread out.
    bunched = [rec(i, 5.0, detected=i >= 40, scene=f"s{i // 20}") for i in range(400)]
    spread = [rec(i, 5.0, detected=i % 10 != 0, scene=f"s{i // 20}") for i in range(400)]
    (b_lo, b_hi), (p_lo, p_hi) = (_intervals(x)["detection_rate_ci95"] for x in (bunched, spread))
    assert b_hi - b_lo > p_hi - p_lo
    summary = _summary([_record(j, j, 0, "right", GT, detections([GT + (3.0, 4.0)], ["right"]), 0)
                        for j in range(12)], 0.1, "data")
    assert summary["median_error_px_at_1280x720_ci95"] == [5.0, 5.0]
    assert summary["detection_rate_ci95"] == [round(1 / (1 + 1.96 ** 2 / 12), 4), 1.0]     # Wilson, 12 of 12 keyframes
    assert "at 1280x720 5.0 px (95 % interval 5.00 to 5.00 over the scenes; goal <= 8)" in format_report(summary)


def test_the_worst_are_half_the_largest_misses_and_half_the_largest_errors():
    misses = [{"detected": False, "hand_size_px": s} for s in (50, 300, 120)]
    hits = [{"detected": True, "hand_size_px": 100, "error_frac": e} for e in (0.1, 0.5, 0.02, 0.3)]
    worst = worst_keyframes(misses + hits, 4)
    assert [r.get("error_frac", r["hand_size_px"]) for r in worst] == [300, 120, 0.5, 0.3]
    assert [r["hand_size_px"] for r in worst_keyframes(misses + hits[:1], 4)] == [300, 120, 50, 100]


runner = CliRunner()


def test_realism_command_scores_every_keyframe_and_draws_the_worst(small_dataset, tmp_path):
    needs_mediapipe()
    sheet = tmp_path / "worst.png"
    result = runner.invoke(gesdata, ["realism", str(small_dataset), "--json", "--sheet", str(sheet), "--worst", "4"])
    assert result.exit_code == 0, result.stderr
    report = json.loads(result.stdout)
    keyframes = report["keyframes"]
    assert report["summary"]["keyframes"] == len(keyframes) >= 6 and report["summary"]["samples"] == 6
    assert all(set(r) >= {"sample", "frame", "detected", "hand_size_px"} for r in keyframes)
    img = cv2.imread(str(sheet))
    assert img is not None and img.shape[1] == 4 * 320


@pytest.mark.parametrize("args, expected", [
    (["--max-samples", "0"], "--max-samples must be at least 1, got 0"),
    (["--sheet", "{tmp}/w.png", "--worst", "0"], "--worst must be at least 1"),
    (["--sheet", "{tmp}/w.txt"], "give an image file name ending in .png"),
    (["--views", "3"], "--views must be 1 or 6, got 3"),
    (["--worst", "-1"], "--worst goes with --sheet"),    # had been accepted, doing nothing
])
def test_realism_with_bad_arguments_is_one_line_before_any_work(small_dataset, tmp_path, args, expected):
    result = runner.invoke(gesdata, ["realism", str(small_dataset), *[a.format(tmp=tmp_path) for a in args]])
    assert result.exit_code == 2 and expected in one_error_line(result)
    assert list(tmp_path.iterdir()) == []
