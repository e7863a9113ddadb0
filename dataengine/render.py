"""Offscreen MuJoCo rendering of the hand, only where the hand is, at the scene's own intrinsics.

A sub-window (x0, y0, w, h) of the real camera is itself a pinhole camera with the same focal
lengths and the principal point shifted by (x0, y0), so rendering a region gives exactly the
pixels a full-frame render would have there, at a fraction of the cost. Colour and depth come from
one `mjr_render` + `mjr_readPixels` into an offscreen buffer of the region's size.
"""
from __future__ import annotations

import gc
import os
import sys
import warnings
from dataclasses import dataclass

import mujoco
import numpy as np

from schemas.scene import Intrinsics

# Buffers grow in steps so a moving hand does not reallocate the framebuffer every frame.
_BUFFER_STEP = 64


@dataclass(frozen=True)
class Region:
    """A pixel window of the full image: columns x0..x0+w, rows y0..y0+h."""

    x0: int
    y0: int
    w: int
    h: int

    @property
    def slices(self) -> tuple[slice, slice]:
        return slice(self.y0, self.y0 + self.h), slice(self.x0, self.x0 + self.w)

    def aligned(self, align: int, width: int, height: int, grow: int = 0) -> "Region":
        """This region grown by `grow` pixels each side, corners moved out to multiples of
        `align`, clipped to a width x height image."""
        x0, y0 = max(self.x0 - grow, 0), max(self.y0 - grow, 0)
        x1, y1 = min(self.x0 + self.w + grow, width), min(self.y0 + self.h + grow, height)
        x0, y0 = x0 - x0 % align, y0 - y0 % align
        x1, y1 = min(width, x1 + (-x1) % align), min(height, y1 + (-y1) % align)
        return Region(x0, y0, x1 - x0, y1 - y0)

    def union(self, other: "Region | None") -> "Region":
        if other is None:
            return self
        x0, y0 = min(self.x0, other.x0), min(self.y0, other.y0)
        x1 = max(self.x0 + self.w, other.x0 + other.w)
        y1 = max(self.y0 + self.h, other.y0 + other.h)
        return Region(x0, y0, x1 - x0, y1 - y0)


def region_camera(K: Intrinsics, region: Region) -> Intrinsics:
    """The pinhole camera of a sub-window: same focal lengths, principal point moved."""
    return Intrinsics(K.fx, K.fy, K.cx - region.x0, K.cy - region.y0, region.w, region.h)


def hand_region(centres: np.ndarray, radii: np.ndarray, K: Intrinsics, margin: int = 4,
                align: int = 2) -> Region | None:
    """The image window that contains every bounding sphere's image, `margin` pixels round it,
    or None when none is in view.

    A sphere's image spans, in u, the pixels between the two planes through the camera centre
    that contain the v axis and touch it: X/Z = (xz ± r·sqrt(x² + z² - r²)) / (z² - r²) for a
    centre (x, y, z), and likewise in v. That is exact anywhere in the picture; the square of
    half-size f·r/(z - r) round the centre's pixel falls short off the axis (by up to 9 pixels
    near the edges of a 1280x720 picture). Corners are aligned to `align` pixels so 4:2:0 chroma
    planes can be updated in place.
    """
    W, H = K.width, K.height
    front = centres[:, 2] - radii > 1e-3
    if not np.any(front):
        return None
    (x, y, z), r = centres[front].T, radii[front]
    den = z * z - r * r
    su, sv = r * np.sqrt(x * x + den), r * np.sqrt(y * y + den)
    x0 = np.floor(K.cx + K.fx * np.min((x * z - su) / den)) - margin
    x1 = np.ceil(K.cx + K.fx * np.max((x * z + su) / den)) + margin
    y0 = np.floor(K.cy + K.fy * np.min((y * z - sv) / den)) - margin
    y1 = np.ceil(K.cy + K.fy * np.max((y * z + sv) / den)) + margin
    x0, y0 = max(0, int(x0)), max(0, int(y0))
    x1, y1 = min(W, int(x1)), min(H, int(y1))
    if x1 <= x0 or y1 <= y0:
        return None
    r = Region(x0, y0, x1 - x0, y1 - y0).aligned(align, W, H)
    return r if r.w >= align and r.h >= align else None


