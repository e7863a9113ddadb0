"""Candidate objects on scenes without annotations (`dataengine.detect`, `gesdata detect`)."""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from cli import gesdata
from dataengine.annotations import (CocoIndex, _coco_mask, _rle_string, load_annotated, read_instance_mask,
                                    read_labelme)
from dataengine.config import GenConfig, load_config
from dataengine.detect import Counts, box_iou, detect, detect_folder, evaluate
from dataengine.generation import generate, scene_sources
from dataengine.errors import SceneError, UserError
from dataengine.geometry import estimate_table_plane
from dataengine.scenes import discover, load_scene, read_candidates, write_scene
from dataengine.shards import Dataset
from dataengine.tabletop_detector import tabletop
from schemas.scene import OBJECT, PLACE, Candidate, Intrinsics, default_role
from synthetic import table_scene
from test_scenes import shared_set

K = Intrinsics(400.0, 400.0, 199.5, 149.5, 400, 300)


def plane_depth(normal, offset: float, K: Intrinsics = K) -> np.ndarray:
    """Depth of the plane n·p + d = 0 (n toward the camera) seen through every pixel."""
    vs, us = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    rays = np.stack([(us - K.cx) / K.fx, (vs - K.cy) / K.fy, np.ones_like(us)], -1)
    return (offset / -(rays @ np.asarray(normal))).astype(np.float32)


def tilted_normal(deg: float) -> np.ndarray:
    t = np.radians(deg)
    return np.array([0.0, -np.sin(t), -np.cos(t)])


# ----------------------------------------------------------------------------------------------
# the table plane


def test_table_plane_is_found_on_a_tilted_plane_with_holes():
    n_true = tilted_normal(55.0)
    depth = plane_depth(n_true, 0.7)
    rng = np.random.default_rng(0)
    depth[rng.random(depth.shape) < 0.3] = 0      # speckle holes
    depth[:, :80] = 0                              # and a wedge of missing columns
    n, d = estimate_table_plane(depth, K)
    assert np.degrees(np.arccos(n @ n_true)) < 0.3 and d == pytest.approx(0.7, rel=0.005)


def test_table_plane_is_the_table_not_the_larger_floor_around_it():
    n_true = tilted_normal(50.0)
    depth = plane_depth(n_true, 1.2)               # the floor fills most of the view ...
    table = plane_depth(n_true, 0.5)
    depth[100:220, 120:300] = table[100:220, 120:300]   # ... a table 0.7 m above it the middle
    n, d = estimate_table_plane(depth, K)
    assert d == pytest.approx(0.5, rel=0.01) and np.degrees(np.arccos(n @ n_true)) < 0.5


def test_plates_side_by_side_do_not_count_as_a_higher_table():
    n_true = tilted_normal(50.0)
    depth = plane_depth(n_true, 0.6)
    depth[100:220, 80:320] = plane_depth(n_true, 0.585)[100:220, 80:320]  # 1.5 cm up, 24 % of it
    n, d = estimate_table_plane(depth, K)
    assert d == pytest.approx(0.6, rel=0.005)


# ----------------------------------------------------------------------------------------------
# the tabletop detector


def best_iou(box, candidates) -> float:
    return max((box_iou(box, c.box) for c in candidates), default=0.0)


def test_objects_on_a_table_get_tight_boxes_masks_colours_and_roles():
    scene = table_scene()      # a red and a blue block, a green plate, on a table seen at 50°
    found = tabletop(scene)
    assert len(found) == 3
    for truth in scene.candidates:
        match = max(found, key=lambda c: box_iou(truth.box, c.box))
        assert box_iou(truth.box, match.box) > 0.9
        assert (match.mask & truth.mask).sum() / (match.mask | truth.mask).sum() > 0.9
        assert match.label.split()[0] == truth.label.split()[0]     # the colour word
        assert match.role == truth.role and 0 < match.score <= 1
    assert sorted(c.label for c in found if c.role == PLACE) == ["green plate"]


def test_touching_boxes_of_different_heights_are_split():
    scene = table_scene(objects=[("red block", OBJECT, (0.45, 0.55), (0.1, 0.12), 0.04),
                                 ("red block", OBJECT, (0.55, 0.55), (0.1, 0.12), 0.07)])
    assert scene.candidates[0].box[2] == scene.candidates[1].box[0]  # they touch
    found = tabletop(scene)
    assert len(found) == 2 and all(best_iou(t.box, found) > 0.9 for t in scene.candidates)


def test_objects_that_touch_only_near_the_table_are_split_at_the_saddle():
    """Two red 6 cm mounds whose slopes meet 3 cm up: no depth step, no colour edge between them."""
    scene = table_scene(objects=[])
    vs, us = np.mgrid[0:360, 0:640]
    height = sum(0.06 * np.exp(-(((us - cu) / 18.0) ** 2 + ((vs - 200) / 14.0) ** 2) / 2) for cu in (290, 350))
    height[height < 0.004] = 0
    scene.depth *= ((0.6 - height) / 0.6).astype(np.float32)
    scene.rgb[height > 0] = (200, 40, 40)
    found = sorted(tabletop(scene), key=lambda c: c.box[0])
    assert [c.box[0] for c in found] == [250, 321] and found[0].box[2] == 321     # apart at u = 320


def test_a_cup_on_a_plate_is_its_own_candidate_even_in_the_same_colour():
    """The paper's "Select Jelly": cups stand on plates, and both are targets."""
    scene = table_scene(objects=[("green plate", PLACE, (0.5, 0.55), (0.3, 0.25), 0.015),
                                 ("green cup", OBJECT, (0.5, 0.5), (0.06, 0.09), 0.06)])
    found = tabletop(scene)
    assert len(found) == 2
    plate, cup = sorted(found, key=lambda c: -c.size[0] * c.size[1])
    assert plate.role == PLACE and cup.role == OBJECT
    assert box_iou(cup.box, scene.candidates[1].box) > 0.85
    assert box_iou(plate.box, scene.candidates[0].box) > 0.9


