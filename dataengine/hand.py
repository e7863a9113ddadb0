"""The articulated hand: a MuJoCo body tree (forearm, wrist, palm, five fingers of three joints).

One MJCF model holds a right and a left hand (mirror images); the inactive one is hidden by geom
group. Shape (size, finger lengths and widths) and appearance (skin, sleeve) change per sample by
editing the compiled model's arrays, so a worker compiles once and keeps one render context.

Hand frame (right hand): origin at the wrist, +x toward the fingers, +y toward the thumb, +z out of
the back of the hand (palm faces -z). The left hand is the right one mirrored in y.

The 21 landmarks are sites in MediaPipe order (`schemas.landmarks`), so their 3D positions are
exact and their pixels follow from the camera intrinsics.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import mujoco
import numpy as np

from dataengine.hand_mesh import PALM_TEXELS
from schemas import landmarks as LM

SIDES = ("right", "left")
FINGERS = ("index", "middle", "ring", "pinky")

# --- Nominal geometry of an average adult right hand (metres, hand frame) -------------------------
# Knuckle (MCP) positions; the fingers splay slightly (yaw about +z, radians).
MCP_POS = {
    "index": (0.092, 0.026, 0.000),
    "middle": (0.095, 0.006, 0.000),
    "ring": (0.089, -0.013, 0.000),
    "pinky": (0.080, -0.030, -0.002),
}
FINGER_YAW = {"index": 0.06, "middle": 0.0, "ring": -0.06, "pinky": -0.13}
# Proximal, middle, distal phalanx lengths and capsule radii.
# The thumb's proximal phalanx (28 mm, was 33) and the distal phalanges of the middle, ring and
# pinky fingers, which are curled in every pointing pose (x0.85), are where MediaPipe puts them:
# its thumb IP was 0.13 palm lengths nearer the wrist than ours and the curled fingertips 0.05-0.1
# further from it. On 300 held-out samples each of seeds 5 and 6 (`gesdata realism`, paired by
# keyframe): median landmark error 8.93 -> 8.45 and 8.99 -> 8.44 px; on seed 5 thumb IP 13.5 ->
# 10.6 px, curled tips 10.9-11.9 -> 9.6-10.1 px. A shorter index tip (x0.9) measured no better
# (+0.16 +- 0.11 px); a 25 mm thumb phalanx a little better (-0.25 +- 0.13 px) but shorter than
# adult thumbs, so not taken. On fresh seeds 7 and 8 the change holds: 9.52 -> 8.95, 9.18 -> 8.70 px.
# The proximal phalanges of the middle and ring fingers x0.9 (42.3 and 39.6 mm, were 47 and 44;
# adults' bones average about 44.6 and 41.4 mm): fitted as fixed offsets in the palm frame,
# MediaPipe put the curled middle finger's PIP 4.7 mm nearer the wrist and 7.7 mm nearer the back
# of the hand than ours, about a phalanx 9 mm shorter (371 keyframes, seed 32, fit on seed 31).
# Rendered again at x0.9, on 300 fresh samples of seed 33: median landmark error 8.51 -> 7.89 px,
# paired by keyframe -0.28 +- 0.16 px, middle PIP 8.7 -> 6.7 px, ring PIP 7.8 -> 6.0 px,
# detection 93.1 -> 93.9 %. x0.85 measured the same (7.79 px; -0.05 +- 0.24 px against x0.9).
# Their middle phalanges x0.9 too (as adults' bones average, with the pinky's) measured -0.54 +-
# 0.30 px on seed 32 but only -0.21 +- 0.17 and -0.09 +- 0.16 px on fresh seeds 33 and 34, with
# detection 1.0 and 0.5 points lower: not taken.
PHALANX_LEN = {
    "index": (0.043, 0.025, 0.022),
    "middle": (0.0423, 0.029, 0.01955),
    "ring": (0.0396, 0.028, 0.0187),
    "pinky": (0.035, 0.020, 0.017),
    "thumb": (0.040, 0.02805, 0.028),  # metacarpal, proximal, distal
}
PHALANX_RADIUS = {
    "index": (0.0095, 0.0085, 0.0078),
    "middle": (0.0098, 0.0088, 0.0080),
    "ring": (0.0092, 0.0082, 0.0075),
    "pinky": (0.0082, 0.0074, 0.0068),
    "thumb": (0.0130, 0.0108, 0.0097),
}
# The thumb's CMC joint, about a third of the way up the palm. 5 mm nearer the wrist than it was:
# on 300 held-out samples each of seeds 5-8, handedness agreement +2.1 to +3.7 points on every
# seed, median landmark error -0.07, +0.13, -0.10 and -0.13 px (paired mean -0.10 px).
THUMB_BASE = (0.033, 0.019, -0.010)
THUMB_DIR = (0.78, 0.56, -0.28)      # thumb metacarpal axis at rest
THUMB_NAIL = (-0.2, 0.70, 0.70)      # roughly where the thumbnail faces
# Thumb CMC axes in the hand frame: flexion sweeps the thumb across the palm (about the palm
# normal), abduction lifts it out of the palm plane.
THUMB_CMC_AXES = ((0.0, 0.0, -1.0), (-0.55, 0.83, 0.0))
FOREARM_LEN = 0.30
# Where MediaPipe puts two landmarks that are not joint centres, in the hand frame. Fitted as
# fixed palm-frame offsets to MediaPipe's landmarks on 326 rendered keyframes (least squares through
# the projection; median error of the wrist 9.2 -> 7.8 px, of the thumb CMC 12.3 -> 8.7 px):
# the wrist is the heel of the palm, ~1 cm distal of where it was; the thumb CMC sits
# distal of and a little palmar to the joint's centre of rotation.
WRIST_LANDMARK = (0.026, 0.0, -0.002)
THUMB_CMC_LANDMARK = (0.046, 0.0197, -0.0144)   # THUMB_BASE + (13.2, 0.7, -4.4) mm; fitted at the old base

# Joint order inside a finger: MCP flexion, MCP abduction, PIP flexion, DIP flexion.
FINGER_JOINTS = ("mcp_flex", "mcp_abd", "pip", "dip")
THUMB_JOINTS = ("cmc_flex", "cmc_abd", "mcp", "ip")


# Per-finger length factors (thumb..pinky) of the nominal hand over the built geometry. The index
# is 0.84 of the middle finger: at 0.91 of it, MediaPipe put the index joints 4-5 % closer to the
# wrist than ours on every view. Shortened here, at run time, rather than in PHALANX_LEN: the skin
# built from a shorter index measured worse (index tip error 6.1-6.8 px against 5.0-5.1 px, 300
# samples each of seeds 5 and 6).
NOMINAL_FINGER_LENGTH = (1.0, 0.92, 1.0, 1.0, 1.0)


@dataclass(frozen=True)
class HandShape:
    """Shape variation: overall size, per-finger length and width factors."""

    scale: float = 1.0
    finger_length: tuple[float, float, float, float, float] = NOMINAL_FINGER_LENGTH  # thumb..pinky
    finger_width: float = 1.0
    palm_width: float = 1.0
    forearm_width: float = 1.0


@dataclass(frozen=True)
class HandAppearance:
    skin_rgb: tuple[float, float, float] = (0.80, 0.62, 0.50)
    sleeve_rgb: tuple[float, float, float] | None = (0.2, 0.3, 0.5)
    sleeve_start: float = 0.12   # metres behind the wrist where the sleeve begins
    specular: float = 0.15
    shininess: float = 0.25


@dataclass(frozen=True)
class HandPose:
    """Joint angles (radians). Positive flexion curls toward the palm."""

    fingers: dict = field(default_factory=lambda: {
        "thumb": (0.6, -0.1, 0.5, 0.5),
        "index": (0.0, 0.0, 0.05, 0.05),
        "middle": (1.25, 0.0, 1.45, 0.6),
        "ring": (1.3, 0.0, 1.45, 0.6),
        "pinky": (1.3, 0.0, 1.35, 0.6),
    })
    wrist_flex: float = 0.2   # positive raises the forearm relative to a downward-pointing hand
    wrist_dev: float = 0.0


# --- MJCF construction -------------------------------------------------------------------------

_MIRROR = np.diag([1.0, -1.0, 1.0])


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _quat_from_matrix(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return q


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _thumb_frame() -> np.ndarray:
    x = np.array(THUMB_DIR) / np.linalg.norm(THUMB_DIR)
    z = np.array(THUMB_NAIL) - np.dot(THUMB_NAIL, x) * x
    z /= np.linalg.norm(z)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


class _Builder:
    """Writes the MJCF for one side; the left side is the right mirrored in y."""

    def __init__(self, side: str):
        self.side = side
        self.M = np.eye(3) if side == "right" else _MIRROR
        self.group = primitive_group(side)

    def pos(self, p) -> str:
        return _fmt(self.M @ np.asarray(p, dtype=float))

    def quat(self, R) -> str:
        return _fmt(_quat_from_matrix(self.M @ R @ self.M))

    def axis(self, a) -> str:
        # Mirroring reverses the sense of rotation; flipping the axis keeps angle semantics.
        a = np.asarray(a, dtype=float)
        return _fmt(a if self.side == "right" else -(self.M @ a))

    def geom(self, name, kind, mat, group=None, **attrs) -> str:
        extra = " ".join(f'{k}="{v}"' for k, v in attrs.items())
        return (f'<geom name="{self.side}_{name}" type="{kind}" material="{self.side}_{mat}" '
                f'group="{self.group if group is None else group}" {extra}/>')

    def capsule(self, name, a, b, r, mat="skin"):
        return self.geom(name, "capsule", mat, fromto=f"{self.pos(a)} {self.pos(b)}", size=f"{r:.6g}")

    def site(self, i, p=(0, 0, 0)):
        return f'<site name="{self.side}_lm{i}" pos="{self.pos(p)}" size="0.002" group="5"/>'

    def finger(self, name: str, base_pos, R_base, joint_axes, lm_ids, base_site: bool = True) -> list[str]:
        lens, radii = PHALANX_LEN[name], PHALANX_RADIUS[name]
        j = THUMB_JOINTS if name == "thumb" else FINGER_JOINTS
        out = [f'<body name="{self.side}_{name}_0" pos="{self.pos(base_pos)}" quat="{self.quat(R_base)}">',
               f'<joint name="{self.side}_{name}_{j[0]}" axis="{self.axis(joint_axes[0])}"/>',
               f'<joint name="{self.side}_{name}_{j[1]}" axis="{self.axis(joint_axes[1])}"/>',
               *([self.site(lm_ids[0])] if base_site else []),
               self.capsule(f"{name}_0", (0, 0, 0), (lens[0], 0, 0), radii[0]),
               f'<body name="{self.side}_{name}_1" pos="{self.pos((lens[0], 0, 0))}">',
               f'<joint name="{self.side}_{name}_{j[2]}" axis="{self.axis((0, 1, 0))}"/>',
               self.site(lm_ids[1]),
               self.capsule(f"{name}_1", (0, 0, 0), (lens[1], 0, 0), radii[1]),
               f'<body name="{self.side}_{name}_2" pos="{self.pos((lens[1], 0, 0))}">',
               f'<joint name="{self.side}_{name}_{j[3]}" axis="{self.axis((0, 1, 0))}"/>',
               self.site(lm_ids[2]),
               self.capsule(f"{name}_2", (0, 0, 0), (lens[2] - radii[2], 0, 0), radii[2]),
               # MediaPipe's tip landmark sits at the end of the finger, just inside the skin.
               self.site(lm_ids[3], (lens[2] - 0.35 * radii[2], 0, 0)),
               # The nail: a strong cue for where a finger points, drawn over the skin.
               self.geom(f"{name}_nail", "ellipsoid", "nail", group=surface_group(self.side),
                         pos=self.pos((lens[2] - 1.45 * radii[2], 0, 0.82 * radii[2])),
                         size=f"{0.95 * radii[2]:.6g} {0.68 * radii[2]:.6g} {0.22 * radii[2]:.6g}",
                         quat=self.quat(np.array([[np.cos(0.12), 0, np.sin(0.12)], [0, 1, 0],
                                                  [-np.sin(0.12), 0, np.cos(0.12)]]))),
               "</body></body></body>"]
        return out

    def build(self) -> str:
        b = self
        # MediaPipe puts the wrist landmark at the heel of the palm, distal of the joint centre.
        L = [f'<body name="{b.side}_hand" pos="0 0 -10">', f'<freejoint name="{b.side}_root"/>', b.site(0, WRIST_LANDMARK)]
        # Palm: metacarpal capsules from the wrist to each knuckle, a flat filler and the thenar pad.
        for f in FINGERS:
            mcp = np.array(MCP_POS[f])
            start = np.array([0.018, mcp[1] * 0.55, -0.002])
            r = PHALANX_RADIUS[f][0] * 1.28
            L.append(b.capsule(f"palm_{f}", start, mcp - np.array([0.004, 0, 0]), r))
        L.append(b.geom("palm_fill", "ellipsoid", "skin", pos=b.pos((0.052, -0.002, -0.002)),
                        size="0.046 0.034 0.0115"))
        L.append(b.geom("wrist", "ellipsoid", "skin", pos=b.pos((0.004, 0.0, -0.002)),
                        size="0.022 0.030 0.0175"))
        R_thenar = _rot_z(0.55)
        L.append(b.geom("thenar", "ellipsoid", "skin", pos=b.pos((0.040, 0.020, -0.009)),
                        quat=b.quat(R_thenar), size="0.030 0.014 0.012"))
        # Fingers.
        for f in FINGERS:
            R = _rot_z(FINGER_YAW[f])
            L += b.finger(f, MCP_POS[f], R, ((0, 1, 0), (0, 0, 1)), LM.FINGERS[f])
        R_thumb = _thumb_frame()
        L += b.finger("thumb", THUMB_BASE, R_thumb, tuple(R_thumb.T @ np.array(a) for a in THUMB_CMC_AXES),
                      LM.FINGERS["thumb"], base_site=False)
        L.append(b.site(LM.FINGERS["thumb"][0], THUMB_CMC_LANDMARK))   # on the palm, not the metacarpal
        L += b.forearm()
        L.append("</body>")
        return "\n".join(L)

    def forearm(self, group: int | None = None) -> list[str]:
        """Forearm and sleeve, hinged at the wrist."""
        b = self
        return [f'<body name="{b.side}_forearm" pos="0 0 0">',
                f'<joint name="{b.side}_wrist_flex" axis="{b.axis((0, 1, 0))}"/>',
                f'<joint name="{b.side}_wrist_dev" axis="{b.axis((0, 0, 1))}"/>',
                b.geom("forearm_0", "capsule", "skin", group=group,
                       fromto=f"{b.pos((-0.012, 0, -0.001))} {b.pos((-0.13, 0, -0.001))}", size="0.0245"),
                b.geom("forearm_1", "capsule", "skin", group=group,
                       fromto=f"{b.pos((-0.13, 0, -0.001))} {b.pos((-FOREARM_LEN, 0, -0.001))}", size="0.0295"),
                b.geom("sleeve", "cylinder", "sleeve", group=surface_group(b.side), pos=b.pos((-0.21, 0, 0)),
                       quat=b.quat(np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0.0]])),
                       size="0.04 0.09"),
                "</body>"]


class _AssetBuilder(_Builder):
    """The MJCF body tree of a rigged glTF hand (`hand_asset.asset_skeleton`), with the built-in
    hand's names, joints and landmark sites, so `HandModel` drives either the same way."""

    def __init__(self, side: str, skeleton):
        super().__init__(side)
        self.skeleton = skeleton

    def build(self) -> str:
        b, sk = self, self.skeleton
        frames = {"hand": (np.zeros(3), np.eye(3))}
        L = [f'<body name="{b.side}_hand" pos="0 0 -10">', f'<freejoint name="{b.side}_root"/>',
             b.site(0, WRIST_LANDMARK)]
        children: dict[str, list] = {}
        for bone in sk.bones:
            children.setdefault(bone.parent, []).append(bone)
            frames[bone.body] = (bone.pos, bone.R)

        def emit(bone) -> list[str]:
            p0, R0 = frames[bone.parent]
            rel_p, rel_R = R0.T @ (bone.pos - p0), R0.T @ bone.R
            finger = bone.body.split("_")[0]
            out = [f'<body name="{b.side}_{bone.body}" pos="{b.pos(rel_p)}" quat="{b.quat(rel_R)}">']
            for name in bone.joints:
                if name == "cmc_flex":
                    axis = bone.R.T @ np.array(THUMB_CMC_AXES[0])
                elif name == "cmc_abd":
                    axis = bone.R.T @ np.array(THUMB_CMC_AXES[1])
                else:
                    axis = np.array((0, 0, 1.0) if name == "mcp_abd" else (0, 1.0, 0))
                out.append(f'<joint name="{b.side}_{finger}_{name}" axis="{b.axis(axis)}"/>')
            if bone.landmark is not None:
                out.append(b.site(bone.landmark))
            # Hidden capsules along the bone: they bound the hand for region rendering.
            radius = 0.013 if bone.body.endswith("_m") or bone.body == "thumb_0" else 0.0095
            geom = f"palm_{finger}" if bone.body.endswith("_m") else bone.body
            out.append(b.capsule(geom, (0, 0, 0), (max(bone.length, 0.005), 0, 0), radius))
            if bone.tip is not None:
                lm, pos = bone.tip
                out.append(b.site(lm, bone.R.T @ (pos - bone.pos)))
            for child in children.get(bone.body, []):
                out += emit(child)
            out.append("</body>")
            return out

        for bone in children["hand"]:
            L += emit(bone)
        # The asset ends at the wrist; ours goes on, drawn as a tube of the asset's skin (`skin`).
        L += b.forearm()
        L.append("</body>")
        return "\n".join(L)

    def skin(self, body_ids: dict[str, int] | None = None) -> str:
        """The asset's own mesh and weights as the <skin> of this side."""
        from dataengine.hand_mesh import TUBE_AROUND, Skin, forearm_tube, skin_xml, tube_hand_weight, wrist_section
        sk = self.skeleton
        M = self.M
        frames = {"hand": (np.zeros(3), np.eye(3))} | {bn.body: (bn.pos, bn.R) for bn in sk.bones}
        joint_body = {0: "hand"} | {bn.joint: bn.body for bn in sk.bones}
        # The forearm: a tube from the asset's own wrist section, on the hand and forearm bodies.
        start = 0.004   # just distal of the wrist joint, inside the hand's surface
        cover = start - sk.vertices[:, 0].min()   # to where the asset's mesh ends
        tube, tube_faces, _ = forearm_tube(start, *wrist_section(sk.vertices, 0.0), FOREARM_LEN, cover,
                                           around=TUBE_AROUND)
        tube_ids = len(sk.vertices) + np.arange(len(tube))
        # One rule for the mesh and the tube: a vertex's share of the hand (its own bones, the tube
        # the hand bone) against the forearm's, by its x. So the mesh's own end, inside the tube,
        # moves as the tube does there as the wrist bends (on the hand alone, its rim stood out of
        # the tube as a lip).
        share = tube_hand_weight(np.concatenate([sk.vertices[:, 0], tube[:, 0]]), start)
        W = np.zeros((len(share), sk.weights.shape[1]))
        W[:len(sk.vertices)] = sk.weights
        W[tube_ids, 0] = 1.0
        W *= share[:, None]
        bones, pos, quat, weights = [], [], [], []
        for j, body in sorted(joint_body.items()):
            ids = np.nonzero(W[:, j] > 1e-4)[0]
            if not len(ids):
                continue
            p, R = frames[body]
            bones.append(body)
            pos.append(M @ p)
            quat.append(_quat_from_matrix(M @ R @ M))
            weights.append((ids.astype(np.int32), W[ids, j].astype(np.float32)))
        on_forearm = np.flatnonzero(share < 1)
        bones.append("forearm")
        pos.append(np.zeros(3))
        quat.append(np.array([1.0, 0, 0, 0]))
        weights.append((on_forearm.astype(np.int32), (1 - share[on_forearm]).astype(np.float32)))
        # For the shape's forearm width: each tube vertex's ring centre, and how much of the width
        # change it takes (none at the wrist, where the tube meets the hand, all from 5 cm on).
        centres = np.repeat(tube[:-1].reshape(-1, TUBE_AROUND, 3).mean(axis=1), TUBE_AROUND, axis=0)
        centres = np.concatenate([centres, tube[-1:]])
        self.forearm_widening = (tube_ids, centres @ M.T, 1 - tube_hand_weight(tube[:, 0], start, 0.05))
        vertices = np.concatenate([sk.vertices, tube])
        faces = np.concatenate([sk.faces, tube_faces + len(sk.vertices)])
        faces = faces if self.side == "right" else faces[:, ::-1]
        skin = Skin(vertices @ M.T, faces, list(range(len(bones))), np.array(pos), np.array(quat), weights)
        names = {k: f"{self.side}_{body}" for k, body in enumerate(bones)}
        return skin_xml(skin, f"{self.side}_skin", f"{self.side}_skin_mesh", surface_group(self.side), names)


