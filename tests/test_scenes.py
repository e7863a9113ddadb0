"""Specifications of real RGB-D scene ingestion (dataengine/scenes.py, schemas/SCENE_LAYOUT.md).

Synthetic scenes are a few pixels, built in tmp_path; the shared real captures are used when
present (../shared next to the repo root, or $GESVLA_SHARED) and skipped otherwise.
"""
from __future__ import annotations

import json
import os
import logging
import pickle
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from dataengine.errors import SceneError, UserError
from dataengine.scenes import discover, load_scene, new_run, read_candidates, write_candidates, write_scene
from schemas.scene import PLACE, ROLES, Candidate, Intrinsics, Scene
from shared_data import shared_path


W, H = 8, 6
K = {"fx": 100.0, "fy": 101.0, "cx": 3.5, "cy": 2.5}
EXPECTED_K = Intrinsics(100.0, 101.0, 3.5, 2.5, W, H)


# ----------------------------------------------------------------------------------------------
# fixtures


def rgb_image(h=H, w=W) -> np.ndarray:
    return np.random.default_rng(h * 100 + w).integers(0, 256, (h, w, 3), dtype=np.uint8)


def depth_mm(h=H, w=W) -> np.ndarray:
    d = np.full((h, w), 800, np.uint16)
    d[0, 0] = 0  # a hole
    return d


def write_image(path: Path, img: np.ndarray) -> Path:
    """Write with OpenCV; 3-channel images are given as RGB."""
    path.parent.mkdir(parents=True, exist_ok=True)
    out = cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 and img.shape[2] == 3 else img
    assert cv2.imwrite(str(path), out)
    return path


def write_json(path: Path, doc) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))
    return path


def generic_scene(folder: Path, depth: np.ndarray | None = None, depth_name="depth.png",
                  intrinsics: dict | None = K, color_name="color.png") -> np.ndarray:
    """color + depth (+ intrinsics.json) in folder; returns the colour image."""
    rgb = rgb_image()
    write_image(folder / color_name, rgb)
    depth = depth_mm() if depth is None else depth
    if depth_name.endswith(".npy"):
        np.save(folder / depth_name, depth)
    else:
        write_image(folder / depth_name, depth)
    if intrinsics is not None:
        write_json(folder / "intrinsics.json", intrinsics)
    return rgb


def only_scene(root: Path, **kw) -> Scene:
    refs, warnings = discover(root, **kw)
    assert len(refs) == 1 and warnings == [], (refs, warnings)
    return load_scene(refs[0])


@pytest.fixture(autouse=True)
def in_tmp_path(tmp_path, monkeypatch):
    """Run in tmp_path, so messages show paths as a user in the capture folder would see them."""
    monkeypatch.chdir(tmp_path)


def names(error: pytest.ExceptionInfo, shown: str) -> bool:
    """The one-line message starts with the file it is about, as shown to the user."""
    message = str(error.value)
    return message.startswith(f"{shown}: ") and "\n" not in message


def write_exr(path: Path, channels: dict[str, np.ndarray], compression: str, dtype) -> Path:
    """An OpenEXR file written by the OpenEXR library itself."""
    import OpenEXR
    code = {"NONE": OpenEXR.NO_COMPRESSION, "ZIPS": OpenEXR.ZIPS_COMPRESSION, "ZIP": OpenEXR.ZIP_COMPRESSION,
            "PIZ": OpenEXR.PIZ_COMPRESSION}[compression]
    header = {"compression": code, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {n: np.ascontiguousarray(c.astype(dtype)) for n, c in channels.items()}) as f:
        f.write(str(path))
    return path


# ----------------------------------------------------------------------------------------------
# layouts


def test_generic_folder_is_one_scene(tmp_path):
    root = tmp_path / "rgbd"
    rgb = generic_scene(root / "a")
    write_json(root / "a" / "boxes.json", {"version": 1, "candidates": [
        {"label": "red block", "box": [1, 1, 4, 4]}]})
    refs, warnings = discover(root)
    assert warnings == []
    (ref,) = refs
    assert (ref.scene_id, ref.layout) == ("rgbd/a", "generic")
    assert ref.color == str((root / "a" / "color.png").resolve())
    assert ref.boxes == str((root / "a" / "boxes.json").resolve())
    assert ref.intrinsics_file == str((root / "a" / "intrinsics.json").resolve())
    scene = load_scene(ref)
    assert np.array_equal(scene.rgb, rgb)
    assert scene.depth.dtype == np.float32 and scene.depth[0, 0] == 0
    assert scene.depth[1, 1] == pytest.approx(0.8)
    assert scene.intrinsics == EXPECTED_K
    assert [(c.label, c.box) for c in scene.candidates] == [("red block", (1, 1, 4, 4))]
    assert scene.depth_metric and scene.scene_id == "rgbd/a" and scene.source == ref.color


def test_root_itself_can_be_the_scene_folder(tmp_path):
    generic_scene(tmp_path / "scene0")
    refs, _ = discover(tmp_path / "scene0")
    assert [r.scene_id for r in refs] == ["scene0"]


def test_nearest_intrinsics_file_wins(tmp_path):
    write_json(tmp_path / "intrinsics.json", K)
    generic_scene(tmp_path / "a" / "deep", intrinsics=None)
    generic_scene(tmp_path / "b", intrinsics=None)
    (tmp_path / "b" / "intrinsics.yaml").write_text(yaml.safe_dump({**K, "fx": 200.0}))
    refs, warnings = discover(tmp_path)
    assert warnings == []
    by_id = {r.scene_id.split("/", 1)[1]: r for r in refs}
    assert by_id["a/deep"].intrinsics_file == str((tmp_path / "intrinsics.json").resolve())
    assert load_scene(by_id["a/deep"]).intrinsics.fx == 100.0
    assert load_scene(by_id["b"]).intrinsics.fx == 200.0


def test_intrinsics_files_of_one_folder_are_read_as_one_camera(tmp_path):
    """intrinsics.json beside an intrinsics.yaml with another fx: the .json one was used and the
    other ignored, silently, a depth_scale of its own with it (two colour or depth files for one
    scene were already refused). Now they are one camera: each value any gives, where every file
    that gives it agrees (to a millionth); else their scenes are skipped with the value named."""
    def folder(name, **files):
        generic_scene(tmp_path / name, intrinsics=None)
        for file, doc in files.items():
            path = tmp_path / name / file.replace("_json", ".json").replace("_yaml", ".yaml")
            path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    folder("same", intrinsics_json=K, intrinsics_yaml=yaml.safe_dump(K))
    folder("more", intrinsics_json=K, camera_params_json={**K, "width": 320, "height": 180, "depth_scale": 0.0001})
    folder("close", intrinsics_json={**K, "fx": 615.3699951171875}, intrinsics_yaml=yaml.safe_dump({**K, "fx": 615.37}))
    folder("other", intrinsics_json=K, intrinsics_yaml=yaml.safe_dump({**K, "fx": 500.0}))
    folder("three", intrinsics_json=K, intrinsics_yaml=yaml.safe_dump({**K, "depth_scale": 0.001}),
           camera_params_json={**K, "depth_scale": 0.0001})
    folder("broken", intrinsics_json=K, camera_params_json="{broken")
    folder("relative", intrinsics_json=K, camera_params_json={**K, "depth_metric": False})
    refs, warnings = discover(tmp_path)
    by = {r.scene_id.split("/")[-1]: r for r in refs}
    assert sorted(by) == ["close", "more", "relative", "same"]
    assert by["relative"].extra.get("depth_metric") is False and "depth_metric" not in by["same"].extra
    assert by["more"].depth_scale == 0.0001 and by["same"].depth_scale is None     # theirs, not dropped
    assert by["more"].intrinsics["width"] == 320 and by["close"].intrinsics["fx"] == 615.3699951171875
    assert sorted(warnings) == [
        f"broken{os.sep}camera_params.json: not valid JSON (Expecting property name enclosed in double quotes at "
        f"line 1, column 2); broken{os.sep}color.png skipped",
        f"other: intrinsics.json and intrinsics.yaml give fx differently (100.0 and 500.0); keep one; "
        f"other{os.sep}color.png skipped",
        f"three: intrinsics.yaml and camera_params.json give depth_scale differently (0.001 and 0.0001); keep one; "
        f"three{os.sep}color.png skipped"], warnings


