"""The `tabletop` detector: candidate objects from RGB-D alone, no learned weights.

1. The table plane is fitted to the back-projected depth by RANSAC (geometry.estimate_table_plane),
   with thresholds relative to the depth, so relative (uint8) depth works like metres.
2. What stands above it (and not too far above) is the foreground; depth holes are simply not in it.
3. The foreground is split into objects (`_segment`): depth steps, concave creases and colour
   edges cut it into fragments, fragments whose border shows no geometric evidence are merged
   again. A cup on a plate or a can in a bowl meets its support in a concave crease, so it is
   its own candidate (the paper's "Select Jelly" points at cups on plates).
4. Each part is kept if it is big enough, not too big, stands over the table and is not cut by
   the image border or by the wedge of missing depth some sensors leave (`_candidate`); it gets
   a box, a mask, a score and a label: a colour word and "plate" (role place) for flat wide
   things, "object" otherwise.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dataengine.errors import SceneError
from dataengine.geometry import backproject_pixels, estimate_table_plane, project
from schemas.scene import OBJECT, PALETTE, PLACE, Candidate, Scene


@dataclass(frozen=True)
class TabletopConfig:
    """Thresholds of the `tabletop` detector.

    Lengths are fractions of the camera's height above the table (the plane offset d), depth
    steps fractions of the depth itself, so metric and relative (uint8) depth behave the same.
    """

    work_size: int = 640            # long image side the segmentation runs at (pixels)
    min_table: float = 0.15         # share of the depth the table plane must fit
    min_height: float = 0.008       # above the table, x d: lower is table (noise, texture)
    noise_factor: float = 4.0       # ... or this many robust sigmas of the table's own depth noise
    max_height: float = 0.7         # x d: higher is not on the table (walls, people)
    depth_step: float = 0.02        # neighbours further apart in depth than this x depth: an edge
    smooth_px: int = 5              # box filter on the points before normals (work-size pixels)
    crease_step_px: int = 3         # baseline of the concavity test
    crease_deg: float = 35.0        # normals turning toward each other by more: a concave crease
    weak_crease_deg: float = 25.0   # ... by more than this: weak evidence (see _segment)
    weak_step: float = 0.006        # x depth: a smaller isolated jump is no evidence
    jump_px: int = 2                # baseline of the isolated-jump test
    jump_ratio: float = 2.0         # the jump against the change just before and after it
    colour_edge: tuple[int, int] = (30, 80)  # Canny thresholds on the Lab image
    merge_evidence: float = 0.3     # fragments merge when less of their border is evidence
    absorb_pixels: int = 300        # work-size pixels: smaller fragments merge more readily
    min_pixels: int = 40            # work-size pixels of the smallest object
    min_extent: float = 0.03        # x its depth: largest 3D dimension of the smallest object
    max_extent: float = 0.8         # x d: footprint of the largest object
    max_area: float = 0.3           # of the image: larger is background
    min_support: float = 0.5        # share of the footprint that must lie over the table
    min_patch: float = 0.02         # of the image: a smaller patch of table is not part of it
    max_border: float = 0.1         # share of the outline on the image border or the void
    flat_ratio: float = 0.2         # height / footprint width below this: a plate (a place)
    grow_px: int = 4                # edge pixels are given back to the object beside them
    hill_height: float = 0.05       # x d: parts with two hills higher than this are two objects
    hill_pixels: int = 150          # work-size pixels of a hill that counts


class _View:
    """The scene at the working size: colour, depth, points, heights over the table plane."""

    def __init__(self, scene: Scene, cfg: TabletopConfig):
        H, W = scene.depth.shape
        s = min(1.0, cfg.work_size / max(H, W))
        self.size = (max(1, round(W * s)), max(1, round(H * s)))
        self.K = scene.intrinsics.scaled(self.size[0] / W, self.size[1] / H)
        self.rgb = cv2.resize(scene.rgb, self.size, interpolation=cv2.INTER_AREA)
        # Nearest, not linear: averaging across a hole or an occluding edge invents depth.
        self.depth = cv2.resize(scene.depth, self.size, interpolation=cv2.INTER_NEAREST)
        self.valid = self.depth > 0
        if self.valid.sum() < 50:
            raise SceneError("depth is missing almost everywhere")
        try:
            self.normal, self.offset = estimate_table_plane(self.depth, self.K)
        except ValueError as e:
            raise SceneError(f"no table plane found ({e})") from None
        vs, us = np.mgrid[0:self.size[1], 0:self.size[0]]
        self.points = backproject_pixels(us, vs, self.depth, self.K)
        self.height = np.where(self.valid, self.points @ self.normal + self.offset, np.nan)


def tabletop(scene: Scene, config: TabletopConfig = TabletopConfig()) -> list[Candidate]:
    """Objects standing on the table, each with a box, a mask, a score and a colour label.

    Raises SceneError (one line; the caller names the scene) when there is no depth, no plane,
    or nothing on it.
    """
    cfg = config
    view = _View(scene, cfg)
    d = view.offset
    band = max(cfg.min_height * d, cfg.noise_factor * _table_sigma(view.height, cfg.min_height * d))
    share = float(np.mean(np.abs(view.height[view.valid]) <= band))
    if share < cfg.min_table:
        raise SceneError(f"no table plane found (the best plane fits only "
                         f"{share:.0%} of the depth)")
    above = (view.height > band) & (view.height < cfg.max_height * d)  # NaN (no depth) is neither
    if not above.any():
        raise SceneError("nothing stands above the table plane")
    table = _table_region(view, band, cfg.min_patch)
    void = _void(view.valid)
    labels = _segment(view, above, cfg)
    candidates = []
    for i in range(1, labels.max() + 1):
        part = labels == i
        cand = _candidate(view, part, table, void, cfg)
        if cand is not None:
            candidates.append(cand)
    if not candidates:
        raise SceneError("no object found above the table plane")
    return [_full_size(c, scene, view, band) for c in candidates]


def _table_sigma(height: np.ndarray, band: float) -> float:
    """Robust spread of the table's own depth noise (MAD of the heights near zero)."""
    near = height[np.abs(height) < 2 * band]
    return 1.4826 * float(np.median(np.abs(near))) if near.size else 0.0


