"""A smooth skinned surface for the articulated hand, built from its own primitives.

MediaPipe does not see a hand made of capsules, but does see a smooth skinned mesh: the surface
shape matters most. So the hand's capsules and ellipsoids are blended into one implicit surface
(a smooth union of their signed distance fields, which rounds knuckles and webs the fingers like
skin), meshed by marching cubes (scikit-image) at the pointing pose, and bound to the same bodies
as a MuJoCo skin: MuJoCo then moves the surface with the joints (linear blend skinning) and the
landmark sites stay exactly where they were.

The bind pose is the default pointing pose, so a sample's pose is a small deviation from it and
blend skinning stays faithful. Each finger is meshed on its own and the palm (with wrist and
forearm) on its own: curled fingers touch each other and the thumb rests on the middle finger, and
one fused surface would tear into webs when a sample moves them apart. Each vertex follows the body
of its nearest primitive, blended with that body's parent or child near a joint.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

# Smooth-union radius: how much the primitives melt into each other (metres).
BLEND = 0.0045
# Weight falloff with extra distance to a neighbouring bone's primitive (metres).
WEIGHT_FALLOFF = 0.003
VOXEL = 0.0022


@dataclass
class Skin:
    """A mesh in the hand frame at the bind pose, and per-bone vertex weights."""

    vertices: np.ndarray        # (V, 3) float64, hand frame
    faces: np.ndarray           # (T, 3) int32, outward (counter-clockwise seen from outside)
    bones: list[int]            # body ids
    bind_pos: np.ndarray        # (B, 3) bone positions at the bind pose (hand frame)
    bind_quat: np.ndarray       # (B, 4)
    weights: list[tuple[np.ndarray, np.ndarray]]   # per bone: (vertex ids, weights)


def _capsule_sdf(p: np.ndarray, a: np.ndarray, b: np.ndarray, r: float) -> np.ndarray:
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(ab @ ab, 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1) - r


def _ellipsoid_sdf(p: np.ndarray, c: np.ndarray, R: np.ndarray, axes: np.ndarray) -> np.ndarray:
    q = (p - c) @ R  # into the ellipsoid's frame
    k0 = np.linalg.norm(q / axes, axis=1)
    k1 = np.linalg.norm(q / (axes * axes), axis=1)
    return np.where(k1 > 0, k0 * (k0 - 1.0) / np.maximum(k1, 1e-12), -axes.min())


def _smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum: the union of two surfaces with a fillet of radius ~k."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def primitive_sdfs(model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray):
    """One signed-distance function per geom, at the data's current pose, and its body id."""
    out = []
    for g in geoms:
        kind = model.geom_type[g]
        c = data.geom_xpos[g].copy()
        R = data.geom_xmat[g].reshape(3, 3).copy()
        size = model.geom_size[g].copy()
        if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
            a, b = c - R[:, 2] * size[1], c + R[:, 2] * size[1]
            fn = (lambda p, a=a, b=b, r=size[0]: _capsule_sdf(p, a, b, r))
            lo, hi = np.minimum(a, b) - size[0], np.maximum(a, b) + size[0]
        elif kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            fn = (lambda p, c=c, R=R, ax=size: _ellipsoid_sdf(p, c, R, ax))
            lo, hi = c - size.max(), c + size.max()
        else:
            continue
        out.append((fn, int(model.geom_bodyid[g]), lo, hi))
    return out


