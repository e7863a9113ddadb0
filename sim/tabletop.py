"""Built-in MuJoCo tabletop scenes: the data engine's default scene source.

A seed becomes one randomised tabletop like the paper's experiments (GesVLA, Sec. "Experimental
Setup", tasks "Pick-and-Place Block" and "Select Jelly"): blocks, plates and jelly cups (some
standing on plates) on a table, seen from the right-side camera that the person points in. The
fixed part of the world (table, floor, lights, cameras, the arm's mount) is the MJCF file
`sim/assets/tabletop/scene.xml`; this module only adds what varies per seed and renders it.

    spec, objects = build_spec(seed)   # the randomised world, simulable (objects on free joints)
    scene = make_scene(seed)           # one RGB-D `Scene` from config.camera with GT candidates

Both are pure functions of (seed, config): the same seed gives the same pixels in any process.
"""
from __future__ import annotations

import math
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import mujoco
import numpy as np

from dataengine.geometry import project
from schemas.scene import OBJECT, PALETTE, PLACE, Candidate, Intrinsics, Scene

SCENE_XML = Path(__file__).parent / "assets" / "tabletop" / "scene.xml"

BLOCK, CUP, PLATE = "block", "cup", "plate"
KINDS = (BLOCK, CUP, PLATE)
# Blocks and cups are picked up, plates are where they go (the paper's "put it there").
KIND_ROLE = {BLOCK: OBJECT, CUP: OBJECT, PLATE: PLACE}

# Table top base colours: wood tones and the laminates of lab tables.
TABLE_TONES = (
    ("oak", (0.66, 0.5, 0.33)), ("walnut", (0.42, 0.29, 0.19)), ("maple", (0.8, 0.65, 0.46)),
    ("birch", (0.86, 0.78, 0.63)), ("teak", (0.56, 0.36, 0.2)), ("gray laminate", (0.58, 0.58, 0.57)),
    ("white laminate", (0.86, 0.86, 0.84)),
)

_BUILTINS = {"flat": mujoco.mjtBuiltin.mjBUILTIN_FLAT, "checker": mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
             "gradient": mujoco.mjtBuiltin.mjBUILTIN_GRADIENT}


