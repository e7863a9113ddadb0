"""The hand model, region rendering and compositing."""
import cv2
import numpy as np
import pytest

import dataengine  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from dataengine.composite import composite
from dataengine.config import HandConfig
from dataengine.geometry import angle_between, project
from dataengine.hand import HandAppearance, HandModel, HandPose, HandShape, sample_hand
from dataengine.render import Region, RegionRenderer, hand_region
from schemas import landmarks as LM
from schemas.scene import Intrinsics

K = Intrinsics(900.0, 905.0, 650.3, 340.7, 1280, 720)
UP = np.array([0.0, -0.8, -0.6])
TARGET = np.array([0.05, 0.1, 0.8])
DIRECTION = np.array([-0.6, 0.5, 0.3]) / np.linalg.norm([-0.6, 0.5, 0.3])


@pytest.fixture(scope="module", params=["skin", "capsules"])
def rig(request):
    hand = HandModel(request.param)
    renderer = RegionRenderer(hand.model, hand.camera_id)
    yield hand, renderer
    renderer.close()


def pose_hand(hand, renderer, side="right", shape=HandShape(), pose=HandPose(), roll=0.3):
    hand.set_hand(side, shape, HandAppearance(sleeve_rgb=None))
    renderer.set_groups(*hand.render_groups)
    hand.point(pose, TARGET, DIRECTION, 0.12, roll, UP)


@pytest.mark.parametrize("side", ["right", "left"])
def test_region_render_matches_the_same_pixels_of_a_full_frame(rig, side):
    hand, renderer = rig
    pose_hand(hand, renderer, side)
    full_rgb, full_depth = renderer.render(hand.data, K)
    region = hand_region(*hand.bounding_spheres(), K)
    rgb, depth = renderer.render(hand.data, K, region)
    ys, xs = region.slices
    assert (full_depth > 0).sum() > 2000
    # A pixel whose centre lies on the silhouette's edge may be drawn in one projection and not in
    # the other (float rounding of the two matrices): a few such ties, on the edge only.
    drawn = (full_depth[ys, xs] > 0).astype(np.uint8)
    edge = cv2.morphologyEx(drawn, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    colour_differs = np.abs(rgb.astype(int) - full_rgb[ys, xs]).max(axis=2) > 1
    differ = colour_differs | (np.abs(depth - full_depth[ys, xs]) >= 1e-4)
    assert differ.sum() <= 3 and not (differ & ~edge).any(), f"{differ.sum()} pixels differ"
    # The region holds every hand pixel of the full frame.
    outside = full_depth.copy()
    outside[ys, xs] = 0
    assert not outside.any()


def test_region_with_odd_offset_also_matches(rig):
    hand, renderer = rig
    pose_hand(hand, renderer)
    full_rgb, _ = renderer.render(hand.data, K)
    region = Region(777, 3, 301, 219)
    rgb, _ = renderer.render(hand.data, K, region)
    assert np.abs(rgb.astype(int) - full_rgb[region.slices]).max() <= 1


def test_a_sphere_s_image_fills_its_region_exactly_anywhere_in_the_picture():
    # Points all over each sphere, projected: those in the picture lie inside its region, off
    # the axis and near the edges too (the square bound f·r/(z - r) missed them by up to 9 px
    # there), and for a sphere wholly in the picture the region is no wider than they are (to
    # the gaps between the samples).
    rng = np.random.default_rng(0)
    n = rng.normal(size=(4000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    checked = 0
    for _ in range(300):
        c = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), rng.uniform(0.3, 1.2)])
        r = rng.uniform(0.005, 0.08)
        uv = project(c + r * n, K)
        in_view = (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height)
        region = hand_region(c[None], np.array([r]), K, margin=0, align=1)
        if not in_view.any():
            continue
        assert region is not None
        lo = np.array([region.x0, region.y0])
        hi = lo + (region.w, region.h)
        assert np.all(uv[in_view] >= lo - 1e-6) and np.all(uv[in_view] <= hi + 1e-6)
        if in_view.all():
            assert np.all(uv.min(axis=0) - lo < 2) and np.all(hi - uv.max(axis=0) < 2)
            checked += 1
    assert checked > 100