def _table_region(view: _View, band: float, min_patch: float) -> np.ndarray:
    """The image region of the table: convex hull of the patches of plane inliers that hold at
    least `min_patch` of the image (objects in a row can cut the table in two).

    The hull, not the inliers: objects hide the table under them, and their footprints must fall
    inside it.
    """
    inliers = (np.abs(view.height) <= band).astype(np.uint8)
    inliers = cv2.morphologyEx(inliers, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, cc, stats, _ = cv2.connectedComponentsWithStats(inliers, connectivity=8)
    big = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] >= min_patch * inliers.size)
    ys, xs = np.nonzero(np.isin(cc, big[big > 0]))
    region = np.zeros_like(inliers)
    if len(xs):
        cv2.fillConvexPoly(region, cv2.convexHull(np.stack([xs, ys], 1).astype(np.int32)), 1)
    return region.astype(bool)


def _void(valid: np.ndarray) -> np.ndarray:
    """The missing depth between the image border and the first valid pixel of each row and
    column: the wedge some depth cameras leave where projector and sensor do not overlap.
    An object touching these is probably cut by them. Holes elsewhere (the shadow beside a tall
    object) are not void: they do not cut what is in front of them."""
    void = np.zeros(valid.shape, bool)
    for axis in (0, 1):
        seen = np.maximum.accumulate(valid, axis=axis)
        seen_back = np.flip(np.maximum.accumulate(np.flip(valid, axis), axis=axis), axis)
        void |= ~seen | ~seen_back
    return void


