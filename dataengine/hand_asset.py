"""A rigged glTF hand (`--hand-asset hand.glb`): mesh, skin weights and joint bind poses.

The asset's skin must have the 25 joints of the WebXR Hand Input spec by name
(`schemas.landmarks.WEBXR_JOINTS`); our 21 landmarks are those joints' positions
(`landmarks.WEBXR_NAMES`), so a posed asset gives exact landmarks as the built-in hand does.

trimesh (a dependency) reads glTF meshes but drops skins (JOINTS_0, WEIGHTS_0,
inverseBindMatrices) and pygltflib is not one, so the skin is read here from the glTF's own
accessors: typed arrays in the binary buffer, a few lines of NumPy. The mesh keeps the file's
vertex order (the skin weights index it).

Everything is in the asset's frame: glTF units are metres, +Y up. WebXR joint frames: -Z runs
along the bone toward the fingertip, +Y out of the back of the hand.
"""
from __future__ import annotations

import base64
import binascii
import hashlib
import json
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
import urllib.parse

from dataengine import fileio
from dataengine.errors import UserError
from schemas import landmarks as LM

_GLB_MAGIC = b"glTF"
_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
_TRIANGLES = 4

# The kinematic parent of each WebXR joint: each finger is a chain from the wrist. Files need not
# encode it (the WebXR generic hand has every joint as a sibling under one armature node).
PARENTS = tuple(-1 if j == 0 else 0 if j in (1, 5, 10, 15, 20) else j - 1 for j in range(len(LM.WEBXR_JOINTS)))


@dataclass
class HandAsset:
    path: Path
    mesh: trimesh.Trimesh        # bind pose, the file's vertex order
    weights: np.ndarray          # (V, 25) float32 skin weights, columns in WEBXR_JOINTS order, rows sum to 1
    bind: np.ndarray             # (25, 4, 4) joint-to-asset transforms at bind time (inverse bind matrices inverted)
    rest: np.ndarray             # (25, 4, 4) joint-to-asset transforms as the file's node tree places them

    @property
    def joint_names(self) -> tuple[str, ...]:
        return LM.WEBXR_JOINTS

    @property
    def landmarks(self) -> np.ndarray:
        """Our 21 landmarks (MediaPipe order) in the bind pose, (21, 3) metres."""
        return self.bind[[LM.WEBXR_JOINTS.index(n) for n in LM.WEBXR_NAMES], :3, 3].copy()


def load_hand_asset(path: str | Path) -> HandAsset:
    """Read a .glb or .gltf hand; any problem is one `UserError` naming the file."""
    path = Path(path)
    gltf, buffers = _read_gltf(path)
    try:
        return _hand(path, gltf, buffers)
    except KeyError as e:
        raise UserError(f"{path}: cannot read this glTF (a required field {e} is missing)") from None
    except IndexError:
        raise UserError(f"{path}: cannot read this glTF (it refers to an item it does not have)") from None
    except (TypeError, ValueError, AttributeError) as e:
        raise UserError(f"{path}: cannot read this glTF ({e})") from None


def content_digest(path: str | Path) -> str:
    """A digest of what the file's hand is made of: its glTF JSON and every buffer, external
    `.bin` files too (a config names an asset by path; another file copied over it is another hand)."""
    gltf, buffers = _read_gltf(Path(path))
    h = hashlib.sha256(json.dumps(gltf, sort_keys=True).encode())
    for b in buffers:
        h.update(b"\0" + bytes(b))
    return h.hexdigest()[:16]