def test_landmark_pixels_lie_on_the_rendered_hand(rig):
    hand, renderer = rig
    rng = np.random.default_rng(0)
    for _ in range(6):
        side, shape, appearance, pose = sample_hand(rng, HandConfig())
        hand.set_hand(side, shape, appearance)
        renderer.set_groups(*hand.render_groups)
        hand.point(pose, TARGET, DIRECTION, 0.12, rng.uniform(-0.4, 1.0), UP)
        _, depth = renderer.render(hand.data, K)
        uv = np.round(project(hand.landmarks(), K)).astype(int)
        on_hand = depth[uv[:, 1], uv[:, 0]] > 0
        assert on_hand.all(), f"landmarks off the hand: {[LM.NAMES[i] for i in np.nonzero(~on_hand)[0]]}"


def test_rendered_depth_is_metric(rig):
    hand, renderer = rig
    pose_hand(hand, renderer)
    _, depth = renderer.render(hand.data, K)
    tip = hand.landmarks()[LM.INDEX_TIP]
    u, v = np.round(project(tip, K)).astype(int)
    # The tip landmark sits just inside the fingertip: the surface there is within a finger radius.
    assert abs(depth[v, u] - tip[2]) < 0.012


@pytest.mark.parametrize("side", ["right", "left"])
def test_index_ray_passes_through_the_target(rig, side):
    hand, renderer = rig
    pose_hand(hand, renderer, side)
    lm = hand.landmarks()
    assert angle_between(lm[LM.INDEX_TIP] - lm[LM.INDEX_MCP], TARGET - lm[LM.INDEX_MCP]) < 1e-6
    assert np.linalg.norm(TARGET - lm[LM.INDEX_TIP]) == pytest.approx(0.12)


def test_skin_is_drawn_instead_of_the_capsules():
    hand = HandModel("skin")
    renderer = RegionRenderer(hand.model, hand.camera_id)
    try:
        pose_hand(hand, renderer)
        _, skin_depth = renderer.render(hand.data, K)
        renderer.set_groups((3,), ())     # the primitives instead
        _, caps_depth = renderer.render(hand.data, K)
        renderer.set_groups((), ())       # neither
        _, none_depth = renderer.render(hand.data, K)
    finally:
        renderer.close()
    assert not none_depth.any()
    both = (skin_depth > 0) & (caps_depth > 0)
    # The skin wraps the primitives: nearly the same silhouette, and (but for decimation and
    # blend-skinning error of a millimetre or two) never behind their surface.
    assert both.sum() > 0.9 * (caps_depth > 0).sum()
    assert np.mean(skin_depth[both] <= caps_depth[both] + 0.002) > 0.98


@pytest.mark.parametrize("side", ["right", "left"])
def test_a_dark_hand_s_palm_is_lighter_than_its_back_and_a_light_hand_s_is_not(side):
    """Palms carry little melanin: the skin's texture runs from the back's colour to the palm's
    (`hand.palm_rgb`), recoloured per sample and re-sent to the GPU when it changes."""
    from dataengine.hand import SKIN_TONES
    hand = HandModel("skin")
    renderer = RegionRenderer(hand.model, hand.camera_id)
    hand.model.light_diffuse[:] = 0          # the headlight alone: both faces lit alike
    x = np.array([1.0, 0.0, 0.0])
    mean = {}
    try:
        for tone in ("dark", "light"):
            hand.set_hand(side, HandShape(), HandAppearance(skin_rgb=tuple(SKIN_TONES[-1 if tone == "dark" else 0]),
                                                            sleeve_rgb=None))
            renderer.set_groups(*hand.render_groups)
            hand.set_joints(HandPose())
            for face, z in (("back", -1.0), ("palm", 1.0)):     # the hand's +z (its back) away or toward us
                zz = np.array([0.0, 0.0, z])       # (a left hand is mirrored across y: +z is its back too)
                hand.set_root(np.stack([x, np.cross(zz, x), zz], axis=1), np.array([-0.04, 0.0, 0.5]))
                rgb, depth = renderer.render(hand.data, K)
                mean[tone, face] = rgb[depth > 0].astype(float).mean()
    finally:
        renderer.close()
    assert mean["dark", "palm"] > 1.5 * mean["dark", "back"], mean
    assert 0.8 < mean["light", "palm"] / mean["light", "back"] < 1.1, mean