def build_skin(model: mujoco.MjModel, data: mujoco.MjData, parts: list[np.ndarray], voxel: float = VOXEL,
               target_reduction: float = 0.8) -> Skin:
    """One closed surface per part (a list of geom ids), at the current pose, weighted to the bodies."""
    meshes = [_mesh_part(model, data, geoms, voxel, target_reduction) for geoms in parts]
    offsets = np.cumsum([0] + [len(v) for v, _, _ in meshes])
    verts = np.concatenate([v for v, _, _ in meshes])
    faces = np.concatenate([f + o for (_, f, _), o in zip(meshes, offsets)])
    bodies = sorted({b for _, _, prims in meshes for _, b, _, _ in prims})
    parent = {b: int(model.body_parentid[b]) for b in bodies}
    w = np.zeros((len(verts), len(bodies)))
    for (v, _, prims), o in zip(meshes, offsets):
        # Distance from each vertex to each body's primitives in its own part (plus the palm
        # for a finger's base, through the parent link).
        dist = np.full((len(v), len(bodies)), np.inf)
        for fn, b, _, _ in prims:
            j = bodies.index(b)
            dist[:, j] = np.minimum(dist[:, j], fn(v))
        nearest = np.argmin(dist, axis=1)
        rows_all = np.arange(o, o + len(v))
        for j, b in enumerate(bodies):
            rows = nearest == j
            if not rows.any():
                continue
            chain = [k for k, c in enumerate(bodies) if c == b or parent.get(c) == b or parent[b] == c]
            d_chain = dist[np.ix_(rows, chain)]
            d_chain = np.where(np.isinf(d_chain), _parent_distance(model, data, prims, chain, bodies, v[rows]),
                               d_chain)
            w[np.ix_(rows_all[rows], chain)] = np.exp(-(d_chain - dist[rows, j][:, None]) / WEIGHT_FALLOFF)
    w[w < 0.03] = 0
    w /= w.sum(axis=1, keepdims=True)
    weights = []
    for j in range(len(bodies)):
        ids = np.nonzero(w[:, j])[0]
        weights.append((ids.astype(np.int32), w[ids, j].astype(np.float32)))
    return Skin(verts, faces, bodies, data.xpos[bodies].copy(), data.xquat[bodies].copy(), weights)


def _parent_distance(model, data, prims, chain, bodies, v) -> np.ndarray:
    """Distance to chain bodies that have no primitive in this part: from their body origin.

    A finger's base blends with the palm body; the palm's primitives are in another part, so the
    distance to the palm is taken to the knuckle (the finger body's origin) instead.
    """
    out = np.full((len(v), len(chain)), np.inf)
    present = {b for _, b, _, _ in prims}
    for k, j in enumerate(chain):
        b = bodies[j]
        if b in present:
            continue
        child = [c for c in present if int(model.body_parentid[c]) == b]
        if child:  # the joint where this part hangs from body b
            out[:, k] = np.linalg.norm(v - data.xpos[child[0]], axis=1) + 0.004
    return out