def _read_gltf(path: Path) -> tuple[dict, list[bytes]]:
    try:
        data = fileio.read_bytes(path)
    except OSError as e:
        raise UserError(f"{path}: cannot read ({e.strerror})") from None
    try:
        if data[:4] == _GLB_MAGIC:
            (json_len,) = struct.unpack_from("<I", data, 12)
            gltf = json.loads(data[20:20 + json_len])
            chunks, off = [], 20 + json_len
            while off + 8 <= len(data):
                length, kind = struct.unpack_from("<I4s", data, off)
                if kind == b"BIN\x00":
                    chunks.append(data[off + 8:off + 8 + length])
                off += 8 + length
        else:
            gltf, chunks = json.loads(data), []
    except (struct.error, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: not a glTF file ({e})") from None
    if not isinstance(gltf, dict) or not isinstance(gltf.get("buffers", []), list):
        raise UserError(f"{path}: not a glTF file (its JSON is not an object with a list of buffers)")
    buffers = []
    for i, buf in enumerate(gltf.get("buffers", [])):
        uri = buf.get("uri") if isinstance(buf, dict) else None
        if not isinstance(uri, (str, type(None))):
            raise UserError(f"{path}: buffer {i}'s uri is not text")
        if uri is None:
            buffers.append(chunks[0] if chunks else b"")
        elif uri.startswith("data:"):
            try:
                buffers.append(base64.b64decode("".join(uri.split(",", 1)[1].split()), validate=True))
            except (IndexError, binascii.Error) as e:
                raise UserError(f"{path}: buffer {i}'s data: URI is not base64 ({e})") from None
        else:
            try:   # a relative URI (RFC 3986): "my%20hand.bin" is the file "my hand.bin"
                buffers.append(fileio.read_bytes(path.parent / urllib.parse.unquote(uri)))
            except OSError as e:
                raise UserError(f"{path}: buffer {i} ({uri}) cannot be read ({e.strerror})") from None
    return gltf, buffers


def _item(gltf: dict, kind: str, index) -> dict:
    """gltf[kind][index], or ValueError saying which reference points at nothing."""
    items = gltf.get(kind, [])
    if not isinstance(items, list):
        raise ValueError(f"its {kind} is not a list")
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(items):
        raise ValueError(f"{kind[:-1]} {index!r} does not exist (the file has {len(items)} {kind})")
    if not isinstance(items[index], dict):
        raise ValueError(f"{kind[:-1]} {index} is not an object")
    return items[index]


def _accessor(gltf: dict, buffers: list[bytes], index: int) -> np.ndarray:
    """One accessor as an (count, width) array (normalised integers scaled to [0, 1])."""
    acc = _item(gltf, "accessors", index)
    if "sparse" in acc or "bufferView" not in acc:
        raise ValueError(f"accessor {index} is sparse or has no buffer view, which this reader does not support")
    if acc.get("componentType") not in _COMPONENTS or acc.get("type") not in _WIDTH:
        raise ValueError(f"accessor {index} holds {acc.get('type')!r} of componentType {acc.get('componentType')!r}, "
                         f"which this reader does not read ({', '.join(_WIDTH)} of {', '.join(map(str, _COMPONENTS))})")
    dtype = np.dtype(_COMPONENTS[acc["componentType"]])
    width, count = _WIDTH[acc["type"]], acc["count"]
    view = _item(gltf, "bufferViews", acc["bufferView"])
    if not isinstance(view.get("buffer"), int) or not 0 <= view["buffer"] < len(buffers):
        raise ValueError(f"buffer view {acc['bufferView']} refers to buffer {view.get('buffer')!r}, "
                         f"and the file has {len(buffers)}")
    buf = buffers[view["buffer"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    stride = view.get("byteStride", dtype.itemsize * width)
    if count > 0 and start + stride * (count - 1) + dtype.itemsize * width > len(buf):
        raise ValueError(f"accessor {index} reads past the end of buffer {view['buffer']} ({len(buf)} bytes): "
                         "is the file cut short?")
    rows = np.ndarray((count, width), dtype, buffer=buf, offset=start, strides=(stride, dtype.itemsize))
    out = rows.astype(np.float64)
    if acc.get("normalized") and dtype.kind in "ui":
        out /= np.iinfo(dtype).max
    return out


def _hand(path: Path, gltf: dict, buffers: list[bytes]) -> HandAsset:
    skins = gltf.get("skins", [])
    if not skins:
        raise UserError(f"{path}: no skin; a rigged hand has one whose joints are the 25 WebXR hand joints")
    skin = skins[0]
    names = [_item(gltf, "nodes", j).get("name", "") for j in skin["joints"]]
    missing = [n for n in LM.WEBXR_JOINTS if n not in names]
    if missing:
        raise UserError(f"{path}: the skin lacks WebXR hand joint(s) {', '.join(missing)} "
                        f"(it has {len(names)} joints; names must follow the WebXR Hand Input spec)")
    column = np.array([LM.WEBXR_JOINTS.index(n) if n in LM.WEBXR_JOINTS else -1 for n in names])
    if "inverseBindMatrices" in skin:
        ibm = _accessor(gltf, buffers, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    else:  # glTF: absent means identity
        ibm = np.tile(np.eye(4), (len(names), 1, 1))
    if not np.isfinite(ibm).all():
        raise UserError(f"{path}: the skin's inverseBindMatrices hold values that are not numbers")
    bind = np.zeros((len(LM.WEBXR_JOINTS), 4, 4))
    for j, c in enumerate(column):
        if c >= 0:
            bind[c] = np.linalg.inv(ibm[j])
    _check_bones(path, bind)
    mesh_index = next((n["mesh"] for n in gltf["nodes"] if n.get("skin") == 0 and "mesh" in n), None)
    if mesh_index is None:
        raise UserError(f"{path}: no mesh node uses the skin")
    vertices, faces, weights = [], [], []
    for prim in _item(gltf, "meshes", mesh_index)["primitives"]:
        if prim.get("mode", _TRIANGLES) != _TRIANGLES:
            continue
        attrs = prim["attributes"]
        if "JOINTS_0" not in attrs or "WEIGHTS_0" not in attrs:
            raise UserError(f"{path}: mesh {mesh_index} has no skin weights (JOINTS_0, WEIGHTS_0)")
        pos = _accessor(gltf, buffers, attrs["POSITION"])
        idx = (_accessor(gltf, buffers, prim["indices"]).reshape(-1, 3).astype(np.int64) if "indices" in prim
               else np.arange(len(pos)).reshape(-1, 3))
        if not np.isfinite(pos).all():
            raise UserError(f"{path}: mesh {mesh_index} has {int((~np.isfinite(pos)).any(axis=1).sum())} vertex "
                            "position(s) that are not numbers")
        if idx.size and (idx.min() < 0 or idx.max() >= len(pos)):
            raise UserError(f"{path}: mesh {mesh_index} has a triangle index {int(idx.max())} past its "
                            f"{len(pos)} vertices")
        w = np.zeros((len(pos), len(LM.WEBXR_JOINTS)))
        for n in (0, 1):  # up to eight influences per vertex
            if f"JOINTS_{n}" in attrs:
                joints = _accessor(gltf, buffers, attrs[f"JOINTS_{n}"]).astype(np.int64)
                vw = _accessor(gltf, buffers, attrs[f"WEIGHTS_{n}"])
                cols = column[joints]
                for slot in range(joints.shape[1]):
                    keep = cols[:, slot] >= 0
                    np.add.at(w, (np.flatnonzero(keep), cols[keep, slot]), vw[keep, slot])
        faces.append(idx + sum(len(v) for v in vertices))
        vertices.append(pos)
        weights.append(w)
    if not vertices:
        raise UserError(f"{path}: the skinned mesh has no triangles")
    w = np.concatenate(weights)
    total = w.sum(axis=1, keepdims=True)
    if np.any(total <= 0):
        raise UserError(f"{path}: {int(np.sum(total <= 0))} vertices carry no weight on any WebXR joint")
    mesh = trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False)
    world = _node_world(path, gltf)
    rest = np.array([world[skin["joints"][names.index(n)]] for n in LM.WEBXR_JOINTS])
    if not np.isfinite(rest).all():
        raise UserError(f"{path}: the joints' node transforms hold values that are not numbers")
    return HandAsset(path, mesh, (w / total).astype(np.float32), bind, rest)


def _node_world(path: Path, gltf: dict) -> np.ndarray:
    """Every node's transform in the file's world frame: (nodes, 4, 4), parents before children
    (the glTF node hierarchy; a node's local transform is its `matrix` or its T * R * S)."""
    nodes = gltf["nodes"]
    parent = [-1] * len(nodes)
    for i, node in enumerate(nodes):
        for c in node.get("children", []):
            if parent[c] >= 0:
                raise UserError(f"{path}: node {c} has two parents, so it is no tree")
            parent[c] = i
    world = np.full((len(nodes), 4, 4), np.nan)

    def place(i: int, depth: int = 0) -> np.ndarray:
        if not np.isnan(world[i, 0, 0]):
            return world[i]
        if depth > len(nodes):
            raise UserError(f"{path}: the node hierarchy has a cycle")
        node = nodes[i]
        if "matrix" in node:
            local = np.asarray(node["matrix"], float).reshape(4, 4).T   # column-major
        else:
            x, y, z, w = node.get("rotation", (0.0, 0.0, 0.0, 1.0))
            local = np.eye(4)
            local[:3, :3] = trimesh.transformations.quaternion_matrix((w, x, y, z))[:3, :3] * \
                np.asarray(node.get("scale", (1.0, 1.0, 1.0)), float)
            local[:3, 3] = node.get("translation", (0.0, 0.0, 0.0))
        world[i] = local if parent[i] < 0 else place(parent[i], depth + 1) @ local
        return world[i]

    for i in range(len(nodes)):
        place(i)
    return world


HAND_LENGTH = (0.10, 0.30)   # metres, wrist to middle fingertip (adults are about 17-21 cm)


def _check_bones(path: Path, bind: np.ndarray) -> None:
    """Refuse a bind pose that is no hand: a bone of no length (all joints at one point when the
    inverse bind matrices are missing), or a phalanx off its parent's -Z, the WebXR bone direction,
    by over 45 degrees (two joints' names swapped: the index tip named as the middle's lay 40-50
    degrees off; the WebXR hand's bones are within 6 degrees)."""
    J = LM.WEBXR_JOINTS
    scale = np.linalg.norm(bind[:, :3, :3], axis=1)          # each joint frame's axis lengths
    if np.abs(scale - 1).max() > 0.01:
        raise UserError(f"{path}: the bind matrices carry a scale of {float(np.median(scale)):.3g} (joint frames "
                        "must be rotations); apply the armature's scale before export")
    for j, parent in enumerate(PARENTS):
        if parent < 0:
            continue
        bone = bind[j, :3, 3] - bind[parent, :3, 3]
        length = float(np.linalg.norm(bone))
        if not length > 1e-3:
            raise UserError(f"{path}: joints {J[parent]} and {J[j]} lie {1000 * length:.2g} mm apart in the "
                            "bind pose (are the skin's inverseBindMatrices missing?)")
        if parent == 0:     # the wrist's children: its frame need not point along them
            continue
        along = -(bind[parent, :3, :3].T @ bone)[2] / length
        if not along > np.cos(np.radians(45)):
            raise UserError(f"{path}: {J[j]} lies {np.degrees(np.arccos(np.clip(along, -1, 1))):.0f} degrees off "
                            f"{J[parent]}'s -Z (the WebXR bone direction): are joint names swapped?")
    at = {n: bind[J.index(n), :3, 3] for n in J}
    # A human hand: wrist to middle fingertip 10-30 cm (children to large adults); else the units
    # or the armature's scale are off, and no gesture could be placed with it.
    length = float(np.linalg.norm(at["middle-finger-tip"] - at["wrist"]))
    if not HAND_LENGTH[0] <= length <= HAND_LENGTH[1]:
        raise UserError(f"{path}: the hand is {100 * length:.3g} cm from wrist to middle fingertip, not a human "
                        f"hand's {100 * HAND_LENGTH[0]:.0f}-{100 * HAND_LENGTH[1]:.0f} cm (units not metres, or an "
                        "armature scale left unapplied?)")
    # The knuckles lie in the order index, middle, ring, pinky away from the thumb: fingers whose
    # names were swapped (whole chains, so every bone still points along its parent) do not.
    fingers = ("index", "middle", "ring", "pinky")
    away = [float(np.linalg.norm(at[f"{f}-finger-phalanx-proximal"] - at["thumb-phalanx-proximal"])) for f in fingers]
    if not all(a < b for a, b in zip(away, away[1:])):
        order = " ".join(f for _, f in sorted(zip(away, fingers)))
        raise UserError(f"{path}: the knuckles lie in the order {order} away from the thumb, not index middle "
                        "ring pinky: are the fingers' joint names swapped?")


def describe(asset: HandAsset) -> str:
    """A few lines on what was loaded: size, joints, units, the bind-pose hand."""
    lm = asset.landmarks
    length = np.linalg.norm(lm[LM.INDEX["middle_tip"]] - lm[LM.WRIST])
    lo, hi = asset.mesh.bounds
    return "\n".join([
        f"{asset.path}: rigged hand, {len(asset.mesh.vertices)} vertices, {len(asset.mesh.faces)} triangles, "
        f"{len(asset.joint_names)} WebXR joints",
        f"  wrist to middle fingertip {100 * length:.1f} cm (bind pose); mesh box {np.round(hi - lo, 3).tolist()} m",
        f"  the file's node pose is the bind pose to {np.abs(asset.rest - asset.bind).max():.1e} (max matrix difference)"])


# --- the asset as an articulated hand in our hand frame ------------------------------------------

# Our body for each WebXR joint (the built-in hand's names), its joints, and its landmark.
_FINGER_BODIES = {"metacarpal": ("m", (), None), "phalanx-proximal": ("0", ("mcp_flex", "mcp_abd"), 0),
                  "phalanx-intermediate": ("1", ("pip",), 1), "phalanx-distal": ("2", ("dip",), 2)}
_THUMB_BODIES = {"metacarpal": ("0", ("cmc_flex", "cmc_abd"), 0), "phalanx-proximal": ("1", ("mcp",), 1),
                 "phalanx-distal": ("2", ("ip",), 2)}


@dataclass
class AssetBone:
    body: str                      # our body name without the side, e.g. "index_1"
    parent: str                    # "hand" for the wrist's children
    joint: int                     # index into WEBXR_JOINTS
    pos: np.ndarray                # body origin in the hand frame at the bind pose
    R: np.ndarray                  # body axes (x along the bone, z out of the back) in the hand frame
    joints: tuple[str, ...]        # our joint names on this body
    landmark: int | None           # our landmark at the body origin
    tip: tuple[int, np.ndarray] | None = None   # (landmark, hand-frame position) of a fingertip
    length: float = 0.0            # to the next joint along the finger (for bounding capsules)


@dataclass
class AssetSkeleton:
    """A right hand in our hand frame: x toward the fingers, y toward the thumb, z out of the back."""

    bones: list[AssetBone]
    vertices: np.ndarray           # (V, 3) bind-pose mesh in the hand frame, seams welded (`weld_seams`)
    faces: np.ndarray              # (T, 3), outward
    weights: np.ndarray            # (V, 25) in WEBXR_JOINTS order
    wrist_R: np.ndarray            # the wrist joint's body axes in the hand frame (identity)


def _body_axes(T: np.ndarray) -> np.ndarray:
    """WebXR joint frame (−Z along the bone, +Y out of the back) to our body axes."""
    x, z = -T[:3, 2], T[:3, 1]
    return np.stack([x, np.cross(z, x), z], axis=1)


def weld_seams(vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray, tol: float = 1e-6
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One vertex per position: a glTF mesh repeats a vertex wherever its UVs or normals are split
    (201 of the WebXR hand's 1360). A MuJoCo skin computes each vertex's normal from its own
    faces and inflates along it (`skin_inflate`, the finger-width variation), so the copies of a
    seam vertex part and the seam opens into a dotted crack of background. Copies on the same
    point of a `tol` grid (the file's units, metres in glTF; a file's copies are bit-identical)
    become one, with the mean of their skin weights; faces that collapse are dropped."""
    key = np.round(vertices / tol).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    w = np.zeros((len(first), weights.shape[1]))
    np.add.at(w, inverse, weights)
    w /= w.sum(axis=1, keepdims=True)
    f = inverse[faces]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    return vertices[first], f.astype(np.int32), w.astype(np.float32)


def asset_skeleton(asset: HandAsset) -> AssetSkeleton:
    """The asset's joints as our body tree, and its mesh, in our (right) hand frame.

    The hand frame is the wrist joint's; a left-hand asset is mirrored into a right one (the
    other side is made by mirroring again, as for the built-in hand).
    """
    J = LM.WEBXR_JOINTS
    W = asset.bind[0]
    to_hand = np.linalg.inv(np.block([[_body_axes(W), W[:3, 3:4]], [np.zeros((1, 3)), np.ones((1, 1))]]))
    bind = np.einsum("ij,njk->nik", to_hand, asset.bind)
    verts, faces, weights = weld_seams(np.asarray(asset.mesh.vertices), np.asarray(asset.mesh.faces), asset.weights)
    verts = verts @ to_hand[:3, :3].T + to_hand[:3, 3]
    if bind[J.index("thumb-metacarpal"), 1, 3] < 0:  # thumb on -y: a left hand; mirror it
        # Points and the joint frames' bone (Z) and back (Y) axes mirror with M; X = Y x Z then
        # turns the other way (M Y x M Z = -M X), so each frame stays a rotation. (M bind M kept
        # rotations too, by flipping Y: every joint then bent toward the back of the hand.)
        M = np.diag([1.0, -1.0, 1.0, 1.0])
        bind = np.einsum("ij,njk,kl->nil", M, bind, np.diag([-1.0, 1.0, 1.0, 1.0]))
        verts = verts * [1, -1, 1]
        faces = faces[:, ::-1].copy()
    # Outward faces: positive signed volume.
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    if np.einsum("ij,ij->i", v0, np.cross(v1, v2)).sum() < 0:
        faces = faces[:, ::-1].copy()
    bones = []
    for finger in ("thumb", "index", "middle", "ring", "pinky"):
        table = _THUMB_BODIES if finger == "thumb" else _FINGER_BODIES
        prefix = "thumb" if finger == "thumb" else f"{finger}-finger"
        parent = "hand"
        segments = list(table.items())
        for k, (joint_name, (suffix, joints, lm_k)) in enumerate(segments):
            j = J.index(f"{prefix}-{joint_name}")
            nxt = J.index(f"{prefix}-{segments[k + 1][0]}") if k + 1 < len(segments) else J.index(f"{prefix}-tip")
            body = f"{finger}_{suffix}"
            landmark = LM.FINGERS[finger][lm_k] if lm_k is not None else None
            tip = (LM.FINGERS[finger][3], bind[nxt, :3, 3].copy()) if k + 1 == len(segments) else None
            bones.append(AssetBone(body, parent, j, bind[j, :3, 3].copy(), _body_axes(bind[j]), joints, landmark,
                                   tip, float(np.linalg.norm(bind[nxt, :3, 3] - bind[j, :3, 3]))))
            parent = body
    return AssetSkeleton(bones, verts, faces, weights, np.eye(3))
