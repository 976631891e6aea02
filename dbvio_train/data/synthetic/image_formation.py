"""Camera and image formation of the synthetic world: a real sensor's view, as the runtime will undo it.

Why: a model trained on perfect pinhole frames meets, at deployment, another focal length and
resolution, lens distortion undone by :class:`dbvio_runtime.camera.CameraRemap`, grey sensors,
auto-exposure steps, noise, motion blur and JPEG.  Each sequence draws one sensor and one
imaging chain (:func:`sample_camera_and_imaging`), recorded in its metadata; every frame then
goes through the chain in the order of the physics:

1. render a pinhole view covering the sensor's field of view (:func:`cover_camera`);
2. optics and motion: :func:`motion_blur` (motion during the exposure), :func:`rolling_shutter`
   (row-by-row capture, optional), :func:`distort` (the lens: pinhole -> the sensor's model),
   :func:`vignette`;
3. sensor: :func:`expose` (exposure / gain, auto-exposure changes), :func:`sensor_noise` (shot
   and read noise, saturation);
4. ISP: :func:`to_grayscale`, :func:`gamma_encode`, :func:`jpeg`;
5. deployment: the runtime's own :class:`~dbvio_runtime.camera.CameraRemap` from the sensor into
   the model's virtual camera (the training camera), exactly as ``dbvio-run`` applies it.

Images between the steps are float32 linear RGB in [0, 1] (``H, W, 3``); the renderer's output is
taken as display-referred with gamma 2.2 (:func:`linearise`).  Every function is pure and
seeded by its caller.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from dbvio_runtime.camera import CameraModel, CameraRemap
from dbvio_runtime.errors import InputError
from dbvio_runtime.formats import decode_image_bytes

FAMILIES = ("train", "ood")
DISPLAY_GAMMA = 2.2


# ---------------------------------------------------------------------- cameras
def cover_camera(sensor: CameraModel, oversample: float = 1.0, margin: float = 1.02) -> CameraModel:
    """A centred pinhole camera whose view covers ``sensor``'s (distorted) view, about ``oversample`` x its pixels."""
    w, h = sensor.width, sensor.height
    edge = np.concatenate([np.stack([np.arange(w), np.full(w, y)], 1) for y in (-0.5, h - 0.5)]
                          + [np.stack([np.full(h, x), np.arange(h)], 1) for x in (-0.5, w - 0.5)]).astype(np.float64)
    xy = sensor.unproject_normalised(edge)
    ax, ay = np.abs(xy[:, 0]).max() * margin, np.abs(xy[:, 1]).max() * margin
    f = max(sensor.fx, sensor.fy) * oversample
    cw, ch = int(np.ceil(2 * ax * f)), int(np.ceil(2 * ay * f))
    return CameraModel(max(cw, 8), max(ch, 8), f, f, (max(cw, 8) - 1) / 2, (max(ch, 8) - 1) / 2,
                       source=f"cover of {sensor.source or 'sensor'}")


def render_K(cam: CameraModel) -> NDArray[np.float64]:
    """``cam``'s K in the renderer's pixel convention (pixel (u, v) is cast through u + 0.5)."""
    K = cam.K.copy()
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    return K