def test_relative_uint8_depth_gives_the_same_objects(tmp_path):
    """8-bit depth spread over the scene's range: one unit is 7 mm here, so a plate is 3 units."""
    scene = table_scene(objects=[("red block", OBJECT, (0.35, 0.55), (0.07, 0.1), 0.04),
                                 ("blue block", OBJECT, (0.6, 0.6), (0.07, 0.1), 0.04),
                                 ("green plate", PLACE, (0.5, 0.35), (0.16, 0.1), 0.02)])
    write_scene(scene, tmp_path / "s")
    scale = float(scene.depth.max()) / 255
    cv2.imwrite(str(tmp_path / "s" / "depth.png"), np.round(scene.depth / scale).astype(np.uint8))
    (tmp_path / "s" / "boxes.json").unlink()
    loaded = load_scene(discover(tmp_path / "s", depth_scale=scale)[0][0])
    assert not loaded.depth_metric and np.unique(loaded.depth).size < 256
    found = tabletop(loaded)
    assert len(found) == 3 and all(best_iou(t.box, found) > 0.85 for t in scene.candidates)


def test_holes_are_ignored_and_objects_cut_by_the_border_or_the_wedge_are_dropped():
    scene = table_scene(objects=[("red block", OBJECT, (0.5, 0.55), (0.08, 0.1), 0.04),
                                 ("blue block", OBJECT, (0.98, 0.5), (0.08, 0.1), 0.04),   # past the border
                                 ("green block", OBJECT, (0.2, 0.5), (0.08, 0.1), 0.04)])  # in the wedge
    rng = np.random.default_rng(1)
    scene.depth[rng.random(scene.depth.shape) < 0.1] = 0         # speckle holes everywhere
    scene.depth[:, :140] = 0                                     # the wedge: no depth on the left
    found = tabletop(scene)
    assert len(found) == 1 and best_iou(scene.candidates[0].box, found) > 0.85


def test_too_small_and_too_large_things_are_not_objects():
    scene = table_scene(objects=[("red block", OBJECT, (0.5, 0.7), (0.08, 0.1), 0.04),
                                 ("crumb", OBJECT, (0.3, 0.8), (0.01, 0.015), 0.01),
                                 ("bench", OBJECT, (0.5, 0.3), (0.9, 0.2), 0.06)])
    found = tabletop(scene)
    assert len(found) == 1 and best_iou(scene.candidates[0].box, found) > 0.9


@pytest.mark.parametrize("spoil, reason", [
    (lambda s: s.depth.fill(0), "depth is missing"),
    (lambda s: s.depth.__setitem__(slice(None), np.random.default_rng(0).uniform(0.3, 3, s.depth.shape)),
     "no table plane found"),
    (lambda s: None, "nothing stands above the table plane"),
])
def test_a_scene_without_table_or_objects_is_one_clear_error(spoil, reason):
    scene = table_scene(objects=[])
    spoil(scene)
    with pytest.raises(SceneError, match=reason) as e:
        tabletop(scene)
    assert "\n" not in str(e.value)


# ----------------------------------------------------------------------------------------------
# annotation readers


def labelme_doc(shapes, size=(180, 320)) -> dict:
    return {"version": "5.4.1", "shapes": shapes, "imagePath": "color.png",
            "imageHeight": size[0], "imageWidth": size[1]}


def test_labelme_polygons_rectangles_circles_and_groups(tmp_path):
    path = tmp_path / "color.json"
    path.write_text(json.dumps(labelme_doc([
        {"label": "red block", "points": [[10, 10], [40, 10], [40, 30], [10, 30]], "shape_type": "polygon"},
        {"label": "blue plate", "points": [[100, 50], [160, 90]], "shape_type": "rectangle"},
        {"label": "cup", "points": [[250, 100], [260, 100]], "shape_type": "circle"},
        {"label": "mug", "points": [[200, 20], [220, 20], [220, 40], [200, 40]], "group_id": 7},
        {"label": "mug", "points": [[220, 25], [228, 25], [228, 35], [220, 35]], "group_id": 7},  # its handle
        {"label": "pointer", "points": [[5, 5]], "shape_type": "point"},
    ])))
    found = {c.label: c for c in read_labelme(path)}
    assert set(found) == {"red block", "blue plate", "cup", "mug"}          # the point is no object
    assert found["red block"].box == (10, 10, 41, 31) and found["red block"].mask.sum() == 31 * 21
    assert found["blue plate"].box == (100, 50, 160, 90) and found["blue plate"].role == PLACE
    assert found["cup"].box == (240, 90, 261, 111)
    assert found["mug"].box == (200, 20, 229, 41)                           # both parts, one object