def test_episodes_share_the_root_intrinsics(tmp_path):
    root = tmp_path / "demo"
    write_json(root / "camera_params.json", {"fx": 100, "fy": 101, "x_offset": 3.5, "y_offset": 2.5})
    for name in ("episode_000", "episode_001"):
        rgb = generic_scene(root / name, color_name="right_rgb_frame_0.png",
                            depth_name="depth_frame_0.png", intrinsics=None)
    write_json(root / "episode_001" / "boxes.json", [{"label": "cup", "box": [0, 0, 2, 2]}])
    refs, warnings = discover(root)
    assert warnings == []
    assert [(r.scene_id, r.layout) for r in refs] == [("demo/episode_000", "episode"),
                                                      ("demo/episode_001", "episode")]
    assert refs[0].boxes is None and refs[1].boxes.endswith("episode_001/boxes.json")
    scene = load_scene(refs[1])
    assert np.array_equal(scene.rgb, rgb) and scene.intrinsics == EXPECTED_K


def test_pairs_match_by_token_position_with_sidecar_boxes(tmp_path):
    root = tmp_path / "uoc"
    write_json(root / "camera_params.json", {"fx": 100, "fy": 101, "x_offset": 3.5, "y_offset": 2.5})
    for n in ("000003", "000004"):
        write_image(root / f"{n}-color.png", rgb_image())
        write_image(root / f"{n}-depth.png", depth_mm())
    write_image(root / "rgb_0042.jpg", rgb_image())
    np.save(root / "depth_0042.npy", np.full((H, W), 0.5, np.float32))
    write_json(root / "000003.boxes.json", [{"label": "bowl", "box": [0, 0, 3, 3]}])
    refs, warnings = discover(root)
    assert warnings == []
    assert [(r.scene_id, r.layout) for r in refs] == [
        ("uoc/000003", "pairs"), ("uoc/000004", "pairs"), ("uoc/0042", "pairs")]
    assert refs[0].boxes == str((root / "000003.boxes.json").resolve())
    assert refs[1].boxes is None
    assert refs[2].depth.endswith("depth_0042.npy")
    assert load_scene(refs[0]).candidates[0].role == PLACE


def test_pairs_cleargrasp_style_share_the_number_mask(tmp_path):
    root = tmp_path / "cg"
    (root).mkdir()
    (root / "camera_intrinsics.yaml").write_text(
        "camera_name: 'D435'\nxres: 8\nyres: 6\nfx: 100\nfy: 101\ncx: 3.5\ncy: 2.5\n")
    for kind in ("opaque", "transparent"):
        write_image(root / f"000000080-{kind}-rgb-img.jpg", rgb_image())
        write_image(root / f"000000080-{kind}-depth-img.png", depth_mm())
    write_image(root / "000000080-mask.png", np.zeros((H, W), np.uint8))
    write_image(root / "000000081-opaque-rgb-img.jpg", rgb_image())
    write_image(root / "000000081-opaque-depth-img.png", depth_mm())
    refs, warnings = discover(root)
    assert warnings == []
    assert [r.scene_id for r in refs] == ["cg/000000080-opaque-img", "cg/000000080-transparent-img",
                                          "cg/000000081-opaque-img"]
    mask = str((root / "000000080-mask.png").resolve())
    assert [r.extra.get("mask") for r in refs] == [mask, mask, None]
    scene = load_scene(refs[0])
    assert scene.meta["mask"] == mask and scene.intrinsics == EXPECTED_K


def test_split_folders_pair_files_by_stem(tmp_path):
    root = tmp_path / "osd"
    for stem in ("learn6", "test42"):
        write_image(root / "image_color" / f"{stem}.png", rgb_image())
        write_image(root / "disparity" / f"{stem}.png", depth_mm())
    write_json(root / "image_color" / "test42.boxes.json", [{"label": "mug", "box": [0, 0, 2, 2]}])
    refs, warnings = discover(root, intrinsics=K)
    assert warnings == []
    assert [(r.scene_id, r.layout) for r in refs] == [("osd/image_color/learn6", "split"),
                                                      ("osd/image_color/test42", "split")]
    assert refs[1].boxes == str((root / "image_color" / "test42.boxes.json").resolve())
    assert load_scene(refs[0]).intrinsics == EXPECTED_K


def test_split_folders_pair_by_token_position_when_several(tmp_path):
    for side in ("left", "right"):
        write_image(tmp_path / f"rgb_{side}" / "0001.png", rgb_image())
        write_image(tmp_path / f"depth_{side}" / "0001.png", depth_mm())
    refs, warnings = discover(tmp_path, intrinsics=K)
    assert warnings == []
    assert [r.scene_id.split("/", 1)[1] for r in refs] == ["rgb_left/0001", "rgb_right/0001"]
    assert [Path(r.depth).parent.name for r in refs] == ["depth_left", "depth_right"]


def test_a_realsense_aligned_depth_folder_pairs_and_a_lone_colour_folder_is_warned_about(tmp_path):
    """realsense-ros's color/ + aligned_depth_to_color/: the depth folder's name has both tokens, so
    neither paired, and beside other scenes the capture was passed over without a word."""
    write_image(tmp_path / "cap" / "color" / "000001.png", rgb_image())
    write_image(tmp_path / "cap" / "aligned_depth_to_color" / "000001.png", depth_mm())
    write_image(tmp_path / "lone" / "rgb" / "000001.png", rgb_image())
    refs, warnings = discover(tmp_path, intrinsics=K)
    assert [(r.scene_id.split("/", 1)[1], Path(r.depth).parent.name) for r in refs] == [
        ("cap/color/000001", "aligned_depth_to_color")]
    (line,) = warnings
    assert line.endswith("lone/rgb: a colour folder with no depth folder beside it to pair with (split "
                         "layout: e.g. rgb/ beside depth/); skipped"), line


def test_a_side_in_a_format_not_read_for_it_is_named(tmp_path):
    """color.tif beside depth.png said only "no colour file to pair with"."""
    generic_scene(tmp_path)
    (tmp_path / "color.png").rename(tmp_path / "color.tif")
    refs, (line,) = discover(tmp_path)
    assert not refs and line.endswith("depth.png: no colour file to pair with (color.tif: not a colour format "
                                      "read here, which are .png, .jpg, .jpeg); skipped"), line


def test_unpaired_files_are_warned_about_and_skipped(tmp_path):
    write_json(tmp_path / "intrinsics.json", K)
    write_image(tmp_path / "a-color.png", rgb_image())
    write_image(tmp_path / "b-depth.png", depth_mm())
    write_image(tmp_path / "c-color.png", rgb_image())
    write_image(tmp_path / "c-color.jpg", rgb_image())
    write_image(tmp_path / "c-depth.png", depth_mm())
    write_image(tmp_path / "d-color.png", rgb_image())
    write_image(tmp_path / "d-depth.png", depth_mm())
    refs, warnings = discover(tmp_path)
    assert [r.scene_id.rsplit("/", 1)[1] for r in refs] == ["d"]
    assert len(warnings) == 3
    assert warnings[0] == "a-color.png: no depth file to pair with; skipped"
    assert warnings[1] == "b-depth.png: no colour file to pair with; skipped"
    assert "c-color.jpg, c-color.png, c-depth.png" in warnings[2]