def test_left_hand_is_the_mirror_of_the_right(rig):
    hand, _ = rig
    hand.set_hand("right", HandShape(), HandAppearance())
    right = hand.local_landmarks(HandPose())
    hand.set_hand("left", HandShape(), HandAppearance())
    left = hand.local_landmarks(HandPose())
    assert np.allclose(left, right * [1, -1, 1], atol=1e-9)
    assert right[LM.FINGERS["thumb"][0], 1] > 0  # thumb on +y for the right hand


def test_shape_scale_scales_the_landmarks(rig):
    hand, _ = rig
    hand.set_hand("right", HandShape(finger_length=(1, 1, 1, 1, 1)), HandAppearance())
    base = hand.local_landmarks(HandPose())
    hand.set_hand("right", HandShape(scale=1.1, finger_length=(1, 1, 1, 1, 1)), HandAppearance())
    assert np.allclose(hand.local_landmarks(HandPose()), base * 1.1, atol=1e-9)
    hand.set_hand("right", HandShape(finger_length=(1, 1.2, 1, 1, 1)), HandAppearance())
    longer = hand.local_landmarks(HandPose())
    index = LM.FINGERS["index"]
    assert np.linalg.norm(longer[index[3]] - longer[index[0]]) == pytest.approx(
        1.2 * np.linalg.norm(base[index[3]] - base[index[0]]), rel=1e-6)


def test_a_depth_without_holes_is_its_own_occlusion_depth():
    from dataengine.worker import occlusion_depth
    depth = np.random.default_rng(1).uniform(0.3, 2.0, (90, 120)).astype(np.float64)
    occ = occlusion_depth(depth)
    assert occ.dtype == np.float32 and np.array_equal(occ, depth.astype(np.float32))
    depth[40, 50] = 0                              # one hole: it takes the farthest depth around it
    depth[40, 55] = 3.0
    occ = occlusion_depth(depth)
    assert occ[40, 50] == np.float32(3.0)
    kept = depth > 0
    assert np.array_equal(occ[kept], depth[kept].astype(np.float32))


def test_depth_holes_are_filled_for_the_depth_test_so_a_hidden_hand_stays_hidden():
    from dataengine.worker import occlusion_depth
    h, w = 120, 160
    depth = np.full((h, w), 1.0, np.float32)
    depth[:, :80] = 0.5                            # a near wall on the left, table behind on the right
    rng = np.random.default_rng(0)
    holes = np.zeros((h, w), bool)
    for _ in range(25):                            # the sensor's blob-shaped dropouts, on the wall
        y, x = rng.integers(10, h - 10), rng.integers(5, 55)
        holes[max(0, y - 5):y + 5, max(0, x - 5):x + 5] = True
    depth[holes] = 0
    depth[:, 78:84] = 0                            # a dropout along the wall's edge
    depth[100:, 100:] = 0                          # a hole far larger than HOLE_FILL_PX
    occ = occlusion_depth(depth)
    assert np.all(occ[holes] == 0.5)              # holes in the wall take the wall's depth
    assert np.all(occ[:, 80:84] == 1.0)            # edge holes take the far side: never cut the hand
    assert np.all(occ[117:, 117:] == 0)            # a big hole stays unknown (far) past 15 px in
    # A hand at 0.7 m across both: hidden behind the wall as a whole, not in speckles.
    hand_depth = np.zeros((h, w), np.float32)
    hand_depth[20:100, 20:140] = 0.7
    hand_rgb = np.full((h, w, 3), 220, np.uint8)
    background = np.full((h, w, 3), 100, np.uint8)
    _, raw = composite(background, depth, hand_rgb, hand_depth, feather=False)
    _, filled = composite(background, occ, hand_rgb, hand_depth, feather=False)
    assert raw[20:100, 20:60].any()                # the raw depth lets it show through the holes
    assert not filled[20:100, 20:78].any() and filled[20:100, 84:140].all()


