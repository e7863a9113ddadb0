"""Hand keypoints from images and videos with MediaPipe (the optional [handpose] extra).

Tests that run MediaPipe skip with the reason when it is not installed; the photos are the shared
ones (skipped when absent). Bad input gives one line naming the file and a non-zero exit.
"""
import json
import os
import re
import sys
from fractions import Fraction
import time
from types import SimpleNamespace

import av
import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from cli import gesdata
from dataengine.errors import UserError
from dataengine.keypoints import (EXTRA_VIEWS, KeypointTrack, extract_keypoints, keypoints_from_path, read_frames,
                                  read_view, refine_box, zoom_boxes)
from schemas import landmarks as LM
from cli_process import fails_if_it_blocks
from shared_data import needs_mediapipe, shared_path
from test_cli import one_error_line

runner = CliRunner()


@pytest.fixture(scope="module")
def photos():
    needs_mediapipe()
    return sorted(shared_path("hands", "photos").glob("*.jpg"))


def rgb(path):
    return cv2.imread(str(path))[:, :, ::-1].copy()


def write_video(path, frames, fps=30):
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.height, s.width = frames[0].shape[:2]
        s.pix_fmt = "yuv420p"
        for f in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


def test_mediapipe_finds_the_hands_on_the_shared_photos(photos):
    found = 0
    for p in photos:
        img = rgb(p)
        track = extract_keypoints([img], static=True)
        if not track.detected[0]:
            continue
        found += 1
        h, w = img.shape[:2]
        px = track.pixels[0]
        assert px.shape == (LM.COUNT, 2) and np.isfinite(px).all()
        assert np.all((px > -0.1 * w) & (px < 1.1 * np.array([w, h])))
        assert track.handedness[0] in ("left", "right") and 0.5 < track.score[0] <= 1
        assert abs(track.rel_z[0, LM.WRIST]) < 1e-3     # MediaPipe's depth is relative to the wrist
        assert LM.hand_size(px) > 20             # not collapsed to a point
    assert found >= 10, f"MediaPipe found hands on {found} of {len(photos)} photos (11 expected)"


