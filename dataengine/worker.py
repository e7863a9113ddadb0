"""One generation worker: a pure function of (scene, seed, config) -> sample.

`Engine.make_sample` draws everything from a generator seeded by the sample's own seed, so a sample
is the same whichever process makes it and in whatever order. The engine only caches what is
expensive and does not change the result: the compiled hand, the GL context, prepared scenes.
"""
from __future__ import annotations

import dataclasses
import time
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from dataengine.composite import (JPEG_GRID, JpegSettings, Look, NoiseTile, composite, match_compression,
                                  scene_noise_sigma, shadow_window)
from dataengine.config import GenConfig
from dataengine.geometry import angle_between, backproject_depth, estimate_table_plane, on_plane, project
from dataengine.hand import HandModel, sample_hand
from dataengine.render import Region, RegionRenderer, hand_region
from dataengine.shards import Sample
from dataengine.targets import TargetError, feasible_tasks, select_targets, table_spot
from dataengine.tasks import phrase
from dataengine.trajectory import GesturePlan, plan_gesture
from dataengine.video import H264Encoder, I420Frame
from schemas import gesture as G
from schemas import landmarks as LM
from schemas import shard as S
from schemas.answer import format_answer
from schemas.scene import Intrinsics, Scene


class SampleFailure(Exception):
    """This index gives no sample (the scene cannot host the gesture); generation moves on.

    `kind` is the reason without the numbers and names in the message: `generate` counts
    skipped samples by kind, so its summary reads "no table plane (12)" rather than listing
    every message."""

    def __init__(self, message: str, kind: str | None = None):
        super().__init__(message)
        self.kind = kind or message


@dataclass
class PreparedScene:
    scene: Scene
    up: np.ndarray            # table normal, camera frame, toward the camera
    plane_d: float
    depth_mm: np.ndarray      # H×W uint16, the depth as the shard stores it (`depth_units`)
    brightness: float
    noise_sigma: float        # the camera's sensor noise, estimated from the image
    on_table: np.ndarray      # H×W bool: pixels that see the table plane (for shadows)
    bgr: np.ndarray           # the image in OpenCV's channel order (keyframe JPEGs)
    occlusion: np.ndarray     # H×W float32: the depth the hand is tested against (`occlusion_depth`)
    jpeg: JpegSettings | None  # the scene image's own JPEG compression, if it is a JPEG
    solid: np.ndarray         # H×W float32: how deep the scene is solid behind its surface (`solid_depth`)
    far_around: np.ndarray    # H×W float32: the farthest surface within ENCLOSED_M around (`far_around`)
    grey: bool = False        # a greyscale image (every pixel R = G = B): the hand is composited in grey too


def sample_seed(dataset_seed: int, index: int) -> int:
    """A sample's own seed: independent streams per index (NumPy SeedSequence spawning)."""
    return int(np.random.SeedSequence([dataset_seed, index]).generate_state(1, np.uint32)[0])


# The drawn arm's end (about the elbow) lies at least this far in front of the person's eye, along
# the sight line (m), and the person steps back, at most ELBOW_PUSHES times, until it does.
ELBOW_AHEAD = 0.10
ELBOW_PUSHES = 3
# Metres: the least room an approach needs between that bound and an arm's reach (motion.max_reach
# times the hand's scale). With less, the approach had no length: a hand that stood still, or, with
# the room below zero, no gesture at all, after 500 sample indices and naming no setting.
MIN_APPROACH_ROOM = 0.05


def is_grey(rgb: np.ndarray) -> bool:
    """Whether an RGB image is greyscale: R = G = B at every pixel (a grey PNG or JPEG, expanded)."""
    return bool(np.array_equal(rgb[..., 0], rgb[..., 1]) and np.array_equal(rgb[..., 1], rgb[..., 2]))


def depth_units(depth: np.ndarray) -> np.ndarray:
    """Depth in metres (or its own units) as the shard stores it: uint16 DEPTH_UNITS_PER_METRE."""
    return np.clip(np.round(depth * S.DEPTH_UNITS_PER_METRE), 0, 65535).astype(np.uint16)


NOISE_SEED = 20240607


