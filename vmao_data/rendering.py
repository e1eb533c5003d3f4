"""Offscreen RGB, metric depth and geom segmentation from MuJoCo cameras, with OpenCV camera models.

Conventions (OpenCV, as in BOP): the camera looks along +z, x right, y down; pixel (u, v) has its
centre at integer coordinates, so the principal point of a W x H image is ((W-1)/2, (H-1)/2).
``K [3, 3]`` maps camera coordinates to pixels; ``world_to_cam [4, 4]`` maps world points into the
camera frame. A MuJoCo camera looks along its -z axis with +y up: ``R_cv = R_mj @ diag(1, -1, -1)``.

:class:`RGBDRenderer` renders two passes per view: a shaded colour pass, and one flat
segmentation pass whose depth buffer gives metric depth (z along the optical axis, metres; the
reverse-Z conversion of ``mujoco.Renderer.enable_depth_rendering()``, which the tests compare
against) and whose colour buffer gives geom ids.

A view can be rendered in a *window*, a pixel rectangle of the full image: the camera's frustum is
narrowed to that rectangle (``mjvGLCamera.frustum_center/bottom/top/width``) and only its pixels are
drawn, with the geoms outside the narrowed frustum skipped. A scan needs only the pixels around the
object, and on a software renderer drawing cost follows the pixels and the geoms in view, so this
is 2-3x cheaper per view. The projection matrix differs in its last bits from the full view's, so
a few pixels on silhouette edges can fall to the other geom (20 of 12,000 in the test scene).
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from vmao_data.errors import VmaoError
from vmao_data.numerics import matvec, rigid_inverse

FLIP_YZ = np.array([1.0, -1.0, -1.0])  # R_cv = R_mj @ diag(FLIP_YZ): negate the y and z columns
_UNBOUNDED = (mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_HFIELD)


class RenderError(VmaoError):
    """A camera or image size that cannot be rendered."""


def intrinsics(fovy_deg: float, width: int, height: int) -> np.ndarray:
    """[3, 3] pinhole K of a MuJoCo camera (square pixels; fovy is the vertical field of view)."""
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def cam_to_world(data: mujoco.MjData, cam: int) -> np.ndarray:
    """[4, 4] OpenCV camera frame in the world, from ``data.cam_xpos/cam_xmat`` (after kinematics)."""
    T = np.eye(4)
    T[:3, :3] = data.cam_xmat[cam].reshape(3, 3) * FLIP_YZ  # exact (sign flips), no BLAS
    T[:3, 3] = data.cam_xpos[cam]
    return T


def world_to_cam(data: mujoco.MjData, cam: int) -> np.ndarray:
    """[4, 4] inverse of :func:`cam_to_world`."""
    return invert(cam_to_world(data, cam))


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid [4, 4] transform (kernel-independent, see :mod:`vmao_data.numerics`)."""
    return rigid_inverse(T)