def test_a_taken_scene_id_keeps_the_first_scene(tmp_path):
    write_json(tmp_path / "intrinsics.json", K)
    write_image(tmp_path / "a" / "b-color.png", rgb_image())
    write_image(tmp_path / "a" / "b-depth.png", depth_mm())
    generic_scene(tmp_path / "a" / "b", intrinsics=None)
    refs, warnings = discover(tmp_path)
    assert [(r.scene_id, r.layout) for r in refs] == [(f"{tmp_path.name}/a/b", "pairs")]
    (warning,) = warnings
    assert warning.startswith(f"a/b/color.png: scene id {tmp_path.name}/a/b is already")


def test_hidden_folders_are_not_searched(tmp_path):
    generic_scene(tmp_path / "a")
    generic_scene(tmp_path / ".ipynb_checkpoints" / "a")
    refs, _ = discover(tmp_path)
    assert [r.scene_id for r in refs] == [f"{tmp_path.name}/a"]


def test_linked_folders_are_searched_each_real_folder_once(tmp_path):
    """A set assembled from links was skipped without a word; a link back up must not loop."""
    root = tmp_path / "rgbd"
    generic_scene(root / "a")
    generic_scene(tmp_path / "elsewhere" / "b")
    (root / "link_b").symlink_to(tmp_path / "elsewhere" / "b", target_is_directory=True)
    (root / "same_as_a").symlink_to(root / "a", target_is_directory=True)
    (root / "loop").symlink_to(root, target_is_directory=True)
    refs, warnings = discover(root)
    assert [r.scene_id for r in refs] == ["rgbd/a", "rgbd/link_b"] and warnings == []


def test_a_link_to_a_folder_of_the_tree_never_takes_its_scene_ids(tmp_path):
    """A link that sorted before the folder it points to took the folder's scenes under its own
    name (and a dataset made before links were followed could not resume); a linked folder's
    sub-folders and a root reached through a link are walked as usual."""
    real = tmp_path / "disk"
    generic_scene(real / "rgbd" / "scenes" / "kitchen")
    generic_scene(tmp_path / "outside" / "deep" / "x")
    (real / "rgbd" / "all_kitchen").symlink_to(real / "rgbd" / "scenes" / "kitchen", target_is_directory=True)
    (real / "rgbd" / "also").symlink_to(tmp_path / "outside", target_is_directory=True)
    (tmp_path / "mnt").symlink_to(real, target_is_directory=True)
    for root in (real / "rgbd", tmp_path / "mnt" / "rgbd"):
        refs, warnings = discover(root)
        assert [r.scene_id for r in refs] == ["rgbd/also/deep/x", "rgbd/scenes/kitchen"], root


def test_a_depth_folder_linked_into_the_tree_still_pairs_with_its_colour_folder(tmp_path):
    """Side-by-side colour and depth folders (OSD's layout) where the depth folder is a link to
    another folder of the tree: the link was dropped before pairing, and no scene was found."""
    root = tmp_path / "osd"
    generic_scene(tmp_path / "tmp")
    (root / "a" / "image_color").mkdir(parents=True)
    (root / "z" / "store").mkdir(parents=True)
    os.replace(tmp_path / "tmp" / "color.png", root / "a" / "image_color" / "s1.png")
    os.replace(tmp_path / "tmp" / "depth.png", root / "z" / "store" / "s1.png")
    os.replace(tmp_path / "tmp" / "intrinsics.json", root / "intrinsics.json")
    (root / "a" / "disparity").symlink_to(root / "z" / "store", target_is_directory=True)
    refs, _ = discover(root)
    assert [(r.scene_id, Path(r.depth).parent.name) for r in refs] == [("osd/a/image_color/s1", "disparity")]


def test_scene_refs_pickle_for_worker_processes(tmp_path):
    generic_scene(tmp_path / "a")
    refs, _ = discover(tmp_path)
    assert pickle.loads(pickle.dumps(refs)) == refs


# ----------------------------------------------------------------------------------------------
# depth encodings


@pytest.mark.parametrize("name", ["depth.png", "depth.tif", "depth.npy"])
def test_integer_depth_is_millimetres_by_default(tmp_path, name):
    generic_scene(tmp_path, depth=depth_mm(), depth_name=name)
    scene = only_scene(tmp_path)
    assert scene.depth.dtype == np.float32 and scene.depth_metric
    assert scene.depth[0, 0] == 0 and np.allclose(scene.depth.ravel()[1:], 0.8)


def test_depth_scale_from_the_file_and_the_argument(tmp_path):
    generic_scene(tmp_path, intrinsics={**K, "depth_scale": 0.00125})
    assert only_scene(tmp_path).depth[1, 1] == pytest.approx(1.0)
    assert only_scene(tmp_path, depth_scale=0.002).depth[1, 1] == pytest.approx(1.6)


@pytest.mark.parametrize("depth, name, scale, hint", [
    (np.full((H, W), 780.0, np.float32), "depth.npy", None, "(in millimetres? saved as metres it would be 0.78 m)"),
    (np.full((H, W), 78.0, np.float32), "depth.npy", None, "(in centimetres? saved as metres it would be 0.78 m)"),
    (depth_mm(), "depth.png", 0.0001, "(depth_scale 0.001 would put it at 0.8 m)"),
    (depth_mm(), "depth.png", 1.0, "(depth_scale 0.001 would put it at 0.8 m)"),
    # RealSense units saved as 16-bit PNG with no depth_scale, read as millimetres: D405's 0.1 mm
    # gave a median of 8 m and samples with a hand a few pixels big; L515's 0.25 mm gives 3.2 m.
    (depth_mm() * 10, "depth.png", None, "(depth_scale 0.0001 would put it at 0.8 m; 0.00025 at 2 m)"),
    (depth_mm() * 4, "depth.png", None, "(depth_scale 0.00025 would put it at 0.8 m; 0.0001 at 0.32 m)"),
])
def test_metric_depth_no_camera_over_a_table_could_see_names_the_unit_it_likely_is(tmp_path, depth, name, scale, hint):
    generic_scene(tmp_path, depth=depth, depth_name=name,
                  intrinsics=K if scale is None else {**K, "depth_scale": scale})
    (ref,), _ = discover(tmp_path)
    with pytest.raises(SceneError, match="a tabletop camera is 0.1-3 m from the table") as e:
        load_scene(ref)
    assert names(e, name) and str(e.value).endswith(hint), e.value


def test_relative_depth_far_from_a_tabletop_s_range_is_scaled_to_one_with_a_warning(tmp_path, caplog):
    depth = np.full((H, W), 200, np.uint8)
    depth[0, :3] = (0, 100, 250)
    generic_scene(tmp_path, depth=depth, intrinsics={**K, "depth_scale": 1.0})
    new_run()   # warnings are given once a run: this one may have been given before
    with caplog.at_level(logging.WARNING, logger="gesdata"):
        scene = only_scene(tmp_path)
    assert not scene.depth_metric
    assert np.median(scene.depth[scene.depth > 0]) == pytest.approx(0.8)
    assert scene.depth[0, 0] == 0 and scene.depth[0, 1] == pytest.approx(0.4) and scene.depth[0, 2] == pytest.approx(1.0)
    assert any(r.getMessage().startswith("depth.png: relative depth with a median of 200 m")
               and "scaled by 0.004 to a median of 0.8 m" in r.getMessage() for r in caplog.records), caplog.text
    # Relative depth in the range keeps the scale it was given, as metric depth does.
    generic_scene(tmp_path, depth=depth, intrinsics={**K, "depth_scale": 0.004})
    assert only_scene(tmp_path).depth[0, 2] == pytest.approx(1.0)
    # And so does relative depth of any encoding (an intrinsics file's "depth_metric": false).
    generic_scene(tmp_path, depth=np.full((H, W), 90.0, np.float32), depth_name="depth.npy",
                  intrinsics={**K, "depth_metric": False})
    (tmp_path / "depth.png").unlink()
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="gesdata"):
        assert np.allclose(only_scene(tmp_path).depth, 0.8)
    assert ("depth.npy: relative depth with a median of 90 (float, in relative units), scaled by 0.00889 to a "
            "median of 0.8 m, a typical tabletop distance (save it in metres (float) or millimetres (16-bit) to set "
            "the scale)") in caplog.text, caplog.text