class Engine:
    """Per-process state for making samples: the hand model, its renderer, a scene cache."""

    def __init__(self, cfg: GenConfig, cache_size: int = 4):
        self.cfg = cfg
        self.hand = HandModel(cfg.hand.surface, cfg.hand.asset)
        self.renderer = RegionRenderer(self.hand.model, self.hand.camera_id)
        self._scenes: OrderedDict[str, PreparedScene] = OrderedDict()
        self._cache_size = cache_size
        # Sensor noise for the hand layer, the same in every engine (see NoiseTile).
        self.noise = NoiseTile(np.random.default_rng(NOISE_SEED))

    def close(self) -> None:
        self.renderer.close()
        self._scenes.clear()

    def forget_scenes(self) -> None:
        self._scenes.clear()

    def prepare(self, scene: Scene) -> PreparedScene:
        key = (scene.scene_id, scene.source)
        if key in self._scenes:
            self._scenes.move_to_end(key)
            return self._scenes[key]
        plane = scene.meta.get("table_plane")
        if plane is not None:
            up, d = np.asarray(plane["normal"], dtype=float), float(plane["offset"])
        else:
            try:
                up, d = estimate_table_plane(scene.depth, scene.intrinsics)
            except ValueError as e:
                raise SampleFailure(f"scene {scene.scene_id}: {e}", kind="no table plane found in the depth") from None
        up = up / np.linalg.norm(up)
        scene = _even_sized(scene)
        pts, vu = backproject_depth(scene.depth, scene.intrinsics)
        on_table = np.zeros(scene.depth.shape, bool)
        on_table[vu[:, 0], vu[:, 1]] = on_plane(pts, up, d)
        occlusion = occlusion_depth(scene.depth)
        prep = PreparedScene(scene, up, d, depth_units(scene.depth), float(scene.rgb.mean() / 255.0),
                             scene_noise_sigma(scene.rgb), on_table, cv2.cvtColor(scene.rgb, cv2.COLOR_RGB2BGR),
                             occlusion, JpegSettings(**scene.meta["jpeg"]) if "jpeg" in scene.meta else None,
                             solid_depth(scene), far_around(occlusion, scene.intrinsics), is_grey(scene.rgb))
        self._scenes[key] = prep
        while len(self._scenes) > self._cache_size:
            self._scenes.popitem(last=False)
        return prep

    # --- the sample --------------------------------------------------------------------------

    def make_sample(self, scene: Scene, index: int, seed: int, split: str = "train") -> Sample:
        t_start = time.perf_counter()
        cfg = self.cfg
        prep = self.prepare(scene)
        scene = prep.scene
        rng = np.random.default_rng(seed)
        # The hand and the targets' jitter draw from streams of their own, so that the ablations
        # change only what they switch off: with --no-hand-aug or --no-jitter a sample keeps the
        # task, targets, instruction, look and gesture draws of the same seed without the flag
        # (until a check that the change decides, a pose or a target pixel, refuses one and not
        # the other and the two redraw differently).
        # (schemas.shard.SAMPLER counts such changes: a dataset resumes only with its own.)
        hand_rng, jitter_rng = (np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(k,))) for k in (1, 2))
        spots = cfg.target.table_spots and not scene.places() and prep.on_table.any()
        tasks = feasible_tasks(scene, cfg.tasks, cfg.target, table_places=spots)
        if not tasks:
            raise SampleFailure(f"scene {scene.scene_id}: no task fits its candidates", kind="no task fits the scene's candidates")
        weights = np.array([cfg.task_weight(t) for t in tasks], dtype=float)
        if weights.sum() <= 0:
            weights[:] = 1
        side, shape, appearance, pose = sample_hand(hand_rng, cfg.hand)
        self.hand.set_hand(side, shape, appearance)
        self.hand.set_pose(pose)
        self.renderer.set_groups(*self.hand.render_groups)
        rc = cfg.render
        look = Look(blur_sigma=rng.uniform(*rc.camera_blur), noise_sigma=prep.noise_sigma if rc.match_noise else 0.0,
                    shutter=rng.uniform(*rc.shutter), shadow=rng.uniform(*rc.shadow), noise_tile=self.noise,
                    jpeg=prep.jpeg if rc.match_compression else None)

        # With MediaPipe keypoints, a keyframe where it misses the hand gives a new gesture with
        # the same hand (cfg.keypoint_attempts in all), so the kept samples' hands are drawn as
        # all samples' are. The first attempt is the sample any other source makes.
        attempts = cfg.keypoint_attempts if cfg.keypoints == "mediapipe" else 1
        # The task is drawn once, here: neither a retry of the gesture nor a MediaPipe redraw may
        # swap a task that is harder to fit (more targets, more keyframes to miss) for an easier
        # one. A sample that fails in the end is skipped and counted, whatever its task.
        task = tasks[int(rng.choice(len(tasks), p=weights / weights.sum()))]
        discarded = {"rendered_frames": 0, "time_hand_render": 0.0, "time_encode": 0.0}   # attempts redrawn
        for attempt in range(attempts):
            data = self._gesture_sample(prep, task, spots, look, rng, jitter_rng, index, seed, split,
                                        (side, shape, appearance, pose))
            try:
                self._gesture_features(data, data.label["keyframes"], rng)
                break
            except SampleFailure as e:
                if attempt + 1 == attempts:
                    if attempts == 1:
                        raise
                    raise SampleFailure(f"{e}, in each of {attempts} gestures",
                                        kind=f"{e.kind}, in each of {attempts} gestures") from None
                for k in discarded:
                    discarded[k] += data.stats[k]
        data.label["stats"]["keypoint_redraws"] = attempt
        for k, v in discarded.items():
            data.stats[k] += v
        data.stats.update(data.label["stats"])
        data.stats["time_total"] = time.perf_counter() - t_start
        return data

    def _gesture_sample(self, prep: PreparedScene, task: str, spots: bool, look: Look,
                        rng: np.random.Generator, jitter_rng: np.random.Generator, index: int, seed: int,
                        split: str, hand) -> Sample:
        """Task, targets and a gesture that fits, rendered and labelled (without its 12-vectors)."""
        cfg = self.cfg
        side, shape, appearance, pose = hand
        # The sample's own candidate list: a table spot made for it must not leak into the cache.
        scene = dataclasses.replace(prep.scene, candidates=list(prep.scene.candidates))
        failures = {"targets": 0, "placement": 0, "arm end": 0, "in an object": 0}
        reach, near = cfg.motion.max_reach * shape.scale, self._approach_start()   # the hand's, whatever the targets
        if reach - near < MIN_APPROACH_ROOM:
            raise SampleFailure(
                f"scene {scene.scene_id}: an arm's reach of {reach:.3f} m (motion.max_reach x hand scale "
                f"{shape.scale:.3f}) leaves an approach less than {MIN_APPROACH_ROOM} m before the drawn elbow, "
                f"which must be {near:.3f} m from the eye",
                kind="no room for an approach: motion.max_reach times the hand's scale is too short for the drawn "
                     "arm; raise motion.max_reach or the smallest hand.scale")
        for _ in range(cfg.motion.retries):   # new targets and gestures for the same task
            try:
                targets = select_targets(scene, task, rng, cfg.target, spot=(
                    (lambda r: table_spot(scene, prep.on_table, prep.up, r)) if spots else None),
                    jitter_rng=jitter_rng)
            except TargetError:
                failures["targets"] += 1
                continue
            points = np.array([t.point for t in targets])
            plan, why = self._plan(prep, points, rng, near)
            if plan is not None:
                break
            failures["placement"] += 1
            failures["arm end"] += why == "arm end"
            failures["in an object"] += why == "in an object"
        else:
            kind = "no valid gesture (targets or hand placement) within the retries"
            # Of the placements refused in a sample that succeeds, the arm's end is a quarter on the
            # built-in scenes and a half on the 640x480 osd set; most of them points at the camera.
            if failures["arm end"] >= max(3, failures["placement"] / 2):
                kind = ("no valid gesture within the retries, most refused because the drawn arm's end (at "
                        "the elbow) would be in view (a camera that sees much more than the table shows it)")
            elif failures["in an object"] >= max(3, failures["placement"] / 2):
                kind = ("no valid gesture within the retries, most refused because the hand would go into an "
                        "object (a cluttered scene, or objects in the way of the pointing)")
            raise SampleFailure(f"scene {scene.scene_id}: no valid gesture after {cfg.motion.retries} tries "
                                f"({failures['targets']} target, {failures['placement']} placement failures, "
                                f"{failures['arm end']} of them with the arm's end in view, "
                                f"{failures['in an object']} with the hand in an object)", kind=kind)

        instruction = phrase(task, len(targets), rng)
        self._set_lighting(prep, rng, targets[0].pixel)
        data = self._render_video(prep, plan, look, rng)

        K = scene.intrinsics
        errors = []
        for (a, _), t in zip(plan.pauses, targets):
            lm = data.landmarks_cam[a]
            errors.append(round(angle_between(lm[LM.INDEX_TIP] - lm[LM.INDEX_MCP], t.point - lm[LM.INDEX_MCP]), 6))
        kf = plan.keyframes
        data.label = {
            "format": S.FORMAT, "version": S.VERSION,
            "sample_index": index, "split": split,
            "scene_id": scene.scene_id, "scene_source": scene.source,
            "seed": int(seed), "config_hash": cfg.hash(),
            "task": task, "instruction": instruction,
            "answer": format_answer([t.answer() for t in targets]),
            "targets": [t.to_dict() for t in targets],
            "candidates": [c.to_dict() for c in scene.candidates],
            "fps": cfg.motion.fps, "num_frames": plan.num_frames,
            "start_ns": 0, "end_ns": 0,  # set when the sample is put on a shard's clock
            "video_frames": [f for f, _ in data.video],
            "pauses": [list(p) for p in plan.pauses],
            "keyframes": kf,
            "hand": {"side": side, "shape": _rounded(shape.__dict__), "appearance": _rounded(appearance.__dict__),
                     "pose": {"fingers": {k: [round(float(x), 4) for x in v] for k, v in pose.fingers.items()},
                              "wrist_flex": round(pose.wrist_flex, 4), "wrist_dev": round(pose.wrist_dev, 4)}},
            "pointing": {"origin": [round(float(x), 5) for x in plan.origin], "tau": [round(t, 5) for t in plan.taus],
                         "angular_error_deg": errors},
            "image": {"width": K.width, "height": K.height},
            "intrinsics": K.to_dict(),
            "depth_metric": bool(scene.depth_metric),
            "gesture": {"source": cfg.keypoints, "keypoints": list(G.KEYPOINT_NAMES), "features": []},
            "stats": {"depth_resamples": int(sum(t.depth_resamples for t in targets)),
                      "target_failures": failures["targets"], "placement_failures": failures["placement"]},
        }
        return data

    def _gesture_features(self, data: Sample, keyframes: list[int], rng: np.random.Generator) -> None:
        """The label's 12-vectors from the configured keypoint source (drawn last from the sample's
        generator, so every other field is the same whichever source is used)."""
        from dataengine.features import gesture_features
        from dataengine.keypoints import HandNotFound
        source = self.cfg.keypoints
        t0 = time.perf_counter()
        try:
            features = gesture_features(data, keyframes, source, rng, views=self.cfg.keypoint_views)
        except HandNotFound as e:
            raise SampleFailure(f"{e} (--keypoints {source})",
                                kind=f"MediaPipe found no hand on a keyframe (--keypoints {source})") from None
        data.stats["time_keypoints"] = time.perf_counter() - t0
        gesture = data.label["gesture"]
        gesture["features"] = [[round(float(x), 6) for x in f] for f in features]
        if source == "gt+noise":
            gesture["noise"] = dataclasses.asdict(G.NoiseModel())
        if source == "mediapipe":
            gesture["views"] = self.cfg.keypoint_views

    def _set_lighting(self, prep: PreparedScene, rng: np.random.Generator, around: tuple[float, float]) -> None:
        """Hand lighting from above the table, its brightness and colour taken from the scene
        around where the hand will point (the light that falls there falls on the hand too)."""
        m = self.hand.model
        H, W = prep.scene.depth.shape
        u, v = int(around[0]), int(around[1])
        r = max(H, W) // 8
        patch = prep.scene.rgb[max(0, v - r): v + r, max(0, u - r): u + r].reshape(-1, 3).astype(np.float64)
        mean = patch.mean(axis=0) / 255.0 if len(patch) else np.full(3, prep.brightness)
        # Mostly white light with a little of the surroundings' colour (bounce light).
        tint = 1.0 + 0.3 * (np.clip(mean / max(mean.mean(), 1e-3), 0.7, 1.3) - 1.0)
        tint /= tint.max()
        b = float(np.clip(mean.mean() / 0.45, 0.55, 1.5)) * rng.uniform(0.85, 1.15)
        # Indoors most light is indirect, and little comes from the camera's own direction (the
        # headlight). Moving about 0.13 of it from the headlight to ambient, at the same total, took the
        # realism error from 8.97 to 8.81 px (seed 6) and 9.15 to 9.00 px (seed 5), and on seed 7,
        # not used to choose it, from 9.73 to 9.45 px (detection 89.5 -> 91.3 %), on the same 300
        # samples each; as much the other way gave 9.70 px (seed 6).
        m.vis.headlight.ambient[:] = rng.uniform(0.38, 0.52) * b * tint
        m.vis.headlight.diffuse[:] = rng.uniform(0.2, 0.35) * b * tint
        down = -prep.up + rng.normal(0, 0.35, 3) + np.array([0, 0, rng.uniform(0.0, 0.6)])
        m.light_dir[0] = down / np.linalg.norm(down)
        m.light_diffuse[0] = rng.uniform(0.3, 0.6) * b * tint

    def _plan(self, prep: PreparedScene, points: np.ndarray, rng: np.random.Generator, near: float
              ) -> tuple[GesturePlan | None, str]:
        """A gesture whose pause poses are physically plausible and in view, whose arm never ends
        in the picture and whose hand never goes into an object, or None, with why: "ok", "pose",
        "arm end" or "in an object"."""
        cfg = self.cfg.motion
        up = prep.up
        # Axes in the table plane: toward the image's right, and toward the camera.
        right = np.array([1.0, 0, 0]) - up[0] * up
        right /= np.linalg.norm(right)
        first = points[0] - (up @ points[0] + prep.plane_d) * up  # first target dropped onto the table
        toward_cam = -first - (up @ -first) * up
        toward_cam -= (toward_cam @ right) * right
        toward_cam /= np.linalg.norm(toward_cam)
        ranges = cfg.person_azimuth_deg
        lo, hi = ranges[int(rng.integers(len(ranges)))]
        phi = np.radians(rng.uniform(lo, hi))
        side = np.cos(phi) * right + np.sin(phi) * toward_cam
        origin = first + side * rng.uniform(*cfg.origin_distance) + up * rng.uniform(*cfg.origin_height)
        # The person stands back far enough that the drawn arm's end (about the elbow) is in front
        # of their eye in every frame: the origin was placed from the first target alone, and a
        # hand pointing at a nearer target was drawn with its elbow at or behind the eye (the
        # wrist as close as 4 cm to it; under the 0.30 m forearm in 150 of 464 keyframes). The
        # same draws are planned again from an origin moved back.
        draws = rng.bit_generator.state
        arm_end = self.hand.arm_end_local()
        for push in range(ELBOW_PUSHES + 1):
            plan = plan_gesture(points, origin, up, rng, cfg, scale=self.hand.shape.scale, near=near)
            # The arm's end is rigid in the hand's frame for the whole gesture, so all moving
            # frames are placed at once.
            moving = np.flatnonzero(plan.moving)
            R, t = self.hand.root_poses(plan.tips[moving], plan.directions[moving], plan.rolls[moving], up)
            end = np.einsum("nij,kj->nki", R, arm_end) + t[:, None]
            ahead = np.einsum("nj,nj->n", end[:, 0] - origin, plan.directions[moving])
            short = ELBOW_AHEAD - float(ahead.min())
            if short <= 0:
                break
            if push == ELBOW_PUSHES:
                return None, "pose"
            # Back along the sight line of the frame that falls short: that frame's pose stays
            # as it was (the same ray, the tip as far from the target), its elbow `short` farther
            # ahead. (Back along the floor instead turned the rays flatter, and the arm's end came
            # into the picture: 12 of 42 indices failed on the test scenes, against 1.)
            origin = origin - plan.directions[moving][int(np.argmin(ahead))] * (short + 0.005)
            rng.bit_generator.state = draws
        for a, _ in plan.pauses:
            if not self._pose_ok(prep, plan.tips[a], plan.directions[a], plan.rolls[a]):
                return None, "pose"
        # The model's arm ends at about the elbow: in no frame may its end be seen.
        if self._arm_end_in_view(prep, end.reshape(-1, 3)):
            return None, "arm end"
        # Nor may the hand or arm go into an object, in any frame (the pauses hold a moving frame's pose).
        body = np.einsum("nij,kj->nki", R, self.hand.body_points_local()) + t[:, None]
        if self._inside_scene(prep, body.reshape(-1, 3)):
            return None, "in an object"
        return plan, "ok"

    def _approach_start(self) -> float:
        """How near the eye an approach may start: with the drawn arm's end ELBOW_AHEAD before it
        (the pauses are at most an arm's reach away, so a longer approach is shortened)."""
        return self.hand.arm_behind_tip() + ELBOW_AHEAD + 0.005

    def _pose_ok(self, prep: PreparedScene, tip, direction, roll) -> bool:
        cfg = self.cfg.motion
        self.hand.place(tip, direction, roll, prep.up)
        lm = self.hand.landmarks()
        if np.any(lm[:, 2] < cfg.min_camera_distance):
            return False
        centres, radii = self.hand.bounding_spheres()
        if np.any(centres[:, 2] - radii < cfg.min_camera_distance):
            return False
        # The bounding spheres overshoot the surface (by the skin margin at least), so half the
        # clearance on them keeps the real surface about the full clearance above the table.
        if np.any(centres @ prep.up + prep.plane_d - radii < cfg.table_clearance * 0.5):
            return False
        # The pointing finger and the wrist must be in the picture, the finger mostly unoccluded.
        K = prep.scene.intrinsics
        key = [LM.WRIST, *LM.FINGERS["index"]]
        uv = project(lm[key], K)
        margin = 4
        if not np.all((uv[:, 0] > margin) & (uv[:, 0] < K.width - margin)
                      & (uv[:, 1] > margin) & (uv[:, 1] < K.height - margin)):
            return False
        if np.count_nonzero(self._landmarks_visible(prep, lm[key[1:]], uv[1:])) < 3:
            return False
        return not self._arm_through_scene(prep)

    def _arm_through_scene(self, prep: PreparedScene) -> bool:
        """Whether most of the forearm that is in the picture lies behind a scene surface (3 cm or
        more): the arm would run through a wall or the furniture, where no person can stand."""
        arm = self.hand.forearm_points()
        inside, hidden = _in_view_and_hidden(prep, arm, project(arm, prep.scene.intrinsics), 0.03)
        return np.count_nonzero(inside) >= 3 and np.count_nonzero(hidden) > 0.5 * np.count_nonzero(inside)

    def _arm_end_in_view(self, prep: PreparedScene, end: np.ndarray | None = None) -> bool:
        """Whether any of the far end of the drawn arm (`HandModel.arm_end`: its tip and the rim of
        its full width; `end`: those points of one or more poses, default the current one) is in the
        picture and not behind a scene surface. There a person's arm goes on past the elbow to the
        body, which the model does not have: the end would float in the air (part of it did in 1
        sample in 5 on the built-in scenes)."""
        end = self.hand.arm_end() if end is None else end
        inside, hidden = _in_view_and_hidden(prep, end, project(end, prep.scene.intrinsics), 0.03)
        return bool(np.any(inside & ~hidden))

    def _inside_scene(self, prep: PreparedScene, points: np.ndarray) -> bool:
        """Whether any of these points (camera frame) is inside the scene: behind the surface the
        camera sees at its pixel by more than the occlusion margin and less than the scene is solid
        there (`PreparedScene.solid`), and behind every surface within ENCLOSED_M around that pixel
        too. Farther back a point is hidden by a surface, not in it; and one with a farther surface
        beside it is just past an object's outline, where depth cannot tell behind from inside.
        A fingertip 11 mm into a cup that stood on the pointing ray had passed every other check."""
        inside, iv, iu = _pixels(prep, project(points, prep.scene.intrinsics))
        iv, iu = iv[inside], iu[inside]
        z, pz = prep.occlusion[iv, iu], points[inside, 2]
        behind, margin = pz - z, self.cfg.render.occlusion_margin
        enclosed = prep.far_around[iv, iu] < pz - margin
        return bool(np.any((z > 0) & (behind > margin) & (behind < prep.solid[iv, iu]) & enclosed))

    def _landmarks_visible(self, prep: PreparedScene, lm: np.ndarray, uv: np.ndarray) -> np.ndarray:
        inside, hidden = _in_view_and_hidden(prep, lm, uv, self.cfg.render.occlusion_margin + 0.01)
        return inside & ~hidden

    def _shadow(self, prep: PreparedScene, look: Look, spheres):
        """The hand's soft contact shadow on the table for the current pose (or None)."""
        if look.shadow <= 0:
            return None
        K = prep.scene.intrinsics
        c, r = spheres
        height = c @ prep.up + prep.plane_d - r
        feet = c - (c @ prep.up + prep.plane_d)[:, None] * prep.up
        ok = feet[:, 2] > 0.05
        if not ok.any():
            return None
        px = project(feet[ok], K)
        return shadow_window(px, K.fx * r[ok] / feet[ok, 2], height[ok], prep.on_table, look.shadow,
                             prep.on_table.shape)

    def _render_video(self, prep: PreparedScene, plan: GesturePlan, look: Look, rng: np.random.Generator) -> Sample:
        cfg = self.cfg
        scene = prep.scene
        K = scene.intrinsics
        bg = scene.rgb
        frame = I420Frame(bg) if cfg.render.video else None
        enc = H264Encoder(K.width, K.height, cfg.motion.fps, cfg.render.qp, cfg.render.preset) if frame else None
        F = plan.num_frames
        lm_px = np.zeros((F, LM.COUNT, 2), np.float32)
        lm_cam = np.zeros((F, LM.COUNT, 3), np.float32)
        visible = np.zeros((F, LM.COUNT), bool)
        video, keyframes = [], []
        keyset = set(plan.keyframes)
        prev_region, last_window = None, None
        t_render = t_encode = 0.0
        rendered = 0
        region_pixels = 0
        with_video = cfg.render.video
        uv = None
        # The hand's root pose of every frame at once (what `place` would set, frame by frame).
        roots = self.hand.root_poses(plan.tips, plan.directions, plan.rolls, prep.up)
        for k in range(F):
            moving = k == 0 or bool(plan.moving[k])
            if moving:
                prev_uv = uv
                self.hand.set_root(roots[0][k], roots[1][k])
                lm = self.hand.landmarks()
                uv = project(lm, K)
                vis = self._landmarks_visible(prep, lm, uv)
                step = uv[LM.INDEX_TIP] - prev_uv[LM.INDEX_TIP] if prev_uv is not None else np.zeros(2)
                motion = tuple(np.nan_to_num(step, posinf=0.0, neginf=0.0))
            # Without video only the keyframes are rendered (the hand rests there: same pose).
            if (moving and with_video) or (not with_video and k in keyset):
                blur_px = 4 + int(np.ceil(look.shutter * np.hypot(*motion) / 2 + 2 * look.blur_sigma))
                spheres = self.hand.bounding_spheres()
                region = hand_region(*spheres, K, margin=blur_px)
                if prev_region is not None and with_video:
                    frame.reset(prev_region.x0, prev_region.y0, prev_region.w, prev_region.h)
                last_window = None
                if region is not None:
                    t0 = time.perf_counter()
                    rgb, depth = self.renderer.render(self.hand.data, K, region)
                    t_render += time.perf_counter() - t0
                    rendered += 1
                    region_pixels += region.w * region.h
                    shadow = self._shadow(prep, look, spheres)
                    window_region = region if shadow is None else region.union(_even_region(shadow[0], K.width, K.height))
                    if look.jpeg is not None:   # on the scene's JPEG block grid, a block of scene around
                        window_region = window_region.aligned(JPEG_GRID, K.width, K.height, grow=JPEG_GRID)
                    ys, xs = window_region.slices
                    back = bg[ys, xs]
                    if shadow is not None:
                        (sy, sx), shade = shadow
                        back = back.copy()
                        oy, ox = sy.start - window_region.y0, sx.start - window_region.x0
                        sub = back[oy:oy + shade.shape[0], ox:ox + shade.shape[1]]
                        sub[:] = cv2.multiply(sub, cv2.merge([shade] * 3), scale=1 / 255)
                    hand = (prep.occlusion[region.slices], rgb, depth, cfg.render.occlusion_margin,
                            cfg.render.feather, look, motion, rng)
                    if window_region == region:
                        window, _ = composite(back, *hand)
                    else:   # the render sits inside a larger window (shadow, JPEG blocks): blend it there
                        window = back if shadow is not None else back.copy()   # never write into the scene
                        oy, ox = region.y0 - window_region.y0, region.x0 - window_region.x0
                        inner = window[oy:oy + region.h, ox:ox + region.w]
                        inner[:], _ = composite(inner, *hand)
                    if look.jpeg is not None:
                        window = match_compression(window, bg[ys, xs], look.jpeg)
                    if prep.grey:   # not a skin-toned hand (nor colour noise) on a greyscale picture;
                        # after the JPEG's blocks, whose luma is coded apart from its chroma
                        window = cv2.cvtColor(cv2.cvtColor(window, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
                    if with_video:
                        frame.paste(window_region.x0, window_region.y0, window)
                    last_window = (window_region, window)
                    region = window_region
                prev_region = region
                if with_video:
                    t0 = time.perf_counter()
                    video += enc.encode(frame.av_frame, k)
                    t_encode += time.perf_counter() - t0
            lm_px[k], lm_cam[k], visible[k] = uv, lm, vis
            if k in keyset:
                full = prep.bgr.copy()
                if last_window is not None:
                    region, window = last_window
                    full[region.slices] = cv2.cvtColor(window, cv2.COLOR_RGB2BGR)
                ok, jpg = cv2.imencode(".jpg", full,
                                       [cv2.IMWRITE_JPEG_QUALITY, cfg.render.keyframe_jpeg_quality])
                keyframes.append((k, jpg.tobytes()))
        if enc is not None:
            t0 = time.perf_counter()
            video += enc.flush()
            t_encode += time.perf_counter() - t0
        stats = {"frames": F, "rendered_frames": rendered, "time_hand_render": t_render, "time_encode": t_encode,
                 "mean_region_pixels": region_pixels / max(rendered, 1)}
        return Sample({}, video, keyframes, prep.depth_mm, lm_px, lm_cam, visible, stats)


def _in_view_and_hidden(prep: PreparedScene, points: np.ndarray, uv: np.ndarray, margin: float
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Per camera-frame point with pixel uv: whether the pixel is in the image, and whether a scene
    surface lies more than `margin` metres in front of the point there."""
    inside, iv, iu = _pixels(prep, uv)
    z = prep.occlusion[iv, iu]
    return inside, inside & (z > 0) & (z < points[:, 2] - margin)


def _pixels(prep: PreparedScene, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Whether each pixel position is in the image, and its nearest pixel's row and column
    (clipped into the image, so they index a scene array even where it is not)."""
    K = prep.scene.intrinsics
    finite = np.all(np.isfinite(uv), axis=1)
    uv = np.where(finite[:, None], uv, -1.0)
    inside = finite & (uv[:, 0] >= 0) & (uv[:, 0] <= K.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= K.height - 1)
    iu = np.clip(np.round(uv[:, 0]).astype(int), 0, K.width - 1)
    iv = np.clip(np.round(uv[:, 1]).astype(int), 0, K.height - 1)
    return inside, iv, iu


# Holes in a sensor's depth up to about this wide (pixels) are filled for the depth test.
HOLE_FILL_PX = 31


def occlusion_depth(depth: np.ndarray, size: int = HOLE_FILL_PX) -> np.ndarray:
    """The scene depth the hand is depth-tested against. A hole (0) up to about `size` pixels across
    takes the farthest valid depth around it, so a hand behind a surface is hidden whole instead
    of showing through the surface's holes in speckles; a hole at an object's edge takes the far
    side's depth, so it still never cuts the hand; larger holes stay 0 (far)."""
    valid = depth > 0
    if valid.all():   # no holes (the built-in scenes): the dilation would cost 27 ms a scene for nothing
        return depth.astype(np.float32)
    around = cv2.dilate(depth, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    return np.where(valid, depth, around).astype(np.float32)


# How deep a surface that is no candidate object is taken to be solid (metres): a point up to this
# far behind it is in it (a wall, a shelf, an unlabelled object), farther is behind it. A candidate
# is as deep as it is wide, up to OBJECT_SOLID_MAX (a detector's boxes run to 15 cm and more).
SOLID_DEPTH = 0.03
OBJECT_SOLID_MAX = 0.04
# A point is enclosed by the scene when every surface this far around it (metres, at the scene's
# median depth) is in front of it.
ENCLOSED_M = 0.01


def far_around(occlusion: np.ndarray, K: Intrinsics) -> np.ndarray:
    """Per pixel, the farthest scene depth within ENCLOSED_M around it (no depth counts as far)."""
    valid = occlusion > 0
    if not valid.any():
        return np.full(occlusion.shape, np.inf, np.float32)
    r = max(1, int(round(K.fx * ENCLOSED_M / float(np.median(occlusion[valid])))))
    far = np.where(valid, occlusion, np.float32(np.inf)).astype(np.float32)
    return cv2.dilate(far, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))


def solid_depth(scene: Scene) -> np.ndarray:
    """Per pixel, how far behind the surface the camera sees the scene is solid: a candidate
    object as deep as it is wide (its box's shorter side at its median depth, up to
    OBJECT_SOLID_MAX; the greatest where objects overlap), anything else SOLID_DEPTH. Depth alone
    cannot say more: a point behind an object by more than its size is behind it, where a hand may
    be and is hidden."""
    solid = np.full(scene.depth.shape, SOLID_DEPTH, np.float32)
    K = scene.intrinsics
    for c in scene.candidates:
        x0, y0, x1, y1 = c.box
        win = (slice(int(y0), int(np.ceil(y1))), slice(int(x0), int(np.ceil(x1))))
        depth = scene.depth[win]
        on = depth > 0
        if c.mask is not None:
            on &= c.mask[win]
        if not on.any():
            continue
        size = np.float32(min(min((x1 - x0) / K.fx, (y1 - y0) / K.fy) * float(np.median(depth[on])), OBJECT_SOLID_MAX))
        solid[win][on] = np.maximum(solid[win][on], size)
    return solid


def _even_sized(scene: Scene) -> Scene:
    """H.264 needs even frame sizes: an odd last row or column is dropped (cx, cy unchanged)."""
    H, W = scene.depth.shape
    h, w = H - H % 2, W - W % 2
    if (h, w) == (H, W):
        return scene
    K = scene.intrinsics
    candidates = []
    for c in scene.candidates:   # boxes clipped with the image (a box to x1 = 481 of 481 had stayed)
        x0, y0, x1, y1 = c.box
        box = (min(x0, w), min(y0, h), min(x1, w), min(y1, h))
        if box[2] > box[0] and box[3] > box[1]:
            candidates.append(dataclasses.replace(c, box=box, mask=None if c.mask is None else c.mask[:h, :w]))
    return dataclasses.replace(scene, rgb=scene.rgb[:h, :w], depth=scene.depth[:h, :w],
                               intrinsics=Intrinsics(K.fx, K.fy, K.cx, K.cy, w, h), candidates=candidates)


def _even_region(win: tuple[slice, slice], width: int, height: int) -> Region:
    """A Region for a (rows, cols) window, grown to even corners (4:2:0 chroma alignment)."""
    ys, xs = win
    return Region(xs.start, ys.start, xs.stop - xs.start, ys.stop - ys.start).aligned(2, width, height)


def _rounded(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, float):
            out[k] = round(v, 4)
        elif isinstance(v, tuple):
            out[k] = [round(float(x), 4) for x in v]
        else:
            out[k] = v
    return out
