"""A rigged glTF hand with WebXR joints: mesh, skin weights, bind pose, and our 21 landmarks."""
import json
import struct

import numpy as np
import pytest
from typer.testing import CliRunner

from cli import gesdata
from dataengine.errors import UserError
from dataengine.hand_asset import PARENTS, load_hand_asset
from schemas import landmarks as LM
from shared_data import shared_path
from test_cli import one_error_line

runner = CliRunner()


@pytest.fixture(scope="module", params=["right", "left"])
def asset(request):
    return load_hand_asset(shared_path("hands", "webxr_generic_hand", f"{request.param}.glb"))


def test_landmarks_are_the_joints_of_the_file(asset):
    """The landmarks (from the skin's bind matrices) are where the file's node tree puts the joints."""
    lm = asset.landmarks
    assert lm.shape == (LM.COUNT, 3)
    for i, name in enumerate(LM.WEBXR_NAMES):
        np.testing.assert_allclose(lm[i], asset.rest[LM.WEBXR_JOINTS.index(name), :3, 3], atol=1e-6)


def test_the_hand_is_a_human_hand_in_metres(asset):
    lm = asset.landmarks
    length = np.linalg.norm(lm[LM.INDEX["middle_tip"]] - lm[LM.WRIST])
    assert 0.15 < length < 0.22
    for chain in LM.FINGERS.values():     # each finger runs away from the wrist, knuckle to tip
        reach = np.linalg.norm(lm[list(chain)] - lm[LM.WRIST], axis=1)
        assert np.all(np.diff(reach) > 0)


def test_joint_frames_follow_webxr_minus_z_toward_the_fingertip(asset):
    for j, parent in enumerate(PARENTS):
        if parent <= 0:                   # the wrist, and the bones that start at it
            continue
        R, p = asset.bind[parent, :3, :3], asset.bind[parent, :3, 3]
        bone = asset.bind[j, :3, 3] - p
        assert (R.T @ bone)[2] / np.linalg.norm(bone) < -0.9, LM.WEBXR_JOINTS[j]


