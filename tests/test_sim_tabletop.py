"""Specification of the built-in MuJoCo tabletop scenes (sim/tabletop.py, sim/assets/tabletop)."""
from __future__ import annotations

import dataclasses
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from dataengine.geometry import backproject_depth, project
from schemas.scene import OBJECT, PLACE, Scene, default_role
from sim.tabletop import (BLOCK, CUP, PLATE, SCENE_XML, TabletopConfig, build_spec, camera_intrinsics,
                          make_scene, render)

SEEDS = (0, 1, 2, 3, 4)
_WORKSPACE = mujoco.MjSpec.from_file(str(SCENE_XML)).site("workspace")
TABLE_TOP = _WORKSPACE.pos[2]            # the workspace site lies on the table surface
WORKSPACE_CENTRE = np.asarray(_WORKSPACE.pos[:2])


@pytest.fixture(scope="module")
def scenes() -> dict[int, Scene]:
    return {seed: make_scene(seed) for seed in SEEDS}


def compiled(seed: int, config: TabletopConfig = TabletopConfig()):
    spec, objects = build_spec(seed, config)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data, objects


def test_scene_xml_loads_standalone_with_the_scene_cameras_and_arm_mount():
    model = mujoco.MjModel.from_xml_path(str(SCENE_XML))
    for name in ("global", "right"):
        assert model.camera(name).id >= 0
    assert model.site("arm_mount").id >= 0 and model.site("workspace").id >= 0


def test_an_arm_attached_at_the_mount_stands_on_the_table_edge():
    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    arm = mujoco.MjSpec()
    arm.worldbody.add_body(name="base").add_geom(size=[0.05, 0, 0])
    spec.attach(arm, site=spec.site("arm_mount"), prefix="arm/")
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.body("arm/base").xpos, data.site("arm_mount").xpos)
    assert data.site("arm_mount").xpos[2] == pytest.approx(TABLE_TOP)


def test_same_seed_gives_identical_scene(scenes):
    again = make_scene(SEEDS[0])
    first = scenes[SEEDS[0]]
    assert np.array_equal(first.rgb, again.rgb) and np.array_equal(first.depth, again.depth)
    assert [c.to_dict() for c in first.candidates] == [c.to_dict() for c in again.candidates]
    assert first.meta == again.meta and first.intrinsics == again.intrinsics
    assert not np.array_equal(first.rgb, scenes[SEEDS[1]].rgb)


def test_scene_fields_follow_the_contract(scenes):
    config = TabletopConfig()
    for seed, scene in scenes.items():
        assert scene.rgb.shape == (config.height, config.width, 3) and scene.rgb.dtype == np.uint8
        assert scene.depth.shape == (config.height, config.width) and scene.depth.dtype == np.float32
        assert (scene.intrinsics.width, scene.intrinsics.height) == (config.width, config.height)
        assert 900 <= scene.intrinsics.fx <= 950 and abs(scene.intrinsics.fy / scene.intrinsics.fx - 1) < 0.01
        assert scene.scene_id == f"sim-{seed:05d}" and scene.source == f"sim:{seed}" and scene.depth_metric
        assert scene.meta["generator"] == "sim.tabletop" and scene.meta["seed"] == seed
        assert scene.meta["camera"] == "right"
        json.dumps(scene.meta)
        for c in scene.candidates:
            assert c.mask.dtype == bool and c.mask.shape == scene.depth.shape


def test_object_count_is_within_range_with_a_plate_and_a_pickable_object():
    config = TabletopConfig(n_objects=(3, 12))
    counts = []
    for seed in range(40):
        _, objects = build_spec(seed, config)
        kinds = [o["kind"] for o in objects]
        counts.append(len(objects))
        assert PLATE in kinds and (BLOCK in kinds or CUP in kinds)
    assert min(counts) >= 3 and max(counts) <= 12
    assert len(set(counts)) > 3  # the count does vary
    for seed in range(10):
        assert len(build_spec(seed, TabletopConfig(n_objects=(5, 5)))[1]) == 5


def test_blocks_are_boxes_between_3_and_6_cm_and_not_all_cubes():
    edges = [[o["size"][a] for a in "xyz"] for seed in range(20) for o in build_spec(seed)[1] if o["kind"] == BLOCK]
    edges = np.array(edges)
    assert edges.min() >= 0.03 and edges.max() <= 0.06
    cubes = np.ptp(edges, axis=1) < 1e-9
    assert cubes.any() and not cubes.all()


def test_candidate_boxes_are_tight_around_their_masks_and_labels_are_unique(scenes):
    for scene in scenes.values():
        labels = [c.label for c in scene.candidates]
        assert len(labels) == len(set(labels)) and labels
        for c in scene.candidates:
            vs, us = np.nonzero(c.mask)
            assert len(us) >= TabletopConfig().min_visible_pixels
            assert c.box == (us.min(), vs.min(), us.max() + 1, vs.max() + 1)


def test_candidates_are_the_visible_objects_labelled_by_colour_and_kind(scenes):
    for scene in scenes.values():
        visible = [o for o in scene.meta["objects"] if o["visible"]]
        assert [c.label for c in scene.candidates] == [o["label"] for o in visible]
        for o in visible:
            assert o["label"] == f"{o['colour']} {o['kind']}"


def test_plates_are_places_and_blocks_and_cups_are_objects(scenes):
    kinds_seen = set()
    for scene in scenes.values():
        for c in scene.candidates:
            kind = c.label.split()[-1]
            kinds_seen.add(kind)
            assert c.role == (PLACE if kind == PLATE else OBJECT)
            assert c.role == default_role(c.label)  # the same rule as for labelled real scenes
    assert kinds_seen == {BLOCK, CUP, PLATE}