@pytest.fixture(scope="module")
def engine():
    """A generation engine whose right hand points at TARGET from DIRECTION (with a sleeve)."""
    from dataengine.config import GenConfig
    from dataengine.worker import Engine
    engine = Engine(GenConfig())
    engine.hand.set_hand("right", HandShape(), HandAppearance())
    engine.hand.point(HandPose(), TARGET, DIRECTION, 0.12, 0.3, UP)
    yield engine
    engine.close()


def scene_at(k: Intrinsics, depth: float):
    """The parts of a prepared scene the placement checks read: intrinsics and a flat occlusion depth."""
    from types import SimpleNamespace
    return SimpleNamespace(scene=SimpleNamespace(intrinsics=k), occlusion=np.full((720, 1280), depth, np.float32))


def test_a_pose_whose_forearm_runs_behind_a_wall_is_refused(engine):
    arm = engine.hand.forearm_points()
    assert arm.shape == (12, 3) and np.all(arm[:, 2] > 0)
    assert not engine._arm_through_scene(scene_at(K, 3.0))
    assert engine._arm_through_scene(scene_at(K, 0.3))      # a wall at 0.3 m
    assert not engine._arm_through_scene(scene_at(K, 0.0))  # no depth: nothing to run through


def test_a_point_in_an_object_is_refused_and_one_behind_it_is_not(engine):
    """A gesture took a fingertip 11 mm into a cup that stood on the pointing ray (an audit
    against the objects' true shapes). A point is in the scene from the occlusion margin behind
    the surface the camera sees to as deep as the scene is solid there: an object as deep as it
    is wide, anything else SOLID_DEPTH. Farther back it is behind the surface, hidden, allowed."""
    from dataengine.geometry import backproject
    from dataengine.worker import OBJECT_SOLID_MAX, SOLID_DEPTH
    from synthetic import table_scene
    prep = engine.prepare(table_scene(480, 270))
    k = prep.scene.intrinsics
    margin = engine.cfg.render.occlusion_margin

    def inside(u, v, behind):
        z = float(prep.occlusion[v, u])
        return engine._inside_scene(prep, backproject(u, v, z + behind, k)[None])

    x0, y0, x1, y1 = prep.scene.candidates[0].box          # a block 33 x 27 px, about 6.5 cm: 4 cm deep
    u, v = (x0 + x1) // 2, (y0 + y1) // 2
    solid = float(prep.solid[v, u])
    assert min((x1 - x0) / k.fx, (y1 - y0) / k.fy) * prep.occlusion[v, u] > OBJECT_SOLID_MAX
    assert solid == pytest.approx(OBJECT_SOLID_MAX)
    assert not inside(u, v, -0.01) and not inside(u, v, margin / 2)    # in front of it; touching it
    assert inside(u, v, 0.02) and inside(u, v, solid - 0.005)
    assert not inside(u, v, solid + 0.005)                               # behind it
    # On the block's outline the table beside it is farther: a point there may be just behind the
    # block, which depth cannot tell from inside it, so it is let be.
    assert not inside(x0, v, 0.02) and inside(x0 + 6, v, 0.02)
    u, v = 20, 250                                                       # the table, no candidate
    assert prep.solid[v, u] == np.float32(SOLID_DEPTH)
    assert inside(u, v, 0.02) and not inside(u, v, SOLID_DEPTH + 0.005)