def gl_context(width: int = 1, height: int = 1):
    """A current offscreen OpenGL context of MuJoCo's backend (MUJOCO_GL), or UserError in one line:
    osmesa without its library, glfw without a display or an unknown value gave a traceback of
    40-68 lines, after the run had written its manifest."""
    from dataengine.errors import UserError
    backend = os.environ.get("MUJOCO_GL", "")
    try:
        with warnings.catch_warnings():   # glfw with no display warns four lines, then fails below
            warnings.simplefilter("ignore")
            gl = mujoco.GLContext(width, height)
            gl.make_current()
            # glfw with no display makes a "context" that fails only here, at MuJoCo's first GL call
            mujoco.MjrContext(mujoco.MjModel.from_xml_string("<mujoco/>"), mujoco.mjtFontScale.mjFONTSCALE_50).free()
    except Exception as e:   # RuntimeError, PyOpenGL's NullFunctionError, mujoco.FatalError, ...
        why = " ".join(str(e).split()) or type(e).__name__
        # The half-made context's __del__ fails too ("Exception ignored in ... GLContext.__del__"):
        # let it go now, quietly, with the frames that hold it.
        hook, sys.unraisablehook = sys.unraisablehook, lambda _: None
        try:
            e.__traceback__ = None
            del e
            gc.collect()
        finally:
            sys.unraisablehook = hook
        raise UserError(f"cannot make an offscreen OpenGL context with MUJOCO_GL={backend!r} ({why[:200]}); "
                        "MUJOCO_GL=egl renders without a display (Debian/Ubuntu: apt-get install libegl1 "
                        "libgl1-mesa-dri)") from None
    return gl