def small_hand_in_a_large_frame(img, hand_px=90):
    """The photo shrunk until its hand is `hand_px` across, at the bottom right of a grey 1280x720
    frame (a person at arm's length from a table camera); with the factor and offset used."""
    base = extract_keypoints([img], static=True, zoom=False)
    if not base.detected[0]:
        return None
    f = min(hand_px / LM.hand_size(base.pixels[0]), 500 / max(img.shape[:2]))
    small = cv2.resize(img, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
    h, w = small.shape[:2]
    canvas = np.full((720, 1280, 3), 128, np.uint8)
    x0, y0 = 1000 - w // 2, 720 - h
    canvas[y0:, x0:x0 + w] = small
    return canvas, base, f, (x0, y0)


def test_zoom_finds_small_hands_in_a_large_frame_at_the_right_pixels(photos):
    """A hand of ~90 px in a 1280x720 frame (a person at arm's length from a table camera) is
    mostly missed by the palm detector on the whole frame; the zoomed crops find it, and their
    landmarks land where the photo's own landmarks, scaled and moved, say they are."""
    full = zoomed = 0
    for p in photos:
        made = small_hand_in_a_large_frame(rgb(p))
        if made is None:
            continue
        canvas, base, f, (x0, y0) = made
        full += extract_keypoints([canvas], static=True, zoom=False).detected[0]
        track = extract_keypoints([canvas], static=True)
        if track.detected[0]:
            zoomed += 1
            err = np.linalg.norm(track.pixels[0] - (base.pixels[0] * f + [x0, y0]), axis=1)
            assert np.median(err) < 4, p.name
            assert abs(track.rel_z[0, LM.WRIST]) < 1e-3
    assert zoomed >= full + 4, f"zoom found {zoomed} hands, the whole frame {full}"


def test_static_mode_reads_an_image_the_same_alone_and_after_another(photos):
    """Static mode carried the last image's hand over as its first zoomed crop, so a keyframe
    read 4.6 px from the exact landmarks in a `realism` batch and 5.3 px alone."""
    compared = 0
    for p in photos:
        made = small_hand_in_a_large_frame(rgb(p))
        if made is None or extract_keypoints([made[0]], static=True, zoom=False).detected[0]:
            continue        # only hands the whole frame misses are zoomed into
        canvas = made[0]
        alone = extract_keypoints([canvas], static=True)
        after = extract_keypoints([np.roll(canvas, -40, axis=1), canvas], static=True)
        np.testing.assert_array_equal(after.pixels[1], alone.pixels[0], err_msg=p.name)
        compared += bool(after.detected[0] and alone.detected[0])   # a hand the second image could inherit
    assert compared >= 3


def test_refining_brings_a_small_hand_closer_to_its_landmarks_at_full_size(photos):
    """A photo's hand pasted at ~150 px into a 1280x720 frame is found on the whole frame, but
    from a coarse palm box; the second look at a crop around it lands nearer to the landmarks
    MediaPipe finds on the photo at full size (scaled and moved)."""
    plain, refined = [], []
    for p in photos:
        img = rgb(p)
        base = extract_keypoints([img], static=True, zoom=False, refine=False)
        if not base.detected[0]:
            continue
        f = min(150 / LM.hand_size(base.pixels[0]), 700 / img.shape[0], 1200 / img.shape[1])
        small = cv2.resize(img, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
        h, w = small.shape[:2]
        canvas = np.full((720, 1280, 3), 128, np.uint8)
        x0, y0 = (1280 - w) // 2, 720 - h
        canvas[y0:, x0:x0 + w] = small
        truth = base.pixels[0] * f + [x0, y0]
        for refine, errors in ((False, plain), (True, refined)):
            track = extract_keypoints([canvas], static=True, refine=refine)
            if track.detected[0]:
                errors.append(np.median(np.linalg.norm(track.pixels[0] - truth, axis=1)))
    assert len(refined) >= len(plain) >= 8
    assert np.median(refined) <= 0.75 * np.median(plain), (np.round(plain, 1), np.round(refined, 1))


def test_refine_box_is_three_hand_sizes_around_the_hand_and_inside_the_image():
    hand = np.array([[600.0, 300.0], [700.0, 380.0]])                  # 100 px across
    x0, y0, s = refine_box(1280, 720, hand)
    assert s == 300 and (x0 + s / 2, y0 + s / 2) == (650, 340)
    x0, y0, s = refine_box(1280, 720, np.array([[1250.0, 700.0], [1270.0, 715.0]]))   # small, in a corner
    assert s == 160 and (x0, y0) == (1120, 560)
    assert refine_box(640, 480, np.array([[0.0, 0.0], [400.0, 400.0]])) == (0, 0, 480)


def test_zoom_boxes_cover_the_frame_and_start_at_the_last_hand():
    boxes = zoom_boxes(1280, 720)
    assert [b[2] for b in boxes] == [720] * 3 and boxes[0][0] == 0 and boxes[-1][0] + 720 == 1280
    hand = np.array([[1200.0, 700.0], [1260.0, 640.0]])            # near the bottom-right corner
    first = zoom_boxes(1280, 720, hand)[0]
    x0, y0, s = first
    assert 160 <= s < 720 and x0 + s <= 1280 and y0 + s <= 720
    assert (x0 <= hand[:, 0]).all() and (hand[:, 0] <= x0 + s).all() and (y0 <= hand[:, 1]).all()
    assert [b[2] for b in zoom_boxes(480, 640)] == [480] * 3 and zoom_boxes(480, 640)[-1][1] == 160


class DotFinder:
    """A stand-in for MediaPipe's graph: every landmark at the centroid of the bright pixels,
    reported the way MediaPipe reports them (x times the width is a column index)."""

    def process(self, img):
        w = img[..., 0].astype(np.float64)
        w = np.where(w > 20, w, 0)
        rows, cols = np.indices(w.shape)
        x, y = (cols * w).sum() / w.sum() / img.shape[1], (rows * w).sum() / w.sum() / img.shape[0]
        return SimpleNamespace(multi_hand_landmarks=[SimpleNamespace(landmark=[SimpleNamespace(x=x, y=y, z=0.01)] * 21)],
                               multi_handedness=[SimpleNamespace(classification=[SimpleNamespace(label="Left", score=1)])])


@pytest.mark.parametrize("mirror, degrees", EXTRA_VIEWS)
def test_each_view_maps_its_landmarks_back_to_the_frame(mirror, degrees):
    """A dot read in a mirrored and/or turned view of its crop comes back to its own frame pixel:
    a wrong sign of the turn or the mirror would put it tens of pixels away, a mirror about the
    wrong centre one pixel."""
    img = np.zeros((720, 1280, 3), np.uint8)
    for u, v in ((700, 330), (655, 421), (812, 300)):
        img[:] = 0
        cv2.circle(img, (u, v), 3, (255, 255, 255), -1)
        p, z = read_view(DotFinder(), img, (600, 260, 240), mirror, degrees)
        assert np.abs(p - (u, v)).max() < 0.2, (u, v, p[0])
        assert np.allclose(z, 0.01 * 240)


def test_six_views_of_each_hand_agree_with_one_and_stay_on_it(photos):
    """The median of six views lands near the single view's landmarks on the shared photos (the
    views are of the same hand), and each view alone does too."""
    for p in photos[:6]:
        img = rgb(p)
        one = extract_keypoints([img], static=True)
        six = extract_keypoints([img], static=True, views=6)
        assert one.detected[0] == six.detected[0]
        if not one.detected[0]:
            continue
        size = LM.hand_size(one.pixels[0])
        assert np.median(np.linalg.norm(six.pixels[0] - one.pixels[0], axis=1)) < 0.05 * size, p.name
        assert six.handedness[0] == one.handedness[0] and abs(six.rel_z[0, LM.WRIST]) < 1e-3


def test_a_new_mediapipe_graph_prints_nothing(photos, capfd):
    """The graph starts its models in its own threads and TFLite prints a notice as each starts;
    that happened after the constructor returned, so a command's stderr got an "INFO:" line."""
    from dataengine.keypoints import _hands
    _hands(True, 1, 0.41, 0.5)       # a setting no other test uses: this starts a new graph
    time.sleep(1.0)
    assert capfd.readouterr().err == ""


def test_a_video_read_with_a_restarted_graph_prints_nothing(photos, capfd):
    """Each video restarts the tracking graph (`reset`), whose models again start in their own
    threads and print: that came out while the first frame was still being decoded, and
    `gesdata keypoints FRAMES_DIR` printed a TFLite "Feedback manager" notice."""
    img = rgb(photos[0])

    def decoded_slowly():      # a video's first frame takes a while to decode
        time.sleep(0.5)
        yield img
        yield img

    for _ in range(2):         # a new graph (a setting no other test uses), then the same one again
        assert extract_keypoints(decoded_slowly(), min_detection=0.42).detected.all()
    time.sleep(1.0)
    assert capfd.readouterr().err == ""


def test_handedness_is_the_persons_hand_on_unmirrored_images(photos):
    img = rgb(photos[0])
    plain = extract_keypoints([img], static=True)
    flipped = extract_keypoints([img[:, ::-1].copy()], static=True)
    selfie = extract_keypoints([img], static=True, mirrored=True)
    assert plain.detected[0] and flipped.detected[0]
    assert plain.handedness[0] != flipped.handedness[0]       # a mirror image shows the other hand
    assert plain.handedness[0] != selfie.handedness[0]        # MediaPipe's own label is the selfie one


def test_video_mode_tracks_the_hand_through_a_video(photos, tmp_path):
    img = rgb(photos[0])
    h, w = img.shape[:2]
    h, w = h - h % 2, w - w % 2
    frames = [np.ascontiguousarray(np.roll(img, 3 * k, axis=1)[:h, :w]) for k in range(8)]   # 3 px a frame
    track = keypoints_from_path(write_video(tmp_path / "hand.mp4", frames, fps=25))
    assert len(track) == 8 and track.detected.all() and track.fps == 25 and (track.width, track.height) == (w, h)
    shift = np.median(np.diff(track.pixels[:, :, 0], axis=0))
    assert abs(shift - 3) < 1.0


def test_keypoints_file_round_trips(photos, tmp_path):
    frames = [rgb(photos[0]), np.zeros_like(rgb(photos[0]))]
    track = extract_keypoints(frames, static=True, origin="two frames")
    back = KeypointTrack.load(track.save(tmp_path / "kp.json"))
    assert back.detected.tolist() == [True, False]
    np.testing.assert_allclose(back.pixels[0], track.pixels[0], atol=0.01)
    assert np.isnan(back.pixels[1]).all() and back.handedness.tolist() == track.handedness.tolist()
    assert (back.width, back.height, back.fps, back.method) == (track.width, track.height, track.fps, "mediapipe")


def test_keypoints_command_writes_the_track(photos, tmp_path):
    result = runner.invoke(gesdata, ["keypoints", str(photos[0]), "--out", str(tmp_path / "kp.json")])
    assert result.exit_code == 0, result.stderr
    assert "1 of 1 frame(s) with a hand" in result.output and "fps" not in result.output   # no rate for one image
    assert KeypointTrack.load(tmp_path / "kp.json").detected.tolist() == [True]
    result = runner.invoke(gesdata, ["keypoints", str(photos[0]), "--out", str(tmp_path / "kp.json")])
    assert result.exit_code == 0, result.stderr    # a keypoints file is replaced by the next


@pytest.mark.parametrize("text", ['{"format": "gesvla-shard", "shards": []}', "not json", ""])
def test_keypoints_never_replace_a_file_that_is_not_keypoints(tmp_path, text):
    """--out DATA/manifest.json replaced the dataset's manifest (an audit). Refused before the
    source is even read (here it does not exist)."""
    (tmp_path / "manifest.json").write_text(text)
    result = runner.invoke(gesdata, ["keypoints", str(tmp_path / "none.png"), "--out", str(tmp_path / "manifest.json")])
    assert result.exit_code == 2 and one_error_line(result) == (
        f"error: {tmp_path / 'manifest.json'}: exists and is not a keypoints file; give another name "
        "(it is never replaced)")
    assert (tmp_path / "manifest.json").read_text() == text


def test_an_undecodable_video_is_one_line(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00\x00\x01 this is not a video" * 50)
    result = runner.invoke(gesdata, ["keypoints", str(bad), "--out", str(tmp_path / "kp.json")])
    assert result.exit_code == 2 and str(bad) in one_error_line(result) and "cannot decode" in result.stderr
    assert not (tmp_path / "kp.json").exists()


def write_audio(path):
    with av.open(str(path), "w") as c:
        s = c.add_stream("aac", rate=8000)
        tone = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
        tone.sample_rate = 8000
        for p in [*s.encode(tone), *s.encode()]:
            c.mux(p)
    return path


def test_a_file_without_a_video_stream_is_one_line_that_says_so(tmp_path):
    """An audio-only .mp4 and one without any stream (what a video of no frames is written as)
    said `cannot decode as a video (tuple index out of range)`."""
    with av.open(str(tmp_path / "empty.mp4"), "w") as c:
        s = c.add_stream("libx264", rate=30)
        s.width = s.height = 16
        c.start_encoding()
    for name, why in (("speech.mp4", "only audio"), ("empty.mp4", "no streams at all")):
        path = write_audio(tmp_path / name) if name == "speech.mp4" else tmp_path / name
        result = runner.invoke(gesdata, ["keypoints", str(path), "--out", str(tmp_path / "kp.json")])
        assert result.exit_code == 2 and one_error_line(result) == f"error: {path}: has no video stream ({why})"


def test_frames_that_are_not_there_are_one_line():
    needs_mediapipe()
    with pytest.raises(UserError, match="^a video: has no frames$"):
        extract_keypoints([], origin="a video")
    with pytest.raises(UserError, match="^a video: none of its 2 frames could be read$"):
        extract_keypoints([None, None], origin="a video")


def test_a_video_without_a_hand_is_one_line(tmp_path):
    needs_mediapipe()
    video = write_video(tmp_path / "table.mp4", [np.full((120, 160, 3), 90, np.uint8)] * 5)
    result = runner.invoke(gesdata, ["keypoints", str(video), "--out", str(tmp_path / "kp.json")])
    line = one_error_line(result)
    assert result.exit_code == 2 and str(video) in line and "finds no hand in any of its 5 frame(s)" in line


def test_an_unreadable_frame_keeps_its_place_in_the_video(photos, tmp_path):
    img = rgb(photos[0])
    for k in range(3):
        cv2.imwrite(str(tmp_path / f"frame{k}.png"), img[:, :, ::-1])
    (tmp_path / "frame1.png").write_bytes(b"not a png")
    track = keypoints_from_path(tmp_path)
    assert track.detected.tolist() == [True, False, True]


def test_a_folders_frames_are_read_in_numeric_order(tmp_path):
    """ffmpeg's %d names: 1.png ... 12.png were read 1, 10, 11, 12, 2, ... as text."""
    for k in range(1, 13):
        cv2.imwrite(str(tmp_path / f"{k}.png"), np.full((4, 6, 3), k, np.uint8))
    frames, fps, is_video = read_frames(tmp_path)
    assert [int(f[0, 0, 0]) for f in frames] == list(range(1, 13)) and (fps, is_video) == (30, True)


def test_fps_sets_the_rate_of_a_frame_folder_and_is_refused_outside_a_camera_s_range(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((4, 6, 3), np.uint8))
    assert read_frames(tmp_path, fps=12.5)[1] == 12.5
    for args, fps in ((["keypoints", "--out", str(tmp_path / "kp.json")], "0"), (["keyframes"], "-2"),
                      (["keyframes"], "inf"), (["keypoints", "--out", str(tmp_path / "kp.json")], "1e-300"),
                      (["keyframes"], "1000.0001")):   # :g had said "got 1000"
        result = runner.invoke(gesdata, [*args, str(tmp_path), "--fps", fps])
        assert result.exit_code == 2 and one_error_line(result) == \
            f"error: --fps must be a frame rate from 1 to 1000, got {float(fps):.12g}"
    assert not (tmp_path / "kp.json").exists()


def test_a_video_is_refused_at_a_rate_a_keypoints_file_could_not_hold(tmp_path):
    """A 0.5 fps video gave a keypoints file at 0.5 fps, which `keyframes` then refused as not
    written by `gesdata keypoints`: a video's own rate is held to --fps's range."""
    video = tmp_path / "slow.mp4"
    with av.open(str(video), "w") as c:
        s = c.add_stream("libx264", rate=Fraction(1, 2))
        s.width = s.height = 16
        s.pix_fmt = "yuv420p"
        for p in [*s.encode(av.VideoFrame.from_ndarray(np.zeros((16, 16, 3), np.uint8), format="rgb24")), *s.encode()]:
            c.mux(p)
    result = runner.invoke(gesdata, ["keypoints", str(video), "--out", str(tmp_path / "kp.json")])
    assert result.exit_code == 2 and one_error_line(result) == \
        f"error: {video}: plays at 0.5 fps; videos are read from 1 to 1000 fps"
    assert not (tmp_path / "kp.json").exists()
    before = len(os.listdir("/proc/self/fd"))
    for _ in range(5):   # the refused file is closed, not left to the garbage collector
        with pytest.raises(UserError):
            read_frames(video)
    assert len(os.listdir("/proc/self/fd")) == before


def test_a_keypoints_file_s_fps_is_a_number(tmp_path):
    """"fps": true was read as 1 fps and "30" as 30."""
    track = KeypointTrack(np.zeros((2, LM.COUNT, 2), np.float32), np.zeros((2, LM.COUNT), np.float32),
                          np.ones(2, bool), np.array(["right"] * 2), np.ones(2, np.float32), 64, 48, 30.0, "gt")
    d = track.to_dict()
    (tmp_path / "kp.json").write_text(json.dumps(d))
    assert KeypointTrack.load(tmp_path / "kp.json").fps == 30
    for bad in (True, "30", None):
        (tmp_path / "kp.json").write_text(json.dumps({**d, "fps": bad}))
        with pytest.raises(UserError, match=rf"kp.json: not a keypoints file .*\(fps {re.escape(repr(bad))} is not a "
                                            r"frame rate from 1 to 1000\)$"):
            KeypointTrack.load(tmp_path / "kp.json")


def test_file_names_that_are_not_utf8_and_pipes_among_frames_are_read_safely(tmp_path):
    """OpenCV's imread takes a C string: a name with a byte that is not UTF-8 crashed the process
    (a segfault), and a FIFO named 2b.png blocked the read forever."""
    frames = tmp_path / "frames"
    frames.mkdir()
    for k in range(3):
        cv2.imwrite(str(frames / f"{k}.png"), np.full((8, 8, 3), 40 * k, np.uint8))
    odd = os.fsdecode(bytes(frames) + b"/1\xff.png")
    os.rename(frames / "1.png", odd)
    os.mkfifo(frames / "2b.png")
    with fails_if_it_blocks():
        got = list(read_frames(frames)[0])
    assert [None if f is None else int(f[0, 0, 0]) for f in got] == [0, 40, 80, None]   # 0, 1\xff, 2, 2b
    assert read_frames(odd)[2] is False and int(next(read_frames(odd)[0])[0, 0, 0]) == 40
    os.mkfifo(tmp_path / "kp.json")
    with fails_if_it_blocks(), pytest.raises(UserError, match=r"kp.json: cannot read \(not a regular file \(a pipe, "
                                                             r"socket or device\)\)$"):
        KeypointTrack.load(tmp_path / "kp.json")


def test_a_header_past_opencv_s_pixel_limit_is_one_line(tmp_path):
    """A PNG claiming 65535x65535 raised cv2.error (CV_IO_MAX_IMAGE_PIXELS) as a traceback."""
    import struct
    import zlib
    ok, png = cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))
    png = bytearray(png.tobytes())
    png[16:24] = struct.pack(">II", 65535, 65535)
    png[29:33] = struct.pack(">I", zlib.crc32(bytes(png[12:29])))
    (tmp_path / "huge.png").write_bytes(bytes(png))
    result = runner.invoke(gesdata, ["keypoints", str(tmp_path / "huge.png"), "--out", str(tmp_path / "kp.json")])
    assert result.exit_code == 2 and one_error_line(result) == (
        f"error: {tmp_path / 'huge.png'}: not a readable image (empty, corrupt, too large or an unsupported format)")


def test_frames_too_thin_for_a_hand_get_no_zoom_tiles_and_wide_ones_a_bounded_number():
    """A 4000x2 video made 2001 MediaPipe passes a frame (minutes for 30 frames)."""
    assert zoom_boxes(4000, 2) == [] and zoom_boxes(2, 4000) == []
    wide = zoom_boxes(8000, 100)
    assert len(wide) == 12 and wide[0][0] == 0 and wide[-1][0] + 100 == 8000
    assert len(zoom_boxes(1280, 720)) == 3


def test_frames_lost_from_a_video_keep_the_later_frames_in_their_place(tmp_path, caplog):
    """Packets 10-14 of 40 damaged (their data garbage, their timestamps kept; intra-only, so the
    rest decode): the frames after them are still frames 15-39, not 10-34."""
    path = tmp_path / "damaged.mp4"
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=30)
        s.height, s.width, s.pix_fmt = 32, 32, "yuv420p"
        s.codec_context.gop_size = 1
        s.options = {"tune": "zerolatency"}
        for k in range(40):
            for pkt in s.encode(av.VideoFrame.from_ndarray(np.full((32, 32, 3), 5 * k, np.uint8), format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    with av.open(str(path)) as c:     # where frames 10-14 lie in the file (the index stays intact)
        spans = [(p.pos, p.size) for p in c.demux(c.streams.video[0]) if p.size and 10 <= p.pts // 512 < 15]
    data = bytearray(path.read_bytes())
    for pos, size in spans:
        data[pos:pos + size] = bytes(size)       # zeros: no NAL unit left
    path.write_bytes(bytes(data))
    frames, fps, is_video = read_frames(path)
    frames = list(frames)
    assert len(frames) == 40 and is_video and fps == 30
    assert [k for k, f in enumerate(frames) if f is None] == list(range(10, 15))
    levels = [float(f.mean()) for f in frames if f is not None]
    assert np.allclose(levels, [5.0 * k for k in range(40) if not 10 <= k < 15], atol=3), levels
    assert "5 frame(s) lost; those count as frames without a hand, in their place" in caplog.text


def intra_video(path, codec: str, start: int = 0, tags: dict | None = None, **open_options):
    """40 frames of grey levels 5k at 30 fps from frame time `start`, every one a keyframe, 32x32,
    the stream tagged with `tags`."""
    with av.open(str(path), "w", **open_options) as c:
        s = c.add_stream(codec, rate=30)
        s.metadata.update(tags or {})
        s.height, s.width, s.pix_fmt = 32, 32, "yuv420p"
        s.codec_context.gop_size = 1
        for k in range(40):
            frame = av.VideoFrame.from_ndarray(np.full((32, 32, 3), 5 * k, np.uint8), format="rgb24")
            frame.pts, frame.time_base = start + k, Fraction(1, 30)
            for pkt in s.encode(frame):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    return path


def test_a_video_cut_short_keeps_its_listed_frames_and_says_it_was_cut(tmp_path, caplog):
    """An mp4 with its index first, cut at half: its last 20 frames were dropped without a word
    (a track of 20 frames, '0 frame(s) lost')."""
    path = intra_video(tmp_path / "cut.mp4", "libx264", options={"movflags": "faststart"})
    with av.open(str(path)) as c:     # cut right after frame 19's packet
        end = max(p.pos + p.size for p in c.demux(c.streams.video[0]) if p.size and p.pts // 512 < 20)
    path.write_bytes(path.read_bytes()[:end])
    frames = list(read_frames(path)[0])
    assert len(frames) == 40 and [k for k, f in enumerate(frames) if f is None] == list(range(20, 40))
    assert "20 frame(s) lost (cut short? its container lists 40 frames, 20 are in the file)" in caplog.text


def test_a_matroska_video_cut_short_keeps_its_tagged_length_and_says_it_was_cut(tmp_path, caplog):
    """Matroska and WebM count no frames, so a WebM cut at half read as 20 frames and no warning;
    the track's DURATION tag, which the cut file keeps, says 40."""
    path = intra_video(tmp_path / "cut.webm", "libvpx")
    assert len(list(read_frames(path)[0])) == 40 and "lost" not in caplog.text
    with av.open(str(path)) as c:     # cut where frame 20's packet starts (a block's header comes before it)
        end = min(p.pos for p in c.demux(c.streams.video[0]) if p.size and p.pts * p.time_base >= 20 / 30)
    path.write_bytes(path.read_bytes()[:end])
    frames = list(read_frames(path)[0])
    assert len(frames) == 40 and [k for k, f in enumerate(frames) if f is None] == list(range(20, 40))
    assert ("20 frame(s) lost (cut short? its container says the video runs to 1.33 s (about 40 frames), 20 are in "
            "the file)") in caplog.text


def test_a_complete_matroska_video_is_not_taken_for_one_cut_short(tmp_path, caplog):
    """FFmpeg tags the time a track ends, and the tag counts the last frame's own duration: a track
    from 0.5 s, and one whose last frame shows for 1 s, each read 15 or 30 frames that do not exist."""
    late = intra_video(tmp_path / "late.webm", "libvpx", start=15)
    held = tmp_path / "held.mkv"
    with av.open(str(intra_video(tmp_path / "src.mkv", "libx264"))) as src, av.open(str(held), "w") as out:
        stream = out.add_stream_from_template(src.streams.video[0])
        packets = [p for p in src.demux(src.streams.video[0]) if p.size]
        packets[-1].duration = 1000         # ms: the Matroska time base
        for p in packets:
            p.stream = stream
            out.mux(p)
    for path in (late, held):
        assert len(list(read_frames(path)[0])) == 40
    assert "lost" not in caplog.text


def test_a_duration_tag_outside_matroska_says_nothing_of_the_file(tmp_path, caplog):
    """A stream tag copied from a longer source (NUT keeps any tag) padded a complete clip."""
    path = intra_video(tmp_path / "clip.nut", "libx264", tags={"DURATION": "00:00:05.000000000"})
    with av.open(str(path)) as c:
        assert c.streams.video[0].metadata.get("DURATION") == "00:00:05.000000000"
    assert len(list(read_frames(path)[0])) == 40 and "lost" not in caplog.text


def damaged_raw_h264(path, frames=range(10, 15)):
    """A raw H.264 stream of `intra_video` whose listed frames name a picture parameter set that is
    not there, so each fails to decode (FFmpeg's parser still splits the stream into 40 packets)."""
    intra_video(path, "libx264", format="h264")
    data = bytearray(path.read_bytes())
    with av.open(str(path)) as c:
        starts = [p.pos for p in c.demux(c.streams.video[0]) if p.size]
    for k in frames:
        at = data.index(b"\x00\x00\x01\x65", starts[k]) + 4     # the IDR slice's header
        data[at + 1] &= 0x7F    # the pps_id's first bit (ue(0) is "1"): a PPS id other than 0
    path.write_bytes(bytes(data))
    return path


def test_a_raw_stream_keeps_damaged_frames_in_place(tmp_path, caplog):
    """An .h264 file keeps no timestamps, so a frame that failed to decode was dropped and every
    later frame slid early."""
    path = damaged_raw_h264(tmp_path / "v.h264")
    frames, fps, is_video = read_frames(path)
    frames = list(frames)
    assert (len(frames), fps, is_video) == (40, 30, True)     # 30: the rate x264 put in its header
    assert [k for k, f in enumerate(frames) if f is None] == list(range(10, 15))
    levels = [float(f.mean()) for f in frames if f is not None]
    assert np.allclose(levels, [5.0 * k for k in range(40) if not 10 <= k < 15], atol=3), levels
    assert "5 damaged packet(s), 5 frame(s) lost; those count as frames without a hand, in their place" in caplog.text
    assert "keeps no timestamps" not in caplog.text


def test_a_raw_stream_takes_fps_and_says_when_it_has_no_rate_at_all(tmp_path, caplog):
    """A raw stream's rate was FFmpeg's default of 25 whatever --fps said; --fps wins over its
    header (an encoder writes one even when not told a rate), and where there is neither (raw
    MJPEG) the 25 is named as a guess."""
    assert read_frames(intra_video(tmp_path / "v.h264", "libx264", format="h264"), fps=24)[1] == 24
    path = tmp_path / "v.mjpeg"
    with av.open(str(path), "w", format="mjpeg") as c:
        s = c.add_stream("mjpeg", rate=30)
        s.height, s.width, s.pix_fmt = 32, 32, "yuvj420p"
        for k in range(5):
            for pkt in s.encode(av.VideoFrame.from_ndarray(np.full((32, 32, 3), 40 * k, np.uint8), format="rgb24")):
                c.mux(pkt)
    assert read_frames(path, fps=12)[1] == 12 and "no frame rate" not in caplog.text
    frames, fps, _ = read_frames(path)
    assert len(list(frames)) == 5 and fps == 25
    assert "a raw MJPEG stream keeps no timestamps and its header no frame rate: read at 25 fps" in caplog.text


def b_frame_mp4(path, frames=60):
    """An mp4 of grey levels 4k with B-frames and a keyframe every 30 (libx264's delay gives it an
    edit list)."""
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=30)
        s.height, s.width, s.pix_fmt = 64, 64, "yuv420p"
        s.options = {"bf": "3", "g": "30"}
        for k in range(frames):
            for pkt in s.encode(av.VideoFrame.from_ndarray(np.full((64, 64, 3), 4 * k, np.uint8), format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    return path


def trim(path, seconds: float, from_frame: int) -> None:
    """Rewrite the mp4's one edit-list entry: play `seconds` (mvhd's 1/1000 s) from `from_frame`
    at 30 fps, as a trim without re-encoding does."""
    import struct
    data = bytearray(path.read_bytes())
    at = data.index(b"elst") - 4       # its one entry: duration (movie time), start (media time)
    (shift,) = struct.unpack_from(">i", data, at + 20)
    with av.open(str(path)) as c:
        media = c.streams.video[0].time_base.denominator
    struct.pack_into(">Ii", data, at + 16, round(seconds * 1000), shift + media * from_frame // 30)
    path.write_bytes(bytes(data))


def test_a_video_trimmed_by_an_edit_list_is_not_taken_for_one_cut_short(tmp_path, caplog):
    """A trim without re-encoding (an mp4 edit list: 1 s from 1 s of 2 s) plays 30 frames while
    the index counts 60 samples: the container's count alone padded 30 frames that do not exist."""
    path = b_frame_mp4(tmp_path / "trimmed.mp4")
    assert len(list(read_frames(path)[0])) == 60 and "lost" not in caplog.text
    trim(path, 1.0, 30)
    frames = list(read_frames(path)[0])
    assert 29 <= len(frames) <= 31 and all(f is not None for f in frames), len(frames)
    assert "lost" not in caplog.text


def test_a_video_trimmed_from_mid_gop_reads_the_frames_it_plays(tmp_path, caplog):
    """A trim from frame 35 of 60 (keyframes every 30): the demuxer gives frames 30-34 as discard
    packets, decoded for the ones after them and never shown. Counting their times read 6 lost
    frames and every frame after them late (review)."""
    path = b_frame_mp4(tmp_path / "trimmed.mp4")
    trim(path, 25 / 30, 35)
    with av.open(str(path)) as c:
        assert any(p.is_discard for p in c.demux(c.streams.video[0]))
    frames = list(read_frames(path)[0])
    assert len(frames) == 25 and all(f is not None for f in frames)
    assert np.allclose([f.mean() for f in frames], [4.0 * k for k in range(35, 60)], atol=3)
    assert "lost" not in caplog.text


@pytest.mark.parametrize("p_only", [0, 20])
def test_an_avi_with_b_frames_reads_its_frames_in_order(tmp_path, caplog, p_only):
    """AVI keeps no presentation times: its packets' pts count in decode order, so with B-frames
    the decoded frames' pts ran 1, 4, 3, 5, 2, ... and 60 frames read as 62, 2 of them "lost".
    B-frames may start late (x264's adaptive B-frames; here after 20 P-frames): judging the file
    by its first 16 frames alone misplaced 9 frames of such a one (review)."""
    path = tmp_path / "bframes.avi"
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=30)
        s.height, s.width, s.pix_fmt = 64, 64, "yuv420p"
        s.options = {"bf": "3"}
        written = []
        for k in range(60):     # a bar moving across a brightening frame: B-frames pay off
            img = np.full((64, 64, 3), 4 * k, np.uint8)
            img[:, k % 64:] = 250
            written.append(img)
            frame = av.VideoFrame.from_ndarray(img, format="rgb24")
            if k < p_only:
                frame.pict_type = av.video.frame.PictureType.P if k else av.video.frame.PictureType.I
            for pkt in s.encode(frame):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    with av.open(str(path)) as c:      # the file does have B-frames out of order (after p_only frames)
        pts = [f.pts for p in c.demux(c.streams.video[0]) for f in p.decode()]
    assert pts != sorted(pts) and pts[:p_only] == sorted(pts[:p_only])
    frames = list(read_frames(path)[0])
    assert len(frames) == 60 and all(f is not None for f in frames)
    assert np.allclose([f.mean() for f in frames], [f.mean() for f in written], atol=3)
    assert "lost" not in caplog.text


def test_an_avi_with_b_frames_keeps_a_damaged_packet_s_frame_near_its_place(tmp_path, caplog):
    """Counting frames as they come (no display times), the frames lost to 3 damaged packets of
    60 were padded at the end, frames 57-59 (review); now each is None where its packet failed."""
    path = tmp_path / "damaged.avi"
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=30)
        s.height, s.width, s.pix_fmt = 64, 64, "yuv420p"
        s.options = {"bf": "3"}
        s.codec_context.gop_size = 10
        for k in range(60):
            img = np.full((64, 64, 3), 4 * k, np.uint8)
            img[:, k % 64:] = 250
            for pkt in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    with av.open(str(path)) as c:
        spans = [(p.pos, p.size) for p in c.demux(c.streams.video[0]) if p.size][30:33]
    data = bytearray(path.read_bytes())
    for pos, size in spans:
        data[pos:pos + size] = bytes(size)
    path.write_bytes(bytes(data))
    frames = list(read_frames(path)[0])
    lost = [k for k, f in enumerate(frames) if f is None]
    assert len(frames) == 60 and len(lost) == 3 and all(26 <= k <= 34 for k in lost), lost
    assert "3 frame(s) lost" in caplog.text and "may sit a few frames off" in caplog.text


def test_a_variable_rate_video_keeps_every_frame_and_no_gap(tmp_path, caplog):
    """Frames 1/30, 1/24 and 1/20 s apart (a phone in low light): as many frames as were written,
    none counted lost (placed at a guessed fixed rate, 150 frames read as 758, 608 of them None)."""
    path = tmp_path / "vfr.mp4"
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=30)
        s.height, s.width, s.pix_fmt = 32, 32, "yuv420p"
        s.codec_context.time_base = Fraction(1, 1200)
        t = 0
        for k in range(60):
            frame = av.VideoFrame.from_ndarray(np.full((32, 32, 3), 4 * k, np.uint8), format="rgb24")
            frame.pts, frame.time_base = t, Fraction(1, 1200)
            t += (40, 50, 60)[k % 3]
            for pkt in s.encode(frame):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    frames = list(read_frames(path)[0])
    assert len(frames) == 60 and all(f is not None for f in frames)
    assert np.allclose([f.mean() for f in frames], [4.0 * k for k in range(60)], atol=3)
    assert "lost" not in caplog.text


def test_a_video_keeps_its_own_rate_whatever_fps_says(tmp_path, caplog):
    video = write_video(tmp_path / "v.mp4", [np.zeros((16, 16, 3), np.uint8)] * 3, fps=25)
    assert read_frames(video, fps=12)[1] == 25
    assert "its own rate, 25 fps (--fps is for frame folders, images and raw streams)" in caplog.text


def test_frames_of_different_sizes_are_refused_in_width_x_height():
    needs_mediapipe()
    frames = [np.zeros((60, 80, 3), np.uint8), np.zeros((40, 80, 3), np.uint8)]
    with pytest.raises(UserError, match="^mixed: frame 1 is 80x40 but the first is 80x60 "):
        extract_keypoints(frames, origin="mixed")
    with pytest.raises(UserError, match=r"^mixed: frame 0 is not RGB \(shape \(60, 80\)\)$"):
        extract_keypoints([frames[0][..., 0]], origin="mixed")


def test_an_image_of_another_size_in_a_folder_is_named(tmp_path):
    """It said `frame 1 is (514, 384, 3), expected 384x512x3`: no file, and sizes two ways."""
    needs_mediapipe()
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((60, 80, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "b.png"), np.zeros((40, 80, 3), np.uint8))
    result = runner.invoke(gesdata, ["keypoints", str(tmp_path), "--out", str(tmp_path / "kp.json")])
    assert result.exit_code == 2 and one_error_line(result).startswith(
        f"error: {tmp_path / 'b.png'}: is 80x40 but the folder's first image a.png is 80x60 ")


def test_without_mediapipe_the_command_says_how_to_install_it(tmp_path, monkeypatch):
    from dataengine import keypoints
    keypoints._hands.cache_clear()
    monkeypatch.setitem(sys.modules, "mediapipe.python.solutions", None)   # as if the extra were not installed
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((20, 20, 3), np.uint8))
    result = runner.invoke(gesdata, ["keypoints", str(tmp_path / "a.png"), "--out", str(tmp_path / "kp.json")])
    assert result.exit_code == 2 and "make handpose" in one_error_line(result)
    keypoints._hands.cache_clear()


def test_mediapipe_and_mujoco_share_a_process():
    """Render, detect, render again: MuJoCo's EGL frames do not change once MediaPipe has run."""
    needs_mediapipe()
    from dataengine.config import GenConfig
    from dataengine.worker import Engine
    from synthetic import table_scene
    scene = table_scene(480, 270)
    engine = Engine(GenConfig())
    try:
        before = engine.make_sample(scene, 0, 11)
        extract_keypoints(before.keyframe_images(), static=True)
        extract_keypoints(before.frames()[:10])
        after = engine.make_sample(scene, 0, 11)
    finally:
        engine.close()
    assert [b for _, b in after.keyframes] == [b for _, b in before.keyframes]
    assert [p for _, p in after.video] == [p for _, p in before.video]


def test_an_output_that_is_a_folder_is_refused_before_mediapipe_runs(tmp_path, monkeypatch):
    """It failed only after MediaPipe had read the whole video."""
    import dataengine.keypoints as keypoints
    ran = []
    monkeypatch.setattr(keypoints, "keypoints_from_path", lambda *a, **k: ran.append(1))
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((20, 20, 3), np.uint8))
    (tmp_path / "kp").mkdir()
    result = runner.invoke(gesdata, ["keypoints", str(tmp_path / "a.png"), "--out", str(tmp_path / "kp")])
    assert result.exit_code == 2 and not ran
    assert one_error_line(result) == f"error: {tmp_path / 'kp'}: is a folder; give a file name for the keypoints (.json)"


def test_an_output_that_is_not_json_is_refused_so_the_source_is_never_overwritten(tmp_path, monkeypatch):
    """--out equal to the video (or to a frame of the folder read) replaced it with the keypoints."""
    import dataengine.keypoints as keypoints
    ran = []
    monkeypatch.setattr(keypoints, "keypoints_from_path", lambda *a, **k: ran.append(1))
    image = tmp_path / "a.png"
    cv2.imwrite(str(image), np.zeros((20, 20, 3), np.uint8))
    before = image.read_bytes()
    result = runner.invoke(gesdata, ["keypoints", str(image), "--out", str(image)])
    assert result.exit_code == 2 and not ran and image.read_bytes() == before
    assert one_error_line(result) == f"error: {image}: give a file name ending in .json for the keypoints, not .png"


def test_a_sheet_that_cannot_be_written_is_refused_before_mediapipe_runs(tmp_path, monkeypatch):
    """realism --sheet under a file, or in a folder it cannot write, failed after the whole pass."""
    import dataengine.realism as realism
    ran = []
    monkeypatch.setattr(realism, "realism_score", lambda *a, **k: ran.append(1))
    (tmp_path / "kp.json").write_text("{}")
    sheet = tmp_path / "kp.json" / "deeper" / "worst.png"
    result = runner.invoke(gesdata, ["realism", str(tmp_path), "--sheet", str(sheet)])
    assert result.exit_code == 2 and not ran
    assert one_error_line(result) == (f"error: {sheet}: cannot write the picture there: {tmp_path / 'kp.json'} is a "
                                      "file, not a folder")