# Render groups. The smooth skin and the sleeve of a side share a group (1 right, 2 left); the
# primitives the skin is built from (and that bound the hand for region rendering) sit in 3 / 4;
# group 5 is never drawn.
HIDDEN_GROUP = 5
# Geom types as plain ints: comparing an array with MuJoCo's enum objects costs 60 us a time.
_CAPSULE, _CYLINDER = int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_CYLINDER)


def surface_group(side: str) -> int:
    return 1 if side == "right" else 2


def primitive_group(side: str) -> int:
    return 3 if side == "right" else 4


def hand_mjcf(skins: dict[str, str] | None = None, builders: dict | None = None) -> str:
    """MJCF with both hands and a camera at the origin whose frame is the OpenCV camera frame.

    World coordinates are therefore camera coordinates: a target back-projected from the scene's
    depth is directly a hand-model position. `skins` holds a <skin> element per side.
    """
    builders = builders or {side: _Builder(side) for side in SIDES}
    bodies = "\n".join(builders[side].build() for side in SIDES)
    deformable = f"<deformable>{''.join(skins.values())}</deformable>" if skins else ""
    mats = "\n".join(
        f'<material name="{s}_skin" rgba="0.8 0.62 0.5 1" specular="0.15" shininess="0.25"/>'
        f'<texture name="{s}_palm" type="2d" builtin="flat" width="{PALM_TEXELS}" height="1" rgb1="1 1 1"/>'
        f'<material name="{s}_skin_mesh" texture="{s}_palm" rgba="0.8 0.62 0.5 1" specular="0.15" shininess="0.25"/>'
        f'<material name="{s}_sleeve" rgba="0.2 0.3 0.5 1" specular="0.05" shininess="0.1"/>'
        f'<material name="{s}_nail" rgba="0.9 0.75 0.7 1" specular="0.45" shininess="0.7"/>'
        for s in SIDES)
    return f"""<mujoco model="gesture_hand">
  <compiler angle="radian" autolimits="true"/>
  <option gravity="0 0 0"/>
  <statistic extent="1" center="0 0 1"/>
  <visual>
    <global offwidth="64" offheight="64"/>
    <quality offsamples="0" shadowsize="0" numslices="16" numstacks="10"/>
    <map znear="0.02" zfar="20"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0.05 0.05 0.05"/>
  </visual>
  <asset>{mats}</asset>
  <worldbody>
    <light name="key" pos="0 -1 0" dir="0.3 1 0.6" directional="true" diffuse="0.5 0.5 0.5"
           specular="0.1 0.1 0.1" castshadow="false"/>
    <camera name="cam" pos="0 0 0" quat="0 1 0 0" sensorsize="1 1" resolution="64 64"
            focalpixel="64 64" principalpixel="0 0"/>
{bodies}
  </worldbody>
  {deformable}
</mujoco>"""