@dataclass(frozen=True)
class TabletopConfig:
    """What a tabletop scene may look like. Lengths in metres, angles in degrees, (lo, hi) ranges
    are sampled uniformly (integer ranges inclusive)."""

    width: int = 1280
    height: int = 720
    n_objects: tuple[int, int] = (3, 12)  # blocks + cups + plates
    camera: str = "right"

    # Objects. Every scene has at least one plate and one block or cup, so "pick this up and put
    # it there" always has a source and a destination; the rest are drawn with these weights.
    kind_weights: tuple[tuple[str, float], ...] = ((BLOCK, 0.55), (CUP, 0.25), (PLATE, 0.2))
    block_edge: tuple[float, float] = (0.03, 0.06)
    cube_prob: float = 0.4                # the other blocks get three independent edges
    cup_radius: tuple[float, float] = (0.026, 0.036)       # rim radius
    cup_height: tuple[float, float] = (0.04, 0.065)
    cup_taper: tuple[float, float] = (0.7, 0.85)           # base radius / rim radius
    plate_diameter: tuple[float, float] = (0.14, 0.22)
    plate_height: tuple[float, float] = (0.012, 0.02)
    plate_taper: tuple[float, float] = (0.72, 0.82)        # foot radius / rim radius
    cup_on_plate_prob: float = 0.35       # "Select Jelly": a cup stands on a free plate
    clearance: float = 0.015              # between footprints of objects on the table
    place_tries: int = 60                 # rejection-sampling tries per object
    placed_in_view: float = 0.85          # share of an object's projected box that must be in view
    palette: tuple[tuple[str, tuple[float, float, float]], ...] = PALETTE

    # Table top look.
    table_builtins: tuple[str, ...] = ("flat", "checker", "gradient")
    table_tones: tuple[tuple[str, tuple[float, float, float]], ...] = TABLE_TONES
    table_brightness: tuple[float, float] = (0.85, 1.1)  # scales the tone
    table_tone_jitter: float = 0.025      # per-channel, added to the tone: a slight hue shift
    table_grain: tuple[float, float] = (0.0, 0.06)  # fraction of darker "grain" texels
    table_contrast: tuple[float, float] = (0.78, 0.95)  # checker/gradient second colour and
                                                         # grain colour = tone times this
    table_repeat: tuple[float, float] = (1.0, 4.0)

    # Lighting: the `key` light casts shadows, `fill` softens them, the headlight is the ambient.
    light_elevation: tuple[float, float] = (35.0, 80.0)
    key_diffuse: tuple[float, float] = (0.45, 0.85)
    fill_diffuse: tuple[float, float] = (0.1, 0.3)
    ambient: tuple[float, float] = (0.12, 0.35)
    light_tint: float = 0.05              # warm/cool shift of the key light

    # Camera: an oblique side view around the azimuth of the named camera in scene.xml, looking
    # at the workspace centre; tilt is from the table normal, distance to the look-at point.
    tilt: tuple[float, float] = (40.0, 65.0)
    distance: tuple[float, float] = (0.55, 1.1)
    azimuth_jitter: float = 20.0
    target_jitter: float = 0.05           # look-at point offset on the table, each axis
    yaw_jitter: float = 4.0               # about the world vertical, after looking at the target
    roll_jitter: float = 3.0              # about the optical axis
    focal_px: tuple[float, float] = (900.0, 950.0)
    aspect_jitter: float = 0.005          # fy = fx * (1 + U(-a, a))
    principal_jitter_px: tuple[float, float] = (12.0, 8.0)  # from the image centre, x and y

    # Ground truth: an object is a candidate only if enough of it is seen.
    min_visible_pixels: int = 150
    min_inside_fraction: float = 0.5      # of its projected bounding box inside the image

    def __post_init__(self):
        lo, hi = self.n_objects
        if not 2 <= lo <= hi:
            raise ValueError(f"n_objects must satisfy 2 <= lo <= hi (a plate and an object), got {self.n_objects}")
        if len(self.palette) < hi:
            # Colours are drawn without replacement per kind, which keeps labels unique.
            raise ValueError(f"palette has {len(self.palette)} colours, fewer than up to {hi} objects")
        unknown = {k for k, _ in self.kind_weights} - set(KINDS)
        if unknown:
            raise ValueError(f"unknown object kinds {sorted(unknown)}; known: {KINDS}")
        if not any(KIND_ROLE[k] == OBJECT and w > 0 for k, w in self.kind_weights):
            raise ValueError(f"kind_weights need a block or a cup to pick up, got {self.kind_weights}")
        unknown = set(self.table_builtins) - set(_BUILTINS)
        if unknown:
            raise ValueError(f"unknown table textures {sorted(unknown)}; known: {sorted(_BUILTINS)}")


# ---------------------------------------------------------------------------------------------
# Camera: OpenCV pose and intrinsics <-> MuJoCo camera.

# MuJoCo cameras look along -z with y up; OpenCV cameras look along +z with y down.
_CV_FROM_MJ = np.diag([1.0, -1.0, -1.0])


def _write_intrinsics(cam: mujoco.MjsCamera, K: Intrinsics) -> None:
    """Set a camera so that it renders with exactly the pinhole K.

    With the sensor size equal to the resolution, focal lengths and the principal offset are in
    pixels. MuJoCo's principal offset is measured from the image centre W/2 in pixel-edge
    coordinates and points the other way, so for OpenCV's (cx, cy) (pixel centres at integers)
    it is (W/2 - (cx + 0.5), H/2 - (cy + 0.5)); `camera_intrinsics` inverts this and
    tests/test_sim_tabletop.py checks it against the render.
    """
    cam.resolution = [K.width, K.height]
    cam.sensor_size = [K.width, K.height]
    cam.focal_pixel = [K.fx, K.fy]
    cam.principal_pixel = [K.width / 2 - (K.cx + 0.5), K.height / 2 - (K.cy + 0.5)]