@pytest.mark.parametrize("label", ["salt; pepper", "cup\n2"])
def test_a_label_that_would_break_the_answer_text_is_one_line(tmp_path, label):
    """'pick salt; pepper (1013, 338) ; place ...' parses as a clause 'pick salt': the scene was
    used and its answers were unreadable (inspect --check found 3 of 8 afterwards)."""
    generic_scene(tmp_path)
    write_json(tmp_path / "boxes.json", {"candidates": [{"label": label, "box": [0, 0, 4, 4]}]})
    (ref,), _ = discover(tmp_path)
    with pytest.raises(SceneError, match="holds a ';' or a non-printing character") as e:
        load_scene(ref)
    assert names(e, "boxes.json")


def test_a_table_plane_that_does_not_fit_the_depth_is_dropped_with_a_warning(tmp_path, caplog):
    from synthetic import table_scene
    scene = table_scene(64, 36)
    write_scene(scene, tmp_path / "s")
    assert only_scene(tmp_path).meta["table_plane"] == scene.meta["table_plane"]
    # The same depth at twice the scale, as a wrong --depth-scale gives it: the plane is off.
    new_run()
    with caplog.at_level(logging.WARNING, logger="gesdata"):
        loaded = only_scene(tmp_path, depth_scale=0.002)
    assert "table_plane" not in loaded.meta
    assert any(r.getMessage().startswith(str(Path("s") / "meta.json") + ": table_plane ignored (only 0% of")
               for r in caplog.records), caplog.text
    # The same plane with its normal away from the camera (another convention) is turned toward it:
    # as written, every sample of the scene failed ("cannot host the gestures").
    plane = scene.meta["table_plane"]
    write_json(tmp_path / "s" / "meta.json", {"table_plane": {"normal": [-x for x in plane["normal"]],
                                                              "offset": -plane["offset"]}})
    turned = only_scene(tmp_path).meta["table_plane"]
    assert np.allclose(turned["normal"], plane["normal"]) and turned["offset"] == pytest.approx(plane["offset"])
    for bad in ({"normal": [0, 0, 2], "offset": 0.5}, {"normal": [0, 1], "offset": 0.5}, {"offset": 0.5}, [1, 2],
                {"normal": [0, 0, 1], "offset": 10 ** 400}):
        caplog.clear()
        new_run()
        write_json(tmp_path / "s" / "meta.json", {"table_plane": bad})
        with caplog.at_level(logging.WARNING, logger="gesdata"):
            assert "table_plane" not in only_scene(tmp_path).meta
        assert "it is not a unit normal and an offset" in caplog.text, bad


def test_8bit_depth_needs_a_stated_scale_and_is_not_metric(tmp_path, caplog):
    generic_scene(tmp_path, depth=np.full((H, W), 40, np.uint8))
    (ref,), _ = discover(tmp_path)
    with pytest.raises(SceneError, match="8-bit") as e:
        load_scene(ref)
    assert names(e, "depth.png")
    with caplog.at_level(logging.WARNING, logger="gesdata"):
        scene = only_scene(tmp_path, depth_scale=0.01)
    assert not scene.depth_metric and np.allclose(scene.depth, 0.4)
    assert any("8-bit" in r.getMessage() and "not metric" in r.getMessage() for r in caplog.records)


def test_float_depth_is_metres_with_bad_values_missing(tmp_path):
    depth = np.full((H, W), 0.75, np.float32)
    depth[0, :4] = [np.nan, np.inf, -1.0, 0.0]
    generic_scene(tmp_path, depth=depth, depth_name="depth.npy",
                  intrinsics={**K, "depth_scale": 0.001})  # a scale does not apply to float depth
    scene = only_scene(tmp_path)
    assert scene.depth_metric and np.isfinite(scene.depth).all()
    assert np.array_equal(scene.depth[0, :4], [0, 0, 0, 0]) and np.all(scene.depth[1:] == 0.75)


def test_float_tiff_depth_is_metres(tmp_path):
    generic_scene(tmp_path, depth=np.full((H, W), 0.625, np.float32), depth_name="depth.tiff")
    assert np.all(only_scene(tmp_path).depth == 0.625)


@pytest.mark.parametrize("compression", ["NONE", "ZIPS", "ZIP", "PIZ"])
@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_exr_depth_is_red_or_first_channel_in_metres(tmp_path, compression, dtype):
    h = 20  # two ZIP chunks of 16 lines, the second part-filled
    rng = np.random.default_rng(0)
    depth = np.linspace(0.3, 1.2, h * W).reshape(h, W)
    depth[16:] = rng.uniform(0.3, 1.2, (h - 16, W))  # random rows: a chunk that may stay raw
    depth[2, 3] = np.nan
    write_image(tmp_path / "color.png", rgb_image(h, W))
    write_json(tmp_path / "intrinsics.json", K)
    write_exr(tmp_path / "depth.exr", {"R": depth, "G": depth + 5, "B": depth + 9}, compression, dtype)
    scene = only_scene(tmp_path)
    expected = depth.astype(dtype).astype(np.float32)
    expected[2, 3] = 0
    assert np.array_equal(scene.depth, expected)


def test_a_layered_exr_gives_its_depth_layer_not_its_colour(tmp_path):
    """Blender writes ViewLayer.Combined.{R,G,B,A} beside ViewLayer.Depth.Z: the first channel by
    name was the colour layer's red, read as metres."""
    depth = np.linspace(0.5, 0.9, H * W).reshape(H, W)
    colour = np.full((H, W), 0.45)
    generic_scene(tmp_path, intrinsics=K)
    (tmp_path / "depth.png").unlink()
    layers = {f"ViewLayer.Combined.{c}": colour for c in "RGBA"}
    write_exr(tmp_path / "depth.exr", {**layers, "ViewLayer.Depth.Z": depth}, "ZIP", np.float32)
    assert np.allclose(only_scene(tmp_path).depth, depth.astype(np.float32))
    # beside the denoiser's depth pass, Blender's own Depth pass is the depth
    write_exr(tmp_path / "depth.exr", {**layers, "ViewLayer.Depth.Z": depth, "ViewLayer.Denoising Depth.Z": depth + 1},
              "ZIP", np.float32)
    assert np.allclose(only_scene(tmp_path).depth, depth.astype(np.float32))
    write_exr(tmp_path / "depth.exr", layers, "ZIP", np.float32)     # no depth layer: refused, not guessed
    (ref,), _ = discover(tmp_path)
    with pytest.raises(SceneError, match=r"no depth channels among the EXR's layers \(ViewLayer.Combined") as e:
        load_scene(ref)
    assert names(e, "depth.exr")


def test_corrupt_exr_is_a_scene_error_naming_the_file(tmp_path):
    generic_scene(tmp_path, depth_name="depth.png")
    (tmp_path / "depth.png").unlink()
    (tmp_path / "depth.exr").write_bytes(b"v/1\x01" + b"\0" * 64)
    (ref,), _ = discover(tmp_path)
    with pytest.raises(SceneError) as e:
        load_scene(ref)
    assert names(e, "depth.exr")