@pytest.mark.parametrize("shape, size, problem", [
    ("rect", (180, 320), r"shapes\[0\]: a shape is an object"),     # raised AttributeError
    ({"label": "cup", "points": [[1, 1], [5, 5]], "group_id": [1]}, (180, 320), "group_id must be a whole number"),
    ({"label": "cup", "points": [[1, 1], [1e15, 1e15]], "shape_type": "rectangle"}, (180, 320),
     "points lie far outside the 320x180 image"),                      # raised cv2.error
    ({"label": "red;cup", "points": [[1, 1], [5, 5]], "shape_type": "rectangle"}, (180, 320),
     r"shapes\[0\] label 'red;cup' holds a ';'"),
    ({"label": "cup", "points": [[1, 1], [5, 5]], "shape_type": "rectangle"}, (90, 160),
     "drawn on a 160x90 image .* but the image is 320x180"),           # silently left to the detector
    ({"label": "cup", "points": [[1, 1], [5, 5]], "shape_type": "rectangle"}, (-5, -5), "drawn on a -5x-5 image"),
])
def test_a_malformed_labelme_file_is_one_error_naming_it(tmp_path, shape, size, problem):
    write_scene(table_scene(320, 180, objects=[]), tmp_path / "s")
    (tmp_path / "s" / "boxes.json").unlink()
    (tmp_path / "s" / "color.json").write_text(json.dumps(labelme_doc([shape], size)))
    (ref,), _ = discover(tmp_path / "s")
    with pytest.raises(SceneError, match=problem) as e:
        load_annotated(ref)
    assert "s/color.json: " in str(e.value)
    assert "\n" not in str(e.value)


def test_instance_masks_with_a_labels_file(tmp_path):
    ids = np.zeros((60, 80), np.uint16)
    ids[5:15, 10:30] = 3
    ids[30:50, 40:70] = 1000
    cv2.imwrite(str(tmp_path / "instances.png"), ids)
    (tmp_path / "labels.json").write_text(json.dumps({"3": "red block", "1000": {"label": "tray", "role": "place"},
                                                      "4": "unused"}))
    found = read_instance_mask(tmp_path / "instances.png", tmp_path / "labels.json")
    assert [(c.label, c.box, c.role) for c in found] == [("red block", (10, 5, 30, 15), OBJECT),
                                                         ("tray", (40, 30, 70, 50), PLACE)]
    unnamed = read_instance_mask(tmp_path / "instances.png")
    assert [c.label for c in unnamed] == ["object 3", "object 1000"]


@pytest.mark.parametrize("labels, problem", [
    ({"3": "red block"}, "ids 1000 have no label in"),
    ({"3": "red block", "1000": "tray", "first": "cup"}, "labels.json"),
    ({"3": "red block", "1000": {"label": "tray", "role": "shelf"}}, "labels.json"),
])
def test_a_labels_file_that_does_not_fit_the_mask_is_one_clear_error(tmp_path, labels, problem):
    ids = np.zeros((60, 80), np.uint16)
    ids[5:15, 10:30], ids[30:50, 40:70] = 3, 1000
    cv2.imwrite(str(tmp_path / "instances.png"), ids)
    (tmp_path / "labels.json").write_text(json.dumps(labels))
    with pytest.raises(SceneError, match=problem) as e:
        read_instance_mask(tmp_path / "instances.png", tmp_path / "labels.json")
    assert "\n" not in str(e.value)


def coco_rle(mask: np.ndarray) -> list[int]:
    """Uncompressed COCO RLE: run lengths down the columns, starting with a run of zeros."""
    counts, value, run = [], False, 0
    for v in mask.T.ravel():
        if v == value:
            run += 1
        else:
            counts.append(run)
            value, run = v, 1
    return counts + [run]


def coco_rle_string(counts: list[int]) -> str:
    """pycocotools' rleToString, line by line: what a COCO file holds as compressed RLE."""
    out = []
    for i, x in enumerate(counts):
        x = x - counts[i - 2] if i > 2 else x
        more = True
        while more:
            c = x & 0x1F
            x >>= 5
            more = x != -1 if c & 0x10 else x != 0
            out.append(chr((c | 0x20 if more else c) + 48))
    return "".join(out)


def test_coco_polygons_rle_and_boxes_are_matched_to_scenes_by_file_name(tmp_path):
    root = tmp_path / "osd"
    scene = table_scene(320, 180, objects=[])
    for stem in ("a", "b"):
        write_scene(scene, root / stem)
    (root / "a" / "boxes.json").unlink()
    (root / "b" / "boxes.json").unlink()
    disc = np.zeros((180, 320), bool)
    disc[40:60, 100:130] = True
    doc = {"images": [{"id": 1, "file_name": "a/color.png", "width": 320, "height": 180},
                      {"id": 2, "file_name": "b/color.png", "width": 320, "height": 180}],
           "categories": [{"id": 1, "name": "block"}, {"id": 2, "name": "plate"}],
           "annotations": [
               {"id": 1, "image_id": 1, "category_id": 1, "bbox": [10, 10, 30, 20],
                "segmentation": [[10, 10, 40, 10, 40, 30, 10, 30]]},
               {"id": 2, "image_id": 1, "category_id": 2, "bbox": [100, 40, 30, 20],
                "segmentation": {"size": [180, 320], "counts": coco_rle(disc)}},
               {"id": 3, "image_id": 2, "category_id": 1, "bbox": [5, 6, 7, 8]},
               {"id": 4, "image_id": 2, "category_id": 1, "bbox": [0, 0, 320, 180], "iscrowd": 1}]}
    (tmp_path / "coco.json").write_text(json.dumps(doc))
    coco = CocoIndex(tmp_path / "coco.json")
    refs = {r.scene_id: r for r in discover(root)[0]}
    a, source = load_annotated(refs["osd/a"], coco)
    assert source == tmp_path / "coco.json"
    assert [(c.label, c.box, c.role) for c in a.candidates] == [("block", (10, 10, 41, 31), OBJECT),
                                                                ("plate", (100, 40, 130, 60), PLACE)]
    assert np.array_equal(a.candidates[1].mask, disc)
    b, _ = load_annotated(refs["osd/b"], coco)
    assert [(c.label, c.box, c.mask) for c in b.candidates] == [("block", (5, 6, 12, 14), None)]