def camera_intrinsics(model: mujoco.MjModel, camera: str) -> Intrinsics:
    """The OpenCV pinhole intrinsics a compiled camera renders with (see `_write_intrinsics`)."""
    i = model.camera(camera).id
    w, h = (int(v) for v in model.cam_resolution[i])
    sx, sy = w / float(model.cam_sensorsize[i, 0]), h / float(model.cam_sensorsize[i, 1])  # px per length
    f_x, f_y, p_x, p_y = (float(v) for v in model.cam_intrinsic[i])
    return Intrinsics(fx=f_x * sx, fy=f_y * sy, cx=w / 2 - p_x * sx - 0.5, cy=h / 2 - p_y * sy - 0.5,
                      width=w, height=h)


def camera_pose(data: mujoco.MjData, camera: str) -> tuple[np.ndarray, np.ndarray]:
    """(position, R) of the OpenCV camera frame in world coordinates: p_world = R p_cam + position."""
    cam = data.camera(camera)
    return cam.xpos.copy(), cam.xmat.reshape(3, 3) @ _CV_FROM_MJ


def _rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _sample_camera(spec: mujoco.MjSpec, rng: np.random.Generator, cfg: TabletopConfig,
                   target: np.ndarray) -> tuple[Intrinsics, np.ndarray, np.ndarray]:
    """Pose and intrinsics for cfg.camera; writes them into the spec and returns (K, position, R)."""
    cam = spec.camera(cfg.camera)
    if cam is None:
        names = [c.name for c in spec.cameras]
        raise ValueError(f"no camera {cfg.camera!r} in {SCENE_XML.name}; cameras: {names}")
    nominal = np.asarray(cam.pos) - target
    azimuth = math.degrees(math.atan2(nominal[1], nominal[0])) + rng.uniform(-cfg.azimuth_jitter, cfg.azimuth_jitter)
    tilt = math.radians(rng.uniform(*cfg.tilt))
    dist = rng.uniform(*cfg.distance)
    look_at = target + np.array([*rng.uniform(-cfg.target_jitter, cfg.target_jitter, 2), 0.0])
    a = math.radians(azimuth)
    pos = look_at + dist * np.array([math.sin(tilt) * math.cos(a), math.sin(tilt) * math.sin(a), math.cos(tilt)])

    z = (look_at - pos) / dist                 # optical axis
    x = np.cross(z, [0.0, 0.0, 1.0])           # image right, level with the table
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], axis=1)  # columns: OpenCV x, y (down), z in world
    R = _rot_z(rng.uniform(-cfg.yaw_jitter, cfg.yaw_jitter)) @ R @ _rot_z(rng.uniform(-cfg.roll_jitter, cfg.roll_jitter))

    # MuJoCo's xyaxes are the image's right and up directions: OpenCV x and -y.
    cam.pos = pos
    cam.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    cam.alt.xyaxes = [*R[:, 0], *-R[:, 1]]

    W, H = cfg.width, cfg.height
    fx = rng.uniform(*cfg.focal_px)
    jx, jy = cfg.principal_jitter_px
    K = Intrinsics(fx=fx, fy=fx * (1 + rng.uniform(-cfg.aspect_jitter, cfg.aspect_jitter)),
                   cx=(W - 1) / 2 + rng.uniform(-jx, jx), cy=(H - 1) / 2 + rng.uniform(-jy, jy),
                   width=W, height=H)
    _write_intrinsics(cam, K)
    return K, pos, R


# ---------------------------------------------------------------------------------------------
# Table and lights.

def _randomise_table(spec: mujoco.MjSpec, rng: np.random.Generator, cfg: TabletopConfig) -> None:
    tex = spec.texture("table")
    _, tone = cfg.table_tones[rng.integers(len(cfg.table_tones))]
    jitter = rng.uniform(-cfg.table_tone_jitter, cfg.table_tone_jitter, 3)
    base = np.clip(np.asarray(tone) * rng.uniform(*cfg.table_brightness) + jitter, 0, 1)
    tex.builtin = _BUILTINS[cfg.table_builtins[rng.integers(len(cfg.table_builtins))]]
    tex.rgb1 = base
    tex.rgb2 = base * rng.uniform(*cfg.table_contrast)
    tex.mark = mujoco.mjtMark.mjMARK_RANDOM
    tex.random = rng.uniform(*cfg.table_grain)
    tex.markrgb = base * rng.uniform(*cfg.table_contrast)
    spec.material("table").texrepeat = [rng.uniform(*cfg.table_repeat)] * 2


def _randomise_lights(spec: mujoco.MjSpec, rng: np.random.Generator, cfg: TabletopConfig,
                      target: np.ndarray) -> None:
    def direction() -> np.ndarray:
        el, az = math.radians(rng.uniform(*cfg.light_elevation)), rng.uniform(0, 2 * math.pi)
        return np.array([-math.cos(el) * math.cos(az), -math.cos(el) * math.sin(az), -math.sin(el)])

    key, fill = spec.light("key"), spec.light("fill")
    tint = rng.uniform(-cfg.light_tint, cfg.light_tint)
    key.dir, key.diffuse = direction(), rng.uniform(*cfg.key_diffuse) * np.array([1 + tint, 1.0, 1 - tint])
    # A directional light's shadow map is centred on its position: keep it over the table.
    key.pos = target - 1.5 * key.dir
    fill.dir, fill.diffuse = direction(), [rng.uniform(*cfg.fill_diffuse)] * 3
    spec.visual.headlight.ambient = [rng.uniform(*cfg.ambient)] * 3


# ---------------------------------------------------------------------------------------------
# Objects.

