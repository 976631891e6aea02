"""Vectorised NumPy ray caster: RGB uint8 + metric z-depth float32 of a :class:`Scene`.

Rays are built in the camera frame with z = 1 (``K^-1 [u + 0.5, v + 0.5, 1]``), so the hit
parameter *is* the z-depth the reprojection geometry uses.  Quads are culled per frame by
distance and by a bounding-sphere test against the half-space in front of the camera; the
rest is a few ``(pixels x quads)`` matrix products in float32, relative to the camera centre
(so large world coordinates never lose precision).  Background pixels (sky, mountains)
are at infinity: depth 0 = "no depth", the convention of ``preprocess_depth``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from dbvio_runtime.errors import InputError

from .scene import Scene
from .textures import ground_rgb, sky_rgb, surface_luminance

NEAR_M = 0.05
MAX_RANGE_M = 150.0


@lru_cache(maxsize=8)
def _camera_rays(fx: float, fy: float, cx: float, cy: float, height: int, width: int) -> NDArray[np.float64]:
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1).reshape(-1, 3)
    d.setflags(write=False)
    return d


def render_frame(
    scene: Scene, T_world_cam: NDArray, K: NDArray, height: int, width: int, exposure_gain: float = 1.0
) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """Render one view: ``(rgb uint8 (H, W, 3), depth float32 (H, W) metres, 0 = background)``."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape != (4, 4) or height < 8 or width < 8:
        raise InputError(f"expected T_world_cam (4, 4) and an image >= 8x8, got {T.shape}, {height}x{width}")
    R, c = T[:3, :3], T[:3, 3]
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    d_cam = _camera_rays(fx, fy, cx, cy, int(height), int(width))
    d = (d_cam @ R.T).astype(np.float32)  # world directions, camera-z component 1
    n_px = d.shape[0]
    ray_len = np.linalg.norm(d_cam, axis=1).astype(np.float32)

    # ground plane
    gn = scene.ground_normal
    g_den = d @ gn.astype(np.float32)
    g_num = np.float32(scene.ground_offset - gn @ c)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_best = np.where(g_den < -1e-6, g_num / g_den, np.inf).astype(np.float32)
    t_best[t_best < NEAR_M] = np.inf
    t_best[t_best * ray_len > MAX_RANGE_M] = np.inf
    hit = np.full(n_px, -1, dtype=np.int64)  # -1 ground/sky, else quad index

    # quads: cull by distance, then ray-test only the pixels inside each quad's projected box
    rel_c = scene.centre - c
    keep = (np.linalg.norm(rel_c, axis=1) - scene.radius < MAX_RANGE_M) & (rel_c @ R[:, 2] > -scene.radius)
    qidx = np.flatnonzero(keep)
    if qidx.size:
        corners = scene.origin[qidx, None, :] + np.stack(
            [np.zeros((qidx.size, 3)), scene.size[qidx, :1] * scene.u_axis[qidx],
             scene.size[qidx, :1] * scene.u_axis[qidx] + scene.size[qidx, 1:] * scene.v_axis[qidx],
             scene.size[qidx, 1:] * scene.v_axis[qidx]], 1)
        pc = (corners - c) @ R  # (Q, 4, 3) camera frame
        z = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            px = fx * pc[..., 0] / z + cx
            py = fy * pc[..., 1] / z + cy
        t_img = t_best.reshape(height, width)
        hit_img = hit.reshape(height, width)
        d_img = d.reshape(height, width, 3)
        for n_q, q in enumerate(qidx):
            zq = z[n_q]
            if np.all(zq < NEAR_M):
                continue
            if np.any(zq < NEAR_M):  # straddles the camera plane: test the whole image
                r0, r1, c0, c1 = 0, height, 0, width
            else:
                c0 = max(int(np.floor(px[n_q].min())), 0)
                c1 = min(int(np.ceil(px[n_q].max())) + 1, width)
                r0 = max(int(np.floor(py[n_q].min())), 0)
                r1 = min(int(np.ceil(py[n_q].max())) + 1, height)
                if c0 >= c1 or r0 >= r1:
                    continue
            o = (scene.origin[q] - c).astype(np.float32)
            nrm, uax, vax = (scene.normal[q].astype(np.float32), scene.u_axis[q].astype(np.float32),
                             scene.v_axis[q].astype(np.float32))
            blk = d_img[r0:r1, c0:c1]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.float32(o @ nrm) / (blk @ nrm)
                a = t * (blk @ uax) - np.float32(o @ uax)
                b = t * (blk @ vax) - np.float32(o @ vax)
            tb = t_img[r0:r1, c0:c1]
            ok = (t > NEAR_M) & (t < tb) & (a >= 0) & (a <= scene.size[q, 0]) & (b >= 0) & (b <= scene.size[q, 1])
            tb[ok] = t[ok]
            hit_img[r0:r1, c0:c1][ok] = q

    finite = np.isfinite(t_best)
    depth = np.where(finite, t_best, 0.0).astype(np.float32)
    rgb = np.empty((n_px, 3), dtype=np.float32)
    rng_m = np.where(finite, t_best, 0.0) * ray_len  # range along the ray
    d_unit = d / ray_len[:, None]

    is_q = hit >= 0
    is_g = finite & ~is_q
    is_s = ~finite
    sun = scene.sun_dir.astype(np.float32)
    if np.any(is_q):
        q = hit[is_q]
        P = c[None, :] + (t_best[is_q, None] * d[is_q]).astype(np.float64)
        rel = P - scene.origin[q]
        uu = np.sum(rel * scene.u_axis[q], axis=1)
        vv = np.sum(rel * scene.v_axis[q], axis=1)
        n = scene.normal[q].astype(np.float32)
        cos_inc = np.abs(np.sum(n * d_unit[is_q], axis=1))
        fp = (rng_m[is_q] / fx / np.maximum(cos_inc, 0.2)).astype(np.float32)
        seeds = scene.tex_seed[q]
        lum = surface_luminance(scene.kind[q], scene.scale[q], uu + (seeds % 97), vv, fp, np.full(q.shape, scene.seed))
        facing = -np.sign(np.sum(n * d_unit[is_q], axis=1))[:, None] * n  # the side the camera sees
        shade = 0.55 + 0.45 * np.clip(facing @ sun, 0.0, 1.0)
        rgb[is_q] = scene.rgb[q] * (lum * shade)[:, None]
    if np.any(is_g):
        P = c[None, :] + (t_best[is_g, None] * d[is_g]).astype(np.float64)
        cos_inc = np.abs(d_unit[is_g] @ scene.ground_normal.astype(np.float32))
        fp = (rng_m[is_g] / fx / np.maximum(cos_inc, 0.05)).astype(np.float32)
        shade = 0.6 + 0.4 * max(float(scene.ground_normal @ scene.sun_dir), 0.0)
        rgb[is_g] = ground_rgb(P[:, 0], P[:, 1], fp, scene.seed) * shade
    if np.any(is_s):
        rgb[is_s] = sky_rgb(d_unit[is_s], scene.seed)
    img = np.clip(rgb * (255.0 * exposure_gain), 0, 255).astype(np.uint8).reshape(height, width, 3)
    return img, depth.reshape(height, width)