def backproject_pixels(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[M, 3] f4 camera-frame points of pixels (u [M], v [M]) with metric depths z [M]."""
    z = z.astype(np.float32)
    x = (u.astype(np.float32) - np.float32(K[0, 2])) * z / np.float32(K[0, 0])
    y = (v.astype(np.float32) - np.float32(K[1, 2])) * z / np.float32(K[1, 1])
    return np.stack([x, y, z], axis=1)


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[N, 2] pixel coordinates (u, v) of camera-frame points [N, 3] (z > 0), without BLAS."""
    p = matvec(np.asarray(K, points_cam.dtype), points_cam)
    return p[:, :2] / p[:, 2:3]


@dataclasses.dataclass
class Frame:
    """One view: ``rgb [h, w, 3] u1``, ``depth [h, w] f4`` metres (0: nothing within range),
    ``geom [h, w] i4`` geom id per pixel (-1: background or not a geom). ``window = (u0, v0, w, h)``:
    the arrays hold pixels u0..u0+w-1, v0..v0+h-1 of the full image (the whole image by default)."""

    rgb: np.ndarray | None
    depth: np.ndarray
    geom: np.ndarray
    window: tuple[int, int, int, int] | None = None


class RGBDRenderer:
    """Offscreen renderer for one model at one image size. Not thread-safe; ``close()`` when done.

    ``geomgroup``: which geom groups the camera sees (default: visuals only, group 1). Sites,
    the goal ghost (group 2) and collision hulls (0, 3) are hidden. ``samples``: multisampling of
    the offscreen buffer (the model's ``offsamples`` is 4). The default 0 draws no antialiasing:
    depth and geom ids are the same either way (tests compare), only colour edges differ, and on
    llvmpipe 4x multisampling costs a third of a view.
    """

    def __init__(self, model: mujoco.MjModel, width: int, height: int,
                 geomgroup: tuple[int, ...] = (0, 1, 0, 0, 0, 0), max_depth: float = 10.0, cull: bool = True,
                 samples: int = 0):
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise RenderError(f"image {width}x{height} exceeds the model's offscreen buffer "
                              f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}")
        if width < 1 or height < 1:
            raise RenderError(f"image size must be positive, got {width}x{height}")
        self.model, self.width, self.height = model, width, height
        self.max_depth, self.cull = max_depth, cull
        self._gl = mujoco.GLContext(width, height)
        self._gl.make_current()
        model_samples = model.vis.quality.offsamples
        model.vis.quality.offsamples = samples  # read once, when the context makes its buffers
        try:
            self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100.value)
        finally:
            model.vis.quality.offsamples = model_samples
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._ctx)
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self.scene = mujoco.MjvScene(model, maxgeom=10000)
        self.option = mujoco.MjvOption()
        self.option.geomgroup[:] = geomgroup
        self.option.sitegroup[:] = 0
        self.option.tendongroup[:] = 0
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._set_view((0, 0, width, height))

    def camera_id(self, camera: int | str) -> int:
        cid = camera if isinstance(camera, int) else mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if not 0 <= cid < self.model.ncam:
            raise RenderError(f"unknown camera {camera!r}")
        return cid

    def K(self, camera: int | str) -> np.ndarray:
        return intrinsics(float(self.model.cam_fovy[self.camera_id(camera)]), self.width, self.height)

    def _set_view(self, window: tuple[int, int, int, int]) -> None:
        self.window = window
        w, h = window[2], window[3]
        if getattr(self, "_rgb", None) is None or self._rgb.shape[:2] != (h, w):
            self._rect = mujoco.MjrRect(0, 0, w, h)
            self._rgb = np.empty((h, w, 3), np.uint8)
            self._depth = np.empty((h, w), np.float32)

    def update(self, data: mujoco.MjData, camera: int | str,
               window: tuple[int, int, int, int] | None = None) -> None:
        """Build the render scene of ``data`` seen from ``camera``; ``window = (u0, v0, w, h)``
        restricts the next passes to that pixel rectangle (module docstring)."""
        full = (0, 0, self.width, self.height)
        window = full if window is None else tuple(int(x) for x in window)
        u0, v0, w, h = window
        if w < 1 or h < 1 or u0 < 0 or v0 < 0 or u0 + w > self.width or v0 + h > self.height:
            raise RenderError(f"window {window} is not inside the {self.width}x{self.height} image")
        self._cam.fixedcamid = self.camera_id(camera)
        mujoco.mjv_updateScene(self.model, data, self.option, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL.value,
                               self.scene)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0  # floor reflections: a second pass, not needed
        self._set_view(window)
        if window != full:
            self._narrow_frustum(window)
        if self.cull:
            self._cull_outside_view()

    def _narrow_frustum(self, window: tuple[int, int, int, int]) -> None:
        """Cut both scene cameras' frusta (mjr_render averages them) to the window's pixels.
        Near-plane coordinates: the full image spans x = centre ± aspect * (top - bottom) / 2 (left to
        right) and y = bottom..top (image bottom to top); ``frustum_width`` is the half width."""
        u0, v0, w, h = window
        for c in (self.scene.camera[0], self.scene.camera[1]):
            top, bottom, centre = c.frustum_top, c.frustum_bottom, c.frustum_center
            pitch = (top - bottom) / self.height  # near-plane size of a pixel (square pixels)
            left = centre - 0.5 * self.width * pitch
            c.frustum_center = left + (u0 + 0.5 * w) * pitch
            c.frustum_width = 0.5 * w * pitch
            c.frustum_bottom = bottom + (self.height - v0 - h) * pitch  # OpenGL rows count from the bottom
            c.frustum_top = bottom + (self.height - v0) * pitch

    def _cull_outside_view(self) -> None:
        """Skip the geoms whose bounding sphere lies wholly outside the view frustum (enlarged by a
        quarter): they cannot reach a pixel, and drawing them is most of a view's cost (robot meshes of
        ~600k triangles, a fifth of them in view). The images are the same bytes (tests compare).
        A skipped geom gets type ``mjGEOM_NONE``, which ``mjr_render`` draws as nothing; planes and
        height fields (no finite bound) are always drawn. Elementwise arithmetic only (no BLAS)."""
        cam = self.scene.camera[0]
        n = self.scene.ngeom
        if n == 0:
            return
        geoms = [self.scene.geoms[i] for i in range(n)]
        centre = np.array([g.pos for g in geoms], np.float64)  # [n, 3]
        radius = np.array([self.model.geom_rbound[g.objid] if g.objtype == mujoco.mjtObj.mjOBJ_GEOM
                           and g.type not in _UNBOUNDED else -1.0 for g in geoms])
        forward, up = np.asarray(cam.forward, np.float64), np.asarray(cam.up, np.float64)
        right = np.array([forward[1] * up[2] - forward[2] * up[1], forward[2] * up[0] - forward[0] * up[2],
                          forward[0] * up[1] - forward[1] * up[0]])
        rel = centre - np.asarray(cam.pos, np.float64)
        x, y, z = ((rel * axis).sum(1) for axis in (right, up, forward))  # camera frame, z into the view
        near = float(cam.frustum_near)
        w, h = self.window[2], self.window[3]
        half = 1.25 * 0.5 * w / h * (cam.frustum_top - cam.frustum_bottom)
        margin = 0.125 * (cam.frustum_top - cam.frustum_bottom)
        out = z + radius < near  # wholly behind the near plane
        for coord, lo, hi in ((x, cam.frustum_center - half, cam.frustum_center + half),
                              (y, cam.frustum_bottom - margin, cam.frustum_top + margin)):
            for slope, sign in ((hi / near, 1.0), (lo / near, -1.0)):  # the plane coord = slope * z
                out |= sign * (coord - slope * z) / math.sqrt(1.0 + slope * slope) > radius
        for i in np.flatnonzero(out & (radius > 0)):
            geoms[int(i)].type = mujoco.mjtGeom.mjGEOM_NONE

    def rgb(self) -> np.ndarray:
        """[H, W, 3] u1 shaded colour of the current scene."""
        self._gl.make_current()
        mujoco.mjr_render(self._rect, self.scene, self._ctx)
        mujoco.mjr_readPixels(self._rgb, None, self._rect, self._ctx)
        return np.flipud(self._rgb).copy()

    def depth_geom(self, keep: np.ndarray | None = None, with_depth: bool = True
                   ) -> tuple[np.ndarray | None, np.ndarray]:
        """(depth [H, W] f4 metres, geom id [H, W] i4) of the current scene in one flat pass.
        ``keep`` [ngeom] bool: render only those geoms (the others are moved out of view).
        ``with_depth=False``: skip reading the depth buffer (returns None for it)."""
        self._gl.make_current()
        flags = self.scene.flags.copy()
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
        self.scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        n = self.scene.ngeom
        objid = np.array([self.scene.geoms[i].objid for i in range(n)], np.int32)
        objtype = np.array([self.scene.geoms[i].objtype for i in range(n)], np.int32)
        segid = np.array([self.scene.geoms[i].segid for i in range(n)], np.int32)
        moved = []
        if keep is not None:
            is_geom = objtype == mujoco.mjtObj.mjOBJ_GEOM
            drop = ~is_geom | ~keep[np.where(is_geom, objid, 0)]
            behind = np.asarray(self.scene.camera[0].pos) - 1e4 * np.asarray(self.scene.camera[0].forward)
            for i in np.flatnonzero(drop):
                g = self.scene.geoms[int(i)]
                moved.append((int(i), g.pos.copy()))
                g.pos[:] = behind  # clipped
        mujoco.mjr_render(self._rect, self.scene, self._ctx)
        mujoco.mjr_readPixels(self._rgb, self._depth if with_depth else None, self._rect, self._ctx)
        for i, pos in moved:
            self.scene.geoms[i].pos[:] = pos
        np.copyto(self.scene.flags, flags)
        code = np.flipud(self._rgb).astype(np.int32)
        code = code[..., 0] + (code[..., 1] << 8) + (code[..., 2] << 16)  # segid + 1, 0: background
        lut = np.full(n + 1, -1, np.int32)
        ok = (segid >= 0) & (objtype == mujoco.mjtObj.mjOBJ_GEOM)
        lut[segid[ok] + 1] = objid[ok]
        geom = lut[np.clip(code, 0, n)]
        if not with_depth:
            return None, geom
        depth = np.flipud(self._linear_depth(self._depth))
        depth[(depth >= self.max_depth) | (geom < 0)] = 0.0
        return depth, geom

    def render(self, data: mujoco.MjData, camera: int | str, rgb: bool = True,
               window: tuple[int, int, int, int] | None = None) -> Frame:
        """Colour (optional), depth and geom ids of one view, or of a window of it."""
        self.update(data, camera, window)
        colour = self.rgb() if rgb else None
        depth, geom = self.depth_geom()
        return Frame(colour, depth, geom, self.window)

    def _linear_depth(self, buf: np.ndarray) -> np.ndarray:
        """Reverse-Z depth buffer -> metres along the optical axis (as ``mujoco.Renderer``)."""
        extent = self.model.stat.extent
        znear = np.float32(self.model.vis.map.znear * extent)
        zfar = np.float32(self.model.vis.map.zfar * extent)
        c = -(zfar + znear) / (zfar - znear)
        d = -(np.float32(2) * zfar * znear) / (zfar - znear)
        c = np.float32(-0.5) * c - np.float32(0.5)
        d = np.float32(-0.5) * d
        return (d / (buf.astype(np.float64) + c)).astype(np.float32)

    def close(self) -> None:
        if self._ctx is not None:
            self._ctx.free()
            self._ctx = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __enter__(self) -> "RGBDRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass
