"""Gesture features h_i: the 12-vector layout and the three keypoint sources (schemas/gesture.py)."""
import cv2
import numpy as np
import pytest

from dataengine.features import depth_on_hand, gesture_features
from dataengine.keypoints import HandNotFound, KeypointTrack, extract_keypoints
from dataengine.shards import Dataset, Sample
from dataengine.worker import depth_units
from schemas import gesture as G
from schemas import landmarks as LM
from schemas.scene import Intrinsics
from shared_data import needs_mediapipe, shared_path

K = Intrinsics(600.0, 600.0, 319.5, 239.5, 640, 480)


def test_the_vector_is_wrist_then_index_mcp_pip_tip_each_x_over_w_y_over_h_depth():
    px = np.arange(42, dtype=float).reshape(21, 2) * 10
    d = 0.5 + np.arange(21) / 100
    h = G.gesture_vector(px, d, 640, 480)
    assert h.shape == (12,) and h.dtype == np.float32
    for j, i in enumerate((LM.WRIST, LM.INDEX_MCP, LM.INDEX_PIP, LM.INDEX_TIP)):
        np.testing.assert_allclose(h[3 * j:3 * j + 3], [px[i, 0] / 640, px[i, 1] / 480, d[i]], rtol=1e-6)
    back_px, back_d = G.keypoints_from_vector(h, 640, 480)
    np.testing.assert_allclose(back_px, px[list(G.KEYPOINTS)], rtol=1e-5)
    np.testing.assert_allclose(back_d, d[list(G.KEYPOINTS)], rtol=1e-6)


def test_gt_features_are_the_ones_the_engine_writes_in_the_label(small_dataset):
    ds = Dataset(small_dataset)
    try:
        for i in range(len(ds)):
            s = ds[i]
            ours = gesture_features(s, s.label["keyframes"], "gt")
            # The shard keeps landmark pixels to 0.01 px (0.005 / 270 in x/W, y/H) and points to 0.01 mm.
            np.testing.assert_allclose(ours, np.array(s.label["gesture"]["features"]), atol=2e-5)
    finally:
        ds.close()


def test_gt_noise_is_reproducible_and_of_the_documented_size(small_dataset):
    s = Dataset(small_dataset)[0]
    kf = s.label["keyframes"]
    a = gesture_features(s, kf, "gt+noise", np.random.default_rng(1))
    b = gesture_features(s, kf, "gt+noise", np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="rng"):
        gesture_features(s, kf, "gt+noise")
    # Statistics over many draws against the model's sigmas.
    noise = G.NoiseModel()
    k = kf[0]
    px, z = s.landmarks_px[k].astype(float), s.landmarks_cam[k][:, 2].astype(float)
    rng = np.random.default_rng(2)
    draws = [noise.apply(px, z, rng) for _ in range(600)]
    dx = np.array([p - px for p, _ in draws])
    dz = np.array([d - z for _, d in draws])
    size = float(LM.hand_size(px))
    assert np.std(dx) / size == pytest.approx(np.hypot(noise.shift, noise.jitter), rel=0.1)
    assert np.corrcoef(dx[:, 0, 0], dx[:, 5, 0])[0, 1] > 0.2        # the hand's shared offset
    np.testing.assert_allclose(dz.std(axis=0), noise.depth_floor + noise.depth_quadratic * z ** 2, rtol=0.15)


def test_unknown_source_is_refused(small_dataset):
    s = Dataset(small_dataset)[0]
    with pytest.raises(ValueError, match="unknown gesture source"):
        gesture_features(s, s.label["keyframes"], "openpose")


# A straight index finger pointing right, 0.5 m away at the wrist and 0.6 m at the tip.
HAND_PX = np.stack([np.linspace(100, 300, 21), np.full(21, 240.0)], axis=1)
HAND_CAM = np.zeros((21, 3))
HAND_CAM[:, 2] = np.linspace(0.5, 0.6, 21)
SCENE = np.full((480, 640), 0.9, np.float32)


def test_depth_on_the_hand_is_the_bones_depth_and_off_it_the_scenes():
    on_bone = [[200.0, 242.0]]                   # half way, 2 px off the bone (radius ~14 px)
    off = [[200.0, 300.0]]
    d = depth_on_hand(np.array(on_bone + off + [[900.0, 10.0]]), HAND_PX, HAND_CAM, SCENE, K)
    assert d[0] == pytest.approx(0.55, abs=0.003)
    assert d[1] == pytest.approx(0.9)
    assert d[2] == 0.0                           # outside the image: no depth at all


def test_depth_where_the_scene_hides_the_hand_is_the_scenes():
    scene = SCENE.copy()
    scene[200:280, 180:220] = 0.3                # an object in front of the finger's middle
    d = depth_on_hand(np.array([[200.0, 240.0], [120.0, 240.0]]), HAND_PX, HAND_CAM, scene, K)
    assert d[0] == pytest.approx(0.3) and d[1] == pytest.approx(0.51, abs=0.003)


def test_a_real_videos_track_reads_d_from_the_depth_camera():
    px = np.repeat(HAND_PX[None], 3, axis=0).astype(np.float32)
    track = KeypointTrack(px, np.zeros((3, 21), np.float32), np.array([True, True, False]), np.full(3, "right"),
                          np.ones(3, np.float32), 640, 480, 30.0, "mediapipe", "clip.mp4")
    depth = SCENE.copy()
    depth[235:246, :] = 0.62
    depth[240, 100] = 0.0                        # a hole at the wrist: the window's median fills it
    h = gesture_features(track, [0], depth=depth)
    np.testing.assert_allclose(h.reshape(4, 3)[:, 2], 0.62, rtol=1e-6)
    np.testing.assert_allclose(h.reshape(4, 3)[:, :2], HAND_PX[list(G.KEYPOINTS)] / [640, 480], rtol=1e-6)
    with pytest.raises(HandNotFound, match="clip.mp4: no hand detected on keyframe"):
        gesture_features(track, [2], depth=depth)


def photo_sample(img: np.ndarray, hand_px: np.ndarray) -> Sample:
    """A one-frame sample whose keyframe is a photo and whose exact hand is `hand_px` at 0.5-0.6 m."""
    h, w = img.shape[:2]
    k = Intrinsics(600.0, 600.0, w / 2 - 0.5, h / 2 - 0.5, w, h)
    ok, jpg = cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    cam = np.zeros((1, 21, 3), np.float32)
    cam[0, :, 2] = np.linspace(0.5, 0.6, 21)
    label = {"sample_index": 7, "num_frames": 1, "keyframes": [0], "intrinsics": k.to_dict()}
    return Sample(label, [], [(0, jpg.tobytes())], depth_units(np.full((h, w), 0.9, np.float32)),
                  hand_px[None].astype(np.float32), cam, np.ones((1, 21), bool))


def test_mediapipe_features_are_mediapipes_pixels_with_the_depth_under_them():
    needs_mediapipe()
    img = cv2.imread(str(sorted(shared_path("hands", "photos").glob("*.jpg"))[0]))[:, :, ::-1].copy()
    mp = extract_keypoints([img], static=True).pixels[0]
    h = gesture_features(photo_sample(img, mp + 1.0), [0], "mediapipe").reshape(4, 3)   # MediaPipe 1 px off
    np.testing.assert_allclose(h[:, :2], mp[list(G.KEYPOINTS)] / [img.shape[1], img.shape[0]], atol=2 / img.shape[0])
    np.testing.assert_allclose(h[:, 2], np.linspace(0.5, 0.6, 21)[list(G.KEYPOINTS)], atol=0.004)
    blank = photo_sample(np.full_like(img, 128), mp)
    with pytest.raises(HandNotFound, match=r"sample 7: MediaPipe finds no hand on keyframe\(s\) \[0\]"):
        gesture_features(blank, [0], "mediapipe")