def _segment(view: _View, above: np.ndarray, cfg: TabletopConfig) -> np.ndarray:
    """Label image of the objects standing on the table.

    1. Cut `above` along strong evidence of two objects (a depth step, a concave crease) and
       along colour edges, into fragments (image-space connected components).
    2. Merge neighbouring fragments whose shared border shows little geometric evidence: there
       the colour edge is print on one surface. Where it coincides with weak evidence (a small
       isolated depth jump, a shallow concave crease) it is the outline of a touching object.
    3. Give the cut pixels back to the part beside them at a similar depth.
    """
    normals = _normals(view, cfg)
    strong = _depth_edges(view.depth, cfg.depth_step) | _creases(view, above, normals, cfg.crease_step_px,
                                                                 cfg.crease_deg)
    weak = _depth_jumps(view.depth, above, cfg) | _creases(view, above, normals, cfg.crease_step_px,
                                                           cfg.weak_crease_deg)
    colour = _colour_edges(view.rgb, cfg)
    _, frag = cv2.connectedComponents((above & ~strong & ~colour).astype(np.uint8), connectivity=4)
    frag = _grow(frag, above & ~strong, view.depth, cfg.depth_step, cfg.grow_px)
    frag = _merge(frag, weak, cfg)
    return _split_hills(view, _grow(frag, above, view.depth, cfg.depth_step, cfg.grow_px), strong, cfg)


def _split_hills(view: _View, labels: np.ndarray, strong: np.ndarray, cfg: TabletopConfig) -> np.ndarray:
    """Split parts that rise as two or more hills: objects that touch only near the table (a
    box and the drill lying against it, a can standing in a bowl, whose rim is a hill of its own)
    are apart `hill_height` above it (and across the strong edges). Each hill then takes the
    part's pixels down its own slopes (`_flood`), so the border between them is the saddle."""
    out = labels.copy()
    top = cfg.hill_height * view.offset
    next_label = int(labels.max()) + 1
    for i in range(1, int(labels.max()) + 1):
        part = labels == i
        ys, xs = np.nonzero(part)
        if len(xs) < 2 * cfg.hill_pixels:
            continue
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        crop = part[y0:y1, x0:x1]
        height = view.height[y0:y1, x0:x1]
        high = crop & (height > top) & ~strong[y0:y1, x0:x1]
        n, hills, stats, _ = cv2.connectedComponentsWithStats(high.astype(np.uint8), connectivity=4)
        # A hill must rise well above the level: the rim of a plate just over it is no hill.
        big = [k for k in range(1, n) if stats[k, cv2.CC_STAT_AREA] >= cfg.hill_pixels
               and np.percentile(height[hills == k], 98) > 1.5 * top]
        if len(big) < 2:
            continue
        seeds = np.zeros(crop.shape, np.int32)
        for j, k in enumerate(big):
            seeds[hills == k] = 1 + j
        flooded = _flood(seeds, crop, np.nan_to_num(height, nan=0.0), top)
        region = out[y0:y1, x0:x1]
        for j in range(2, len(big) + 1):
            region[crop & (flooded == j)] = next_label
            next_label += 1
    return out


def _flood(seeds: np.ndarray, mask: np.ndarray, height: np.ndarray, top: float, levels: int = 8
           ) -> np.ndarray:
    """Watershed by immersion, in reverse: the hills grow down the slopes of `height` level by
    level, each over the pixels of `mask` it reaches first, so two hills meet at the saddle."""
    labels = seeds.copy()
    kernel = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)
    for level in [*np.linspace(top, 0, levels), -np.inf]:
        free = mask & (height > level)
        while True:
            grown = False
            for j in range(1, int(seeds.max()) + 1):
                reach = cv2.dilate((labels == j).astype(np.uint8), kernel).astype(bool) & free & (labels == 0)
                if reach.any():
                    labels[reach] = j
                    grown = True
            if not grown:
                break
    return labels