def _one_coco_annotation(tmp_path, **fields) -> "CocoIndex":
    """A COCO file of one 320x180 image and one annotation of category 1 with `fields`."""
    doc = {"images": [{"id": 1, "file_name": "a/color.png", "width": 320, "height": 180}],
           "categories": [{"id": 1, "name": "block"}],
           "annotations": [{"id": 7, "image_id": 1, "category_id": 1, "bbox": [10, 10, 30, 20], **fields}]}
    (tmp_path / "coco.json").write_text(json.dumps(doc))
    return CocoIndex(tmp_path / "coco.json")


@pytest.mark.parametrize("fields, problem", [
    ({"bbox": None}, r"annotations\[0\] has bbox None, not \[x, y, width, height\]"),   # TypeError
    ({"bbox": {"x": 1}}, r"annotations\[0\] has bbox \{'x': 1\}"),
    ({"category_id": [1]}, r"annotations\[0\] has category_id \[1\], which no category names"),
    ({"image_id": "1"}, r"annotations\[0\] has image_id '1', which no image has"),
])
def test_a_malformed_coco_annotation_is_one_error_when_the_file_is_read(tmp_path, fields, problem):
    with pytest.raises(SceneError, match=problem):
        _one_coco_annotation(tmp_path, **fields)


@pytest.mark.parametrize("segmentation, problem", [
    ([[0, 0, 3e9, 0, 3e9, 3e9]], "annotation 7: points lie far outside the 320x180 image"),   # hung fillPoly
    ([[1, 2, 3, 4, 5]], r"annotation 7: a segmentation polygon is a flat list \[x1, y1"),     # ValueError
    ({"size": [180, 320], "counts": [-5, 57605]}, "annotation 7: segmentation is neither polygons nor an RLE"),
    ({"size": [180, 320], "counts": [28800.5, 28799.5]}, "annotation 7: segmentation is neither"),
])
def test_a_malformed_coco_segmentation_is_one_error_naming_the_annotation(tmp_path, segmentation, problem):
    coco = _one_coco_annotation(tmp_path, segmentation=segmentation)
    write_scene(table_scene(320, 180, objects=[]), tmp_path / "a")
    (ref,), _ = discover(tmp_path / "a")
    with pytest.raises(SceneError, match=problem):
        coco.candidates(ref)


def test_a_coco_segmentation_may_be_a_list_of_rles_and_an_empty_one_is_said(tmp_path, caplog):
    top, bottom = np.zeros((180, 320), bool), np.zeros((180, 320), bool)
    top[10:20, 10:40], bottom[30:50, 10:40] = True, True
    write_scene(table_scene(320, 180, objects=[]), tmp_path / "a")
    (ref,), _ = discover(tmp_path / "a")
    coco = _one_coco_annotation(tmp_path, segmentation=[{"size": [180, 320], "counts": coco_rle(m)}
                                                        for m in (top, bottom)])
    (cand,) = coco.candidates(ref)
    assert np.array_equal(cand.mask, top | bottom)
    coco = _one_coco_annotation(tmp_path, bbox=[10, 10, 0, 5])
    with caplog.at_level(logging.WARNING, logger="gesdata"):
        assert coco.candidates(ref) == []
    assert any("annotation 7: its bbox is empty; dropped" in r.getMessage() for r in caplog.records)


def test_coco_compressed_rle_is_decoded():
    mask = np.zeros((4, 3), bool)
    mask[1, 0] = mask[2, 0] = mask[1, 1] = mask[3, 2] = True
    assert coco_rle(mask) == [1, 2, 2, 1, 5, 1] and coco_rle_string([1, 2, 2, 1, 5, 1]) == "122O30"
    assert _rle_string("122O30") == [1, 2, 2, 1, 5, 1]
    rng = np.random.default_rng(0)
    big = rng.random((90, 70)) < 0.02                                   # long runs and short ones
    big[10:60, 5:50] = True
    text = coco_rle_string(coco_rle(big))
    assert np.array_equal(_coco_mask({"size": [90, 70], "counts": text}, (90, 70), "x"), big)


def test_coco_annotation_of_an_unknown_category_is_one_clear_error(tmp_path):
    doc = {"images": [{"id": 1, "file_name": "a.png", "width": 4, "height": 4}],
           "categories": [{"id": 1, "name": "block"}],
           "annotations": [{"id": 9, "image_id": 1, "category_id": 5, "bbox": [0, 0, 1, 1]}]}
    (tmp_path / "coco.json").write_text(json.dumps(doc))
    with pytest.raises(SceneError, match=r"coco.json: annotations\[0\] has category_id 5"):
        CocoIndex(tmp_path / "coco.json")


def test_annotations_are_read_in_order_candidates_file_labelme_instance_masks(tmp_path):
    scene = table_scene(320, 180)
    write_scene(scene, tmp_path / "s")
    (tmp_path / "s" / "color.json").write_text(json.dumps(labelme_doc(
        [{"label": "from labelme", "points": [[1, 1], [9, 9]], "shape_type": "rectangle"}])))
    ids = np.zeros((180, 320), np.uint8)
    ids[100:120, 10:20] = 1
    cv2.imwrite(str(tmp_path / "s" / "instances.png"), ids)
    ref = discover(tmp_path / "s")[0][0]
    first, source = load_annotated(ref)
    assert source == tmp_path / "s" / "boxes.json" and len(first.candidates) == 3
    (tmp_path / "s" / "boxes.json").unlink()
    ref = discover(tmp_path / "s")[0][0]
    assert [c.label for c in load_annotated(ref)[0].candidates] == ["from labelme"]
    (tmp_path / "s" / "color.json").unlink()
    assert [c.label for c in load_annotated(ref)[0].candidates] == ["object 1"]
    (tmp_path / "s" / "instances.png").unlink()
    scene, source = load_annotated(ref)
    assert source is None and not scene.candidates


# ----------------------------------------------------------------------------------------------
# GroundingDINO through transformers