def _mesh_part(model, data, geoms, voxel, target_reduction):
    """Marching cubes over the smooth union of one part's primitives, decimated."""
    from skimage.measure import marching_cubes

    prims = primitive_sdfs(model, data, geoms)
    lo = np.min([p[2] for p in prims], axis=0) - 3 * voxel - BLEND
    hi = np.max([p[3] for p in prims], axis=0) + 3 * voxel + BLEND
    axes = [np.arange(lo[i], hi[i] + voxel, voxel) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    field = np.full(len(grid), 1.0)   # "far outside" until a primitive is near
    for fn, _, plo, phi in prims:
        near = np.all((grid >= plo - 2 * BLEND) & (grid <= phi + 2 * BLEND), axis=1)
        field[near] = _smooth_min(field[near], fn(grid[near]), BLEND)
    field = field.reshape(len(axes[0]), len(axes[1]), len(axes[2]))
    verts, faces, _, _ = marching_cubes(field, level=0.0, spacing=(voxel,) * 3)
    # Quadric decimation keeps the shape with a fifth of the triangles (render cost is per triangle).
    # Tried and not taken (2026-12-18): the palm part (palm, wrist, forearm: 8,634 of a hand's
    # 12,054 triangles) at 8 %. A bare region render about 15 % faster alone, and on 300 samples of
    # seed 33 MediaPipe's median error moved 7.89 -> 7.86 px, but on `make realism`'s seed 6
    # 7.87 -> 8.10 px (the same keyframes: 7.87 -> 8.07), past the 8 px goal.
    import fast_simplification
    verts, faces = fast_simplification.simplify(verts.astype(np.float32), faces.astype(np.int32), target_reduction)
    verts = verts.astype(np.float64) + lo
    faces = faces.astype(np.int32)
    # Outward orientation: the signed volume of a closed outward mesh is positive.
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    if np.einsum("ij,ij->i", v0, np.cross(v1, v2)).sum() < 0:
        faces = faces[:, ::-1].copy()
    return verts, faces, prims


def mirror_skin(skin: Skin, bone_map: dict[int, int]) -> Skin:
    """The same skin for the mirrored hand (y -> -y), bound to the mirrored bodies."""
    M = np.diag([1.0, -1.0, 1.0])
    quats = []
    for q in skin.bind_quat:
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, q)
        qm = np.zeros(4)
        mujoco.mju_mat2Quat(qm, (M @ R.reshape(3, 3) @ M).reshape(9))
        quats.append(qm)
    return Skin(skin.vertices * [1, -1, 1], skin.faces[:, ::-1].copy(), [bone_map[b] for b in skin.bones],
                skin.bind_pos * [1, -1, 1], np.array(quats), skin.weights)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit vertex normals, the area-weighted mean of the outward normals of their faces."""
    v0, v1, v2 = (vertices[faces[:, k]] for k in range(3))
    fn = np.cross(v1 - v0, v2 - v0)
    n = np.zeros_like(vertices, dtype=np.float64)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


# Where the skin turns from the back's colour to the palm's: on the sides of the fingers and the
# hand, eased over this band of the normal's palm-ward component.
PALM_EDGE = (0.0, 0.45)
FOREARM_PALM = 0.4   # the inner forearm is lighter too, less than the palm
PALM_TEXELS = 64     # the skin texture's width: the ramp from the back's colour to the palm's


def palm_side(skin: Skin) -> np.ndarray:
    """How much each vertex is palm skin, 0 (the back of the hand) to 1 (the palm and the fingers'
    pads), for the skin's texture coordinate. From the vertex normal against its main bone's +z
    (out of the back of the hand, of each phalanx and of the thumbnail) at the bind pose; behind
    the wrist (hand-frame x < 0) it eases to FOREARM_PALM over 4 cm."""
    n = vertex_normals(skin.vertices, skin.faces)
    w = np.zeros((len(skin.vertices), len(skin.bones)))
    for j, (ids, wt) in enumerate(skin.weights):
        w[ids, j] = wt
    back = np.zeros((len(skin.bones), 3))
    for j, q in enumerate(skin.bind_quat):
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, np.asarray(q, dtype=np.float64))
        back[j] = R.reshape(3, 3)[:, 2]
    palmward = -np.einsum("ij,ij->i", n, back[w.argmax(axis=1)])
    lo, hi = PALM_EDGE
    t = np.clip((palmward - lo) / (hi - lo), 0.0, 1.0)
    eased = t * t * (3 - 2 * t)
    return eased * np.interp(skin.vertices[:, 0], [-0.04, 0.0], [FOREARM_PALM, 1.0])


def skin_xml(skin: Skin, name: str, material: str, group: int, body_names: dict[int, str]) -> str:
    """The <skin> element for an MJCF <deformable> block; its texture coordinate u is
    `palm_side` (the material's texture runs from the back's colour to the palm's)."""
    f = lambda a: " ".join(f"{x:.6g}" for x in np.asarray(a).reshape(-1))  # noqa: E731
    bones = "\n".join(
        f'<bone body="{body_names[b]}" bindpos="{f(p)}" bindquat="{f(q)}" vertid="{" ".join(map(str, ids))}" '
        f'vertweight="{f(wt)}"/>'
        for b, p, q, (ids, wt) in zip(skin.bones, skin.bind_pos, skin.bind_quat, skin.weights) if len(ids))
    u = (0.5 + (PALM_TEXELS - 1) * palm_side(skin)) / PALM_TEXELS   # texel centres: no wrap at the ends
    uv = np.stack([u, np.full(len(skin.vertices), 0.5)], axis=1)
    return (f'<skin name="{name}" material="{material}" group="{group}" vertex="{f(skin.vertices)}" '
            f'texcoord="{f(uv)}" face="{" ".join(map(str, skin.faces.reshape(-1)))}">\n{bones}\n</skin>')


def wrist_section(vertices: np.ndarray, at: float = 0.0, width: float = 0.003) -> tuple[np.ndarray, np.ndarray]:
    """Centre (y, z) and semi-axes (y, z) of a hand mesh's cross-section near x = `at` (hand
    frame: x along the hand, the wrist joint at 0), from the vertices within `width` of it; the
    slice is kept at least 8 mm distal of the mesh's proximal end, where a cut end is partial."""
    x = vertices[:, 0]
    at = float(np.clip(at, x.min() + 0.008, x.max()))
    ring = vertices[np.abs(x - at) < width, 1:]
    lo, hi = ring.min(axis=0), ring.max(axis=0)
    return (lo + hi) / 2, (hi - lo) / 2


TUBE_AROUND = 32   # vertices around each ring of a forearm tube
TUBE_BLEND = 0.03  # metres behind a tube's start over which it passes from the hand bone to the forearm


def tube_hand_weight(x: np.ndarray, start: float, blend: float = TUBE_BLEND) -> np.ndarray:
    """The hand bone's share of a point at hand-frame x on a forearm tube from x = `start`:
    1 at the start and distal of it, 0 from `blend` metres behind it (the forearm bone)."""
    return np.clip(1 - (start - np.asarray(x)) / blend, 0.0, 1.0)


def forearm_tube(start: float, centre: np.ndarray, semi: np.ndarray, length: float, cover: float = 0.0,
                 far_centre=(0.0, -0.001), far_semi=(0.028, 0.024), widen: float = 0.15,
                 blend: float = TUBE_BLEND, around: int = TUBE_AROUND, step: float = 0.005
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A forearm for a hand mesh that ends at the wrist: an elliptic tube from x = `start`, where
    its section is the hand's own (`wrist_section`), widening to `far_semi` over `widen` metres and
    running to x = -`length`, closed there (it stays within 28.5 mm of the forearm capsules'
    axis, their radius plus the skin's 4 mm allowance in `HandModel.bounding_spheres`). Returns
    (vertices, faces outward, weight of the hand bone per vertex): 1 at the start, 0 from `blend`
    metres on (the forearm bone), so the wrist bends smoothly.

    Hand assets end at the wrist and our forearm capsule is round: where the two met, the capsule
    stood about 5 mm proud of the WebXR hand's 26 x 19 mm wrist, a step any camera sees."""
    xs = np.concatenate([np.arange(start, -length, -step), [-length]])
    t = np.clip((start - xs) / widen, 0.0, 1.0)[:, None]
    c = (1 - t) * np.asarray(centre) + t * np.asarray(far_centre)
    # Starting just inside the hand's surface, the tube swells past it over `cover` metres, so
    # the hand mesh's open end (often cut at a slant) lies inside the tube, not on it, then
    # settles back over 2 cm (inside the forearm capsules that bound it for region rendering).
    d = (start - xs) / max(cover, 1e-9)
    swell = np.where(d <= 1, 0.97 + 0.07 * np.clip(d, 0, 1), 1.04 - 0.04 * np.clip((d - 1) * cover / 0.02, 0, 1))
    swell = swell[:, None]
    s = swell * ((1 - t) * np.asarray(semi) + t * np.maximum(np.asarray(far_semi), semi))
    a = np.linspace(0.0, 2 * np.pi, around, endpoint=False)
    rings = np.stack([np.repeat(xs[:, None], around, 1),
                      c[:, :1] + s[:, :1] * np.cos(a), c[:, 1:] + s[:, 1:] * np.sin(a)], axis=-1)
    verts = np.concatenate([rings.reshape(-1, 3), [[-length - s[-1].min() / 2, *c[-1]]]])
    faces = []
    for i in range(len(xs) - 1):
        for j in range(around):
            p, q = i * around + j, i * around + (j + 1) % around
            faces += [(p, p + around, q), (q, p + around, q + around)]
    cap = len(verts) - 1
    last = (len(xs) - 1) * around
    faces += [(last + j, cap, last + (j + 1) % around) for j in range(around)]
    return verts, np.array(faces, np.int32), tube_hand_weight(verts[:, 0], start, blend)