@pytest.mark.parametrize("sleeve", [None, (0.2, 0.3, 0.5)])
def test_the_arm_ends_where_the_forearm_or_its_sleeve_stops(sleeve):
    from dataengine.hand import FOREARM_LEN
    hand = HandModel()
    for side in ("right", "left"):
        hand.set_hand(side, HandShape(scale=1.1, forearm_width=1.1), HandAppearance(sleeve_rgb=sleeve))
        hand.point(HandPose(), TARGET, DIRECTION, 0.12, 0.3, UP)
        arm = hand.forearm_points()
        axis = (arm[6] - arm[11]) / np.linalg.norm(arm[6] - arm[11])   # toward the forearm's far end
        wrist = hand.data.xpos[hand.model.body(f"{side}_forearm").id]
        tip, rim = hand.arm_end()[0], hand.arm_end()[1:]
        # The capsule's far cap (radius 0.0295 times scale and width), or the sleeve 4 cm past it.
        radius = 0.0295 * 1.1 * 1.1 if sleeve is None else hand.model.geom_size[hand.model.geom(f"{side}_sleeve").id, 0]
        reach = FOREARM_LEN * 1.1 + radius if sleeve is None else (FOREARM_LEN + 0.04) * 1.1
        assert (tip - wrist) @ axis == pytest.approx(reach, abs=1e-6)
        assert np.linalg.norm(np.cross(tip - wrist, axis)) < 2e-3      # on the axis (1 mm below the joint)
        # The rim: the end's full width, round the axis where the cap starts (or at the flat end).
        base = tip - (radius if sleeve is None else 0.0) * axis
        assert len(rim) == 12 and np.allclose((rim - base) @ axis, 0, atol=1e-9)
        assert np.allclose(np.linalg.norm(rim - base, axis=1), radius, atol=1e-9)


def test_a_pose_whose_arm_ends_in_the_picture_is_refused(engine):
    """The arm ends at about the elbow, so its end must lie outside the picture or behind the scene."""
    end = engine.hand.arm_end()
    wide = Intrinsics(300.0, 300.0, 640.0, 360.0, 1280, 720)
    u, v = project(end[0], wide)
    assert 0 < u < 1280 and 0 < v < 720               # a wide view sees where the arm ends
    assert np.all(project(end, K)[:, 0] > 1280)         # the test camera does not
    assert engine._arm_end_in_view(scene_at(wide, 3.0))
    assert not engine._arm_end_in_view(scene_at(wide, end[:, 2].min() - 0.1))  # a surface in front hides it
    assert engine._arm_end_in_view(scene_at(wide, 0.0))                        # no depth: nothing hides it
    assert not engine._arm_end_in_view(scene_at(K, 3.0))
    # The tip just past the left border while the rim of the end is still in the picture.
    shifted = Intrinsics(300.0, 300.0, 640.0 - u - 3.0, 360.0, 1280, 720)
    rim_u = project(end[1:], shifted)[:, 0]
    assert project(end[0], shifted)[0] < 0 and rim_u.max() > 2
    assert engine._arm_end_in_view(scene_at(shifted, 3.0))


def test_no_frame_of_a_generated_gesture_shows_the_end_of_the_arm():
    """Sample 8 on built-in scene 0 showed the arm ending in mid-air before the check (part of the
    end showed in a fifth of samples); every moving frame of samples 6-9 there is checked."""
    import dataclasses
    from dataengine.config import GenConfig
    from dataengine.generation import SimSceneRef, load_source
    from dataengine.worker import Engine, sample_seed
    cfg = GenConfig()
    engine = Engine(dataclasses.replace(cfg, render=dataclasses.replace(cfg.render, video=False)))
    seen, frames = [], {"on": False, "n": 0}
    set_root, render_video = engine.hand.set_root, engine._render_video

    def placed(*args):          # the video sets each moving frame's root pose
        set_root(*args)
        if frames["on"]:
            frames["n"] += 1
            seen.append(engine._arm_end_in_view(frames["prep"]))

    def rendering(prep, *args):
        frames.update(on=True, prep=prep)
        try:
            return render_video(prep, *args)
        finally:
            frames["on"] = False

    engine.hand.set_root, engine._render_video = placed, rendering
    try:
        scene = load_source(SimSceneRef(0))
        for i in range(6, 10):
            engine.make_sample(scene, i, sample_seed(0, i))
    finally:
        engine.close()
    assert frames["n"] > 40 and not any(seen)


