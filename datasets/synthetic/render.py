"""Rendering grey camera images of a :class:`~datasets.synthetic.world.World`.

How a frame is made (each step exact, none approximated by a screen-space trick):

1. Every face is drawn into a *virtual pinhole canvas*: an undistorted image with the
   camera's focal lengths, large enough to hold the whole distorted field of view.
   A face is back-face culled, clipped in 3D against the near plane and the canvas
   frustum (Sutherland-Hodgman), filled as a polygon, and textured by the plane's
   texture-to-canvas homography ``H = K_v [R u, R v, R o + t]`` with the mip level
   that suits its distance (``cv2.warpPerspective``, wrap-around tiling).
2. Occlusion by a z-buffer: for a plane, inverse depth is an affine function of the
   canvas pixel, ``1/z = (n_c . K_v^-1 [u v 1]^T) / d_c``, so each face writes its
   pixels only where it is nearer than what is there.
3. The canvas is resampled into the real, distorted image with one precomputed map:
   each distorted pixel is undistorted (Newton's method, exact to 1e-12) and looked
   up in the canvas (``cv2.remap``). So a world point lands exactly where
   :meth:`Pinhole.project` says.
4. Optics and sensor: vignetting, exposure gain, a slight optical blur, then
   signal-dependent shot noise and read noise, quantised to 8 bits.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mono_slam.datasets.camera import Pinhole
from mono_slam.datasets.synthetic.world import World


@dataclass(frozen=True)
class SensorModel:
    """Photometric model of the image sensor (grey levels in 0..255)."""

    read_noise: float = 1.5  # DN, standard deviation
    shot_noise: float = 0.08  # variance per DN of signal (photon noise)
    blur_sigma: float = 0.6  # px, optics
    vignetting: float = 0.25  # brightness loss at the image corners
    brightness: float = 235.0  # DN for a white, fully lit surface at gain 1


def _clip_polygon(poly: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clipping of a 3D polygon against half-spaces ``a.x + b >= 0``."""
    for plane in planes:
        if len(poly) == 0:
            break
        d = poly @ plane[:3] + plane[3]
        if np.all(d >= 0):
            continue
        if np.all(d < 0):
            return poly[:0]
        out = []
        n = len(poly)
        for i in range(n):
            j = (i + 1) % n
            pi, pj, di, dj = poly[i], poly[j], d[i], d[j]
            if di >= 0:
                out.append(pi)
            if (di >= 0) != (dj >= 0):
                out.append(pi + (pj - pi) * (di / (di - dj)))
        poly = np.array(out)
    return poly