# ---------------------------------------------------------------------- optics and motion
@lru_cache(maxsize=16)
def _rays(cam: CameraModel, h: int, w: int) -> NDArray[np.float64]:
    """``(h, w, 3)`` rays ``(x, y, 1)`` of every pixel of ``cam`` (computed once per camera: every
    blur tap and the rolling shutter of every frame reuse them)."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    xy = cam.unproject_normalised(np.stack([u, v], -1).reshape(-1, 2)).reshape(h, w, 2)
    rays = np.concatenate([xy, np.ones((h, w, 1))], -1)
    rays.flags.writeable = False
    return rays


def _reproject_maps(depth: NDArray, cam: CameraModel, T_ref_other: NDArray) -> tuple[NDArray, NDArray]:
    """Where pixel p's scene point (seen at p by camera 'other', depth from the reference frame)
    lies in the reference image.  ``T_ref_other``: (4, 4) or one per row (H, 4, 4); ``cam``: a pinhole
    camera (the cover), its rays :meth:`~dbvio_runtime.camera.CameraModel.unproject_normalised`."""
    h, w = depth.shape
    z = np.where(depth > 0, depth, 1e4)[..., None]  # background: far away, only rotation moves it
    X = _rays(cam, h, w) * z
    T = np.asarray(T_ref_other, dtype=np.float64)
    if T.ndim == 2:
        Y = X @ T[:3, :3].T + T[:3, 3]
    else:  # per row: (h, w, 3) @ (h, 3, 3), one rotation per row
        Y = X @ T[:, :3, :3].transpose(0, 2, 1) + T[:, None, :3, 3]
    zz = np.maximum(Y[..., 2], 1e-6)
    return ((cam.fx * Y[..., 0] / zz + cam.cx).astype(np.float32), (cam.fy * Y[..., 1] / zz + cam.cy).astype(np.float32))


def motion_blur(img: NDArray, depth: NDArray, cam: CameraModel, T_ref_at: list[NDArray]) -> NDArray[np.float32]:
    """The image integrated over the exposure: the mean over the camera poses ``T_ref_at``
    (reference camera <- camera at each instant of the exposure) of the reference image seen
    from there.  A still camera (all identity) returns ``img`` unchanged."""
    import cv2

    acc = np.zeros(img.shape, dtype=np.float32)
    for T in T_ref_at:
        mx, my = _reproject_maps(depth, cam, T)
        acc += cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return acc / len(T_ref_at)


def rolling_shutter(img: NDArray, depth: NDArray, cam: CameraModel, T_ref_row: NDArray) -> NDArray[np.float32]:
    """Row r captured at its own instant: ``T_ref_row`` (H, 4, 4) = reference camera <- camera at row r."""
    import cv2

    mx, my = _reproject_maps(depth, cam, T_ref_row)
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def distort(img: NDArray, cover: CameraModel, sensor: CameraModel, nearest: bool = False) -> NDArray:
    """A pinhole ``cover`` image seen through ``sensor``'s lens (the runtime's remap, run backwards)."""
    remap = CameraRemap(cover, sensor, oversample=1)
    return remap.depth(img) if nearest else remap.frame(img)


def vignette(img: NDArray, strength: float, cam: CameraModel) -> NDArray[np.float32]:
    """Fall-off ``1 - strength * r^2`` with r = 1 at the image corner farthest from the principal point."""
    h, w = img.shape[:2]
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    r2 = ((u - cam.cx) ** 2 + (v - cam.cy) ** 2)
    r2 = r2 / r2.max()
    fall = (1.0 - strength * r2).astype(np.float32)
    return img * (fall[..., None] if img.ndim == 3 else fall)


# ---------------------------------------------------------------------- sensor
def linearise(display: NDArray, gamma: float = DISPLAY_GAMMA) -> NDArray[np.float32]:
    """Display-referred values in [0, 1] -> linear light."""
    return np.power(np.clip(display, 0.0, None), gamma).astype(np.float32)


def expose(lin: NDArray, brightness: float) -> NDArray[np.float32]:
    """Scale linear light by the frame's exposure x gain relative to the nominal (auto-exposure steps)."""
    return (lin * np.float32(brightness)).astype(np.float32)


def sensor_noise(lin: NDArray, rng: np.random.Generator, full_well_e: float, read_noise_e: float,
                 gain: float = 1.0) -> NDArray[np.float32]:
    """Shot (Poisson) and read (Gaussian) noise, then saturation.

    At gain g a full-scale signal collects ``full_well_e / g`` electrons: the variance of an
    output of mean x is ``x * g / full_well_e + (read_noise_e * g / full_well_e)**2``.
    """
    if full_well_e <= 0 or read_noise_e < 0 or gain <= 0:
        raise InputError(f"need full_well_e > 0, read_noise_e >= 0, gain > 0; got {full_well_e}, {read_noise_e}, {gain}")
    per_e = gain / full_well_e  # output units per electron
    electrons = rng.poisson(np.clip(lin, 0.0, None) / per_e).astype(np.float32)
    electrons += rng.normal(0.0, read_noise_e, size=lin.shape).astype(np.float32)
    return np.clip(electrons * np.float32(per_e), 0.0, 1.0)