def _depth_edges(depth: np.ndarray, step: float) -> np.ndarray:
    """Pixels whose right or lower neighbour is further than `step` x depth away; the farther
    pixel of each pair is marked, so the nearer object keeps its outline."""
    edges = np.zeros(depth.shape, bool)
    for axis in (0, 1):
        a = depth
        b = np.roll(depth, -1, axis=axis)
        jump = (a > 0) & (b > 0) & (np.abs(a - b) > step * np.minimum(a, b))
        if axis == 0:
            jump[-1, :] = False
        else:
            jump[:, -1] = False
        edges |= jump & (a > b)
        edges |= np.roll(jump & (b >= a), 1, axis=axis)
    return edges


def _depth_jumps(depth: np.ndarray, above: np.ndarray, cfg: TabletopConfig) -> np.ndarray:
    """Small depth discontinuities that filtered sensors smear over a few pixels: the change
    over k pixels is larger than `weak_step` x depth and `jump_ratio` times the change over the
    k pixels before and after it. A surface seen at a grazing angle changes fast but evenly, so
    it is no jump; nor is the few-pixel rim of a plate, whose far side is the table, not an
    object (all four samples must stand above the table)."""
    k = cfg.jump_px
    z = np.where(above, depth, 0).astype(np.float32)
    out = np.zeros(z.shape, bool)
    for axis in (0, 1):
        before, at, after, further = (np.roll(z, s, axis=axis) for s in (k, 0, -k, -2 * k))
        jump = np.abs(after - at)
        trend = np.maximum(np.abs(at - before), np.abs(further - after))
        hit = (jump > cfg.weak_step * at) & (jump > cfg.jump_ratio * trend)
        hit &= (before > 0) & (at > 0) & (after > 0) & (further > 0)
        for j in range(k + 1):
            out |= np.roll(hit, j, axis=axis)
    out[:2 * k] = out[-2 * k:] = out[:, :2 * k] = out[:, -2 * k:] = False
    return out


def _colour_edges(rgb: np.ndarray, cfg: TabletopConfig) -> np.ndarray:
    """Canny edges of the smoothed image in CIE Lab (gradients there follow perceived colour)."""
    lab = cv2.cvtColor(cv2.GaussianBlur(rgb, (5, 5), 0), cv2.COLOR_RGB2Lab)
    return cv2.Canny(lab, cfg.colour_edge[0], cfg.colour_edge[1], L2gradient=True) > 0