# --- Runtime model: shape, appearance, pose -----------------------------------------------------

SURFACES = ("skin", "capsules")


@functools.lru_cache(maxsize=1)
def _skins_xml() -> dict[str, str]:
    """The smooth skin of both hands, built once per process from the primitives at the bind pose."""
    from dataengine.hand_mesh import build_skin, mirror_skin, skin_xml
    m = mujoco.MjModel.from_xml_string(hand_mjcf())
    d = mujoco.MjData(m)
    parts: dict[str, list[int]] = {}
    for g in range(m.ngeom):
        name = m.geom(g).name
        if name.startswith("right_") and name != "right_sleeve" and not name.endswith("_nail"):
            part = name[len("right_"):].split("_")[0]
            parts.setdefault(part if part in ("thumb",) + FINGERS else "palm", []).append(g)
    adr = m.jnt_qposadr[m.joint("right_root").id]
    d.qpos[adr:adr + 7] = [0, 0, 0, 1, 0, 0, 0]
    pose = HandPose()
    for f, names in [("thumb", THUMB_JOINTS)] + [(f, FINGER_JOINTS) for f in FINGERS]:
        for n, q in zip(names, pose.fingers[f]):
            d.qpos[m.jnt_qposadr[m.joint(f"right_{f}_{n}").id]] = q
    d.qpos[m.jnt_qposadr[m.joint("right_wrist_flex").id]] = pose.wrist_flex
    mujoco.mj_kinematics(m, d)
    skin = build_skin(m, d, [np.array(g) for g in parts.values()])
    names = {b: m.body(b).name for b in range(m.nbody)}
    to_left = {b: m.body("left_" + names[b][len("right_"):]).id for b in skin.bones}
    left = mirror_skin(skin, to_left)
    return {side: skin_xml(sk, f"{side}_skin", f"{side}_skin_mesh", surface_group(side), names)
            for side, sk in (("right", skin), ("left", left))}