def test_hand_behind_an_object_is_hidden():
    h, w = 40, 60
    background = np.full((h, w, 3), 100, np.uint8)
    scene_depth = np.full((h, w), 1.0, np.float32)
    scene_depth[:, :30] = 0.5                     # an object at 0.5 m on the left half
    scene_depth[0:5, :] = 0                       # a hole: counts as far
    hand_rgb = np.full((h, w, 3), 220, np.uint8)
    hand_depth = np.zeros((h, w), np.float32)
    hand_depth[10:30, 10:50] = 0.7                # a hand at 0.7 m across both halves
    hand_depth[0:5, 10:50] = 0.7
    out, mask = composite(background, scene_depth, hand_rgb, hand_depth, feather=False)
    assert not mask[10:30, 10:30].any() and (out[10:30, 10:30] == 100).all()    # behind the object
    assert mask[10:30, 30:50].all() and (out[10:30, 30:50] == 220).all()        # in front of the table
    assert mask[0:5, 10:50].all()                                               # over the hole
    assert (out[35:, :] == 100).all()                                           # no hand, no change


def test_feathered_edges_blend_only_hand_colour():
    background = np.zeros((20, 20, 3), np.uint8)
    hand_rgb = np.full((20, 20, 3), 200, np.uint8)
    hand_depth = np.zeros((20, 20), np.float32)
    hand_depth[5:15, 5:15] = 0.5
    out, mask = composite(background, np.zeros((20, 20), np.float32), hand_rgb, hand_depth, feather=True)
    assert (out[~mask] == 0).all()                     # nothing bleeds outside the hand
    assert (out[8:12, 8:12] == 200).all()              # the inside is the hand's colour
    edge = out[5, 8:12, 0]
    assert ((edge > 0) & (edge < 200)).all()           # the edge is a blend, not a step


def test_sampled_hands_cover_left_and_right_and_skin_range():
    rng = np.random.default_rng(0)
    hands = [sample_hand(rng, HandConfig()) for _ in range(300)]
    right = sum(1 for h in hands if h[0] == "right") / len(hands)
    assert 0.6 < right < 0.8
    lum = [np.mean(h[2].skin_rgb) for h in hands]
    assert min(lum) < 0.3 and max(lum) > 0.75
    fixed = [sample_hand(rng, HandConfig(augment=False)) for _ in range(5)]
    assert all(f == fixed[0] for f in fixed) and fixed[0][0] == "right"
    # The fixed hand kept right whatever the setting: right_fraction 0 gave right hands.
    lefts = [sample_hand(rng, HandConfig(augment=False, right_fraction=0.0)) for _ in range(5)]
    assert all(f == (("left",) + fixed[0][1:]) for f in lefts)


def test_window_updates_of_the_video_frame_equal_a_full_conversion():
    from dataengine.video import I420Frame
    rng = np.random.default_rng(0)
    bg = rng.integers(0, 255, (72, 100, 3), dtype=np.uint8)
    frame = I420Frame(bg)
    patch = rng.integers(0, 255, (20, 30, 3), dtype=np.uint8)
    frame.paste(40, 10, patch)
    full = bg.copy()
    full[10:30, 40:70] = patch
    assert np.abs(frame.rgb().astype(int) - I420Frame(full).rgb().astype(int)).max() == 0
    frame.reset(40, 10, 30, 20)
    assert np.array_equal(frame.rgb(), I420Frame(bg).rgb())