def _merge(frag: np.ndarray, weak: np.ndarray, cfg: TabletopConfig) -> np.ndarray:
    """Union of neighbouring fragments whose shared border is weak evidence on less than
    `merge_evidence` of its length, or less than twice that when one of them is smaller than
    `absorb_pixels` (a piece of print, a handle, a highlight); returns consecutive labels."""
    codes, flags = [], []
    n = int(frag.max()) + 1
    for a, b, wa, wb in ((frag[:, :-1], frag[:, 1:], weak[:, :-1], weak[:, 1:]),
                         (frag[:-1], frag[1:], weak[:-1], weak[1:])):
        pair = (a != b) & (a > 0) & (b > 0)
        lo, hi = np.minimum(a[pair], b[pair]), np.maximum(a[pair], b[pair])
        codes.append(lo.astype(np.int64) * n + hi)
        flags.append(wa[pair] | wb[pair])
    codes, flags = np.concatenate(codes), np.concatenate(flags)
    parent = np.arange(n)

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    if codes.size:
        pairs, inverse, length = np.unique(codes, return_inverse=True, return_counts=True)
        share = np.bincount(inverse, weights=flags) / length
        size = np.bincount(frag.ravel(), minlength=n)
        small = np.minimum(size[pairs // n], size[pairs % n]) < cfg.absorb_pixels
        limit = np.where(small, 2 * cfg.merge_evidence, cfg.merge_evidence)
        for code in pairs[share < limit]:
            ra, rb = root(int(code // n)), root(int(code % n))
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([root(i) for i in range(n)])
    _, merged = np.unique(roots[frag], return_inverse=True)
    return merged.reshape(frag.shape).astype(np.int32)


def _normals(view: _View, cfg: TabletopConfig) -> np.ndarray:
    """Unit surface normals (toward the camera) of the box-filtered points; 0 where unknown."""
    k = (cfg.smooth_px, cfg.smooth_px)
    weight = cv2.boxFilter(view.valid.astype(np.float32), -1, k, normalize=False)
    pts = np.where(view.valid[..., None], view.points, 0).astype(np.float32)
    smooth = cv2.boxFilter(pts, -1, k, normalize=False) / np.maximum(weight, 1)[..., None]
    dx = np.zeros_like(smooth)
    dy = np.zeros_like(smooth)
    dx[:, 1:-1] = smooth[:, 2:] - smooth[:, :-2]
    dy[1:-1] = smooth[2:] - smooth[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(norm > 0, n / np.maximum(norm, 1e-12), 0)
    n *= np.where((n * smooth).sum(-1, keepdims=True) > 0, -1, 1)  # toward the camera
    n[weight < 0.5 * k[0] * k[1]] = 0
    return n


def _creases(view: _View, above: np.ndarray, n: np.ndarray, s: int, degrees: float) -> np.ndarray:
    """Concave creases: where two surfaces meet in a valley, as a cup's wall meets the plate it
    stands on (LCCP's convexity test, Stein et al. 2014): the normals of points s pixels apart
    turn toward each other by more than `degrees`. Convex edges (a box's faces) are kept whole."""
    p = view.points
    cos = np.cos(np.radians(degrees))
    out = np.zeros(above.shape, bool)
    for axis in (0, 1):
        n2 = np.roll(n, -s, axis=axis)
        p2 = np.roll(p, -s, axis=axis)
        turn = (n * n2).sum(-1) < cos
        concave = ((n - n2) * (p - p2)).sum(-1) < 0
        known = (np.abs(n).sum(-1) > 0) & (np.abs(n2).sum(-1) > 0)
        hit = turn & concave & known & above & np.roll(above, -s, axis=axis)
        if axis == 0:
            hit[-s:] = False
        else:
            hit[:, -s:] = False
        for k in range(1, s):  # the pixels between the pair
            out |= np.roll(hit, k, axis=axis)
    return cv2.dilate(out.astype(np.uint8), np.ones((2, 2), np.uint8)).astype(bool)


def _grow(labels: np.ndarray, above: np.ndarray, depth: np.ndarray, step: float, iters: int
          ) -> np.ndarray:
    """Give unlabelled `above` pixels to a labelled 4-neighbour at a similar depth, `iters` times."""
    labels = labels.copy()
    for _ in range(iters):
        todo = above & (labels == 0)
        if not todo.any():
            break
        for axis, shift in ((0, 1), (0, -1), (1, 1), (1, -1)):
            lab = np.roll(labels, shift, axis=axis)
            dep = np.roll(depth, shift, axis=axis)
            ok = todo & (lab > 0) & (np.abs(dep - depth) <= step * depth)
            labels[ok] = lab[ok]
            todo &= ~ok
    return labels


def _candidate(view: _View, part: np.ndarray, table: np.ndarray, void: np.ndarray,
               cfg: TabletopConfig) -> Candidate | None:
    """One part as a candidate, or None when it is too small, too large, off the table or cut."""
    area = int(part.sum())
    h, w = part.shape
    if area < cfg.min_pixels or area > cfg.max_area * h * w:
        return None
    d = view.offset
    pts = view.points[part]
    hts = view.height[part]
    foot = pts - hts[:, None] * view.normal  # dropped onto the table plane
    centred = foot - foot.mean(0)
    _, _, vt = np.linalg.svd(centred[:: max(1, len(centred) // 2000)], full_matrices=False)
    along = centred @ vt[:2].T
    lo, hi = np.percentile(along, [2, 98], axis=0)
    width = float((hi - lo).max())
    tall = float(np.percentile(hts, 98))
    if max(width, tall) < cfg.min_extent * float(np.median(pts[:, 2])) or width > cfg.max_extent * d:
        return None
    uv = np.round(project(foot, view.K)).clip(-1, max(h, w)).astype(np.int64)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    support = float(np.mean(inside & table[np.clip(uv[:, 1], 0, h - 1), np.clip(uv[:, 0], 0, w - 1)]))
    if support < cfg.min_support:
        return None
    border = _border_share(part, void)
    if border > cfg.max_border:
        return None
    flat = tall < cfg.flat_ratio * width
    colour = colour_name(view.rgb[part])
    label, role = (f"{colour} plate", PLACE) if flat else (f"{colour} object", OBJECT)
    # How sure: all of it over the table, none of it at the void, and clearly above the table.
    score = support * (1 - border) * min(1.0, float(np.median(hts)) / (4 * cfg.min_height * d))
    return Candidate.from_mask(label, part, role, round(float(np.clip(score, 0.01, 1.0)), 4))


def _border_share(part: np.ndarray, void: np.ndarray) -> float:
    """Share of the part's outline (just outside its outer contour, so holes in it do not
    count) that is void; the image is padded with void, so the image border counts too."""
    padded = np.pad(part, 1).astype(np.uint8)
    contours, _ = cv2.findContours(padded, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = cv2.drawContours(np.zeros_like(padded), contours, -1, 1, -1)
    outline = cv2.dilate(filled, np.ones((3, 3), np.uint8)).astype(bool) & ~filled.astype(bool)
    return float(np.mean(np.pad(void, 1, constant_values=True)[outline]))


def _full_size(cand: Candidate, scene: Scene, view: _View, band: float) -> Candidate:
    """The candidate at the scene's own resolution: the label image scaled up, kept to the pixels
    that stand above the table there (so the box is tight at full resolution)."""
    H, W = scene.depth.shape
    if (W, H) == view.size:
        return cand
    mask = cv2.resize(cand.mask.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST).astype(bool)
    ys, xs = np.nonzero(mask)
    z = scene.depth[ys, xs]
    keep = (z > 0) & (backproject_pixels(xs, ys, z, scene.intrinsics) @ view.normal + view.offset > band)
    if keep.sum() >= 0.5 * len(xs):  # else the upscaled mask, rather than a few pixels of it
        mask = np.zeros((H, W), bool)
        mask[ys[keep], xs[keep]] = True
    return Candidate.from_mask(cand.label, mask, cand.role, cand.score)


def colour_name(pixels: np.ndarray) -> str:
    """The palette word for an object's colour, from the median CIE Lab colour of its brighter
    half (the lit faces).

    Shading changes lightness far more than hue, so a colourful object is named by the nearest
    hue among the colourful words (lightness only tells orange from brown, red from pink), and a
    nearly grey one (chroma below 12) by its lightness alone: white, gray or black. On the sim's
    ground-truth masks this names 96 % of the objects as the sim does.
    """
    px = pixels.reshape(-1, 3).astype(np.float32)
    lum = px @ np.array([0.299, 0.587, 0.114], np.float32)
    rgb = np.median(px[lum >= np.median(lum)], axis=0) / 255.0
    L, a, b = _lab(rgb[None])[0]
    chroma = np.hypot(a, b)
    if chroma < _GREY_CHROMA:
        return "white" if L > 70 else ("black" if L < 18 else "gray")
    names, ref = _palette_lab()
    ref_chroma = np.hypot(ref[:, 1], ref[:, 2])
    cos = (ref[:, 1] * a + ref[:, 2] * b) / np.maximum(ref_chroma * chroma, 1e-9)
    distance = np.degrees(np.arccos(np.clip(cos, -1, 1))) + 0.4 * np.abs(ref[:, 0] - L)
    distance[ref_chroma < _GREY_CHROMA] = np.inf
    return names[int(np.argmin(distance))]


_GREY_CHROMA = 12.0


def _lab(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.asarray(rgb, np.float32).reshape(1, -1, 3), cv2.COLOR_RGB2Lab)[0]


def _palette_lab() -> tuple[list[str], np.ndarray]:
    return [name for name, _ in PALETTE], _lab(np.array([c for _, c in PALETTE]))