class HandModel:
    """A compiled two-hand model plus the bookkeeping to reshape, recolour and pose one hand.

    surface "skin" draws the smooth skinned mesh (what MediaPipe recognises as a hand);
    "capsules" draws the primitives themselves (the ablation, and for debugging).
    """

    def __init__(self, surface: str = "skin", asset: str | None = None):
        if surface not in SURFACES:
            raise ValueError(f"hand surface must be one of {SURFACES}, got {surface!r}")
        self.surface = surface
        self.asset = asset
        if asset is not None:  # a rigged glTF hand: its own mesh and skeleton (always skinned)
            from dataengine.hand_asset import asset_skeleton, load_hand_asset
            skeleton = asset_skeleton(load_hand_asset(asset))
            builders = {side: _AssetBuilder(side, skeleton) for side in SIDES}
            self.surface = "skin"
            xml = hand_mjcf({side: b.skin() for side, b in builders.items()}, builders)
            widening = {side: b.forearm_widening for side, b in builders.items()}
        else:
            xml = hand_mjcf(_skins_xml() if surface == "skin" else None)
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._nominal = {
            "body_pos": m.body_pos.copy(),
            "geom_pos": m.geom_pos.copy(),
            "geom_size": m.geom_size.copy(),
            "site_pos": m.site_pos.copy(),
        }
        self.side = "right"
        self.shape = HandShape()
        self.appearance = HandAppearance()
        self._ids = {}
        for side in SIDES:
            ids = {
                "root_qpos": m.jnt_qposadr[m.joint(f"{side}_root").id],
                "sites": np.array([m.site(f"{side}_lm{i}").id for i in range(LM.COUNT)]),
                "geoms": np.array([g for g in range(m.ngeom) if m.geom(g).name.startswith(side + "_")]),
                "hand_body": m.body(f"{side}_hand").id,
                "skin_mat": m.material(f"{side}_skin").id,
                "skin_mesh_mat": m.material(f"{side}_skin_mesh").id,
                "palm_tex": m.texture(f"{side}_palm").id,
                "sleeve_mat": m.material(f"{side}_sleeve").id,
                "nail_mat": m.material(f"{side}_nail").id,
                "sleeve_geom": m.geom(f"{side}_sleeve").id,
                "forearm_geoms": [m.geom(f"{side}_forearm_{i}").id for i in (0, 1)],   # wrist side first
                "joints": {},
            }
            for f in ("thumb",) + FINGERS:
                names = THUMB_JOINTS if f == "thumb" else FINGER_JOINTS
                ids["joints"][f] = [m.jnt_qposadr[m.joint(f"{side}_{f}_{n}").id] for n in names]
            ids["wrist"] = [m.jnt_qposadr[m.joint(f"{side}_wrist_{n}").id] for n in ("flex", "dev")]
            self._ids[side] = ids
        self.camera_id = m.camera("cam").id
        self._skin = {}
        for k in range(m.nskin):
            side = m.skin(k).name.split("_")[0]
            v0, nv = m.skin_vertadr[k], m.skin_vertnum[k]
            b0, nb = m.skin_boneadr[k], m.skin_bonenum[k]
            self._skin[side] = {"id": k, "verts": slice(v0, v0 + nv), "bones": slice(b0, b0 + nb),
                                "vert0": m.skin_vert[v0:v0 + nv].copy(),
                                "bind0": m.skin_bonebindpos[b0:b0 + nb].copy(),
                                "forearm": widening[side] if asset is not None else None}
        self._part_cache: dict = {}
        self._local = np.zeros((LM.COUNT, 3))
        self.set_hand("right", HandShape(), HandAppearance())

    @property
    def render_groups(self) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """(geom groups, skin groups) to draw for the active hand."""
        if self.surface == "skin":
            return (surface_group(self.side),), (surface_group(self.side),)
        return (surface_group(self.side), primitive_group(self.side)), ()

    @property
    def geoms(self) -> np.ndarray:
        return self._ids[self.side]["geoms"]

    def _parts(self, side: str) -> dict:
        """Which finger or palm part each geom, body and site of one side belongs to."""
        m = self.model
        pre = side + "_"
        geoms = [(g, m.geom(g).name[len(pre):]) for g in range(m.ngeom) if m.geom(g).name.startswith(pre)]
        bodies = [(b, m.body(b).name[len(pre):]) for b in range(m.nbody) if m.body(b).name.startswith(pre)]
        sites = [(i, m.body(m.site_bodyid[i]).name[len(pre):]) for i in self._ids[side]["sites"]]
        return {"geoms": geoms, "bodies": bodies, "sites": sites}

    def set_hand(self, side: str, shape: HandShape, appearance: HandAppearance) -> None:
        """Choose the active hand and apply shape and appearance to the compiled model."""
        if side not in SIDES:
            raise ValueError(f"hand side must be one of {SIDES}, got {side!r}")
        m, nom, ids = self.model, self._nominal, self._ids[side]
        self.side, self.shape, self.appearance = side, shape, appearance
        m.body_pos[:] = nom["body_pos"]
        m.geom_pos[:] = nom["geom_pos"]
        m.geom_size[:] = nom["geom_size"]
        m.site_pos[:] = nom["site_pos"]
        lengths = dict(zip(("thumb",) + FINGERS, shape.finger_length))
        if side not in self._part_cache:
            self._part_cache[side] = self._parts(side)
        parts = self._part_cache[side]
        for g, part in parts["geoms"]:
            finger = part.split("_")[0]
            if part == "sleeve" or (part.startswith("forearm") and self.asset is None):
                m.geom_size[g, 0] *= shape.forearm_width
            elif part.startswith("forearm"):
                # An asset's forearm is its skin's tube (widened below) and these capsules only bound
                # it: they widen with it, and never narrow, as the tube keeps the wrist's own width.
                m.geom_size[g, 0] *= max(shape.forearm_width, 1.0)
            elif finger in lengths:  # a phalanx: thicker or thinner, longer or shorter
                m.geom_size[g, 0] *= shape.finger_width
                m.geom_size[g, 1] *= lengths[finger]
                m.geom_pos[g] *= lengths[finger]
            else:  # palm, wrist, thenar
                m.geom_pos[g, 1] *= shape.palm_width
                if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
                    m.geom_size[g, 1] *= shape.palm_width
                else:
                    m.geom_size[g, 0] *= shape.finger_width
        for b, part in parts["bodies"]:
            finger = part.split("_")[0]
            if finger in lengths and part[-1] in "12":
                m.body_pos[b] *= lengths[finger]
            if finger in FINGERS and part.endswith("_0"):
                m.body_pos[b, 1] *= shape.palm_width
        for i, body in parts["sites"]:
            finger = body.split("_")[0]
            if finger in lengths:
                m.site_pos[i] *= lengths[finger]
        # Uniform size: every length of this side (the root's position is set per frame).
        s = shape.scale
        for b, _ in parts["bodies"]:
            if b != ids["hand_body"]:
                m.body_pos[b] *= s
        m.geom_pos[ids["geoms"]] *= s
        m.geom_size[ids["geoms"]] *= s
        m.site_pos[ids["sites"]] *= s
        sk = self._skin.get(side)
        if sk is not None:  # the skin scales with the bones; width is an offset along its normals
            verts = sk["vert0"]
            if sk["forearm"] is not None and shape.forearm_width != 1.0:   # an asset's forearm tube
                ids_, centres, share = sk["forearm"]
                verts = verts.copy()
                f = 1.0 + (shape.forearm_width - 1.0) * share[:, None]
                verts[ids_] = centres + (verts[ids_] - centres) * f
            m.skin_vert[sk["verts"]] = verts * s
            m.skin_bonebindpos[sk["bones"]] = sk["bind0"] * s
            m.skin_inflate[sk["id"]] = (shape.finger_width - 1.0) * 0.008 * s
        # Appearance.
        m.mat_rgba[ids["skin_mat"], :3] = appearance.skin_rgb
        # Nails are the skin's colour lifted toward a pale pink, as on any skin tone.
        m.mat_rgba[ids["nail_mat"], :3] = 0.55 * np.asarray(appearance.skin_rgb) + 0.45 * np.array([0.95, 0.82, 0.8])
        # The skin mesh: its texture (times the material's colour) runs from the back's colour to the palm's.
        back, palm = np.asarray(appearance.skin_rgb), palm_rgb(appearance.skin_rgb)
        top = np.maximum(np.maximum(back, palm), 1e-3)
        ramp = np.linspace(back / top, palm / top, PALM_TEXELS)
        tex = ids["palm_tex"]
        assert m.tex_nchannel[tex] == 3 and m.tex_width[tex] * m.tex_height[tex] == PALM_TEXELS
        a = m.tex_adr[tex]
        m.tex_data[a:a + ramp.size] = np.round(255 * ramp).astype(np.uint8).reshape(-1)
        m.mat_rgba[ids["skin_mesh_mat"], :3] = top
        for mat in ("skin_mat", "skin_mesh_mat"):
            m.mat_specular[ids[mat]] = appearance.specular
            m.mat_shininess[ids[mat]] = appearance.shininess
        sleeve = ids["sleeve_geom"]
        if appearance.sleeve_rgb is None:
            m.geom_group[sleeve] = HIDDEN_GROUP
        else:
            m.geom_group[sleeve] = surface_group(side)
            m.mat_rgba[ids["sleeve_mat"], :3] = appearance.sleeve_rgb
            # The sleeve covers the forearm from sleeve_start to the forearm's end.
            # It runs past the forearm's rounded end so no skin shows beyond the cuff.
            start, end = appearance.sleeve_start * s, (FOREARM_LEN + 0.04) * s
            half = max(end - start, 0.01) / 2
            m.geom_size[sleeve, 1] = half
            m.geom_pos[sleeve] = self._mirror((-(start + half), 0.0, 0.0))
        # Park the other hand far behind the camera.
        other = self._ids["left" if side == "right" else "right"]
        self.data.qpos[other["root_qpos"]: other["root_qpos"] + 7] = [0, 0, -10, 1, 0, 0, 0]

    def _mirror(self, p) -> np.ndarray:
        p = np.asarray(p, dtype=float)
        return p if self.side == "right" else _MIRROR @ p

    def set_joints(self, pose: HandPose) -> None:
        ids = self._ids[self.side]
        q = self.data.qpos
        for f, adr in ids["joints"].items():
            q[adr] = pose.fingers[f]
        q[ids["wrist"]] = (pose.wrist_flex, pose.wrist_dev)

    def set_root(self, R: np.ndarray, t: np.ndarray) -> None:
        """Place the hand frame at rotation R, translation t (camera frame) and update kinematics."""
        adr = self._ids[self.side]["root_qpos"]
        self.data.qpos[adr: adr + 3] = t
        self.data.qpos[adr + 3: adr + 7] = _quat_from_matrix(R)
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)  # camera and light poses are not in kinematics

    def landmarks(self) -> np.ndarray:
        """The 21 landmarks (MediaPipe order) in the camera frame, shape (21, 3)."""
        return self.data.site_xpos[self._ids[self.side]["sites"]].copy()

    def local_landmarks(self, pose: HandPose) -> np.ndarray:
        """Landmarks in the hand frame for a joint pose (root at the identity)."""
        self.set_joints(pose)
        self.set_root(np.eye(3), np.zeros(3))
        return self.landmarks()

    def forearm_points(self, per_capsule: int = 6) -> np.ndarray:
        """Points along the forearm's axis (camera frame), for checking where the arm runs."""
        m, d = self.model, self.data
        t = np.linspace(-1.0, 1.0, per_capsule)[:, None]
        return np.concatenate([d.geom_xpos[g] + t * m.geom_size[g, 1] * d.geom_xmat[g].reshape(3, 3)[:, 2]
                               for g in self._ids[self.side]["forearm_geoms"]])

    def arm_end(self, rim: int = 12) -> np.ndarray:
        """The far end of the arm as drawn (camera frame), shape (1 + rim, 3): its tip on the axis,
        then `rim` points round its full width there. The end is the forearm's rounded end, or the
        sleeve's flat end where the sleeve runs past it. The model stops there, a person's arm does
        not, so the engine keeps all of these out of the picture."""
        m, d = self.model, self.data
        g = self._ids[self.side]["forearm_geoms"][1]
        axis = d.geom_xmat[g].reshape(3, 3)[:, 2]     # points toward the wrist (fromto's "from" is far)
        radius = m.geom_size[g, 0]
        base = d.geom_xpos[g] - m.geom_size[g, 1] * axis   # where the rounded end starts
        tip = base - radius * axis
        sleeve = self._ids[self.side]["sleeve_geom"]
        if m.geom_group[sleeve] != HIDDEN_GROUP:
            s_axis = d.geom_xmat[sleeve].reshape(3, 3)[:, 2]
            ends = d.geom_xpos[sleeve] + np.outer((1.0, -1.0), m.geom_size[sleeve, 1] * s_axis)
            sleeve_end = ends[int(np.argmin(ends @ axis))]
            if (sleeve_end - tip) @ axis < 0:
                tip = base = sleeve_end
                radius = m.geom_size[sleeve, 0]
        # Round the rim in the forearm's own frame (its x and y axes are normal to its axis), so
        # the points are fixed on the arm: rigid with the hand (see `arm_end_local`).
        u, v = d.geom_xmat[g].reshape(3, 3)[:, 0], d.geom_xmat[g].reshape(3, 3)[:, 1]
        a = np.linspace(0, 2 * np.pi, rim, endpoint=False)[:, None]
        return np.vstack([tip, base + radius * (np.cos(a) * u + np.sin(a) * v)])

    def bounding_spheres(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres (camera frame) and radii of spheres that together enclose every drawn geom.

        Capsules and cylinders are covered by a sphere at each end of their axis (their image
        lies within the two end spheres' images); other geoms by one sphere.
        """
        m, d = self.model, self.data
        g = self.geoms
        g = g[m.geom_group[g] != HIDDEN_GROUP]
        size, kind = m.geom_size[g], m.geom_type[g]
        pos, axis = d.geom_xpos[g], d.geom_xmat[g].reshape(-1, 3, 3)[:, :, 2]
        long = (kind == _CAPSULE) | (kind == _CYLINDER)
        half = np.where(long, size[:, 1], 0.0)[:, None]
        # The skin bulges a little past its primitives (smooth union, inflation).
        radius = np.where(long, size[:, 0], size.max(axis=1)) + (0.004 if self.surface == "skin" else 0.0)
        centres = np.concatenate([pos + half * axis, pos - half * axis])
        return centres, np.concatenate([radius, radius])

    def set_pose(self, pose: HandPose) -> None:
        """Set the joint angles; the finger's shape in the hand frame is cached for `place`."""
        self._local = self.local_landmarks(pose)

    def place(self, tip: np.ndarray, direction: np.ndarray, roll: float, up: np.ndarray) -> None:
        """Put the index fingertip at `tip`, the index ray (MCP -> tip) along `direction`.

        The back of the hand faces `up` as far as the ray allows, then turns by `roll` (radians)
        about the ray; positive turns the thumb up, for either hand.
        """
        R, t = self.root_poses(np.asarray(tip, dtype=float)[None], np.asarray(direction, dtype=float)[None],
                               np.array([roll], dtype=float), up)
        self.set_root(R[0], t[0])

    def root_poses(self, tips: np.ndarray, directions: np.ndarray, rolls: np.ndarray, up: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """The root rotations (N, 3, 3) and translations (N, 3) that `place` would set for each of
        N (tip, direction, roll), computed together and without moving the model."""
        local = self._local
        R = aim_rotations(local[LM.INDEX_TIP] - local[LM.INDEX_MCP], directions, up,
                          rolls if self.side == "right" else -rolls)
        return R, tips - R @ local[LM.INDEX_TIP]

    def arm_end_local(self) -> np.ndarray:
        """`arm_end` in the hand's root frame for the current joints. The arm is rigid in that frame
        while the joints hold still (a whole gesture), so its end anywhere is R @ p + t of a root pose."""
        self.set_root(np.eye(3), np.zeros(3))
        return self.arm_end()

    def arm_behind_tip(self) -> float:
        """How far behind the index fingertip, along the finger's ray, the drawn arm ends (m), for the
        current joints: the same in every pose of a gesture, whose rays are its pointing directions."""
        local = self._local
        ray = local[LM.INDEX_TIP] - local[LM.INDEX_MCP]
        return float(np.max((local[LM.INDEX_TIP] - self.arm_end_local()) @ (ray / np.linalg.norm(ray))))

    def body_points_local(self) -> np.ndarray:
        """The landmarks (joint centres, inside the skin) and `forearm_points` in the hand's root
        frame for the current joints: where the hand and arm are, rigid through a gesture."""
        self.set_root(np.eye(3), np.zeros(3))
        return np.vstack([self.landmarks(), self.forearm_points()])

    def point(self, pose: HandPose, target: np.ndarray, direction: np.ndarray, distance: float,
              roll: float, up: np.ndarray) -> None:
        """Pose the hand so its index ray passes through `target`, the tip `distance` short of it."""
        self.set_pose(pose)
        d = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
        self.place(np.asarray(target, dtype=float) - distance * d, d, roll, up)


def aim_rotations(ray_local: np.ndarray, directions: np.ndarray, up: np.ndarray, rolls: np.ndarray) -> np.ndarray:
    """Rotations (N, 3, 3) taking the hand-frame ray to each of N `directions`, hand +z toward
    `up`, then rolled about the direction by `rolls` (radians)."""
    u = np.asarray(ray_local, dtype=float)
    u = u / np.linalg.norm(u)
    d = np.asarray(directions, dtype=float)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)

    def frames(axis, hint):   # (N, 3, 3): columns axis, z x axis, z, with z the hint made orthogonal
        z = hint - (axis @ hint)[:, None] * axis
        flat = np.linalg.norm(z, axis=1) < 1e-6    # pointing straight along `up`: any perpendicular will do
        if flat.any():
            other = np.where(np.abs(axis[flat, :1]) < 0.9, [1.0, 0, 0], [0, 1.0, 0])
            z[flat] = np.cross(axis[flat], other)
        z /= np.linalg.norm(z, axis=1, keepdims=True)
        return np.stack([axis, np.cross(z, axis), z], axis=2)

    R0 = frames(d, np.asarray(up, dtype=float)) @ frames(u[None], np.array([0, 0, 1.0]))[0].T
    c, s = np.cos(rolls)[:, None, None], np.sin(rolls)[:, None, None]
    K = np.zeros((len(d), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -d[:, 2], d[:, 1], -d[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = d[:, 2], -d[:, 1], d[:, 0]
    return (np.eye(3) + s * K + (1 - c) * K @ K) @ R0


# --- Variation ---------------------------------------------------------------------------------

# Skin tones spanning the human range (linear-ish RGB in [0, 1]), from very light to very dark;
# a sample interpolates between two neighbours so the whole range is covered, not just these.
SKIN_TONES = np.array([
    (0.96, 0.80, 0.69), (0.92, 0.74, 0.62), (0.87, 0.67, 0.53), (0.80, 0.58, 0.45),
    (0.72, 0.51, 0.38), (0.62, 0.42, 0.30), (0.52, 0.34, 0.24), (0.42, 0.27, 0.19),
    (0.33, 0.21, 0.15), (0.25, 0.16, 0.11),
])
SLEEVE_COLOURS = np.array([
    (0.10, 0.10, 0.12), (0.85, 0.85, 0.85), (0.15, 0.22, 0.45), (0.45, 0.08, 0.10),
    (0.20, 0.35, 0.20), (0.55, 0.55, 0.58), (0.75, 0.60, 0.35), (0.30, 0.18, 0.40),
    (0.90, 0.45, 0.15), (0.20, 0.45, 0.65),
])

FIXED_HAND = (HandShape(), HandAppearance(), HandPose())
# Palms and the fingers' pads carry little melanin: on dark hands they are much lighter than the
# back, on light hands a little pinker. A palm is its hand's back colour mixed with this one.
PALM_BASE = np.array([0.86, 0.64, 0.56])
PALM_MIX = 0.55


def palm_rgb(skin_rgb) -> np.ndarray:
    """The palm's colour for a hand whose back is `skin_rgb`."""
    return (1 - PALM_MIX) * np.asarray(skin_rgb, dtype=np.float64) + PALM_MIX * PALM_BASE


def sample_hand(rng: np.random.Generator, cfg) -> tuple[str, HandShape, HandAppearance, HandPose]:
    """Side, shape, appearance and pointing pose for one sample (`cfg` is a `HandConfig`).

    With cfg.augment False every sample gets the same hand (the --no-hand-aug ablation): a right
    one, or a left one where right_fraction asks for mostly left hands.
    """
    if not cfg.augment:
        shape, appearance, pose = FIXED_HAND
        return "right" if cfg.right_fraction >= 0.5 else "left", shape, appearance, pose
    side = "right" if rng.random() < cfg.right_fraction else "left"
    u = rng.uniform
    shape = HandShape(scale=u(*cfg.scale),
                      finger_length=tuple(float(n * x) for n, x in zip(NOMINAL_FINGER_LENGTH,
                                                                        u(*cfg.finger_length, size=5))),
                      finger_width=u(*cfg.finger_width), palm_width=u(*cfg.palm_width),
                      forearm_width=u(0.9, 1.15))
    t = u(0, len(SKIN_TONES) - 1)
    i = int(t)
    tone = SKIN_TONES[i] + (t - i) * (SKIN_TONES[min(i + 1, len(SKIN_TONES) - 1)] - SKIN_TONES[i])
    tone = np.clip(tone * u(0.93, 1.07, size=3), 0, 1)
    sleeve = None
    if rng.random() < cfg.sleeve_probability:
        sleeve = tuple(float(c) for c in np.clip(SLEEVE_COLOURS[rng.integers(len(SLEEVE_COLOURS))]
                                                 * u(0.8, 1.2, size=3), 0, 1))
    appearance = HandAppearance(skin_rgb=tuple(float(c) for c in tone), sleeve_rgb=sleeve,
                                sleeve_start=u(0.06, 0.2), specular=u(0.05, 0.3), shininess=u(0.1, 0.5))
    # A fist looser than a clenched one, bent more at the middle joints than at the knuckles, the
    # thumb resting along the middle finger rather than across it: where MediaPipe, trained on
    # real hands, puts the hidden fingers. Against curl 0.85-1.1 and thumb flexion 0.45-0.8 on
    # 200 held-out samples (seed 6): median landmark error 12.4 -> 9.8 px, thumb tip 20.5 -> 11.3
    # px. Then knuckles x0.75 (were 1.0-1.6) with the shorter index (NOMINAL_FINGER_LENGTH), 300
    # held-out samples: 10.2 -> 9.9 px, gesture keypoints 7.6 -> 6.2 px, detection 89.0 -> 90.9 %.
    # Then middle joints x0.85 (were 1.1-1.7): 9.9 -> 9.5 px, detection 90.9 -> 91.0 %.
    curl = u(0.7, 0.95)
    fingers = {
        "index": (u(-0.08, 0.15), u(-0.08, 0.08), u(0.0, 0.2), u(0.0, 0.15)),
        "middle": (u(0.75, 1.125) * curl, u(-0.05, 0.05), u(1.02, 1.445) * curl, u(0.4, 0.8)),
        "ring": (u(0.7875, 1.1625) * curl, u(-0.08, 0.02), u(1.02, 1.445) * curl, u(0.4, 0.8)),
        "pinky": (u(0.825, 1.2) * curl, u(-0.15, 0.0), u(0.935, 1.36) * curl, u(0.4, 0.8)),
    }
    if rng.random() < 0.75:  # thumb tucked in, along the middle finger
        fingers["thumb"] = (u(0.135, 0.24), u(-0.15, 0.05), u(0.35, 0.7), u(0.3, 0.7))
    else:                    # thumb out, as in a "finger gun"
        fingers["thumb"] = (u(-0.35, 0.0), u(-0.1, 0.1), u(0.0, 0.25), u(0.0, 0.25))
    pose = HandPose(fingers=fingers, wrist_flex=u(0.0, 0.45), wrist_dev=u(-0.15, 0.15))
    return side, shape, appearance, pose