class Renderer:
    """Renders ``world`` as seen by ``camera`` from camera poses ``wTc``."""

    def __init__(
        self,
        camera: Pinhole,
        world: World,
        textures: list[list[np.ndarray]],
        sensor: SensorModel | None = None,
        near: float = 0.05,
    ) -> None:
        self.camera = camera
        self.world = world
        self.textures = textures
        self.sensor = sensor or SensorModel()
        self.near = near
        W, H = camera.width, camera.height
        # 1. undistorted normalised coordinates of every distorted pixel
        uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        xy = camera.undistort(camera.pixels_to_normalized(np.stack([uu, vv], axis=-1)))
        # the canvas: same focal lengths, extended to the undistorted field of view + margin
        fx, fy = camera.fx, camera.fy
        x_lo, x_hi = xy[..., 0].min() - 3 / fx, xy[..., 0].max() + 3 / fx
        y_lo, y_hi = xy[..., 1].min() - 3 / fy, xy[..., 1].max() + 3 / fy
        self.cx_v, self.cy_v = -x_lo * fx, -y_lo * fy
        self.canvas_w = int(np.ceil((x_hi - x_lo) * fx)) + 1
        self.canvas_h = int(np.ceil((y_hi - y_lo) * fy)) + 1
        self.K_v = np.array([[fx, 0.0, self.cx_v], [0.0, fy, self.cy_v], [0.0, 0.0, 1.0]])
        self.map_x = (fx * xy[..., 0] + self.cx_v).astype(np.float32)
        self.map_y = (fy * xy[..., 1] + self.cy_v).astype(np.float32)
        # canvas pixels the image never looks at start "infinitely near", so nothing is drawn there
        used = np.zeros((self.canvas_h, self.canvas_w), np.uint8)
        used[np.floor(self.map_y).astype(int), np.floor(self.map_x).astype(int)] = 1
        near_used = cv2.dilate(used, np.ones((5, 5), np.uint8))
        self._zbuf_init = np.where(near_used > 0, 0.0, np.inf).astype(np.float32)
        self._u = np.arange(self.canvas_w, dtype=np.float32)
        self._v = np.arange(self.canvas_h, dtype=np.float32)
        # clipping half-spaces in the camera frame: near plane and the canvas frustum
        xl, xr = (-0.5 - self.cx_v) / fx, (self.canvas_w - 0.5 - self.cx_v) / fx
        yt, yb = (-0.5 - self.cy_v) / fy, (self.canvas_h - 0.5 - self.cy_v) / fy
        self._planes = np.array(
            [[0, 0, 1, -near], [1, 0, -xl, 0], [-1, 0, xr, 0], [0, 1, -yt, 0], [0, -1, yb, 0]], dtype=np.float64
        )
        pn = np.linalg.norm(self._planes[:, :3], axis=1)
        self._planes_unit = self._planes / pn[:, None]
        # per-face arrays for vectorised culling
        faces = world.faces
        self._corners = np.array([f.corners() for f in faces])  # (F, 4, 3)
        self._normals = np.array([f.normal for f in faces])
        self._centres = self._corners.mean(axis=1)
        self._radii = np.linalg.norm(self._corners - self._centres[:, None], axis=2).max(axis=1)
        self._plane_d = np.einsum("ij,ij->i", self._normals, self._corners[:, 0])
        # vignetting: cos^4-like fall-off towards the corners
        r2 = ((uu - camera.cx) / camera.cx) ** 2 + ((vv - camera.cy) / camera.cy) ** 2
        self.vignette = (1.0 - self.sensor.vignetting * np.clip(r2 / 2.0, 0, 1)).astype(np.float32)
        self._gain_map = self.vignette * np.float32(self.sensor.brightness)

    # ------------------------------------------------------------------------- canvas
    def render_canvas(self, wTc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Radiance (0..1) and inverse depth of the undistorted canvas for pose ``wTc``."""
        R_cw = wTc[:3, :3].T
        t_cw = -R_cw @ wTc[:3, 3]
        centre = wTc[:3, 3]
        canvas = np.zeros((self.canvas_h, self.canvas_w), np.float32)
        zbuf = self._zbuf_init.copy()  # inverse depth: 0 = empty, inf = outside the image's view
        # back-face and frustum culling of bounding spheres, all faces at once
        facing = self._normals @ centre - self._plane_d > 1e-9
        c_cam = self._centres @ R_cw.T + t_cw
        dist = c_cam @ self._planes_unit[:, :3].T + self._planes_unit[:, 3]
        inside = np.all(dist >= -self._radii[:, None], axis=1)
        visible = np.flatnonzero(facing & inside)
        # front to back: hidden parts of far faces are then rejected before texturing
        order = visible[np.argsort(np.linalg.norm(c_cam[visible], axis=1) - self._radii[visible])]
        for k in order:
            self._draw_face(k, R_cw, t_cw, canvas, zbuf)
        return canvas, zbuf

    def _draw_face(self, k: int, R_cw: np.ndarray, t_cw: np.ndarray, canvas: np.ndarray, zbuf: np.ndarray) -> None:
        face = self.world.faces[k]
        poly = _clip_polygon(self._corners[k] @ R_cw.T + t_cw, self._planes)
        if len(poly) < 3:
            return
        uvw = poly @ self.K_v.T
        px = uvw[:, :2] / uvw[:, 2:3]
        x0 = max(int(np.floor(px[:, 0].min())), 0)
        y0 = max(int(np.floor(px[:, 1].min())), 0)
        x1 = min(int(np.ceil(px[:, 0].max())) + 1, self.canvas_w)
        y1 = min(int(np.ceil(px[:, 1].max())) + 1, self.canvas_h)
        w, h = x1 - x0, y1 - y0
        if w <= 0 or h <= 0:
            return
        mask = np.zeros((h, w), np.uint8)
        pts = np.round((px - [x0, y0]) * 16).astype(np.int32)
        cv2.fillPoly(mask, [pts], 1, lineType=cv2.LINE_8, shift=4)
        # inverse depth of the face's plane over the rectangle
        n_c = R_cw @ self._normals[k]
        d_c = float(n_c @ (R_cw @ face.origin + t_cw))
        fx, fy = self.K_v[0, 0], self.K_v[1, 1]
        a = n_c[0] / (fx * d_c)
        b = n_c[1] / (fy * d_c)
        c = (n_c[2] - n_c[0] * self.cx_v / fx - n_c[1] * self.cy_v / fy) / d_c
        invz = np.float32(b) * self._v[y0:y1, None] + (np.float32(a) * self._u[None, x0:x1] + np.float32(c))
        zb = zbuf[y0:y1, x0:x1]
        write = np.greater(invz, zb)
        write &= mask.view(bool)
        rows, cols = np.flatnonzero(write.any(axis=1)), np.flatnonzero(write.any(axis=0))
        if rows.size == 0:
            return
        # texture only the part of the rectangle that is written
        r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        write, invz, zb = write[r0:r1, c0:c1], invz[r0:r1, c0:c1], zb[r0:r1, c0:c1]
        x0, y0, w, h = x0 + c0, y0 + r0, c1 - c0, r1 - r0
        # texture: mip level from the face's depth over this view
        pyramid = self.textures[face.material]
        depth = float(np.median(poly[:, 2]))
        level = int(np.clip(np.floor(np.log2(max(depth / (fx * face.texel), 1.0))), 0, len(pyramid) - 1))
        tex = pyramid[level]
        scale = face.texel * (1 << level)
        ru, rv = R_cw @ face.u, R_cw @ face.v
        size = tex.shape[0] * (1 << level)  # texture period in level-0 texels
        off_u, off_v = face.tex_offset[0] % size, face.tex_offset[1] % size
        o_c = R_cw @ face.origin + t_cw - face.texel * (off_u * ru + off_v * rv)
        H = self.K_v @ np.column_stack([scale * ru, scale * rv, o_c])
        H = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]]) @ H
        warped: np.ndarray = cv2.warpPerspective(tex, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        warped *= np.float32(face.shade)
        np.copyto(zb, invz, where=write)
        np.copyto(canvas[y0 : y0 + h, x0 : x0 + w], warped, where=write)

    # ------------------------------------------------------------------------- image
    def render(self, wTc: np.ndarray, noise_seed: int | None = None, gain: float = 1.0) -> np.ndarray:
        """The 8-bit grey image for camera pose ``wTc``.

        ``noise_seed=None`` renders without sensor noise; otherwise the noise is drawn
        from OpenCV's generator seeded with ``noise_seed`` (deterministic, and several
        times faster than NumPy's normal sampler at this size).
        """
        canvas, _ = self.render_canvas(wTc)
        img: np.ndarray = cv2.remap(canvas, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        img *= self._gain_map
        if gain != 1.0:
            img *= np.float32(gain)
        if self.sensor.blur_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.sensor.blur_sigma)
        if noise_seed is not None:
            # shot noise (variance proportional to the signal) plus read noise
            sigma = np.maximum(img, 0.0)
            sigma *= np.float32(self.sensor.shot_noise)
            sigma += np.float32(self.sensor.read_noise**2)
            np.sqrt(sigma, out=sigma)
            noise = np.empty_like(img)
            cv2.setRNGSeed(int(noise_seed) & 0x7FFFFFFF)
            cv2.randn(noise, 0.0, 1.0)  # type: ignore[call-overload]
            noise *= sigma
            img += noise
        np.clip(img, 0.0, 255.0, out=img)
        return cv2.convertScaleAbs(img)  # rounds to the nearest level

    def depth(self, wTc: np.ndarray) -> np.ndarray:
        """Depth (z in the camera frame, m) at every distorted pixel; inf where nothing is seen."""
        _, zbuf = self.render_canvas(wTc)
        inv = cv2.remap(zbuf, self.map_x, self.map_y, cv2.INTER_NEAREST)
        with np.errstate(divide="ignore"):
            return np.where((inv > 0) & np.isfinite(inv), 1.0 / inv, np.inf)