def test_a_cut_short_exr_is_one_error_and_no_lines_of_the_library_s_own(tmp_path, capfd):
    """OpenEXR printed '(EXR_ERR_BAD_CHUNK_LEADER) ...' on stderr and 'Warning: Exception raised
    reading pixel data' on stdout before the error, whose own words ('file has 0 parts') did not
    say what was wrong."""
    generic_scene(tmp_path, depth_name="depth.png")
    (tmp_path / "depth.png").unlink()
    depth = np.full((64, 64), 0.8, np.float32)
    whole = write_exr(tmp_path / "whole.exr", {"Z": depth}, "ZIP", np.float32).read_bytes()
    (tmp_path / "whole.exr").unlink()
    (tmp_path / "depth.exr").write_bytes(whole[:len(whole) * 3 // 4])
    (ref,), _ = discover(tmp_path)
    capfd.readouterr()
    with pytest.raises(SceneError, match="depth.exr: cannot read as OpenEXR: damaged, cut short or not EXR"):
        load_scene(ref)
    out, err = capfd.readouterr()
    assert out == "" and err == "", (out, err)


# ----------------------------------------------------------------------------------------------
# intrinsics files


@pytest.mark.parametrize("name, text", [
    ("intrinsics.json", json.dumps({**K, "width": W, "height": H})),
    ("intrinsics.yaml", "fx: 100\nfy: 101\ncx: 3.5\ncy: 2.5\n"),
    ("intrinsics.yml", "fx: 100\nfy: 101\ncx: 3.5\ncy: 2.5\nwidth: 8\nheight: 6\n"),
    ("camera_params.json", json.dumps({"img_width": W, "img_height": H, "fx": 100, "fy": 101,
                                       "x_offset": 3.5, "y_offset": 2.5})),
    ("camera_intrinsics.yaml", "camera_name: 'D435'\nxres: 8\nyres: 6\nfx: 100\nfy: 101\n"
                               "cx: 3.5\ncy: 2.5\n"),
    ("camera_intrinsics.json", json.dumps({"xres": W, "yres": H, **K})),
    ("intrinsics.json", json.dumps({"K": [[100, 0, 3.5], [0, 101, 2.5], [0, 0, 1]]})),
    ("intrinsics.json", json.dumps({"K": [100, 0, 3.5, 0, 101, 2.5, 0, 0, 1]})),
    ("intrinsics.yaml", "image_width: 8\nimage_height: 6\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
                        "  data: [100, 0, 3.5, 0, 101, 2.5, 0, 0, 1]\n"),
    # a CameraInfo as `rostopic echo -n 1` prints it, ending with the message separator (refused)
    ("camera_intrinsics.yaml", "header:\n  seq: 1\n  frame_id: camera\nheight: 6\nwidth: 8\n"
                               "distortion_model: plumb_bob\nD: [0.0, 0.0, 0.0, 0.0, 0.0]\n"
                               "K: [100.0, 0.0, 3.5, 0.0, 101.0, 2.5, 0.0, 0.0, 1.0]\n---\n"),
    # a skew under half a pixel anywhere in the image is let be
    ("intrinsics.json", json.dumps({"K": [[100, 0.02, 3.5], [0, 101, 2.5], [0, 0, 1]]})),
    # and so is a calibration's rounding where a matrix has its zeros and one
    ("intrinsics.json", json.dumps({"K": [[100, 0, 3.5], [1e-13, 101, 2.5], [0, 0, 0.9999999999999999]]})),
    # OpenCV 3's cv2.FileStorage: its own directive spelling and a tagged matrix
    ("intrinsics.yml", "%YAML:1.0\n---\nimage_width: 8\nimage_height: 6\ncamera_matrix: !!opencv-matrix\n"
                       "   rows: 3\n   cols: 3\n   dt: d\n   data: [ 100., 0., 3.5, 0., 101., 2.5, 0., 0., 1. ]\n"),
    # OpenCV 2's wrote no document start after the directive
    ("intrinsics.yml", "%YAML:1.0\nimage_width: 8\nimage_height: 6\ncamera_matrix: !!opencv-matrix\n"
                       "   rows: 3\n   cols: 3\n   dt: d\n   data: [ 100., 0., 3.5, 0., 101., 2.5, 0., 0., 1. ]\n"),
])
def test_intrinsics_dialects_give_the_same_camera(tmp_path, name, text):
    generic_scene(tmp_path, intrinsics=None)
    (tmp_path / name).write_text(text)
    assert only_scene(tmp_path).intrinsics == EXPECTED_K


@pytest.mark.parametrize("matrix, expect", [
    # MATLAB's IntrinsicMatrix is K transposed: read row by row it gave cx = cy = 0, every 3D point
    # 20-40 cm off, and shards that `inspect --check` passed.
    ([[100, 0, 0], [0, 101, 0], [3.5, 2.5, 1]], r"is not a pinhole camera's: it is transposed \(as MATLAB"),
    ([[100, 0, 3.5], [0, 101, 2.5], [0, 0, 2]], r"is not a pinhole camera's: a pinhole camera matrix is"),
    ([[100, 50, 3.5], [0, 101, 2.5], [0, 0, 1]], r"skew 50, which moves pixels by up to 1.2 px"),
])
def test_a_camera_matrix_that_is_not_a_pinhole_camera_s_is_refused(tmp_path, matrix, expect):
    generic_scene(tmp_path, intrinsics=None)
    write_json(tmp_path / "intrinsics.json", {"K": matrix})
    refs, warnings = discover(tmp_path)
    if refs:     # the skew is known only once the image's size is
        with pytest.raises(SceneError, match=expect) as e:
            load_scene(refs[0])
        assert names(e, "intrinsics.json")
    else:
        (line,) = warnings
        assert line.startswith("intrinsics.json: camera matrix ") and re.search(expect, line), line


def test_a_skew_too_small_to_matter_is_no_other_camera(tmp_path):
    """A skew below half a pixel is ignored, and so it may not change the camera's identity, which a
    resumed dataset is checked against (it made an unchanged scene "different scene intrinsics")."""
    generic_scene(tmp_path, intrinsics=None)
    write_json(tmp_path / "intrinsics.json", {"K": [[100, 0.05, 3.5], [0, 101, 2.5], [0, 0, 1]]})
    (skewed,), _ = discover(tmp_path)
    write_json(tmp_path / "intrinsics.json", {"K": [[100, 0, 3.5], [0, 101, 2.5], [0, 0, 1]]})
    (plain,), _ = discover(tmp_path)
    assert skewed.intrinsics == plain.intrinsics and skewed.extra["skew"] == 0.05


def test_a_calibration_written_by_opencv_file_storage_is_read(tmp_path):
    """It was refused: "could not determine a constructor for the tag ...opencv-matrix"."""
    generic_scene(tmp_path, intrinsics=None)
    fs = cv2.FileStorage(str(tmp_path / "intrinsics.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", W), fs.write("image_height", H)
    fs.write("camera_matrix", np.array([[100, 0, 3.5], [0, 101, 2.5], [0, 0, 1]], np.float64))
    fs.release()
    assert "!!opencv-matrix" in (tmp_path / "intrinsics.yaml").read_text()
    assert only_scene(tmp_path).intrinsics == EXPECTED_K


def test_intrinsics_argument_replaces_the_files(tmp_path):
    generic_scene(tmp_path / "a", intrinsics={**K, "depth_scale": 0.0001})
    refs, _ = discover(tmp_path, intrinsics=Intrinsics(300.0, 300.0, 4.0, 3.0, W, H))
    assert refs[0].intrinsics_file is None and refs[0].depth_scale is None
    scene = load_scene(refs[0])
    assert scene.intrinsics == Intrinsics(300.0, 300.0, 4.0, 3.0, W, H)
    assert scene.depth[1, 1] == pytest.approx(0.8)


@pytest.mark.parametrize("kw", [{"intrinsics": {**K, "fx": float("nan")}},
                                {"intrinsics": {"fx": 1.0, "fy": 1.0, "cx": 0.0}},
                                {"depth_scale": -1.0}])
def test_bad_arguments_are_user_errors(tmp_path, kw):
    generic_scene(tmp_path)
    with pytest.raises(UserError, match="argument"):
        discover(tmp_path, **kw)


# ----------------------------------------------------------------------------------------------
# candidates files


def test_bare_list_candidates_get_default_role_and_score(tmp_path):
    path = write_json(tmp_path / "boxes.json", [{"label": "red bowl", "box": [1, 2, 3, 4]},
                                                {"label": "block", "box": [0, 0, 1, 1], "score": 0.5}])
    a, b = read_candidates(path)
    assert (a.label, a.box, a.role, a.score, a.mask) == ("red bowl", (1, 2, 3, 4), PLACE, 1.0, None)
    assert (b.role, b.score) == ("object", 0.5)


def test_boxes_are_clipped_and_empty_ones_dropped(tmp_path, caplog):
    generic_scene(tmp_path)
    write_json(tmp_path / "boxes.json", [{"label": "cup", "box": [-2, 1, 20, 4]},
                                         {"label": "ghost", "box": [9, 0, 12, 3]}])
    with caplog.at_level(logging.WARNING, logger="gesdata"):
        scene = only_scene(tmp_path)
    assert [(c.label, c.box) for c in scene.candidates] == [("cup", (0, 1, W, 4))]
    assert any("ghost" in r.getMessage() and "dropped" in r.getMessage() for r in caplog.records)


def test_a_reversed_box_is_said_to_be_one_not_empty(tmp_path, caplog):
    generic_scene(tmp_path)
    write_json(tmp_path / "boxes.json", [{"label": "cup", "box": [1, 1, 4, 4]}, {"label": "mug", "box": [6, 4, 5, 3]},
                                         {"label": "line", "box": [2, 1, 2, 3]}, {"label": "far", "box": [1234567, 1, 1234568.5, 2]}])
    with caplog.at_level(logging.WARNING, logger="gesdata"):
        scene = only_scene(tmp_path)
    said = [r.getMessage() for r in caplog.records]
    assert [c.label for c in scene.candidates] == ["cup"]
    assert any("mug) box [6, 4, 5, 3] has its far corner before its near one (a box is [x0, y0, x1, y1]"
               in m for m in said), said
    # A box with no width is empty, not reversed; boxes are printed as written, not rounded.
    assert any("line) box [2, 1, 2, 3] is empty inside the 8x6 image" in m for m in said), said
    assert any("far) box [1234567, 1, 1234568.5, 2] is empty inside" in m for m in said), said


def test_candidates_and_intrinsics_files_are_found_in_any_case(tmp_path):
    """Boxes.json was ignored without a word (and with --detect auto replaced by detections),
    though COLOR.PNG and DEPTH.PNG were found."""
    generic_scene(tmp_path, intrinsics=None, color_name="COLOR.PNG", depth_name="Depth.png")
    write_json(tmp_path / "INTRINSICS.JSON", K)
    write_json(tmp_path / "Boxes.json", [{"label": "cup", "box": [1, 1, 4, 4]}])
    scene = only_scene(tmp_path)
    assert scene.intrinsics == EXPECTED_K and [c.label for c in scene.candidates] == ["cup"]


def test_candidate_masks_round_trip_beside_a_sidecar(tmp_path):
    mask = np.zeros((H, W), bool)
    mask[1:3, 2:5] = True
    path = tmp_path / "000003.boxes.json"
    write_candidates(path, [Candidate("cup", (2, 1, 5, 3), mask=mask),
                            Candidate("tray", (0, 0, 8, 6), role=PLACE, score=0.25)])
    assert (tmp_path / "masks" / "000003.0.png").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000003.boxes.json", "masks"]  # no temps
    cup, tray = read_candidates(path)
    assert np.array_equal(cup.mask, mask) and tray.mask is None
    assert (tray.label, tray.box, tray.role, tray.score) == ("tray", (0, 0, 8, 6), PLACE, 0.25)


@pytest.mark.parametrize("doc, where", [
    ({"version": 1, "candidates": [{"box": [0, 0, 1, 1]}]}, "candidates[0]"),
    ({"version": 1, "candidates": [{"label": "a", "box": [0, 0, 1]}]}, "candidates[0].box"),
    ([{"label": "a", "box": [0, 0, 1, 1], "role": "thing"}], "[0].role"),
    ([{"label": "a", "bbox": [0, 0, 1, 1], "box": [0, 0, 1, 1]}], "[0]"),
    ({"version": 2, "candidates": []}, "version"),
])
def test_boxes_file_failing_the_schema_names_file_and_json_path(tmp_path, doc, where):
    path = write_json(tmp_path / "boxes.json", doc)
    with pytest.raises(SceneError) as e:
        read_candidates(path)
    assert str(e.value).startswith(f"boxes.json: {where}: ")


@pytest.mark.parametrize("item, expect", [
    # json writes and reads NaN, the schema's range lets it by, and every label then held a bare
    # NaN, which is not JSON (Foxglove's parser refuses it), in shards that `inspect --check` passed
    ({"label": "cup", "box": [0, 0, 4, 4], "score": float("nan")}, r"candidate 0 score nan is not a number in \[0, 1\]"),
    # a number too large for a float stopped the whole run with a traceback
    ({"label": "cup", "box": [10 ** 400, 0, 4, 4]}, "candidate 0 box .* is not finite"),
])
def test_a_candidate_number_that_is_not_one_names_the_file(tmp_path, item, expect):
    path = tmp_path / "boxes.json"
    path.write_text(json.dumps([item]))
    with pytest.raises(SceneError, match=expect) as e:
        read_candidates(path)
    assert names(e, "boxes.json")


def test_schema_roles_are_the_scene_roles():
    schema = json.loads((Path(__file__).resolve().parents[1] / "schemas"
                         / "scene_layout.schema.json").read_text())
    assert tuple(schema["$defs"]["candidate"]["properties"]["role"]["enum"]) == ROLES


# ----------------------------------------------------------------------------------------------
# write_scene


def sim_like_scene(depth_metric=True) -> Scene:
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.4, 1.4, (H, W)).astype(np.float32)
    depth[0, 0] = 0
    mask = np.zeros((H, W), bool)
    mask[2:4, 2:6] = True
    return Scene("sim:3", rgb_image(), depth, EXPECTED_K,
                 [Candidate("red block", (2.0, 2.0, 6.0, 4.0), mask=mask),
                  Candidate("blue plate", (0.5, 0.25, 3.75, 5.5), role=PLACE, score=0.75)],
                 depth_metric=depth_metric, source="sim:3", meta={"seed": 3, "table_z": np.float64(0.7)})


def test_write_scene_round_trips(tmp_path):
    original = sim_like_scene()
    folder = write_scene(original, tmp_path / "out")
    assert sorted(p.name for p in folder.iterdir()) == [
        "boxes.json", "color.png", "depth.png", "intrinsics.json", "masks", "meta.json"]
    scene = only_scene(folder)
    assert np.array_equal(scene.rgb, original.rgb)
    assert np.abs(scene.depth - original.depth).max() <= 0.0005 and scene.depth[0, 0] == 0
    assert scene.intrinsics == original.intrinsics and scene.depth_metric
    assert [(c.label, c.box, c.role, c.score) for c in scene.candidates] == [
        (c.label, c.box, c.role, c.score) for c in original.candidates]
    assert np.array_equal(scene.candidates[0].mask, original.candidates[0].mask)
    assert scene.meta == {"seed": 3, "table_z": 0.7}


def test_a_scene_s_jpeg_compression_comes_from_its_colour_file_alone(tmp_path):
    """The settings the hand is compressed with are read from the colour file; a "jpeg" key in the
    folder's own meta.json (hand-written, or kept from a JPEG the PNG was made from) is dropped."""
    original = sim_like_scene()
    original.meta["jpeg"] = {"quality": "high"}
    folder = write_scene(original, tmp_path / "png")
    assert "jpeg" not in only_scene(folder).meta
    cv2.imwrite(str(folder / "color.jpg"), cv2.imread(str(folder / "color.png")), [cv2.IMWRITE_JPEG_QUALITY, 70])
    (folder / "color.png").unlink()
    assert only_scene(folder).meta["jpeg"] == {"quality": 70, "subsampling": "4:2:0"}


def test_relative_depth_round_trips_as_npy_and_rewriting_leaves_one_depth(tmp_path):
    original = sim_like_scene(depth_metric=False)
    write_scene(original, tmp_path)
    scene = only_scene(tmp_path)
    assert not scene.depth_metric and np.array_equal(scene.depth, original.depth)
    write_scene(sim_like_scene(), tmp_path)
    assert not (tmp_path / "depth.npy").exists() and only_scene(tmp_path).depth_metric


# ----------------------------------------------------------------------------------------------
# bad input: one line naming the file


@pytest.mark.parametrize("content", [b"this is not a png", b"", "truncated"])
def test_unreadable_colour_is_a_scene_error(tmp_path, content):
    generic_scene(tmp_path)
    color = tmp_path / "color.png"
    data = color.read_bytes()
    color.write_bytes(data[: len(data) // 2] if content == "truncated" else content)
    with pytest.raises(SceneError, match="not a readable image") as e:
        only_scene(tmp_path)
    assert names(e, "color.png")


def test_16bit_colour_is_a_scene_error(tmp_path):
    generic_scene(tmp_path)
    write_image(tmp_path / "color.png", rgb_image().astype(np.uint16) * 256)
    with pytest.raises(SceneError, match="8-bit") as e:
        only_scene(tmp_path)
    assert names(e, "color.png")


@pytest.mark.parametrize("img, rgb", [(np.full((H, W), 77, np.uint8), (77, 77, 77)),
                                      (np.full((H, W, 4), (10, 20, 30, 0), np.uint8), (30, 20, 10))])
def test_gray_colour_is_expanded_and_alpha_dropped(tmp_path, img, rgb):
    generic_scene(tmp_path)
    write_image(tmp_path / "color.png", img)  # as OpenCV stores it: BGRA for 4 channels
    scene = only_scene(tmp_path)
    assert scene.rgb.shape == (H, W, 3) and scene.rgb.dtype == np.uint8
    assert np.all(scene.rgb == rgb)


def test_depth_size_differs_from_colour(tmp_path):
    generic_scene(tmp_path, depth=np.full((3, 4), 800, np.uint16))
    with pytest.raises(SceneError) as e:
        only_scene(tmp_path)
    assert str(e.value) == "depth.png: depth is 4x3 but color.png is 8x6"


def test_colour_depth_is_a_scene_error(tmp_path):
    generic_scene(tmp_path, depth=np.full((H, W, 3), 80, np.uint8))
    with pytest.raises(SceneError, match="one channel") as e:
        only_scene(tmp_path)
    assert names(e, "depth.png")


def test_all_zero_depth_is_a_scene_error(tmp_path):
    generic_scene(tmp_path, depth=np.zeros((H, W), np.uint16))
    with pytest.raises(SceneError, match="no valid pixel") as e:
        only_scene(tmp_path)
    assert names(e, "depth.png")


def test_missing_intrinsics_is_warned_and_skipped(tmp_path):
    generic_scene(tmp_path / "a", intrinsics=None)
    generic_scene(tmp_path / "b")
    refs, warnings = discover(tmp_path)
    assert [r.scene_id for r in refs] == [f"{tmp_path.name}/b"]
    (warning,) = warnings
    assert warning.startswith("a/color.png: no intrinsics file")
    assert "intrinsics.json" in warning and "--intrinsics fx,fy,cx,cy" in warning


@pytest.mark.parametrize("text, problem", [
    ('{"fx": NaN, "fy": 101, "cx": 3.5, "cy": 2.5}', "fx is not a finite number"),
    ('{"fx": 100, "fy": 101, "cx": 3.5, "cy": 2.5, "width": 640, "height": 480}',
     "intrinsics are for 640x480 images but the image is 8x6"),
    ('{"fx": 100, "fy": 101, "cx": 320, "cy": 2.5}',   # intrinsics of a 640-wide camera on an 8x6 image
     r"the principal point \(320, 2.5\) lies outside the 8x6 image"),
])
def test_bad_intrinsics_values_are_scene_errors_naming_the_file(tmp_path, text, problem):
    generic_scene(tmp_path, intrinsics=None)
    (tmp_path / "intrinsics.json").write_text(text)
    with pytest.raises(SceneError, match=problem) as e:
        only_scene(tmp_path)
    assert names(e, "intrinsics.json")


@pytest.mark.parametrize("text, problem", [
    ('{"fx": -5, "fy": 101, "cx": 3.5, "cy": 2.5}', "fx: -5 is less than or equal to"),
    ('{"fy": 101, "cx": 3.5, "cy": 2.5}', "'fx' is a required property"),
    ('{"fx": 100, "fy": 101, "cy": 2.5}', "needs cx"),
    ('{"fx": 100, "fy": 101,', "not valid JSON"),
])
def test_unusable_intrinsics_file_skips_its_scenes_with_a_warning(tmp_path, text, problem):
    generic_scene(tmp_path, intrinsics=None)
    (tmp_path / "intrinsics.json").write_text(text)
    refs, warnings = discover(tmp_path)
    assert refs == [] and len(warnings) == 1
    assert warnings[0].startswith(f"intrinsics.json: {problem}")


def test_boxes_file_failing_the_schema_fails_the_scene(tmp_path):
    generic_scene(tmp_path)
    write_json(tmp_path / "boxes.json", {"candidates": [{"label": "a", "box": "wide"}]})
    with pytest.raises(SceneError, match=r"boxes.json: candidates\[0\]\.box") as e:
        only_scene(tmp_path)
    assert names(e, "boxes.json")


def test_mask_of_another_size_is_a_scene_error(tmp_path):
    generic_scene(tmp_path)
    write_image(tmp_path / "masks" / "0.png", np.full((3, 4), 255, np.uint8))
    write_json(tmp_path / "boxes.json", [{"label": "a", "box": [0, 0, 2, 2],
                                                  "mask": "masks/0.png"}])
    with pytest.raises(SceneError, match="mask is 4x3 but the image is 8x6") as e:
        only_scene(tmp_path)
    assert names(e, "boxes.json")


def test_root_that_is_not_a_scene_folder_is_a_user_error(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    for root, problem in [(tmp_path / "missing", "no such folder"),
                          (tmp_path / "notes.txt", "not a folder"),
                          (tmp_path, "no RGB-D scene found")]:
        with pytest.raises(UserError, match=problem) as e:
            discover(root)
        assert not isinstance(e.value, SceneError) and names(e, str(root))


# ----------------------------------------------------------------------------------------------
# the shared real captures


def shared_set(name: str) -> Path:
    return shared_path("rgbd", name)


def check_real(scene: Scene, size: tuple[int, int], holes: tuple[float, float]) -> None:
    assert (scene.width, scene.height) == size and scene.rgb.dtype == np.uint8
    assert scene.depth.shape == (size[1], size[0]) and scene.depth.dtype == np.float32
    valid = scene.depth[scene.depth > 0]
    assert 0.3 < float(np.median(valid)) < 1.5, scene.scene_id
    assert holes[0] <= float(np.mean(scene.depth == 0)) <= holes[1], scene.scene_id
    assert scene.depth_metric


def test_uoc_demo_pairs_with_realsense_json():
    refs, warnings = discover(shared_set("uoc_demo"))
    assert warnings == [] and [r.scene_id for r in refs] == [f"uoc_demo/{i:06d}" for i in range(9)]
    for ref in refs:
        scene = load_scene(ref)
        assert scene.intrinsics == Intrinsics(612.937, 613.173, 322.549, 248.158, 640, 480)
        check_real(scene, (640, 480), holes=(0.015, 0.11))


def test_cleargrasp_exr_metres_and_masks():
    root = shared_set("cleargrasp_d435")
    refs, warnings = discover(root)
    numbers = ("000000080", "000000123", "000000130", "000000153")
    assert warnings == [] and [r.scene_id for r in refs] == [
        f"cleargrasp_d435/{n}-{kind}-img" for n in numbers for kind in ("opaque", "transparent")]
    for ref in refs:
        assert ref.extra["mask"] == str(root.resolve() / f"{ref.scene_id.split('/')[1][:9]}-mask.png")
        scene = load_scene(ref)
        assert scene.intrinsics == Intrinsics(921.0, 921.0, 642.0, 359.0, 1280, 720)
        check_real(scene, (1280, 720), holes=(0.05, 0.5))


def test_osd_split_needs_intrinsics_argument():
    root = shared_set("osd")
    refs, warnings = discover(root)
    assert refs == [] and len(warnings) == 5 and all("--intrinsics" in w for w in warnings)
    kinect_v1 = {"fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5}
    refs, warnings = discover(root, intrinsics=kinect_v1)
    assert warnings == [] and [r.scene_id for r in refs] == [
        f"osd/image_color/{stem}" for stem in ("learn6", "test42", "test50", "test63", "test64")]
    for ref in refs:
        scene = load_scene(ref)
        assert scene.intrinsics == Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
        check_real(scene, (640, 480), holes=(0.2, 0.3))


@pytest.mark.parametrize("fx, fov", [(0.00193, "180"), (0.5, "166"), (1e5, "0.00458")])   # on an 8x6 image
def test_a_focal_length_that_gives_no_camera_s_field_of_view_is_refused(tmp_path, fx, fov):
    """fx in metres or millimetres (on 1280x720) made samples with no visible hand (exit 0), and fx 1e-300 stopped
    a whole run with an IndexError in the table fit."""
    generic_scene(tmp_path / "a", intrinsics={**K, "fx": fx})
    (ref,), _ = discover(tmp_path / "a")
    with pytest.raises(SceneError, match=rf"intrinsics.json: fx {fx:g} gives a {fov} degree field of view across "
                                         rf"the {W}x{H} image, outside 1-160 \(focal lengths are in pixels"):
        load_scene(ref)


def test_an_intrinsic_too_large_for_a_float_is_one_error(tmp_path):
    generic_scene(tmp_path / "a", intrinsics=None)
    (tmp_path / "a" / "intrinsics.json").write_text(json.dumps({**K, "fx": 10 ** 400}))
    refs, warnings = discover(tmp_path / "a")
    assert refs == [] and len(warnings) == 1 and "intrinsics.json: an intrinsic is too large" in warnings[0], warnings


@pytest.mark.parametrize("make", ["folder", "dangling link"])
def test_a_candidates_file_that_is_not_a_file_skips_its_scene(tmp_path, make):
    """boxes.json as a folder or a link to nothing was taken as no annotation: the detector's
    candidates replaced the user's without a word."""
    generic_scene(tmp_path / "a")
    boxes = tmp_path / "a" / "boxes.json"
    if make == "folder":
        boxes.mkdir()
    else:
        boxes.symlink_to(tmp_path / "missing.json")
    refs, warnings = discover(tmp_path / "a")
    assert refs == [] and len(warnings) == 1, (refs, warnings)
    assert "boxes.json: not a file (a folder, or a link to nothing)" in warnings[0] and "skipped" in warnings[0]


def test_an_intrinsics_file_nested_too_deeply_is_one_warning(tmp_path):
    generic_scene(tmp_path / "a", intrinsics=None)
    (tmp_path / "a" / "intrinsics.json").write_text("[" * 100_000 + "]" * 100_000)   # raised RecursionError
    refs, warnings = discover(tmp_path / "a")
    assert refs == [] and len(warnings) == 1 and "intrinsics.json: nested too deeply to read" in warnings[0], warnings


def test_a_candidate_whose_mask_misses_its_box_is_dropped_with_a_warning(tmp_path, caplog):
    """A target is drawn on the mask inside the box: an empty mask, or one beside its box, failed
    500 sample indices later naming only the output folder."""
    generic_scene(tmp_path)
    beside = np.zeros((H, W), np.uint8)
    beside[0:2, 6:8] = 255
    inside = np.zeros((H, W), np.uint8)
    inside[2:4, 1:3] = 255
    for name, mask in (("empty", np.zeros((H, W), np.uint8)), ("beside", beside), ("inside", inside)):
        write_image(tmp_path / "masks" / f"{name}.png", mask)
    write_json(tmp_path / "boxes.json", [{"label": f"{name} cup", "box": [1, 1, 4, 5], "mask": f"masks/{name}.png"}
                                         for name in ("empty", "beside", "inside")])
    with caplog.at_level(logging.WARNING, logger="gesdata"):
        scene = only_scene(tmp_path)
    assert [c.label for c in scene.candidates] == ["inside cup"]
    said = [r.getMessage() for r in caplog.records]
    for i, name in enumerate(("empty", "beside")):
        assert any(f"candidate {i} ({name} cup) mask has no pixel inside its box [1, 1, 4, 5]; dropped" in m
                   for m in said), said


def test_a_depth_valid_on_almost_no_pixel_is_refused(tmp_path):
    """5 valid pixels of 921,600 passed the load and printed numpy warnings and "nan%" on the way
    to failing every sample."""
    depth = np.zeros((200, 300), np.uint16)
    depth[100, 100:105] = 800
    generic_scene(tmp_path, depth=depth, intrinsics={**K, "cx": 150, "cy": 100, "width": 300, "height": 200})
    (tmp_path / "color.png").unlink()
    write_image(tmp_path / "color.png", rgb_image(200, 300))
    (ref,), _ = discover(tmp_path)
    with pytest.raises(SceneError, match=r"depth.png: depth is valid on only 5 of 60000 pixels \(0.01%\); a table"):
        load_scene(ref)


def test_a_float64_depth_past_float32_s_range_is_invalid_without_a_numpy_warning(tmp_path):
    import warnings
    depth = np.full((H, W), 0.8)
    depth[:, :W // 2] = 1e300            # the half that float32 cannot hold
    generic_scene(tmp_path, depth=depth, depth_name="depth.npy")
    (ref,), _ = discover(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # "RuntimeWarning: overflow encountered in cast" was printed
        scene = load_scene(ref)
    assert (scene.depth[:, :W // 2] == 0).all() and (scene.depth[:, W // 2:] == np.float32(0.8)).all()


@pytest.mark.parametrize("label, problem", [("   ", r"label '   ' is blank"),
                                            ("cup " * 60, r"label 'cup cup .*\.\.\. is 240 characters long, more "
                                                          r"than 200")])
def test_a_blank_or_overlong_label_is_refused_naming_the_file(tmp_path, label, problem):
    generic_scene(tmp_path)
    write_json(tmp_path / "boxes.json", [{"label": label, "box": [1, 1, 4, 4]}])
    (ref,), _ = discover(tmp_path)
    with pytest.raises(SceneError, match=r"boxes.json: candidate 0 " + problem):
        load_scene(ref)


def test_an_intrinsics_file_with_a_byte_order_mark_is_read(tmp_path):
    """Windows editors start UTF-8 files with a BOM, which json refused ("Unexpected UTF-8 BOM")."""
    generic_scene(tmp_path, intrinsics=None)
    (tmp_path / "intrinsics.json").write_bytes(b"\xef\xbb\xbf" + json.dumps(K).encode())
    assert only_scene(tmp_path).intrinsics == EXPECTED_K


def test_a_label_with_a_non_breaking_space_is_text_and_a_format_character_is_not(tmp_path):
    """isprintable() refused U+00A0, as spreadsheets and web pages give it (review of 44d4401)."""
    generic_scene(tmp_path)
    write_json(tmp_path / "boxes.json", [{"label": "red\u00a0cup", "box": [1, 1, 4, 4]}])
    assert [c.label for c in only_scene(tmp_path).candidates] == ["red\u00a0cup"]
    write_json(tmp_path / "boxes.json", [{"label": "red\u200bcup", "box": [1, 1, 4, 4]}])   # zero-width space
    (ref,), _ = discover(tmp_path)
    with pytest.raises(SceneError, match="holds a ';' or a non-printing character"):
        load_scene(ref)