def test_bare_table_pixels_back_project_onto_the_table_plane(scenes):
    seed = SEEDS[0]
    scene = scenes[seed]
    model, data, _ = compiled(seed)
    table = render(model, data, "right").geom == model.geom("table_top").id
    assert table.sum() > 10_000
    depth = np.where(table, scene.depth, 0)
    points, _ = backproject_depth(depth, scene.intrinsics)
    plane = scene.meta["table_plane"]
    n, d = np.asarray(plane["normal"]), plane["offset"]
    assert np.abs(points @ n + d).max() < 1e-4  # 0.1 mm; the render is exact to ~1e-7 m
    # Normal up (toward the camera side): the camera origin is on the positive side.
    position, rotation = (np.asarray(scene.meta["camera_pose"][k]) for k in ("position", "rotation"))
    np.testing.assert_allclose(rotation @ n, [0, 0, 1], atol=1e-9)
    assert d == pytest.approx(position[2] - TABLE_TOP)


def test_a_known_point_projects_where_it_is_rendered(scenes):
    """The principal offset's sign and half-pixel: a sphere's rendered centre is its projection."""
    seed = SEEDS[0]
    scene = scenes[seed]
    K = scene.intrinsics
    assert abs(K.cx - (K.width - 1) / 2) > 2 and abs(K.cy - (K.height - 1) / 2) > 2  # a sign error shows

    spec, _ = build_spec(seed)
    target = np.asarray(spec.site("workspace").pos)
    points = target + np.array([[0, 0, 0.15], [0.12, 0.1, 0.12], [-0.12, 0.08, 0.2], [0.1, -0.1, 0.1], [-0.1, -0.08, 0.18]])
    for i, p in enumerate(points):
        spec.worldbody.add_geom(name=f"probe_{i}", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.008, 0, 0],
                                pos=p, contype=0, conaffinity=0)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert camera_intrinsics(model, "right") == K
    geom = render(model, data, "right").geom

    position, rotation = (np.asarray(scene.meta["camera_pose"][k]) for k in ("position", "rotation"))
    for i, p in enumerate(points):
        vs, us = np.nonzero(geom == model.geom(f"probe_{i}").id)
        assert len(us) > 30
        expected = project(rotation.T @ (p - position), K)
        assert np.hypot(us.mean() - expected[0], vs.mean() - expected[1]) < 0.25


def test_camera_looks_obliquely_at_the_workspace_from_the_configured_range(scenes):
    config = TabletopConfig()
    for scene in scenes.values():
        position, rotation = (np.asarray(scene.meta["camera_pose"][k]) for k in ("position", "rotation"))
        axis = rotation[:, 2]
        # Yaw (about the vertical) and roll (about the axis) leave the tilt from the table normal,
        # and so the distance along the axis to the table, as sampled.
        assert config.tilt[0] <= np.degrees(np.arccos(-axis[2])) <= config.tilt[1]
        t = (TABLE_TOP - position[2]) / axis[2]
        assert config.distance[0] - 1e-9 <= t <= config.distance[1] + 1e-9
        hit = position + t * axis
        assert np.linalg.norm(hit[:2] - WORKSPACE_CENTRE) < 0.2
        assert position[1] < -0.2  # from the right-hand (-y) side, where scene.xml puts it


def test_cups_stand_on_plates_when_forced_and_never_when_disabled():
    always = TabletopConfig(cup_on_plate_prob=1.0, kind_weights=((CUP, 0.5), (PLATE, 0.5)))
    stacked = 0
    for seed in range(5):
        _, objects = build_spec(seed, always)
        by_name = {o["name"]: o for o in objects}
        for cup in (o for o in objects if o["kind"] == CUP and o["on"] != "table"):
            plate = by_name[cup["on"]]
            cup_bottom = cup["pose"]["pos"][2] - cup["size"]["height"] / 2
            plate_top = plate["pose"]["pos"][2] + plate["size"]["height"] / 2
            assert cup_bottom == pytest.approx(plate_top)
            offset = np.linalg.norm(np.subtract(cup["pose"]["pos"][:2], plate["pose"]["pos"][:2]))
            assert offset + cup["size"]["radius"] <= plate["size"]["radius"]
            stacked += 1
    assert stacked >= 3
    never = dataclasses.replace(always, cup_on_plate_prob=0.0)
    assert all(o["on"] == "table" for seed in range(5) for o in build_spec(seed, never)[1])


def test_objects_rest_where_they_are_placed_when_simulated():
    config = TabletopConfig(cup_on_plate_prob=1.0)
    model, data, objects = compiled(3, config)
    start = {o["name"]: data.body(o["name"]).xpos.copy() for o in objects}
    mujoco.mj_step(model, data, nstep=250)  # half a second
    for o in objects:
        assert np.linalg.norm(data.body(o["name"]).xpos - start[o["name"]]) < 0.003, o["name"]


def test_objects_cut_by_the_image_border_are_not_candidates():
    # A narrow view with placement not kept in view: many objects fall partly outside the image.
    config = TabletopConfig(placed_in_view=0.0, width=320, height=180, min_visible_pixels=10, n_objects=(12, 12))
    dropped = 0
    for seed in range(6):
        model, data, _ = compiled(seed, config)
        geom = render(model, data, "right").geom
        for o in make_scene(seed, config).meta["objects"]:
            if o["visible_pixels"] >= config.min_visible_pixels and not o["visible"]:
                dropped += 1
                rows, cols = np.nonzero(geom == model.geom(o["name"]).id)
                assert rows.min() == 0 or cols.min() == 0 or rows.max() == 179 or cols.max() == 319
    assert dropped > 0


def test_config_needs_a_colour_per_object():
    with pytest.raises(ValueError, match="palette"):
        TabletopConfig(n_objects=(3, 20))