# ---------------------------------------------------------------------- ISP
def gamma_encode(lin: NDArray, gamma: float) -> NDArray[np.uint8]:
    """Linear light -> 8-bit display values with the sensor's transfer curve ``x ** (1 / gamma)``."""
    return np.round(np.power(np.clip(lin, 0.0, 1.0), 1.0 / gamma) * 255.0).astype(np.uint8)


def to_grayscale(img: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """A monochrome sensor's frame as RGB with three equal channels (the model takes three)."""
    import cv2

    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    return np.repeat(g[..., None], 3, axis=2)


def jpeg(img: NDArray[np.uint8], quality: int) -> NDArray[np.uint8]:
    """JPEG round trip at ``quality``: OpenCV's encoder, decoded by the runtime's one image decoder
    (:func:`dbvio_runtime.formats.decode_image_bytes`, as ``dbvio-run`` decodes a compressed frame)."""
    import cv2

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise InputError("JPEG encoding failed")
    return decode_image_bytes(buf.tobytes(), what="JPEG round trip")


# ---------------------------------------------------------------------- randomisation
Range = tuple[float, float]


@dataclass(frozen=True)
class ImagingConfig:
    """Ranges a sequence's sensor and imaging chain are drawn from (uniform unless said)."""

    #: sensor focal / virtual focal, at the same angular resolution.  At most 1: the sensor sees the
    #: whole virtual view.  Up to 1.25 (until this was measured) a narrower sensor left 20-25 % of the
    #: virtual image black; on two wide held-out drives so drawn (76-79 % of the view) the same imaging
    #: chain with a full view cut t_rel from 36-43 % to 11-12 % for a model trained without borders
    #: (README, "The wide world").  The runtime warns about such a camera (``inputs.Rig.create``).
    focal_scale: Range = (0.8, 1.0)
    resolution_scale: Range = (1.0, 1.5)  # sensor pixels / virtual pixels, per axis
    principal_offset: float = 0.03  # |offset| of the principal point, fraction of the size
    p_radtan: float = 0.45
    p_equidistant: float = 0.2  # else pinhole
    radtan_k1: Range = (-0.3, 0.08)
    radtan_k2: Range = (-0.02, 0.08)
    radtan_p: float = 0.002  # |p1|, |p2|
    equi_k1: Range = (-0.05, 0.05)
    equi_k2: Range = (-0.02, 0.02)
    p_grayscale: float = 0.2
    exposure_ms: Range = (0.5, 8.0)  # motion blur
    gain: Range = (1.0, 4.0)
    brightness: Range = (0.7, 1.3)  # the sequence's mean exposure x gain vs nominal
    brightness_jitter: Range = (0.0, 0.08)  # per-frame auto-exposure wobble (relative)
    brightness_step_prob: float = 0.02  # chance a frame starts a new auto-exposure level
    gamma: Range = (1.9, 2.5)
    full_well_e: Range = (3000.0, 20000.0)
    read_noise_e: Range = (1.0, 6.0)
    vignetting: Range = (0.0, 0.35)
    p_jpeg: float = 0.5
    jpeg_quality: Range = (60.0, 95.0)
    p_rolling_shutter: float = 0.0
    readout_ms: Range = (10.0, 30.0)  # whole-frame readout of a rolling shutter

    @classmethod
    def train(cls) -> ImagingConfig:
        return cls()

    @classmethod
    def ood(cls) -> ImagingConfig:
        """Settings never drawn by :meth:`train`: narrower/wider lenses, strong fisheye or barrel,
        always grey, longer exposures (more blur), more noise, harder JPEG, rolling shutter."""
        return cls(focal_scale=(0.6, 0.75), resolution_scale=(1.6, 2.0), principal_offset=0.05, p_radtan=0.5,
                   p_equidistant=0.5, radtan_k1=(-0.45, -0.35), radtan_k2=(0.1, 0.15), radtan_p=0.004,
                   equi_k1=(0.08, 0.15), equi_k2=(0.03, 0.05), p_grayscale=1.0, exposure_ms=(12.0, 20.0),
                   gain=(4.5, 6.0), brightness=(0.5, 0.65), brightness_jitter=(0.1, 0.14), brightness_step_prob=0.05,
                   gamma=(2.6, 2.9), full_well_e=(2000.0, 2900.0), read_noise_e=(7.0, 10.0), vignetting=(0.4, 0.55),
                   p_jpeg=1.0, jpeg_quality=(40.0, 55.0), p_rolling_shutter=1.0, readout_ms=(30.0, 40.0))


@dataclass(frozen=True)
class ImagingParams:
    """One sequence's sensor and imaging chain (drawn once, recorded with the sequence)."""

    family: str
    sensor: CameraModel
    grayscale: bool
    exposure_s: float
    gain: float
    brightness: float
    brightness_jitter: float
    brightness_step_prob: float
    gamma: float
    full_well_e: float
    read_noise_e: float
    vignetting: float
    jpeg_quality: int  # 0: no JPEG
    readout_s: float  # 0: global shutter
    seed: int

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["sensor"] = self.sensor.to_dict()
        return d


def sample_camera_and_imaging(rng: np.random.Generator, virtual: CameraModel, family: str = "train",
                              config: ImagingConfig | None = None) -> ImagingParams:
    """Draw a sensor (intrinsics, distortion, resolution) and its imaging chain around ``virtual``.

    ``virtual`` is the model's camera (the one the runtime remaps every sensor into); ``family``
    ``"train"`` or ``"ood"`` (held-out settings never drawn in training), or pass ``config``.
    """
    custom = config is not None
    if config is None:
        if family not in FAMILIES:
            raise InputError(f"unknown imaging family {family!r}; choose one of {FAMILIES}")
        config = ImagingConfig.ood() if family == "ood" else ImagingConfig.train()
    c = config
    u = lambda r: float(rng.uniform(*r))  # noqa: E731
    res = u(c.resolution_scale)
    w, h = int(round(virtual.width * res)), int(round(virtual.height * res))
    f = virtual.fx * res * u(c.focal_scale)
    cx = (w - 1) / 2 + rng.uniform(-1, 1) * c.principal_offset * w
    cy = (h - 1) / 2 + rng.uniform(-1, 1) * c.principal_offset * h
    pick = rng.uniform()
    if pick < c.p_radtan:
        model, coeffs = "radtan", (u(c.radtan_k1), u(c.radtan_k2), float(rng.uniform(-1, 1) * c.radtan_p),
                                   float(rng.uniform(-1, 1) * c.radtan_p))
    elif pick < c.p_radtan + c.p_equidistant:
        model, coeffs = "equidistant", (u(c.equi_k1), u(c.equi_k2), 0.0, 0.0)
    else:
        model, coeffs = "none", ()
    sensor = CameraModel(w, h, f, f * virtual.fy / virtual.fx, cx, cy, model, coeffs, source=f"synthetic {family} sensor")
    return ImagingParams(
        family="custom" if custom else family, sensor=sensor,
        grayscale=bool(rng.uniform() < c.p_grayscale), exposure_s=u(c.exposure_ms) * 1e-3, gain=u(c.gain),
        brightness=u(c.brightness), brightness_jitter=u(c.brightness_jitter),
        brightness_step_prob=float(c.brightness_step_prob), gamma=u(c.gamma), full_well_e=u(c.full_well_e),
        read_noise_e=u(c.read_noise_e), vignetting=u(c.vignetting),
        jpeg_quality=int(round(u(c.jpeg_quality))) if rng.uniform() < c.p_jpeg else 0,
        readout_s=u(c.readout_ms) * 1e-3 if rng.uniform() < c.p_rolling_shutter else 0.0,
        seed=int(rng.integers(0, 2**31)))


def brightness_series(params: ImagingParams, n_frames: int) -> NDArray[np.float64]:
    """Per-frame exposure x gain: the sequence's level, occasional auto-exposure steps, a wobble."""
    rng = np.random.default_rng([params.seed, 1])
    level = np.empty(n_frames)
    cur = params.brightness
    for i in range(n_frames):
        if i and rng.uniform() < params.brightness_step_prob:
            cur = params.brightness * rng.uniform(0.7, 1.4)
        level[i] = cur
    return level * (1.0 + params.brightness_jitter * rng.standard_normal(n_frames))


# ---------------------------------------------------------------------- the chain
class ImageFormation:
    """A sequence's imaging chain: renders the cover view and returns what the sensor and the model see.

    ``render(T_world_cam, K, height, width) -> (rgb float [0, 1], depth)``: a pinhole renderer;
    ``pose_at(times_s) -> (n, 4, 4)`` T_world_cam at any instants (motion blur, rolling shutter).
    ``noise_stream``: which noise draws this camera takes; a stereo rig's two cameras share the
    sensor model and the exposure series (one trigger, one auto-exposure) but not their noise.
    """

    def __init__(self, params: ImagingParams, virtual: CameraModel, render: Callable, pose_at: Callable,
                 n_frames: int, blur_taps: int = 5, noise_stream: int = 2):
        self.params, self.virtual = params, virtual
        self.cover = cover_camera(params.sensor)
        self.K_cover = render_K(self.cover)
        self._render, self._pose_at = render, pose_at
        self.to_sensor = CameraRemap(self.cover, params.sensor, oversample=1)
        self.to_virtual = CameraRemap(params.sensor, virtual, oversample=1)  # what dbvio-run applies
        self.brightness = brightness_series(params, n_frames)
        self.blur_taps = blur_taps
        self.noise_stream = int(noise_stream)

    def sensor_frame(self, i: int, t_s: float) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """Frame ``i`` (mid-exposure time ``t_s``) as the sensor records it, and its depth in sensor pixels."""
        p = self.params
        T_mid = self._pose_at(np.array([t_s]))[0]
        rgb, depth = self._render(T_mid, self.K_cover, self.cover.height, self.cover.width)
        lin = linearise(rgb)
        T_mid_inv = np.linalg.inv(T_mid)
        if p.exposure_s > 0 and self.blur_taps > 1:
            ts = t_s + p.exposure_s * (np.linspace(0.0, 1.0, self.blur_taps) - 0.5)
            lin = motion_blur(lin, depth, self.cover, list(T_mid_inv @ self._pose_at(ts)))
        if p.readout_s > 0:
            rows = t_s + p.readout_s * ((np.arange(self.cover.height) + 0.5) / self.cover.height - 0.5)
            lin = rolling_shutter(lin, depth, self.cover, T_mid_inv @ self._pose_at(rows))
        lin = self.to_sensor.frame(lin)
        depth_s = self.to_sensor.depth(depth)
        lin = vignette(lin, p.vignetting, p.sensor)
        lin = expose(lin, float(self.brightness[i]))
        rng = np.random.default_rng([p.seed, self.noise_stream, i])
        lin = sensor_noise(lin, rng, p.full_well_e, p.read_noise_e, p.gain)
        img = gamma_encode(lin, p.gamma)
        if p.grayscale:
            img = to_grayscale(img)
        if p.jpeg_quality:
            img = jpeg(img, p.jpeg_quality)
        return img, depth_s

    def model_frame(self, i: int, t_s: float) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """Frame ``i`` after the runtime's remap into the virtual camera (the model's input), and depth."""
        img, depth_s = self.sensor_frame(i, t_s)
        return self.to_virtual.frame(img), self.to_virtual.depth(depth_s)


def resolve_imaging(imaging: str | ImagingParams, virtual: CameraModel, seed: int) -> ImagingParams:
    """``"train"`` / ``"ood"`` -> this sequence's draw (seeded by the sequence seed); params pass through."""
    if isinstance(imaging, ImagingParams):
        return imaging
    return sample_camera_and_imaging(np.random.default_rng([int(seed), 0x1A6E]), virtual, str(imaging))


def scene_image_formation(params: ImagingParams, virtual: CameraModel, scene, pose_at: Callable,
                          n_frames: int, noise_stream: int = 2) -> ImageFormation:
    """The chain over a :class:`~.scene.Scene` rendered by :mod:`.render` (cached renderers)."""
    from .render import renderer_for

    def render(T, K, h, w):
        return renderer_for(scene, K, h, w).render_float(T)

    return ImageFormation(params, virtual, render, pose_at, n_frames, noise_stream=noise_stream)