def _box_corners(pos: np.ndarray, rot: np.ndarray, centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    """World corners of the box (centre, half-sizes) given in the frame (pos, rot) in the world."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    return pos + (centre + half * signs) @ rot.T


def _inside_fraction(corners: np.ndarray, K: Intrinsics, cam_pos: np.ndarray, cam_R: np.ndarray) -> float:
    """Share of the image box of these world points that lies inside the image (0 if any is behind)."""
    uv = project((corners - cam_pos) @ cam_R, K)
    if not np.isfinite(uv).all():
        return 0.0
    (x0, y0), (x1, y1) = uv.min(axis=0), uv.max(axis=0)
    inside = max(0.0, min(x1, K.width) - max(x0, 0.0)) * max(0.0, min(y1, K.height) - max(y0, 0.0))
    return inside / max((x1 - x0) * (y1 - y0), 1e-9)


def _frustum(spec: mujoco.MjSpec, name: str, rim_radius: float, base_radius: float, height: float) -> str:
    """A closed truncated cone, wide end up: a jelly cup or a plate (its foot narrower than its rim).

    Convex on purpose: MuJoCo collides meshes as their convex hull, so a dished plate would hold
    cups at its rim height in a rollout; a flat-topped frustum holds them where they are drawn.
    """
    mesh = spec.add_mesh(name=name)
    mesh.make_cone(nedge=48, radius=base_radius / rim_radius)  # unit base at z=-1, scaled top at z=+1
    mesh.scale = [rim_radius, rim_radius, height / 2]
    return name


def _sample_kinds(rng: np.random.Generator, cfg: TabletopConfig) -> list[str]:
    kinds, weights = zip(*cfg.kind_weights)
    p = np.asarray(weights) / sum(weights)
    pickable = [i for i, k in enumerate(kinds) if KIND_ROLE[k] == OBJECT]
    n = int(rng.integers(cfg.n_objects[0], cfg.n_objects[1] + 1))
    first_object = kinds[pickable[rng.choice(len(pickable), p=p[pickable] / p[pickable].sum())]]
    drawn = [PLATE, first_object] + [kinds[i] for i in rng.choice(len(kinds), n - 2, p=p)]
    # Big things first: rejection sampling packs plates before the table fills up with blocks,
    # and cups find their plates already placed.
    return sorted(drawn, key=(PLATE, CUP, BLOCK).index)


def _yaw_quat(rng: np.random.Generator) -> np.ndarray:
    a = rng.uniform(0, math.pi)
    return np.array([math.cos(a), 0.0, 0.0, math.sin(a)])


def _place_objects(spec: mujoco.MjSpec, rng: np.random.Generator, cfg: TabletopConfig,
                   K: Intrinsics, cam_pos: np.ndarray, cam_R: np.ndarray) -> list[dict]:
    """Add the objects to the spec, each on a free joint, resting on the table or on a plate.

    Positions are rejection-sampled inside the `workspace` site: footprints (circles) keep
    `clearance` apart and `placed_in_view` of each object's projected box must be inside the
    image, so the scene is in view with few objects cut by its border. An object that finds no
    place in `place_tries` is left out.
    """
    ws = spec.site("workspace")
    centre, half = np.asarray(ws.pos, dtype=float), np.asarray(ws.size[:2], dtype=float)
    top = centre[2]
    colours = {kind: list(rng.permutation(len(cfg.palette))) for kind in KINDS}
    placed: list[tuple[np.ndarray, float]] = []   # footprints on the table: (xy, radius)
    free_plates: list[dict] = []                 # plates without a cup on them
    objects: list[dict] = []

    for kind in _sample_kinds(rng, cfg):
        colour, rgb = cfg.palette[colours[kind].pop()]
        if kind == BLOCK:
            edges = (np.full(3, rng.uniform(*cfg.block_edge)) if rng.random() < cfg.cube_prob
                     else rng.uniform(*cfg.block_edge, 3))
            size = {"x": edges[0], "y": edges[1], "z": edges[2]}
            radius, height = 0.5 * math.hypot(edges[0], edges[1]), edges[2]
        else:
            if kind == CUP:
                r, h, taper = rng.uniform(*cfg.cup_radius), rng.uniform(*cfg.cup_height), rng.uniform(*cfg.cup_taper)
            else:
                r, h, taper = rng.uniform(*cfg.plate_diameter) / 2, rng.uniform(*cfg.plate_height), rng.uniform(*cfg.plate_taper)
            size = {"radius": r, "base_radius": r * taper, "height": h}
            radius, height = r, h

        support, xy = "table", None
        if kind == CUP and free_plates and rng.random() < cfg.cup_on_plate_prob:
            plate = free_plates.pop(rng.integers(len(free_plates)))
            slack = max(0.0, plate["size"]["radius"] - 0.01 - radius)  # 1 cm inside the rim
            angle, off = rng.uniform(0, 2 * math.pi), slack * math.sqrt(rng.random())
            xy = np.asarray(plate["pose"]["pos"][:2]) + off * np.array([math.cos(angle), math.sin(angle)])
            support, base_z = plate["name"], top + plate["size"]["height"]
        else:
            base_z = top
            lo, hi = centre[:2] - half + radius, centre[:2] + half - radius
            for _ in range(cfg.place_tries):
                p = rng.uniform(lo, hi)
                corners = _box_corners(np.array([*p, top]), np.eye(3), np.array([0, 0, height / 2]),
                                       np.array([radius, radius, height / 2]))
                if (all(np.linalg.norm(p - q) >= radius + rq + cfg.clearance for q, rq in placed)
                        and _inside_fraction(corners, K, cam_pos, cam_R) >= cfg.placed_in_view):
                    xy = p
                    break
            if xy is None:
                continue
            placed.append((xy, radius))

        name = f"{kind}_{len(objects)}"
        pos = np.array([xy[0], xy[1], base_z + height / 2])
        quat = _yaw_quat(rng)
        body = spec.worldbody.add_body(name=name, pos=pos, quat=quat)
        body.add_freejoint(name=name)
        rgba = [*rgb, 1.0]
        if kind == BLOCK:
            body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=edges / 2, rgba=rgba)
        else:
            mesh = _frustum(spec, name, size["radius"], size["base_radius"], size["height"])
            # The cone is built narrow end up; turn it over so the rim is on top.
            body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh,
                          quat=[0.0, 1.0, 0.0, 0.0], rgba=rgba)
        obj = {"name": name, "kind": kind, "label": f"{colour} {kind}", "role": KIND_ROLE[kind],
               "colour": colour, "rgb": [float(c) for c in rgb],
               "size": {k: float(v) for k, v in size.items()},
               "pose": {"pos": [float(c) for c in pos], "quat": [float(c) for c in quat]},
               "on": support}
        objects.append(obj)
        if kind == PLATE:
            free_plates.append(obj)
    return objects


def build_spec(seed: int, config: TabletopConfig = TabletopConfig()) -> tuple[mujoco.MjSpec, list[dict]]:
    """The randomised tabletop as an MjSpec (loaded from scene.xml, objects added) and one dict per
    object (name, kind, label, role, colour, rgb, size, world pose, what it stands "on")."""
    rng = np.random.default_rng(seed)
    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    spec.visual.global_.offwidth = max(spec.visual.global_.offwidth, config.width)
    spec.visual.global_.offheight = max(spec.visual.global_.offheight, config.height)
    _randomise_table(spec, rng, config)
    target = np.asarray(spec.site("workspace").pos, dtype=float)
    _randomise_lights(spec, rng, config, target)
    K, cam_pos, cam_R = _sample_camera(spec, rng, config, target)
    objects = _place_objects(spec, rng, config, K, cam_pos, cam_R)
    return spec, objects


# ---------------------------------------------------------------------------------------------
# Rendering.

class Views(NamedTuple):
    rgb: np.ndarray    # H×W×3 uint8
    depth: np.ndarray  # H×W float32 metres along the optical axis, 0 where nothing was hit
    geom: np.ndarray   # H×W int32 geom id seen at each pixel, -1 for none


# One GL context per (process, size): contexts are slow to make and cannot cross a fork, so a
# forked worker makes its own instead of using its parent's.
_GL_CONTEXTS: dict[tuple[int, int, int], mujoco.GLContext] = {}


def _gl_context(width: int, height: int) -> mujoco.GLContext:
    key = (os.getpid(), width, height)
    if key not in _GL_CONTEXTS:
        _GL_CONTEXTS[key] = mujoco.GLContext(width, height)
    return _GL_CONTEXTS[key]


def _metric_depth(buffer: np.ndarray, model: mujoco.MjModel) -> np.ndarray:
    """Reverse-Z depth buffer (mjDEPTH_ZEROFAR) to z along the optical axis, as
    mujoco/rendering/classic/renderer.py does: z = d / (buffer + c) with MuJoCo's
    glFrustum-derived coefficients, in float64 for precision."""
    near = np.float32(model.vis.map.znear * model.stat.extent)
    far = np.float32(model.vis.map.zfar * model.stat.extent)
    c = np.float32(-0.5) * (-(far + near) / (far - near)) - np.float32(0.5)
    d = np.float32(-0.5) * (-(np.float32(2) * far * near) / (far - near))
    return (d / (buffer.astype(np.float64) + c)).astype(np.float32)


def render(model: mujoco.MjModel, data: mujoco.MjData, camera: str) -> Views:
    """Colour, metric depth and per-pixel geom ids from a model camera at its own resolution.

    Two passes: a lit colour pass, then a flat segmentation pass (no lighting, no reflections,
    no anti-aliasing of ids) that also gives the depth. The render context is made and freed
    per call because it belongs to one compiled model; only the GL context is kept.
    """
    w, h = (int(v) for v in model.cam_resolution[model.camera(camera).id])
    gl = _gl_context(w, h)
    gl.make_current()
    con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_50)
    try:
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, con)
        con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        scn = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom))
        cam = mujoco.MjvCamera()
        cam.type, cam.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, model.camera(camera).id
        mujoco.mjv_updateScene(model, data, mujoco.MjvOption(), None, cam, mujoco.mjtCatBit.mjCAT_ALL, scn)
        rect = mujoco.MjrRect(0, 0, w, h)

        rgb = np.empty((h, w, 3), np.uint8)
        mujoco.mjr_render(rect, scn, con)
        mujoco.mjr_readPixels(rgb, None, rect, con)

        scn.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        scn.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        ids, zbuf = np.empty((h, w, 3), np.uint8), np.empty((h, w), np.float32)
        mujoco.mjr_render(rect, scn, con)
        mujoco.mjr_readPixels(ids, zbuf, rect, con)
    finally:
        con.free()

    # Segmentation colours encode (scene geom index + 1); 0 is the background.
    segid = ids[..., 0].astype(np.int64) | ids[..., 1].astype(np.int64) << 8 | ids[..., 2].astype(np.int64) << 16
    lut = np.full(scn.ngeom + 1, -1, np.int32)
    for g in scn.geoms[:scn.ngeom]:
        if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
            lut[g.segid + 1] = g.objid
    geom = lut[segid]
    depth = np.where(geom >= 0, _metric_depth(zbuf, model), np.float32(0))
    # GL's rows run bottom-up.
    return Views(np.ascontiguousarray(rgb[::-1]), np.ascontiguousarray(depth[::-1]), np.ascontiguousarray(geom[::-1]))


# ---------------------------------------------------------------------------------------------
# The scene.

def make_scene(seed: int, config: TabletopConfig = TabletopConfig()) -> Scene:
    """Render the randomised tabletop from config.camera: RGB + metric depth + exact intrinsics +
    one Candidate (tight box of the visible pixels, and their mask) per object seen well enough."""
    spec, objects = build_spec(seed, config)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    K = camera_intrinsics(model, config.camera)
    cam_pos, cam_R = camera_pose(data, config.camera)
    views = render(model, data, config.camera)

    candidates = []
    for obj in objects:
        gid = model.geom(obj["name"]).id
        mask = views.geom == gid
        vs, us = np.nonzero(mask)
        corners = _box_corners(data.geom_xpos[gid], data.geom_xmat[gid].reshape(3, 3),
                               model.geom_aabb[gid, :3], model.geom_aabb[gid, 3:])
        inside = _inside_fraction(corners, K, cam_pos, cam_R)
        obj["visible_pixels"] = int(len(us))
        obj["visible"] = bool(len(us) >= config.min_visible_pixels and inside >= config.min_inside_fraction)
        if obj["visible"]:
            box = (float(us.min()), float(vs.min()), float(us.max() + 1), float(vs.max() + 1))
            candidates.append(Candidate(label=obj["label"], box=box, role=obj["role"], mask=mask))

    top = float(spec.site("workspace").pos[2])
    normal = cam_R.T @ np.array([0.0, 0.0, 1.0])
    meta = {
        "generator": "sim.tabletop",
        "seed": seed,
        "camera": config.camera,
        "camera_pose": {"position": cam_pos.tolist(), "rotation": cam_R.tolist()},
        # World plane z = top in the camera frame: n·p + d = 0 with n up, d = camera height.
        "table_plane": {"normal": normal.tolist(), "offset": float(cam_pos[2] - top)},
        "objects": objects,
    }
    return Scene(scene_id=f"sim-{seed:05d}", rgb=views.rgb, depth=views.depth, intrinsics=K,
                 candidates=candidates, depth_metric=True, source=f"sim:{seed}", meta=meta)


def export_scenes(n: int, out: str | Path, seed: int = 0, config: TabletopConfig = TabletopConfig(),
                  progress: bool = True, overwrite: bool = False, keep_existing: bool = False
                  ) -> tuple[list[Path], int]:
    """Write scenes seed .. seed+n-1 in the generic folder layout, so they also go through the
    real-folder path (`gesdata generate --scenes OUT`). Scene folders already in OUT are an error,
    as they may hold a user's edits, unless `overwrite` (replace them) or `keep_existing` (keep
    them as they are and write the others: an export that was stopped continues; each folder is
    written whole under a hidden name and renamed). Returns the n scene folders and how many of
    them were kept as they were."""
    from dataengine.errors import Interrupted, UserError
    if overwrite and keep_existing:
        raise UserError("--overwrite replaces the scene folders already there and --keep-existing keeps them; "
                        "give one")
    if n <= 0:
        raise UserError(f"--n must be positive, got {n}")
    if seed < 0:
        raise UserError(f"--seed must be 0 or more, got {seed}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: is a file, not a folder")
    # The folders there, read once: a test of each of n names took minutes before anything
    # showed for a mistyped --n of 20 digits.
    names = os.listdir(out) if out.is_dir() else []
    there = sorted(out / name for name in names
                   if (m := re.fullmatch(r"sim-(\d+)", name)) and seed <= int(m[1]) < seed + n
                   and name == f"sim-{int(m[1]):05d}")
    if there and not (overwrite or keep_existing):
        raise UserError(f"{there[0]}: already exists ({len(there)} of the {n} scene folders do); "
                        "pass --keep-existing to keep them and write the others, --overwrite to replace "
                        "them, or choose another --out or --seed")
    kept = set(there) if keep_existing else set()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"{out}: cannot create ({e.strerror})") from None
    from dataengine.progress import GracefulInterrupt, progress_bar
    paths = []
    # A first Ctrl-C (or SIGTERM) ends the export after the scene in hand: raised inside the GL
    # calls of a render, it came out as ctypes' ArgumentError, a traceback.
    interrupt = GracefulInterrupt("stopping after the scene in hand")
    try:
        with progress_bar("scenes", progress) as bar, interrupt:
            task = bar.add_task("writing scenes", total=n)
            for j in range(n):
                if interrupt.asked:
                    break
                dest = out / f"sim-{seed + j:05d}"
                if dest not in kept:
                    _write_whole(make_scene(seed + j, config), out, dest)
                paths.append(dest)
                bar.advance(task)
    except KeyboardInterrupt:   # a second one: at once (the scene in hand is not left half-written)
        interrupt.asked = True
    if interrupt.asked:   # it said only "interrupted"
        raise Interrupted(f"interrupted after {len(paths)} of {n} scenes, each folder whole; the same command with "
                          "--keep-existing writes the others")
    return paths, len(kept)


def _write_whole(scene: Scene, out: Path, dest: Path) -> None:
    """`scene` in folder `dest` of `out`, or nothing there if it stops halfway."""
    from dataengine.errors import UserError
    from dataengine.scenes import write_scene
    # Written whole under a hidden name, then renamed: a stopped export leaves no half scene.
    tmp = out / f".{dest.name}.partial"
    try:
        shutil.rmtree(tmp, ignore_errors=True)
        write_scene(scene, tmp)
        if dest.exists():            # only with overwrite (checked by the caller)
            shutil.rmtree(dest)
        os.replace(tmp, dest)
    except OSError as e:
        raise UserError(f"{dest}: cannot write ({e.strerror})") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