class RegionRenderer:
    """Renders one camera of a MuJoCo model into arbitrary windows of a virtual image.

    The model's camera `camera` is reconfigured per render so that it is the sub-window of the
    full camera K. World coordinates must be the OpenCV camera frame (see `hand.hand_mjcf`).
    """

    def __init__(self, model: mujoco.MjModel, camera: int = 0, max_geom: int = 400):
        self.model = model
        self.camera = camera
        self._gl = gl_context(_BUFFER_STEP, _BUFFER_STEP)
        model.vis.global_.offwidth = _BUFFER_STEP
        model.vis.global_.offheight = _BUFFER_STEP
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_50)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._buffer = (_BUFFER_STEP, _BUFFER_STEP)
        self._scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self.option = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = camera
        self._perturb = mujoco.MjvPerturb()
        extent = model.stat.extent
        self._znear = np.float64(np.float32(model.vis.map.znear * extent))
        self._zfar = np.float64(np.float32(model.vis.map.zfar * extent))
        self._textures = model.tex_data.copy()   # as the context uploaded them
        for t in range(model.ntex):
            self._sample_nearest(t)

    def set_groups(self, geom_groups: tuple[int, ...], skin_groups: tuple[int, ...] = ()) -> None:
        """Only geoms and skins in these groups are drawn."""
        self.option.geomgroup[:] = 0
        self.option.skingroup[:] = 0
        for g in geom_groups:
            self.option.geomgroup[g] = 1
        for g in skin_groups:
            self.option.skingroup[g] = 1

    def _ensure_buffer(self, w: int, h: int) -> None:
        bw, bh = self._buffer
        if w <= bw and h <= bh:
            return
        bw = max(bw, -(-w // _BUFFER_STEP) * _BUFFER_STEP)
        bh = max(bh, -(-h // _BUFFER_STEP) * _BUFFER_STEP)
        self._gl.make_current()
        mujoco.mjr_resizeOffscreen(bw, bh, self._ctx)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._buffer = (bw, bh)

    def _set_camera(self, K: Intrinsics) -> None:
        # With the sensor size equal to the resolution in pixels, MuJoCo's focal and principal
        # "lengths" are pixels. Its principal offset is measured from the sensor centre in
        # OpenGL's pixel-edge convention and opposite in sign to OpenCV's (cx, cy) (tested).
        m, c = self.model, self.camera
        m.cam_resolution[c] = (K.width, K.height)
        m.cam_sensorsize[c] = (K.width, K.height)
        m.cam_intrinsic[c] = (K.fx, K.fy, K.width / 2 - (K.cx + 0.5), K.height / 2 - (K.cy + 0.5))

    def render(self, data: mujoco.MjData, K: Intrinsics, region: Region | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """RGB (h×w×3 uint8) and metric depth (h×w float32, 0 where nothing was drawn)."""
        region = region or Region(0, 0, K.width, K.height)
        self._gl.make_current()
        self._ensure_buffer(region.w, region.h)
        self._set_camera(region_camera(K, region))
        self._upload_textures()
        mujoco.mjv_updateScene(self.model, data, self.option, self._perturb, self._cam,
                               mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        rect = mujoco.MjrRect(0, 0, region.w, region.h)
        mujoco.mjr_render(rect, self._scene, self._ctx)
        rgb = np.empty((region.h, region.w, 3), dtype=np.uint8)
        zbuf = np.empty((region.h, region.w), dtype=np.float32)
        mujoco.mjr_readPixels(rgb, zbuf, rect, self._ctx)
        return rgb[::-1], self._metric_depth(zbuf[::-1])

    def _upload_textures(self) -> None:
        """Send the model's textures to the GPU again where they changed since the last render
        (the hand's skin texture is recoloured per sample; a few hundred bytes to compare)."""
        m = self.model
        if np.array_equal(self._textures, m.tex_data):
            return
        for t in range(m.ntex):
            n = int(m.tex_width[t] * m.tex_height[t] * m.tex_nchannel[t])
            part = slice(m.tex_adr[t], m.tex_adr[t] + n)
            if not np.array_equal(self._textures[part], m.tex_data[part]):
                mujoco.mjr_uploadTexture(m, self._ctx, t)
                self._sample_nearest(t)
        self._textures[:] = m.tex_data

    def _sample_nearest(self, t: int) -> None:
        """Nearest-texel sampling, no mipmaps, for 2D texture t. The hand's textures (one per side)
        are smooth 64-texel colour ramps, where this looks the same; MuJoCo's trilinear mipmapping
        cost 7-18 % of a region render on llvmpipe, nearest sampling about 2 %."""
        if self.model.tex_type[t] != mujoco.mjtTexture.mjTEXTURE_2D:
            return
        from OpenGL import GL
        GL.glBindTexture(GL.GL_TEXTURE_2D, int(self._ctx.texture[t]))
        GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MIN_FILTER, GL.GL_NEAREST)
        GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MAG_FILTER, GL.GL_NEAREST)

    def _metric_depth(self, zbuf: np.ndarray) -> np.ndarray:
        """Reverse-Z depth buffer values to distance along the optical axis (0 = background)."""
        n, f = self._znear, self._zfar
        c = -(f + n) / (f - n)
        d = -(2.0 * f * n) / (f - n)
        c, d = -0.5 * c - 0.5, -0.5 * d
        # float32 throughout: the buffer is float32 already, and c > 0 keeps the sum from
        # cancelling (relative error ~1e-7, a tenth of a micrometre at a metre).
        depth = zbuf + np.float32(c)
        np.divide(np.float32(d), depth, out=depth)
        depth[zbuf <= 0] = 0  # cleared to "far" in reverse-Z
        return depth

    def close(self) -> None:
        if self._ctx is not None:
            self._gl.make_current()
            self._ctx.free()
            self._ctx = None
            self._gl.free()