def test_scene_noise_estimate_recovers_added_noise():
    from dataengine.composite import scene_noise_sigma
    rng = np.random.default_rng(0)
    base = np.tile(np.linspace(40, 200, 200, dtype=np.float32), (150, 1))
    for sigma in (0.0, 3.0, 6.0):
        img = np.clip(base[..., None] + rng.normal(0, sigma, (150, 200, 3)), 0, 255).astype(np.uint8)
        est = scene_noise_sigma(img)
        assert abs(est - sigma) < 0.35 * sigma + 0.6


@pytest.mark.parametrize("quality", [35, 75, 95])
@pytest.mark.parametrize("subsampling", ["4:2:0", "4:4:4"])
def test_a_jpeg_scene_s_quality_and_subsampling_are_read_from_its_file(tmp_path, quality, subsampling):
    from dataengine.composite import _CV_SAMPLING, jpeg_settings
    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality,
                                         cv2.IMWRITE_JPEG_SAMPLING_FACTOR, _CV_SAMPLING[subsampling]])
    (tmp_path / "a.jpg").write_bytes(buf.tobytes())
    found = jpeg_settings(tmp_path / "a.jpg")
    assert (found.quality, found.subsampling) == (quality, subsampling)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    (tmp_path / "b.jpg").write_bytes(b"not an image")
    assert jpeg_settings(tmp_path / "a.png") is None and jpeg_settings(tmp_path / "b.jpg") is None


def test_only_the_blocks_the_hand_changed_are_compressed_as_the_scene_was():
    from dataengine.composite import JPEG_GRID, JpegSettings, match_compression
    rng = np.random.default_rng(1)
    original = rng.integers(0, 255, (64, 96, 3), dtype=np.uint8)
    window = original.copy()
    window[20:30, 40:52] = (230, 180, 150)                     # the hand, within blocks (1, 2) and (1, 3)
    out = match_compression(window, original, JpegSettings(40, "4:2:0"))
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(window, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 40])
    coded = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    g = JPEG_GRID
    touched = (slice(g, 2 * g), slice(2 * g, 4 * g))
    assert np.array_equal(out[touched], coded[touched]) and not np.array_equal(out[touched], window[touched])
    untouched = np.ones(out.shape[:2], bool)
    untouched[touched] = False
    assert np.array_equal(out[untouched], original[untouched])
    assert match_compression(original, original, JpegSettings(40, "4:2:0")) is original


def test_motion_blur_streaks_along_the_motion_only():
    from dataengine.composite import Look
    h, w = 60, 80
    background = np.zeros((h, w, 3), np.uint8)
    hand_rgb = np.full((h, w, 3), 200, np.uint8)
    hand_depth = np.zeros((h, w), np.float32)
    hand_depth[25:35, 35:45] = 0.5
    far = np.zeros((h, w), np.float32)
    look = Look(shutter=1.0)
    out, _ = composite(background, far, hand_rgb, hand_depth, look=look, motion=(16.0, 0.0))
    lit = out[..., 0] > 20
    rows, cols = np.nonzero(lit)
    assert cols.max() - cols.min() > 10 + 8            # streaked along x...
    assert rows.max() - rows.min() <= 10 + 2           # ...not along y
    still, _ = composite(background, far, hand_rgb, hand_depth, look=look, motion=(0.0, 0.0))
    still_cols = np.nonzero(still[..., 0] > 20)[1]
    assert still_cols.max() - still_cols.min() <= 10


def test_contact_shadow_darkens_only_the_table_and_fades_with_height():
    from dataengine.composite import shadow_window
    on_table = np.ones((100, 100), bool)
    on_table[:, 60:] = False                            # an object's side, not table
    pts = np.array([[50.0, 50.0]])
    low = shadow_window(pts, np.array([8.0]), np.array([0.01]), on_table, 0.5, (100, 100))
    high = shadow_window(pts, np.array([8.0]), np.array([0.12]), on_table, 0.5, (100, 100))
    assert shadow_window(pts, np.array([8.0]), np.array([0.3]), on_table, 0.5, (100, 100)) is None
    (ys, xs), shade = low
    assert shade.dtype == np.uint8                      # light kept, 255 = none taken
    full = np.full((100, 100), 255)
    full[ys, xs] = shade
    assert full[50, 50] < 0.85 * 255 and full[50, 50] >= 0.5 * 255 - 1 and np.all(full[:, 60:] == 255)
    (ys2, xs2), shade2 = high
    full2 = np.full((100, 100), 255)
    full2[ys2, xs2] = shade2
    assert full2[50, 50] > full[50, 50]