def test_skin_weights_bind_each_vertex_to_nearby_joints(asset):
    w = asset.weights
    assert w.shape == (len(asset.mesh.vertices), 25)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-5)
    tips = [LM.WEBXR_JOINTS.index(n) for n in LM.WEBXR_JOINTS if n.endswith("-tip")]
    carrying = w.max(axis=0) > 0
    assert not carrying[tips].any() and carrying.sum() == 20      # WebXR tips are end points, not bones
    # Skin bound mostly to a phalanx lies on that bone, within a finger's radius of the segment from
    # its joint to the next (the palm's bones start at the wrist and are wider apart: left out).
    for j in np.flatnonzero(carrying):
        if PARENTS[j] <= 0:
            continue
        verts = asset.mesh.vertices[w[:, j] > 0.8]
        a, b = asset.bind[j, :3, 3], asset.bind[j + 1, :3, 3]
        t = np.clip((verts - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
        dist = np.linalg.norm(verts - (a + t[:, None] * (b - a)), axis=1)
        assert len(verts) > 10 and np.median(dist) < 0.012, LM.WEBXR_JOINTS[j]


def test_a_left_asset_is_mirrored_into_the_right_hand_the_right_asset_gives():
    """The two WebXR files are one hand and its mirror image (their rigs differ by a few degrees
    and millimetres): in our right-hand frame each bone must face the same way, its back (z) out of
    the back of the hand. A mirror that flipped the frames' y kept them rotations but turned every
    back axis into the palm, and every finger of a left asset bent backwards."""
    from dataengine.hand_asset import asset_skeleton
    right, left = (asset_skeleton(load_hand_asset(shared_path("hands", "webxr_generic_hand", f"{s}.glb")))
                   for s in ("right", "left"))
    np.testing.assert_allclose(np.sort(left.vertices, axis=0), np.sort(right.vertices, axis=0), atol=1e-5)
    for a, b in zip(left.bones, right.bones):
        assert a.body == b.body and np.linalg.norm(a.pos - b.pos) < 0.008, a.body
        assert np.linalg.det(a.R) == pytest.approx(1.0) and np.all(np.einsum("ij,ij->j", a.R, b.R) > 0.99), a.body


def glb_with(tmp_path, edit) -> str:
    """A copy of the right hand with its glTF JSON changed by `edit`."""
    data = shared_path("hands", "webxr_generic_hand", "right.glb").read_bytes()
    (n,) = struct.unpack_from("<I", data, 12)
    gltf = json.loads(data[20:20 + n])
    edit(gltf)
    text = json.dumps(gltf).encode()
    text += b" " * (-len(text) % 4)
    rest = data[20 + n:]
    out = struct.pack("<4sII", b"glTF", 2, 20 + len(text) + len(rest)) + struct.pack("<I4s", len(text), b"JSON") + text + rest
    path = tmp_path / "edited.glb"
    path.write_bytes(out)
    return str(path)


def rename(*names):
    def edit(gltf):
        for node in gltf["nodes"]:
            if node.get("name") in names:
                node["name"] = "bone_" + node["name"]
    return edit


def test_missing_joints_are_one_line_naming_the_file_and_the_joints(tmp_path):
    path = glb_with(tmp_path, rename("index-finger-tip", "thumb-metacarpal"))
    with pytest.raises(UserError) as e:
        load_hand_asset(path)
    assert str(e.value) == (f"{path}: the skin lacks WebXR hand joint(s) thumb-metacarpal, index-finger-tip "
                            "(it has 25 joints; names must follow the WebXR Hand Input spec)")
    result = runner.invoke(gesdata, ["hand-asset", path])
    assert result.exit_code == 2 and one_error_line(result) == f"error: {e.value}"


@pytest.mark.parametrize("content, reason", [(b"not a gltf at all", "not a glTF file"),
                                             (b'{"asset": {"version": "2.0"}}', "no skin")])
def test_a_file_that_is_no_rigged_hand_is_one_line(tmp_path, content, reason):
    path = tmp_path / "hand.gltf"
    path.write_bytes(content)
    result = runner.invoke(gesdata, ["hand-asset", str(path)])
    line = one_error_line(result)
    assert result.exit_code == 2 and str(path) in line and reason in line


def swap_names(a, b):
    def edit(gltf):
        for node in gltf["nodes"]:
            node["name"] = {a: b, b: a}.get(node.get("name"), node.get("name"))
    return edit


def no_inverse_bind_matrices(gltf):
    del gltf["skins"][0]["inverseBindMatrices"]


@pytest.mark.parametrize("edit, reason", [
    (swap_names("index-finger-tip", "middle-finger-tip"),
     "index-finger-tip lies 4"),     # 40-50 degrees off index-finger-phalanx-distal's -Z
    (swap_names("ring-finger-phalanx-distal", "pinky-finger-phalanx-distal"), "are joint names swapped?"),
    (no_inverse_bind_matrices, "lie 0 mm apart in the bind pose (are the skin's inverseBindMatrices missing?)"),
])
def test_a_skeleton_that_is_no_hand_is_one_line(tmp_path, edit, reason):
    path = glb_with(tmp_path, edit)
    result = runner.invoke(gesdata, ["hand-asset", path])
    line = one_error_line(result)
    assert result.exit_code == 2 and line.startswith(f"error: {path}: ") and reason in line, line


def set_path(*keys_and_value):
    *keys, value = keys_and_value
    def edit(gltf):
        d = gltf
        for k in keys[:-1]:
            d = d[k(gltf) if callable(k) else k]
        d[keys[-1]] = value
    return edit


@pytest.mark.parametrize("edit, reason", [
    # Each was "cannot read this glTF (IndexError('list index out of range'))" or a bare KeyError.
    (set_path("skins", 0, "inverseBindMatrices", 999), "accessor 999 does not exist (the file has "),
    (set_path("meshes", 0, "primitives", 0, "attributes", "POSITION", -1), "accessor -1 does not exist"),
    (set_path("accessors", lambda g: g["skins"][0]["inverseBindMatrices"], "bufferView", 99),
     "bufferView 99 does not exist (the file has "),
    (set_path("bufferViews", 0, "buffer", 3), "buffer view 0 refers to buffer 3, and the file has 1"),
    (set_path("skins", 0, "joints", 0, 4000), "node 4000 does not exist"),
    (set_path("accessors", 0, "count", "many"), "cannot read this glTF ("),
    (lambda g: g["accessors"][0].pop("count"), "a required field 'count' is missing"),
    (set_path("accessors", lambda g: g["skins"][0]["inverseBindMatrices"], "type", "MAT3"),
     "holds 'MAT3' of componentType 5126, which this reader does not read"),   # was "field 5126 is missing"
    (set_path("nodes", {}), "its nodes is not a list"),
])
def test_a_gltf_that_refers_to_what_it_lacks_says_what(tmp_path, edit, reason):
    path = glb_with(tmp_path, edit)
    line = one_error_line(runner.invoke(gesdata, ["hand-asset", path]))
    assert line.startswith(f"error: {path}: ") and reason in line, line


def glb_with_data(tmp_path, accessor_of, edit, json_edit=None) -> str:
    """A copy of the right hand with the float data of one accessor (`accessor_of(gltf)` gives
    its index) changed in place by `edit(array)`, and optionally its JSON by `json_edit`."""
    data = bytearray(shared_path("hands", "webxr_generic_hand", "right.glb").read_bytes())
    (n,) = struct.unpack_from("<I", data, 12)
    gltf = json.loads(data[20:20 + n])
    acc = gltf["accessors"][accessor_of(gltf)]
    view = gltf["bufferViews"][acc["bufferView"]]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc["type"]]
    start = 20 + n + 8 + view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    values = np.frombuffer(bytes(data[start:start + 4 * width * acc["count"]]), "<f4").reshape(acc["count"], width).copy()
    edit(values)
    data[start:start + values.nbytes] = values.astype("<f4").tobytes()
    if json_edit is not None:
        json_edit(gltf)
        text = json.dumps(gltf, separators=(",", ":")).encode()
        assert len(text) <= n
        data[20:20 + n] = text + b" " * (n - len(text))
    path = tmp_path / "edited.glb"
    path.write_bytes(bytes(data))
    return str(path)


def positions(gltf):
    return gltf["meshes"][0]["primitives"][0]["attributes"]["POSITION"]


def bind_matrices(gltf):
    return gltf["skins"][0]["inverseBindMatrices"]


def swap_fingers(a, b):
    def edit(gltf):
        for j in ("metacarpal", "phalanx-proximal", "phalanx-intermediate", "phalanx-distal", "tip"):
            swap_names(f"{a}-finger-{j}", f"{b}-finger-{j}")(gltf)
    return edit


def fewer_vertices(gltf):
    gltf["accessors"][positions(gltf)]["count"] -= 500


def test_a_hand_generate_could_not_use_or_would_label_wrongly_is_one_line(tmp_path):
    """Each passed `hand-asset` and then, in generate, raised a traceback (triangles past the
    vertices, a NaN vertex), labelled the pinky as the index (whole fingers' names swapped: every
    bone still points along its parent), or drew 500 poses and blamed the scenes (a 17 m hand)."""
    def nan_vertex(v):
        v[0, 0] = np.nan

    def bigger(m):        # inverse bind translations x100: the bind pose 100 times the size
        m[:, 12:15] *= 100
    cases = [(lambda: glb_with_data(tmp_path, positions, nan_vertex),
              "mesh 0 has 1 vertex position(s) that are not numbers"),
             (lambda: glb_with_data(tmp_path, positions, lambda v: None, fewer_vertices), "has a triangle index"),
             (lambda: glb_with(tmp_path, swap_fingers("index", "pinky")),
              "the knuckles lie in the order pinky middle ring index away from the thumb, not index middle ring "
              "pinky: are the fingers' joint names swapped?"),
             (lambda: glb_with_data(tmp_path, bind_matrices, bigger),
              "cm from wrist to middle fingertip, not a human hand's")]
    for make, reason in cases:
        path = make()
        result = runner.invoke(gesdata, ["hand-asset", path])
        line = one_error_line(result)
        assert result.exit_code == 2 and line.startswith(f"error: {path}: ") and reason in line, line


def test_bind_matrices_with_a_scale_are_said_to_be_so_not_swapped_joints():
    """An armature exported at scale 0.01 (FBX to glTF): its joint frames are no rotations, which
    the bone-direction check read as 'lies 89 degrees off: are joint names swapped?'."""
    from dataengine.hand_asset import _check_bones
    bind = load_hand_asset(shared_path("hands", "webxr_generic_hand", "right.glb")).bind.copy()
    _check_bones("hand.glb", bind)
    bind[:, :3, :3] *= 0.01
    with pytest.raises(UserError, match=r"^hand.glb: the bind matrices carry a scale of 0.01 \(joint frames must be "
                                        r"rotations\); apply the armature's scale before export$"):
        _check_bones("hand.glb", bind)


@pytest.mark.parametrize("text, reason", [
    ('[1, 2, 3]', "not a glTF file (its JSON is not an object"),
    ('{"buffers": [{"uri": "data:application/octet-stream;base64,@@@@"}]}', "buffer 0's data: URI is not base64"),
    ('{"buffers": [{"uri": 7}]}', "buffer 0's uri is not text"),
])
def test_a_gltf_whose_json_or_buffers_are_broken_is_one_line(tmp_path, text, reason):
    path = tmp_path / "hand.gltf"
    path.write_text(text)
    line = one_error_line(runner.invoke(gesdata, ["hand-asset", str(path)]))
    assert str(path) in line and reason in line, line


def gltf_with_external_buffer(tmp_path, file_name: str, uri: str, edit=None):
    """The right hand as a .gltf whose buffer is the file `file_name`, referred to as `uri`."""
    data = shared_path("hands", "webxr_generic_hand", "right.glb").read_bytes()
    (n,) = struct.unpack_from("<I", data, 12)
    gltf = json.loads(data[20:20 + n])
    (length,) = struct.unpack_from("<I", data, 20 + n)
    (tmp_path / file_name).write_bytes(data[20 + n + 8:20 + n + 8 + length])
    gltf["buffers"] = [{"uri": uri, "byteLength": length}]
    if edit:
        edit(gltf)
    path = tmp_path / "hand.gltf"
    path.write_text(json.dumps(gltf))
    return path


def test_a_buffer_uri_is_percent_decoded_and_the_pose_needs_no_scene_list(tmp_path):
    """A buffer URI is an RFC 3986 reference: Blender writes "my%20hand.bin" for "my hand.bin". The
    node pose comes from the node tree itself, so a file whose scene lists no nodes still loads
    (trimesh's scene graph had said "No path from world->wrist")."""
    ref = load_hand_asset(shared_path("hands", "webxr_generic_hand", "right.glb"))
    def no_scene(gltf):
        gltf.pop("scenes", None), gltf.pop("scene", None)
    for edit in (None, no_scene):
        asset = load_hand_asset(gltf_with_external_buffer(tmp_path, "my hand.bin", "my%20hand.bin", edit))
        np.testing.assert_allclose(asset.rest, ref.rest, atol=1e-6)
        np.testing.assert_allclose(asset.bind, ref.bind, atol=1e-6)


def test_a_buffer_cut_short_is_said_to_be_so(tmp_path):
    path = gltf_with_external_buffer(tmp_path, "hand.bin", "hand.bin")
    full = (tmp_path / "hand.bin").read_bytes()
    (tmp_path / "hand.bin").write_bytes(full[:len(full) // 2])
    line = one_error_line(runner.invoke(gesdata, ["hand-asset", str(path)]))
    assert str(path) in line and "reads past the end of buffer 0" in line and "cut short?" in line, line


def test_hand_asset_command_describes_the_hand():
    path = shared_path("hands", "webxr_generic_hand", "right.glb")
    result = runner.invoke(gesdata, ["hand-asset", str(path)])
    assert result.exit_code == 0, result.stderr
    assert "1360 vertices, 2314 triangles, 25 WebXR joints" in result.output and "17.8 cm" in result.output


def test_the_asset_hand_renders_posed_with_its_landmarks_on_it():
    import dataengine  # noqa: F401
    from dataengine.config import HandConfig
    from dataengine.geometry import angle_between, project
    from dataengine.hand import HandModel, sample_hand
    from dataengine.render import RegionRenderer, hand_region
    from schemas.scene import Intrinsics
    path = shared_path("hands", "webxr_generic_hand", "right.glb")
    hand = HandModel(asset=str(path))
    renderer = RegionRenderer(hand.model, hand.camera_id)
    K = Intrinsics(900.0, 900.0, 639.5, 359.5, 1280, 720)
    target, d = np.array([0.05, 0.1, 0.8]), np.array([-0.6, 0.5, 0.3]) / np.linalg.norm([-0.6, 0.5, 0.3])
    rng = np.random.default_rng(0)
    try:
        for side in ("right", "left"):
            _, shape, appearance, pose = sample_hand(rng, HandConfig())
            hand.set_hand(side, shape, appearance)
            renderer.set_groups(*hand.render_groups)
            hand.point(pose, target, d, 0.12, 0.3, np.array([0.0, -0.8, -0.6]))
            lm = hand.landmarks()
            assert angle_between(lm[LM.INDEX_TIP] - lm[LM.INDEX_MCP], target - lm[LM.INDEX_MCP]) < 1e-6
            full_rgb, depth = renderer.render(hand.data, K)
            uv = np.round(project(lm, K)).astype(int)
            assert (depth[uv[:, 1], uv[:, 0]] > 0).mean() >= 20 / 21   # landmarks lie on the drawn hand
            region = hand_region(*hand.bounding_spheres(), K)
            outside = depth.copy()
            outside[region.slices] = 0
            assert not outside.any()                                    # the region holds all of it
            thumb_y = hand.local_landmarks(pose)[LM.FINGERS["thumb"][0], 1]
            assert thumb_y > 0 if side == "right" else thumb_y < 0      # mirrored for the left
    finally:
        renderer.close()


def test_the_forearm_continues_the_asset_s_wrist_and_hides_its_open_end(asset):
    """Our round forearm capsule stood ~5 mm proud of the WebXR hand's 26 x 19 mm wrist: a step at
    every wrist. The asset's forearm is now a tube of its skin from its own wrist section, which
    takes in the mesh's cut end and stays inside the capsules that bound the hand for rendering."""
    from dataengine.hand import FOREARM_LEN, HandModel, primitive_group
    from dataengine.hand_asset import asset_skeleton
    from dataengine.hand_mesh import forearm_tube, wrist_section
    vertices = asset_skeleton(asset).vertices
    start, end = 0.004, vertices[:, 0].min()
    tube, faces, on_hand = forearm_tube(start, *wrist_section(vertices, 0.0), FOREARM_LEN, start - end)
    rings = tube[:-1].reshape(-1, 32, 3)
    lo, hi = rings[:, :, 1:].min(axis=1), rings[:, :, 1:].max(axis=1)
    last = vertices[vertices[:, 0] < end + 0.007]              # the mesh's last 7 mm
    k = np.abs(rings[:, 0, 0][None] - last[:, :1]).argmin(axis=1)
    inside = np.hypot(*((last[:, 1:] - (lo[k] + hi[k]) / 2) / ((hi[k] - lo[k]) / 2)).T)
    assert len(last) > 10 and inside.max() < 1.0
    assert np.hypot(tube[:, 1], tube[:, 2] + 0.001).max() <= 0.0245 + 0.004     # capsule + skin allowance
    assert on_hand[0] == 1 and on_hand[-1] == 0 and faces.max() == len(tube) - 1
    hand = HandModel(asset=str(asset.path))
    for side in ("right", "left"):
        for g in hand._ids[side]["forearm_geoms"]:           # bounds only: the tube is what is drawn
            assert hand.model.geom_group[g] == primitive_group(side)


def test_seams_are_welded_so_a_wider_finger_does_not_crack_open(asset):
    """A glTF mesh repeats vertices along its UV and normal seams. MuJoCo's skin inflates each copy
    along its own normal (finger-width variation), which parted them into dotted cracks of
    background: in the renders below, 1828 pinholes at finger width 1.15 against 101 at 1.0
    (right hand; left 3163 against 111), and 101-149 at either width once welded."""
    import dataclasses

    import cv2

    from dataengine.config import HandConfig
    from dataengine.hand import HandModel, sample_hand
    from dataengine.hand_asset import asset_skeleton
    from dataengine.render import RegionRenderer
    from schemas.scene import Intrinsics
    sk = asset_skeleton(asset)
    assert len(np.unique(sk.vertices.round(7), axis=0)) == len(sk.vertices) < len(asset.mesh.vertices)
    assert np.allclose(sk.weights.sum(axis=1), 1, atol=1e-5) and sk.faces.max() < len(sk.vertices)
    hand = HandModel(asset=str(asset.path))
    renderer = RegionRenderer(hand.model, hand.camera_id)
    K = Intrinsics(900.0, 900.0, 639.5, 359.5, 1280, 720)
    rng = np.random.default_rng(0)
    poses = [sample_hand(rng, HandConfig()) for _ in range(6)]
    dirs = [np.array([0.5, 0.7, 0.5]), np.array([-0.6, 0.5, 0.6]), np.array([0.1, 0.9, 0.4])]
    pinholes = {}
    try:
        for width in (1.0, 1.15):
            n = 0
            for k, (side, shape, appearance, pose) in enumerate(poses):
                hand.set_hand(side, dataclasses.replace(shape, finger_width=width), appearance)
                renderer.set_groups(*hand.render_groups)
                d = dirs[k % 3]
                hand.point(pose, np.array([0.05, 0.1, 0.6]), d / np.linalg.norm(d), 0.1, 0.5 * k - 1,
                           np.array([0.0, -0.8, -0.6]))
                _, depth = renderer.render(hand.data, K)
                mask = (depth > 0).astype(np.uint8)
                closed = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
                n += int(np.count_nonzero(closed > mask))
            pinholes[width] = n
    finally:
        renderer.close()
    assert pinholes[1.15] < 1.5 * pinholes[1.0] + 30, pinholes


def test_an_asset_s_forearm_is_as_wide_as_the_shape_says_and_stays_in_its_bounds(asset):
    """Built-in forearms vary in width (`HandShape.forearm_width`); an asset's tube now does too,
    from 5 cm behind the wrist (where it meets the hand it keeps the hand's own section), and the
    capsules that bound it for region rendering (plus the skin's 4 mm) widen with it."""
    from dataengine.hand import HandAppearance, HandModel, HandShape
    hand = HandModel(asset=str(asset.path))
    m = hand.model
    for side in ("right", "left"):
        sk = hand._skin[side]
        ids, centres, share = sk["forearm"]
        near, far = hand._ids[side]["forearm_geoms"]          # capsules from the wrist, then to the elbow
        spread = {}
        for width in (1.0, 0.9, 1.15):
            hand.set_hand(side, HandShape(forearm_width=width), HandAppearance(sleeve_rgb=None))
            v = m.skin_vert[sk["verts"]][ids]                  # hand frame, bind pose
            spread[width] = np.linalg.norm((v - centres)[:, 1:], axis=1)
            from_axis = np.hypot(v[:, 1], v[:, 2] + 0.001)
            x = v[:, 0]
            for g, span in ((near, (x < -0.012) & (x >= -0.13)), (far, x < -0.13)):
                assert span.any() and from_axis[span].max() <= m.geom_size[g, 0] + 0.004 + 1e-6, (side, width)
        far_part, wrist = share == 1, share == 0
        assert far_part.sum() > 100 and wrist.sum() >= 32
        for width in (0.9, 1.15):
            assert np.allclose(spread[width][far_part], width * spread[1.0][far_part], rtol=1e-4)
            assert np.allclose(spread[width][wrist], spread[1.0][wrist], rtol=1e-4)


def test_the_asset_s_cut_end_bends_with_the_forearm_tube_around_it(asset):
    """The mesh's open end lies inside the tube; on the hand bone alone it stayed put while the
    tube bent with the wrist, and its rim stood out as a bright lip. Now every mesh vertex behind
    the tube's start has the tube's own hand/forearm split at its x, so the two move as one."""
    from dataengine.hand import HandModel
    from dataengine.hand_asset import asset_skeleton
    from dataengine.hand_mesh import tube_hand_weight
    hand = HandModel(asset=str(asset.path))
    m = hand.model
    n_mesh = len(asset_skeleton(asset).vertices)
    for side in ("right", "left"):
        k = m.skin(f"{side}_skin").id
        vert = m.skin_vert[m.skin_vertadr[k]:m.skin_vertadr[k] + m.skin_vertnum[k]]
        on_forearm = np.zeros(len(vert))
        for b in range(m.skin_boneadr[k], m.skin_boneadr[k] + m.skin_bonenum[k]):
            if m.skin_bonebodyid[b] == m.body(f"{side}_forearm").id:
                a, n = m.skin_bonevertadr[b], m.skin_bonevertnum[b]
                np.add.at(on_forearm, m.skin_bonevertid[a:a + n], m.skin_bonevertweight[a:a + n])
        x = vert[:, 0]
        behind = x[:n_mesh] < 0.004 - 0.005                    # the mesh's end, 5 mm behind the tube's start on
        assert behind.sum() > 20
        expected = 1 - tube_hand_weight(x, 0.004)
        assert np.allclose(on_forearm[:n_mesh][behind], expected[:n_mesh][behind], atol=1e-4)
        assert np.allclose(on_forearm[n_mesh:], expected[n_mesh:], atol=1e-4)    # the tube's own
        assert not on_forearm[:n_mesh][x[:n_mesh] > 0.004].any()                # the hand is not on it


def test_a_config_file_s_asset_is_found_beside_it_and_hashes_as_the_flag_does(tmp_path, monkeypatch):
    """hand.asset in a config was taken from the current folder and stored as written, so the
    same file given as --hand-asset (made absolute) gave another config hash."""
    import shutil
    from dataengine.config import load_config
    folder = tmp_path / "configs"
    folder.mkdir()
    shutil.copy(shared_path("hands", "webxr_generic_hand", "right.glb"), folder / "hand.glb")
    (folder / "gen.yaml").write_text("hand: {asset: hand.glb}\n")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    from_file = load_config(folder / "gen.yaml")
    assert from_file.hand.asset == str((folder / "hand.glb").resolve())
    assert from_file.hash() == load_config(None, hand={"asset": str(folder / "hand.glb")}).hash()
    monkeypatch.chdir(folder)          # a relative path given in code is the current folder's
    assert load_config(None, hand={"asset": "hand.glb"}).hash() == from_file.hash()
