"""Render a :class:`Scene`: RGB uint8 + metric z-depth float32, ray cast and shaded per pixel.

Rays are built in the camera frame with z = 1 (``K^-1 [u + 0.5, v + 0.5, 1]``), so the hit
parameter *is* the z-depth the reprojection geometry uses.  Quads are cast by a
:mod:`.raycast` backend (Open3D/Embree when installed, else vectorised NumPy; the same images
either way), the ground plane and the background (sky, mountains: depth 0 = "no depth", the
convention of ``preprocess_depth``) analytically.  Shading samples the baked, mip-mapped
texture families of :mod:`.textures` at the pixel's footprint and lights them with the scene's
sun (ambient + Lambert, optional Blinn-Phong highlights, contact darkening near the ground).

:class:`Renderer` holds what is fixed for one scene and camera (rays, the caster); the function
:func:`render_frame` keeps a few of them cached.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np
from numpy.typing import NDArray

from dbvio_runtime.errors import InputError

from .raycast import NEAR_M, camera_rays, make_caster
from .scene import Scene
from .textures import KIND_GROUND, ground_colour, sky_rgb, texture_bank

MAX_RANGE_M = 150.0


class Renderer:
    """One scene seen by one pinhole camera ``K`` at ``height x width``; ``backend`` see :mod:`.raycast`."""

    def __init__(self, scene: Scene, K: NDArray, height: int, width: int, backend: str = "auto"):
        if height < 8 or width < 8:
            raise InputError(f"expected an image >= 8x8, got {height}x{width}")
        self.scene, self.h, self.w = scene, int(height), int(width)
        self.K = np.asarray(K, dtype=np.float64).copy()
        self.caster = make_caster(scene, self.K, self.h, self.w, backend)
        rays = camera_rays(self.K, self.h, self.w)
        self._rxy = np.ascontiguousarray(rays[:, :2].T, dtype=np.float32)  # (2, N)
        self.ray_len = np.linalg.norm(rays, axis=1).astype(np.float32)
        self.inv_fx = np.float32(1.0 / self.K[0, 0])
        self.bank = texture_bank()
        self._attr, self._origin, self._kinds = _surface_table(scene)
        self._any_spec = bool(np.any(scene.specular > 0))

    @property
    def backend(self) -> str:
        return self.caster.name

    def render_float(self, T_world_cam: NDArray) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """``(rgb float32 (H, W, 3), about [0, 1], depth float32 (H, W) metres, 0 = background)``."""
        T = np.asarray(T_world_cam, dtype=np.float64)
        if T.shape != (4, 4):
            raise InputError(f"expected T_world_cam (4, 4), got {T.shape}")
        sc = self.scene
        R, c = T[:3, :3].astype(np.float32), T[:3, 3]
        D = R[:, :2] @ self._rxy + R[:, 2:]  # (3, N) world directions, camera-z component 1
        t_q, hit = self.caster.cast(T, D)
        gn = self._attr[6:9, -1]
        g_den = gn @ D
        g_num = np.float32(sc.ground_offset - sc.ground_normal @ c)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_g = g_num / g_den
        t_g[(g_den > -1e-6) | (t_g < NEAR_M)] = np.inf
        ground_first = t_g < t_q
        np.copyto(t_q, t_g, where=ground_first)
        t_best = t_q
        rng_m = t_best * self.ray_len
        t_best[rng_m > MAX_RANGE_M] = np.inf
        finite = np.isfinite(t_best)
        hit[ground_first] = sc.num_quads  # the ground's row of the surface table
        depth = t_best.copy()
        depth[~finite] = 0.0
        rgb = np.empty((t_best.size, 3), dtype=np.float32)
        surf = np.flatnonzero(finite)
        if surf.size == t_best.size:
            rgb[:] = self._shade_surfaces(hit, c, t_best, D, rng_m)
        elif surf.size:
            rgb[surf] = self._shade_surfaces(hit.take(surf), c, t_best.take(surf), D.take(surf, axis=1),
                                             rng_m.take(surf))
        sky = np.flatnonzero(~finite)
        if sky.size:
            rgb[sky] = sky_rgb((D.take(sky, axis=1) / self.ray_len.take(sky)).T, sc.seed)
        return rgb.reshape(self.h, self.w, 3), depth.reshape(self.h, self.w)

    def _shade_surfaces(self, k, c, t, D, rng_m) -> NDArray[np.float32]:
        """Quads and ground as rows of one table: texture lookup, colour, ambient + Lambert (+ extras)."""
        sc = self.scene
        A = self._attr.take(k, axis=1)  # (rows, N)
        rel = t * D - (self._origin - c.astype(np.float32)[:, None]).take(k, axis=1)  # hit - surface origin
        inv_len = t / rng_m
        n_dot_d = (A[6] * D[0] + A[7] * D[1] + A[8] * D[2]) * inv_len
        s = (A[0] * rel[0] + A[1] * rel[1] + A[2] * rel[2]) * A[12] + A[13]
        tt = (A[3] * rel[0] + A[4] * rel[1] + A[5] * rel[2]) * A[12] + A[14]
        fp = rng_m * self.inv_fx * A[12] / np.maximum(np.abs(n_dot_d), A[17])
        lum = self.bank.sample(self._kinds.take(k), s, tt, fp)
        lum = 1.0 + A[15] * (lum - 1.0)
        sign = -np.sign(n_dot_d)  # the side the camera sees
        sun = sc.sun_dir.astype(np.float32)
        lambert = np.maximum((A[6] * sun[0] + A[7] * sun[1] + A[8] * sun[2]) * sign, 0.0)
        shade = np.float32(sc.ambient) + np.float32(sc.sun_strength) * lambert
        if sc.contact_shadow > 0:  # darker near the ground (ambient occlusion at a box's foot)
            gn = self._attr[6:9, -1]
            h = np.maximum(gn @ (t * D) + np.float32(sc.ground_normal @ c - sc.ground_offset), 0.0)
            shade *= 1.0 - np.float32(sc.contact_shadow) * A[18] * np.exp(h * np.float32(-1.0 / 0.4))
        col = A[9:12].copy()
        g = np.flatnonzero(k == sc.num_quads)
        if g.size:
            col[:, g] = ground_colour(s.take(g), tt.take(g)).T
        out = col * (lum * shade)
        if self._any_spec:  # Blinn-Phong: the highlight moves with the viewpoint
            hx, hy, hz = (sun[i] - D[i] * inv_len for i in range(3))
            h_dot_n = (A[6] * hx + A[7] * hy + A[8] * hz) * sign / np.sqrt(hx * hx + hy * hy + hz * hz)
            out += A[16] * np.float32(sc.sun_strength) * (np.maximum(h_dot_n, 0.0) ** 40) * (lambert > 0)
        return out.T

    def render(self, T_world_cam: NDArray, exposure_gain: float = 1.0) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """``(rgb uint8 (H, W, 3), depth float32 (H, W) metres, 0 = background)``."""
        rgb, depth = self.render_float(T_world_cam)
        return np.clip(rgb * (255.0 * exposure_gain), 0, 255).astype(np.uint8), depth


def _surface_table(scene: Scene) -> tuple[NDArray[np.float32], NDArray[np.float64], NDArray[np.int64]]:
    """Per-surface attributes, one column per quad and a last one for the ground.

    Rows: 0-2 u axis, 3-5 v axis, 6-8 normal, 9-11 colour, 12 1/texture scale, 13-14 texture
    offset (metres), 15 contrast, 16 specular, 17 the footprint's cosine floor, 18 contact
    shadow weight.  The ground's texture coordinates are its world (x, y) plus a per-scene offset.
    Also the surfaces' origins ``(3, Q + 1)`` and texture families ``(Q + 1,)``.
    """
    sc = scene
    q = sc.num_quads
    seed_g = sc.tex_seed_ground
    g_off = np.array([seed_g % 4096, (seed_g // 4096) % 4096], dtype=np.float64)
    cols = np.concatenate([sc.u_axis, sc.v_axis, sc.normal, sc.rgb, 1.0 / sc.scale[:, None], sc.tex_offset,
                           sc.contrast[:, None], sc.specular[:, None], np.full((q, 1), 0.2), np.ones((q, 1))], 1)
    ground = np.r_[1, 0, 0, 0, 1, 0, sc.ground_normal, 0, 0, 0, 1, 0, 0, 1, 0, 0.05, 0]
    table = np.vstack([cols, ground[None, :]]).T.astype(np.float32)
    origin = np.vstack([sc.origin, [-g_off[0], -g_off[1], 0.0]]).T
    return np.ascontiguousarray(table), origin, np.r_[sc.kind, KIND_GROUND].astype(np.int64)


def render_many(renderer: Renderer, poses: NDArray, exposure_gains: NDArray | None = None, threads: int = 2
                ) -> list[tuple[NDArray[np.uint8], NDArray[np.float32]]]:
    """Render many views with ``threads`` Python threads (NumPy and Embree release the GIL)."""
    gains = np.ones(len(poses)) if exposure_gains is None else np.asarray(exposure_gains, dtype=np.float64)
    if threads <= 1:
        return [renderer.render(T, g) for T, g in zip(poses, gains)]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(threads) as pool:
        return list(pool.map(renderer.render, poses, gains))


_CACHE: OrderedDict[tuple, Renderer] = OrderedDict()
_CACHE_SIZE = 8
_CACHE_LOCK = threading.Lock()


def renderer_for(scene: Scene, K: NDArray, height: int, width: int, backend: str = "auto") -> Renderer:
    """A cached :class:`Renderer` (the cache holds the scene: ids are not reused while cached)."""
    K = np.asarray(K, dtype=np.float64)
    key = (id(scene), K.tobytes(), int(height), int(width), backend)
    with _CACHE_LOCK:  # sequences render on several threads (dbvio_train.demo)
        r = _CACHE.get(key)
        if r is not None and r.scene is scene:
            _CACHE.move_to_end(key)
            return r
    r = Renderer(scene, K, height, width, backend)  # outside the lock: other scenes need not wait
    with _CACHE_LOCK:
        _CACHE[key] = r
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return r


def render_frame(
    scene: Scene, T_world_cam: NDArray, K: NDArray, height: int, width: int, exposure_gain: float = 1.0,
    backend: str = "auto",
) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """Render one view: ``(rgb uint8 (H, W, 3), depth float32 (H, W) metres, 0 = background)``."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape != (4, 4) or height < 8 or width < 8:
        raise InputError(f"expected T_world_cam (4, 4) and an image >= 8x8, got {T.shape}, {height}x{width}")
    return renderer_for(scene, K, height, width, backend).render(T, exposure_gain)