@pytest.fixture(scope="module")
def tiny_gdino(tmp_path_factory) -> Path:
    """A GroundingDINO with random weights and a 12-word BERT tokenizer, saved like a real one,
    so loading, preprocessing and post-processing all run for real."""
    transformers = pytest.importorskip("transformers")
    import torch
    folder = tmp_path_factory.mktemp("tiny-gdino")
    vocab = folder / "vocab.txt"
    vocab.write_text("\n".join(["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "block", "plate", "cup",
                                "red", "blue", "bowl"]) + "\n")
    config = transformers.GroundingDinoConfig(
        backbone_config=transformers.SwinConfig(embed_dim=16, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1],
                                                out_features=["stage2", "stage3", "stage4"]),
        text_config=transformers.BertConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                                            intermediate_size=32, vocab_size=12, max_position_embeddings=32),
        d_model=32, num_queries=20, disable_custom_kernels=True, encoder_layers=1, decoder_layers=2,
        encoder_ffn_dim=32, decoder_ffn_dim=32, encoder_attention_heads=2, decoder_attention_heads=2,
        encoder_n_points=1, decoder_n_points=1, max_text_len=32)
    torch.manual_seed(0)
    transformers.GroundingDinoForObjectDetection(config).save_pretrained(folder)
    processor = transformers.GroundingDinoProcessor(
        image_processor=transformers.GroundingDinoImageProcessorPil(size={"shortest_edge": 64,
                                                                          "longest_edge": 96}),
        tokenizer=transformers.BertTokenizerFast(str(vocab)))
    processor.save_pretrained(folder)
    return folder


def test_gdino_round_trip_through_a_saved_tiny_model(tiny_gdino):
    scene = table_scene(320, 180)
    found = detect(scene, "gdino", labels="block . plate", weights=tiny_gdino)
    assert found
    scores = [c.score for c in found]
    assert scores == sorted(scores, reverse=True) and all(0.35 < s <= 1 for s in scores)
    for c in found:
        assert c.label in ("block", "plate") and c.role == default_role(c.label)
        x0, y0, x1, y1 = c.box
        assert 0 <= x0 < x1 <= 320 and 0 <= y0 < y1 <= 180 and c.mask is None
    assert all(box_iou(a.box, b.box) <= 0.5 for i, a in enumerate(found) for b in found[i + 1:])  # NMS


def test_a_folder_that_is_not_a_groundingdino_model_is_one_line_for_the_whole_run(tmp_path):
    scenes = tmp_path / "rgbd"
    for name in ("a", "b"):
        write_scene(table_scene(320, 180, scene_id=name), scenes / name)
        (scenes / name / "boxes.json").unlink()
    weights = tmp_path / "bert"
    weights.mkdir()
    (weights / "config.json").write_text(json.dumps({"model_type": "bert"}))
    result = run_cli("detect", "--scenes", scenes, "--method", "gdino", "--weights", weights, "--quiet")
    assert result.exit_code == 2 and "Traceback" not in result.output + result.stderr
    assert result.stderr.replace(str(tmp_path) + "/", "").strip() == (
        "error: bert: not a GroundingDINO model folder (its config.json has model_type 'bert')")
    assert not (scenes / ".detect").exists()
    (weights / "config.json").write_text("{}")   # readable, but no model's: not "no readable config.json"
    result = run_cli("detect", "--scenes", scenes, "--method", "gdino", "--weights", weights, "--quiet")
    assert result.stderr.replace(str(tmp_path) + "/", "").strip() == (
        "error: bert: not a GroundingDINO model folder (its config.json names no model_type)")


def test_an_unwritable_detect_output_is_one_line_before_any_work(tmp_path):
    scenes = tmp_path / "rgbd"
    write_scene(table_scene(320, 180, scene_id="a"), scenes / "a")
    (scenes / "a" / "boxes.json").unlink()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    result = run_cli("detect", "--scenes", scenes, "--out", blocker / "out", "--quiet")
    assert result.exit_code == 2 and "Traceback" not in result.output + result.stderr
    lines = [ln for ln in result.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "cannot write the overlays there" in lines[0] and "pass --out" not in lines[0]
    assert "overlays in" not in result.output
    result = run_cli("detect", "--scenes", scenes, "--out", blocker, "--quiet")   # said "(File exists)"
    assert result.exit_code == 2 and f"error: {blocker}: cannot write the overlays there (it is a file, not a " \
        "folder)" in result.stderr and blocker.read_text() == "x"
    os.mkfifo(tmp_path / "fifo")
    result = run_cli("detect", "--scenes", scenes, "--out", tmp_path / "fifo", "--quiet")
    assert result.exit_code == 2 and "cannot write the overlays there (it is a pipe, socket or device, not a " \
        "folder)" in result.stderr


# ----------------------------------------------------------------------------------------------
# gesdata detect: a folder


def run_cli(*args):
    return CliRunner().invoke(gesdata, [str(a) for a in args])


def unannotated(folder: Path, *names: str, **kw) -> Path:
    for name in names:
        write_scene(table_scene(320, 180, scene_id=name, **kw), folder / name)
        (folder / name / "boxes.json").unlink()
    return folder


@pytest.mark.parametrize("args, expect", [
    (["--labels", "cup"], "--labels is the GroundingDINO prompt (with --weights)"),   # auto with no weights
    (["--method", "tabletop", "--weights", "w"], "--weights is GroundingDINO's; --method tabletop does not use it"),
])
def test_detect_options_a_method_would_ignore_are_refused(tmp_path, args, expect):
    """They were ignored without a word (audit)."""
    scenes = unannotated(tmp_path / "rgbd", "a")
    result = run_cli("detect", "--scenes", scenes, "--quiet", *args)
    assert result.exit_code == 2 and expect in result.output, result.output
    assert not (scenes / "a" / "boxes.json").exists()


def test_detect_writes_candidates_beside_the_scenes_an_overlay_each_and_one_sheet(tmp_path):
    scenes = unannotated(tmp_path / "rgbd", "a", "b")
    result = run_cli("detect", "--scenes", scenes, "--quiet")
    assert result.exit_code == 0, result.output + result.stderr
    for name in ("a", "b"):
        cands = read_candidates(scenes / name / "boxes.json")
        assert sorted(c.label for c in cands) == ["blue object", "green plate", "red object"]
        assert all(c.mask is not None and c.mask.shape == (180, 320) for c in cands)
        assert cv2.imread(str(scenes / ".detect" / "overlays" / f"rgbd__{name}.png")).shape == (180, 320, 3)
    sheet = cv2.imread(str(scenes / ".detect" / "sheet.png"))
    assert sheet.shape[:2] == (180 + 24, 2 * 320) and "2 scene(s), 6 candidates" in result.output  # + caption
    assert [r.scene_id for r in discover(scenes)[0]] == ["rgbd/a", "rgbd/b"]   # overlays are no scenes


def test_a_second_run_keeps_the_candidates_files_unless_asked(tmp_path):
    scenes = unannotated(tmp_path / "rgbd", "a")
    run_cli("detect", "--scenes", scenes, "--quiet")
    (scenes / "a" / "boxes.json").write_text(json.dumps({"candidates": [{"label": "mine", "box": [1, 1, 9, 9]}]}))
    again = run_cli("detect", "--scenes", scenes, "--quiet")          # auto: they are annotations now
    assert again.exit_code == 0 and "1 candidate(s) by annotations" in again.output
    assert [c.label for c in read_candidates(scenes / "a" / "boxes.json")] == ["mine"]
    refused = run_cli("detect", "--scenes", scenes, "--method", "tabletop", "--quiet")
    assert refused.exit_code == 2 and "pass --overwrite" in refused.stderr
    assert [c.label for c in read_candidates(scenes / "a" / "boxes.json")] == ["mine"]
    forced = run_cli("detect", "--scenes", scenes, "--method", "tabletop", "--overwrite", "--quiet")
    assert forced.exit_code == 0 and len(read_candidates(scenes / "a" / "boxes.json")) == 3


def test_a_candidates_file_named_in_another_case_is_the_one_kept_and_overwritten(tmp_path):
    """Boxes.json is read as the scene's candidates, but the detector wrote a boxes.json beside it,
    unasked, which then won: the user's boxes were replaced without a word."""
    scenes = unannotated(tmp_path / "rgbd", "a")
    mine = scenes / "a" / "Boxes.json"
    mine.write_text(json.dumps({"candidates": [{"label": "mine", "box": [1, 1, 9, 9]}]}))
    refused = run_cli("detect", "--scenes", scenes, "--method", "tabletop", "--quiet")
    assert refused.exit_code == 2 and "Boxes.json exists (its annotations?); pass --overwrite" in refused.stderr
    assert "boxes.json" not in {p.name for p in (scenes / "a").iterdir()}
    forced = run_cli("detect", "--scenes", scenes, "--method", "tabletop", "--overwrite", "--quiet")
    assert forced.exit_code == 0 and "boxes.json" not in {p.name for p in (scenes / "a").iterdir()}
    assert len(read_candidates(mine)) == 3


def test_out_takes_everything_when_the_scenes_are_read_only(tmp_path):
    scenes = unannotated(tmp_path / "rgbd", "a")
    result = run_cli("detect", "--scenes", scenes, "--out", tmp_path / "out", "--quiet")
    assert result.exit_code == 0 and not (scenes / "a" / "boxes.json").exists()
    assert len(read_candidates(tmp_path / "out" / "rgbd" / "a.boxes.json")) == 3
    assert (tmp_path / "out" / "sheet.png").is_file() and (tmp_path / "out" / "overlays" / "rgbd__a.png").is_file()


def test_a_bad_scene_is_skipped_with_one_line_and_counted(tmp_path):
    scenes = unannotated(tmp_path / "rgbd", "a")
    unannotated(scenes, "empty", objects=[])
    result = run_cli("detect", "--scenes", scenes, "--quiet")
    assert result.exit_code == 0
    assert "warning: skipping scene rgbd/empty: nothing stands above the table plane" in result.stderr
    assert "1 scene(s) skipped" in result.output and "rgbd/a: 3 candidate(s) by tabletop" in result.output


# ----------------------------------------------------------------------------------------------
# --eval


def test_eval_counts_recall_and_precision_against_the_annotations(tmp_path):
    scene = table_scene(320, 180, scene_id="a")
    scene.candidates.append(Candidate("ghost", (250, 140, 290, 170)))     # annotated, not there
    write_scene(scene, tmp_path / "rgbd" / "a")
    result = run_cli("detect", "--scenes", tmp_path / "rgbd", "--eval", "--quiet")
    assert result.exit_code == 0, result.stderr
    assert "recall 75.0% (3/4), precision 100.0% (3/3) at IoU >= 0.5" in result.output
    doc = json.loads((tmp_path / "rgbd" / ".detect" / "eval.json").read_text())
    assert (doc["truth"], doc["matched"], doc["found"], doc["found_matched"]) == (4, 3, 3, 3)
    assert len(read_candidates(tmp_path / "rgbd" / "a" / "boxes.json")) == 4   # the truth is untouched


def test_eval_never_scores_the_detector_against_its_own_candidates(tmp_path):
    """`detect` then `detect --eval` (the README's order): the first run's boxes file beside each
    scene was taken as the annotations, and the detector scored 100 % against itself."""
    scene = table_scene(320, 180, scene_id="a")
    folder = tmp_path / "rgbd"                                  # the pairs layout, ClearGrasp's
    folder.mkdir()
    cv2.imwrite(str(folder / "000001-color.png"), scene.rgb[:, :, ::-1])
    cv2.imwrite(str(folder / "000001-depth.png"), np.round(scene.depth * 1000).astype(np.uint16))
    K = scene.intrinsics
    (folder / "intrinsics.json").write_text(json.dumps({"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy}))
    mask = np.zeros((180, 320), np.uint8)
    x0, y0, x1, y1 = (int(v) for v in scene.candidates[0].box)
    mask[y0:y1, x0:x1] = 255                                    # one object's mask: truth for recall
    cv2.imwrite(str(folder / "000001-mask.png"), mask)
    assert run_cli("detect", "--scenes", folder, "--quiet").exit_code == 0
    written = json.loads((folder / "000001.boxes.json").read_text())
    assert written["source"] == "gesdata detect (tabletop)" and len(written["candidates"]) == 3
    result = run_cli("detect", "--scenes", folder, "--eval", "--quiet")
    assert result.exit_code == 0, result.stderr
    assert "recall 100.0% (1/1), precision not measured" in result.output, result.output


def test_eval_with_nothing_to_score_against_fails_and_says_why(tmp_path):
    """It exited 0 with no recall line, and eval.json held "recall": null."""
    scene = table_scene(320, 180, scene_id="a")
    write_scene(scene, tmp_path / "rgbd" / "a")
    (tmp_path / "rgbd" / "a" / "boxes.json").unlink()
    result = run_cli("detect", "--scenes", tmp_path / "rgbd", "--eval", "--quiet")
    assert result.exit_code == 2, result.output
    assert "--eval found nothing to score against: no scene has annotations" in result.stderr, result.stderr


def test_eval_against_a_scene_mask_gives_recall_only():
    truth = [Candidate("masked object", (0, 0, 10, 10)), Candidate("masked object", (50, 50, 60, 60))]
    counts = evaluate([Candidate("x", (0, 0, 10, 11)), Candidate("y", (100, 0, 110, 10))], truth,
                      complete=False)
    assert (counts.recall, counts.precision) == (0.5, None)
    assert evaluate([Candidate("x", (0, 0, 10, 21))], truth).matched == 0         # IoU 0.48 < 0.5


def test_eval_on_exported_sim_scenes_meets_the_quality_bar(tmp_path):
    from sim.tabletop import export_scenes
    export_scenes(3, tmp_path / "sim", seed=0, progress=False)
    result = run_cli("detect", "--scenes", tmp_path / "sim", "--eval", "--quiet")
    assert result.exit_code == 0, result.stderr
    doc = json.loads((tmp_path / "sim" / ".detect" / "eval.json").read_text())
    assert doc["truth"] == 18 and doc["recall"] >= 0.95 and doc["precision"] >= 0.9


# ----------------------------------------------------------------------------------------------
# generate --detect auto


def test_generate_detects_candidates_for_scenes_without_annotations(tmp_path):
    scenes = unannotated(tmp_path / "rgbd", "a")
    out = tmp_path / "data"
    report = generate(2, out, scenes=scenes, workers=1, seed=0, progress=False,
                      config=load_config(None, tasks=("grab_and_move",)))
    assert report["samples"] == 2
    kept = read_candidates(out / "detected" / "rgbd" / "a.boxes.json")
    assert sorted(c.label for c in kept) == ["blue object", "green plate", "red object"]
    ds = Dataset(out)
    try:
        targets = [t["label"] for i in range(len(ds)) for t in ds[i].label["targets"]]
    finally:
        ds.close()
    assert set(targets) <= {"blue object", "green plate", "red object"} and "green plate" in targets
    assert not (scenes / "a" / "boxes.json").exists()            # the user's folder is left as it was


def test_generate_leaves_out_detected_boxes_too_thin_to_point_at(tmp_path, monkeypatch):
    """Strips of table at a far edge and of other objects' edges, 5-8 px thin, were targets in 21
    of 80 osd and uoc_demo samples (a "white plate" 28x5 px at 1.9 m, every place of its scene)."""
    import dataengine.detect as D
    real = D.tabletop

    def with_a_sliver(scene, *args, **kwargs):
        return real(scene, *args, **kwargs) + [Candidate("white plate", (20.0, 5.0, 60.0, 12.0), role=PLACE)]

    monkeypatch.setattr(D, "tabletop", with_a_sliver)
    scenes = unannotated(tmp_path / "rgbd", "a")
    sources = scene_sources(scenes, GenConfig(), detect="auto", detected=tmp_path / "detected")
    kept = read_candidates(sources[0].boxes)
    assert kept and all(min(c.box[2] - c.box[0], c.box[3] - c.box[1]) >= 10 for c in kept)
    assert len(kept) == len(real(load_scene(discover(scenes)[0][0])))
    # and so do the thin boxes of a candidates file `gesdata detect` wrote (not a user's own)
    from dataengine.scenes import DETECTED_BY, write_candidates
    sliver = Candidate("white plate", (20.0, 5.0, 60.0, 12.0), role=PLACE)
    write_candidates(scenes / "a" / "boxes.json", kept + [sliver], f"{DETECTED_BY} (tabletop)")
    sources = scene_sources(scenes, GenConfig(), detect="auto", detected=tmp_path / "detected2")
    assert [c.box for c in read_candidates(sources[0].boxes)] == [c.box for c in kept]


def test_gesdata_detect_leaves_out_boxes_too_thin_to_point_at(tmp_path, monkeypatch):
    """generate left them out, but `gesdata detect` wrote and scored them: the candidates file a
    user reviewed was not what generate pointed at."""
    import dataengine.detect as D
    real = D.tabletop
    sliver = Candidate("white plate", (20.0, 5.0, 60.0, 14.9), role=PLACE)      # 9.9 px high
    monkeypatch.setattr(D, "tabletop", lambda scene, *a, **k: real(scene, *a, **k) + [sliver])
    scenes = unannotated(tmp_path / "rgbd", "a")
    report = detect_folder(scenes, "tabletop")
    written = read_candidates(scenes / "a" / "boxes.json")
    assert report.results[0].candidates == len(written) == len(real(load_scene(discover(scenes)[0][0])))
    assert sliver.box not in [c.box for c in written]
    # a scene with nothing else says why it has no candidates, as GroundingDINO's boxes do
    monkeypatch.setattr(D, "tabletop", lambda scene, *a, **k: [sliver])
    with pytest.raises(SceneError, match="no object of 10 px and 20 mm or more found above the table plane"):
        D.detect(load_scene(discover(scenes)[0][0]), "tabletop")
    monkeypatch.setattr(D, "grounding_dino", lambda weights: lambda scene, prompt: [sliver])
    with pytest.raises(SceneError, match="GroundingDINO found none of 'cup' of 10 px and 20 mm or more"):
        D.detect(load_scene(discover(scenes)[0][0]), "gdino", labels="cup", weights="w")
    thick = Candidate("cup", (20.0, 5.0, 60.0, 15.0))
    monkeypatch.setattr(D, "grounding_dino", lambda weights: lambda scene, prompt: [sliver, thick])
    assert D.detect(load_scene(discover(scenes)[0][0]), "gdino", labels="cup", weights="w") == [thick]


def test_a_detected_box_smaller_than_an_object_at_its_depth_is_left_out():
    """On transparent captures the tabletop detector boxed flecks of glass edge 1-2 cm across, 27
    of its 98 boxes on cleargrasp_d435 under 25 mm, and samples pointed at them."""
    from types import SimpleNamespace
    import dataengine.detect as D
    from schemas.scene import Intrinsics
    scene = SimpleNamespace(intrinsics=Intrinsics(920.0, 920.0, 639.5, 359.5, 1280, 720),
                            depth=np.full((720, 1280), 0.8, np.float32), depth_metric=True)   # a D435 at 80 cm
    fleck = Candidate("white object", (600.0, 300.0, 617.0, 317.0))          # 17 px: 14.8 mm
    block = Candidate("red block", (700.0, 300.0, 735.0, 317.0))             # 35 px: 30.4 mm
    assert D.pointable([fleck, block]) == [fleck, block]                     # pixels alone keep both
    assert D.pointable([fleck, block], scene) == [block]
    scene.depth_metric = False                                               # relative depth: no millimetres
    assert D.pointable([fleck, block], scene) == [fleck, block]
    scene.depth_metric = True
    scene.depth[:] = 0                                                       # no depth: nothing to say
    assert D.pointable([fleck, block], scene) == [fleck, block]


def test_the_size_at_depth_rule_holds_wherever_detected_boxes_are_used(tmp_path, monkeypatch):
    """The rule above, wired: the tabletop and GroundingDINO paths of detect() and a candidates
    file `gesdata detect` wrote all apply it; a user's own boxes never (a review: dropping the
    scene from any of the three calls failed no test). With 1 m as the least size, no box stays."""
    import dataengine.detect as D
    from dataengine.scenes import DETECTED_BY, write_candidates
    scenes = unannotated(tmp_path / "rgbd", "a")
    scene = load_scene(discover(scenes)[0][0])
    found = D.detect(scene, "tabletop")
    assert found
    monkeypatch.setattr(D, "MIN_DETECTED_MM", 1000.0)
    with pytest.raises(SceneError, match="no object of 10 px and 1000 mm or more found above the table plane"):
        D.detect(scene, "tabletop")
    monkeypatch.setattr(D, "grounding_dino", lambda weights: lambda scene, prompt: found)
    with pytest.raises(SceneError, match="GroundingDINO found none of 'cup' of 10 px and 1000 mm or more"):
        D.detect(scene, "gdino", labels="cup", weights="w")
    write_candidates(scenes / "a" / "boxes.json", found, f"{DETECTED_BY} (tabletop)")
    with pytest.raises(UserError, match="rgbd/a: no candidate objects"):
        scene_sources(scenes, GenConfig(), detect="off", detected=tmp_path / "d1")
    write_candidates(scenes / "a" / "boxes.json", found)                 # the user's own: kept as they are
    sources = scene_sources(scenes, GenConfig(), detect="off", detected=tmp_path / "d2")
    assert [c.box for c in load_scene(sources[0]).candidates] == [c.box for c in found]


def test_generate_with_detection_off_skips_scenes_without_annotations(tmp_path):
    scenes = unannotated(tmp_path / "rgbd", "a")
    write_scene(table_scene(320, 180, scene_id="b"), scenes / "b")
    sources = scene_sources(scenes, GenConfig(), detect="off", detected=tmp_path / "detected")
    assert [r.scene_id for r in sources] == ["rgbd/b"] and not (tmp_path / "detected").exists()


# ----------------------------------------------------------------------------------------------
# the shared real captures


def test_cleargrasp_opaque_objects_are_found_against_the_masks(tmp_path):
    """The opaque captures put painted copies where the mask's transparent objects stand; where
    two touch, the mask has one region, which splitting them correctly misses (130, 153)."""
    report = detect_folder(shared_set("cleargrasp_d435"), "tabletop", out=tmp_path, evaluate_only=True)
    opaque = sum((r.counts for r in report.results if "opaque" in r.scene_id), Counts())
    assert len(report.results) == 8 and not report.skipped
    assert opaque.truth == 11 and opaque.matched >= 9
