"""Procedural, band-limited surface textures (value-noise fBm, bricks, windows, checkers, sky).

Textures are functions of surface coordinates in metres, evaluated per pixel with the
pixel's footprint (metres per pixel on the surface): octaves/patterns finer than ~2 pixels
fade to their mean, the procedural equivalent of mip-mapping.  Without it distant surfaces
alias into flicker and optical flow stops being learnable.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

KIND_NOISE, KIND_BRICKS, KIND_WINDOWS, KIND_CHECKER = 0, 1, 2, 3
NUM_KINDS = 4


def hash01(ix: NDArray, iy: NDArray, seed: int) -> NDArray[np.float32]:
    """Deterministic integer-lattice hash in [0, 1) (wrapping int64 arithmetic)."""
    with np.errstate(over="ignore"):
        h = ix.astype(np.int64) * np.int64(73856093) ^ iy.astype(np.int64) * np.int64(19349663) ^ np.int64(seed * 83492791 + 1)
        h = (h ^ (h >> 13)) * np.int64(1274126177)
        h = h ^ (h >> 16)
    return ((h & 0xFFFF).astype(np.float32)) * np.float32(1.0 / 65536.0)


def value_noise(x: NDArray, y: NDArray, seed: int) -> NDArray[np.float32]:
    """Smooth (C1) value noise in [0, 1) with unit lattice spacing."""
    fx, fy = np.floor(x), np.floor(y)
    ix, iy = fx.astype(np.int64), fy.astype(np.int64)
    tx, ty = (x - fx).astype(np.float32), (y - fy).astype(np.float32)
    sx, sy = tx * tx * (3 - 2 * tx), ty * ty * (3 - 2 * ty)
    a, b = hash01(ix, iy, seed), hash01(ix + 1, iy, seed)
    c, d = hash01(ix, iy + 1, seed), hash01(ix + 1, iy + 1, seed)
    return (a + (b - a) * sx) * (1 - sy) + (c + (d - c) * sx) * sy


def lod_weight(freq_per_m: float | NDArray, footprint_m: NDArray) -> NDArray[np.float32]:
    """1 where a pattern of this frequency has >= 4 px a cycle, 0 at the Nyquist limit."""
    return np.clip(2.0 - 4.0 * freq_per_m * footprint_m, 0.0, 1.0).astype(np.float32)


def fbm(x: NDArray, y: NDArray, footprint_m: NDArray, seed: int, base_freq: float, octaves: int = 5) -> NDArray[np.float32]:
    """Band-limited fractal noise, zero mean, roughly in [-0.5, 0.5]."""
    out = np.zeros(np.shape(x), dtype=np.float32)
    amp, freq = 1.0, base_freq
    for o in range(octaves):
        w = lod_weight(freq, footprint_m)
        if np.any(w > 0):
            out += np.float32(amp) * w * (value_noise(x * freq, y * freq, seed + 101 * o) - 0.5)
        amp *= 0.55
        freq *= 2.0
    return out


def _fade_to_mean(pattern: NDArray, mean: float, w: NDArray) -> NDArray[np.float32]:
    return (w * pattern + (1 - w) * mean).astype(np.float32)


def surface_luminance(kind: NDArray, scale: NDArray, u: NDArray, v: NDArray, footprint_m: NDArray, seed: NDArray) -> NDArray[np.float32]:
    """Luminance factor (~0.2..1.3) of façade/box surfaces; per-pixel arrays of one kind-mix."""
    lum = np.ones(u.shape, dtype=np.float32)
    for kd in range(NUM_KINDS):
        m = kind == kd
        if not np.any(m):
            continue
        uu, vv, fp, sc = u[m], v[m], footprint_m[m], scale[m]
        sd = int(seed[m][0]) if kd == KIND_NOISE else 7 + kd
        if kd == KIND_BRICKS:
            bh = 0.12 * sc
            bw = 2.6 * bh
            row = np.floor(vv / bh)
            uo = uu / bw + 0.5 * (row % 2)
            col = np.floor(uo)
            mortar = ((uo - col) < 0.08) | ((vv / bh - row) < 0.15)
            brick = 0.75 + 0.4 * hash01(col, row, sd)
            pat = np.where(mortar, 0.45, brick)
            p = _fade_to_mean(pat, 0.8, lod_weight(1.0 / bh, fp))
        elif kd == KIND_WINDOWS:
            cw, ch = 2.2 * sc, 3.0 * sc
            cu, cv = uu / cw, vv / ch
            iu, iv = np.floor(cu), np.floor(cv)
            fu, fv = cu - iu, cv - iv
            win = (fu > 0.2) & (fu < 0.8) & (fv > 0.3) & (fv < 0.85)
            pat = np.where(win, 0.25 + 0.5 * hash01(iu, iv, sd), 1.0)
            p = _fade_to_mean(pat, 0.8, lod_weight(3.0 / cw, fp))
        elif kd == KIND_CHECKER:
            c = 0.5 * sc
            pat = np.where((np.floor(uu / c) + np.floor(vv / c)) % 2 == 0, 1.15, 0.6)
            p = _fade_to_mean(pat, 0.875, lod_weight(1.0 / c, fp))
        else:
            p = np.ones(uu.shape, dtype=np.float32)
        noise = fbm(uu, vv, fp, sd, base_freq=0.35 / sc.mean(), octaves=6)
        lum[m] = p * (1.0 + 0.9 * noise)
    return lum


def ground_rgb(x: NDArray, y: NDArray, footprint_m: NDArray, seed: int) -> NDArray[np.float32]:
    """Ground: asphalt/gravel/grass patches with fine grain, in [0, 1] RGB."""
    patch = value_noise(x * 0.05, y * 0.05, seed) + 0.5 * value_noise(x * 0.13, y * 0.13, seed + 1)
    grass = np.clip((patch - 0.85) * 3.0, 0.0, 1.0)[:, None]
    asphalt = np.array([0.42, 0.41, 0.40], dtype=np.float32)
    green = np.array([0.30, 0.45, 0.22], dtype=np.float32)
    base = asphalt * (1 - grass) + green * grass
    grain = fbm(x, y, footprint_m, seed + 5, base_freq=0.4, octaves=7)
    # tiles / road marks: a sparse pattern of bright slabs at 2 m scale
    tiles = hash01(np.floor(x / 2.0), np.floor(y / 2.0), seed + 9)
    slab = np.where(tiles > 0.9, 0.35, 0.0) * lod_weight(0.5, footprint_m)
    return np.clip(base * (1.0 + 1.2 * grain + slab)[:, None], 0.0, 1.0)


def sky_rgb(d_world: NDArray, seed: int) -> NDArray[np.float32]:
    """Far background by direction: a noisy mountain skyline under a cloudy gradient sky."""
    el = np.arcsin(np.clip(d_world[:, 2], -1.0, 1.0))
    az = np.arctan2(d_world[:, 1], d_world[:, 0])
    a = (az + np.pi) * 6.0
    ridge = 0.04 + 0.12 * value_noise(a, np.zeros_like(a), seed) + 0.05 * value_noise(a * 4, np.ones_like(a), seed)
    mountain = el < ridge
    fp = np.full(el.shape, 0.01, dtype=np.float32)
    m_tex = 0.35 + 0.6 * fbm(a * 3, el * 60, fp, seed + 3, 1.0, 4)
    sky_grad = np.clip(el / 0.8, 0.0, 1.0)
    clouds = np.clip(0.5 + 1.5 * fbm(a * 0.8, el * 8, fp, seed + 4, 1.0, 4), 0.0, 1.0)
    sky = (1 - sky_grad)[:, None] * np.array([0.75, 0.82, 0.92]) + sky_grad[:, None] * np.array([0.35, 0.5, 0.85])
    sky = sky * (1 - 0.5 * clouds[:, None]) + 0.5 * clouds[:, None]
    mcol = m_tex[:, None] * np.array([0.45, 0.5, 0.42])
    return np.where(mountain[:, None], mcol, sky).astype(np.float32)