def test_hand_noise_windows_of_any_size_come_from_the_tile_and_vary():
    from dataengine.composite import NOISE_ONE, NoiseTile
    rng = np.random.default_rng(0)
    tile = NoiseTile(rng, period=64, reach=(100, 100))
    base = tile.array[:64, :64]
    for shape in [(10, 20, 3), (64, 64, 3), (150, 90, 3)]:        # the last one is past the reach
        a, b = tile.window(rng, shape), tile.window(rng, shape)
        assert a.shape == shape and not np.array_equal(a, b)
        assert np.isin(a[:, :, 0], base[:, :, 0]).all()          # values read from the tile
        assert abs(float(a.std()) / NOISE_ONE - 1.0) < 0.2
    # wrapping: the window continues the tile periodically, sliced or gathered
    for size in (100, 130):
        big = tile.window(np.random.default_rng(1), (size, size, 3))
        assert np.array_equal(big[:size - 64], big[64:]) and np.array_equal(big[:, :size - 64], big[:, 64:])


@pytest.mark.parametrize("motion", [(3.0, 1.0), (7.0, 5.0), (24.0, -6.0)])
def test_8bit_streak_is_within_a_grey_level_of_the_float_sum_of_its_copies(motion):
    import cv2
    from dataengine.composite import apply_streak, motion_streak
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 255, (90, 120, 4), dtype=np.uint8), (0, 0), 2)
    image[30:60, 40:90] = 230
    streak = motion_streak(*motion)
    kernel, offsets = streak
    f = cv2.filter2D(image.astype(np.float32), -1, kernel, borderType=cv2.BORDER_CONSTANT)
    acc = np.zeros_like(f)
    h, w = f.shape[:2]
    for ox, oy in offsets:
        acc[max(oy, 0):h + min(oy, 0), max(ox, 0):w + min(ox, 0)] += \
            f[max(-oy, 0):h - max(oy, 0), max(-ox, 0):w - max(ox, 0)]
    reference = acc / len(offsets)
    assert np.abs(apply_streak(image, streak).astype(float) - reference).max() <= 1.0


def test_aim_rotations_take_the_ray_to_each_direction_one_at_a_time_or_together():
    from dataengine.hand import aim_rotations
    rng = np.random.default_rng(3)
    ray = np.array([0.9, 0.1, -0.2])
    dirs = np.vstack([rng.normal(size=(7, 3)), -UP])          # the last points straight along -up
    rolls = rng.uniform(-1, 1, len(dirs))
    R = aim_rotations(ray, dirs, UP, rolls)
    for k, Rk in enumerate(R):
        assert np.allclose(Rk @ Rk.T, np.eye(3)) and np.isclose(np.linalg.det(Rk), 1.0)
        assert np.allclose(Rk @ (ray / np.linalg.norm(ray)), dirs[k] / np.linalg.norm(dirs[k]))
        assert np.allclose(Rk, aim_rotations(ray, dirs[k:k + 1], UP, rolls[k:k + 1])[0], atol=1e-12)


def test_the_arm_end_of_a_root_pose_is_where_placing_the_hand_puts_it(rig):
    hand, renderer = rig
    pose_hand(hand, renderer)
    local = hand.arm_end_local()
    tip, direction, up = TARGET - 0.1 * DIRECTION, DIRECTION, UP
    R, t = hand.root_poses(tip[None], direction[None], np.array([0.4]), up)
    hand.place(tip, direction, 0.4, up)
    assert np.allclose(local @ R[0].T + t[0], hand.arm_end(), atol=1e-9)
