"""Real cameras: intrinsics + distortion (:class:`CameraModel`), calibration readers, the remap into
the model's virtual camera (:class:`CameraRemap`).

Why: the network was trained on one camera (the manifest's ``camera``: pinhole K at the input
size).  A real camera has its own focal length, principal point, distortion and resolution;
stretching its frames to the input size shows the network a different geometry (a different
optical flow for the same motion).  :class:`CameraRemap` maps each frame into the virtual
camera with one precomputed map: undistort, then rescale / crop to the virtual camera's field
of view (pixels the real camera does not see are 0, as holes in depth are).

Conventions: pixel coordinates are OpenCV's (pixel ``(u, v)`` has its centre at ``(u, v)``),
as Kalibr, EuRoC and KITTI calibrations are.  Distortion models:

* ``"none"`` -- pinhole;
* ``"radtan"`` -- radial-tangential ``[k1, k2, p1, p2(, k3)]`` (Kalibr ``radtan``, EuRoC
  ``radial-tangential``, ROS ``plumb_bob``), OpenCV's standard model;
* ``"equidistant"`` -- Kannala-Brandt ``[k1, k2, k3, k4]`` (Kalibr ``equidistant``, OpenCV ``fisheye``).

Readers (every bad input raises :class:`~dbvio_runtime.errors.CalibrationError` naming the file
and the key): :func:`read_kalibr_camchain` (``camchain.yaml`` / ``camchain-imucam.yaml``),
:func:`read_euroc_camera` (``sensor.yaml``), :func:`read_kitti_calib` (``calib.txt``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .calib_yaml import read_calib_yaml
from .errors import CalibrationError, CameraMismatchError, InputError

#: accepted spellings of each distortion model (Kalibr, EuRoC, ROS, OpenCV)
DISTORTION_ALIASES = {
    "none": "none", "pinhole": "none", "": "none",
    "radtan": "radtan", "radial-tangential": "radtan", "plumb_bob": "radtan", "radial_tangential": "radtan",
    "equidistant": "equidistant", "equi": "equidistant", "fisheye": "equidistant", "kannala_brandt": "equidistant",
}
_N_COEFFS = {"none": (0,), "radtan": (4, 5), "equidistant": (4,)}


@dataclass(frozen=True)
class CameraModel:
    """A calibrated camera: pinhole intrinsics (OpenCV pixel convention), distortion, resolution."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: str = "none"
    coeffs: tuple[float, ...] = ()
    #: where it was read from (for error messages)
    source: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        model = DISTORTION_ALIASES.get(str(self.distortion).lower())
        if model is None:
            raise InputError(f"camera {self.source or ''}: unknown distortion model {self.distortion!r}; "
                             f"known: {sorted(set(DISTORTION_ALIASES))}")
        object.__setattr__(self, "distortion", model)
        coeffs = tuple(float(c) for c in self.coeffs)
        if len(coeffs) not in _N_COEFFS[model] and not (model == "none" and all(c == 0 for c in coeffs)):
            raise InputError(f"camera {self.source or ''}: {model} distortion needs {_N_COEFFS[model]} "
                             f"coefficients, got {len(coeffs)}")
        if model == "radtan" and all(c == 0.0 for c in coeffs):
            model = "none"  # radtan with zero coefficients is the pinhole (equidistant with zeros is not)
            object.__setattr__(self, "distortion", model)
        object.__setattr__(self, "coeffs", coeffs if model != "none" else ())
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 8 <= int(v) <= 65536:
                raise InputError(f"camera {self.source or ''}: {name} must be an int in [8, 65536], got {v!r}")
            object.__setattr__(self, name, int(v))
        vals = [float(getattr(self, n)) for n in ("fx", "fy", "cx", "cy")]
        if not all(np.isfinite(vals)) or vals[0] <= 0 or vals[1] <= 0 or not all(np.isfinite(coeffs)):
            raise InputError(f"camera {self.source or ''}: intrinsics must be finite with fx, fy > 0, got {vals}")
        for n, v in zip(("fx", "fy", "cx", "cy"), vals):
            object.__setattr__(self, n, v)

    # ------------------------------------------------------------------ construction / access
    @classmethod
    def pinhole(cls, K: Any, size_hw: tuple[int, int], source: str = "") -> CameraModel:
        """An undistorted camera from a 3x3 ``K`` and ``(height, width)``."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise InputError(f"K must be 3x3, got {K.shape}")
        return cls(int(size_hw[1]), int(size_hw[0]), K[0, 0], K[1, 1], K[0, 2], K[1, 2], source=source)

    @property
    def K(self) -> NDArray[np.float64]:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def D(self) -> NDArray[np.float64]:
        """Distortion coefficients as OpenCV takes them."""
        return np.asarray(self.coeffs, dtype=np.float64)

    @property
    def size_hw(self) -> tuple[int, int]:
        return (self.height, self.width)

    def scaled(self, height: int, width: int) -> CameraModel:
        """The same camera (same field of view) resampled to ``height x width`` pixels."""
        sx, sy = width / self.width, height / self.height
        return replace(self, width=int(width), height=int(height), fx=self.fx * sx, fy=self.fy * sy,
                       cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5)

    def to_dict(self) -> dict[str, Any]:
        return {"model": "pinhole", "distortion": self.distortion, "coeffs": list(self.coeffs),
                "K": self.K.tolist(), "size_hw": [self.height, self.width]}

    def check_image(self, image: NDArray, what: str = "frame") -> None:
        """Refuse an image whose resolution is not the calibrated one (the calibration would not apply)."""
        if tuple(image.shape[:2]) != self.size_hw:
            raise CameraMismatchError(f"{what}: size {image.shape[1]}x{image.shape[0]} (WxH) disagrees with the "
                                      f"camera's resolution {self.width}x{self.height}"
                                      + (f" ({self.source})" if self.source else ""))

    # ------------------------------------------------------------------ geometry
    def project_normalised(self, xy: NDArray) -> NDArray[np.float64]:
        """Normalised pinhole coordinates ``(x/z, y/z)`` ``(N, 2)`` -> distorted pixels ``(N, 2)``."""
        import cv2

        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if self.distortion == "none":
            return pts * [self.fx, self.fy] + [self.cx, self.cy]
        obj = np.concatenate([pts, np.ones((pts.shape[0], 1))], 1).reshape(-1, 1, 3)
        zero = np.zeros(3)
        if self.distortion == "equidistant":
            out, _ = cv2.fisheye.projectPoints(obj, zero, zero, self.K, self.D)
        else:
            out, _ = cv2.projectPoints(obj, zero, zero, self.K, self.D)
        return out.reshape(-1, 2)

    def unproject_normalised(self, uv: NDArray) -> NDArray[np.float64]:
        """Distorted pixels ``(N, 2)`` -> normalised pinhole coordinates ``(x/z, y/z)`` ``(N, 2)``."""
        import cv2

        pts = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        if self.distortion == "none":
            return (pts.reshape(-1, 2) - [self.cx, self.cy]) / [self.fx, self.fy]
        if self.distortion == "equidistant":
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
            out = cv2.fisheye.undistortPoints(pts, self.K, self.D, criteria=crit)
        else:
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
            out = cv2.undistortPoints(pts, self.K, self.D, None, None, None, crit)
        return out.reshape(-1, 2)

    def pixel_grid(self) -> NDArray[np.float64]:
        """``(H*W, 2)`` pixel centres ``(u, v)`` row by row."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        return np.stack([u.ravel(), v.ravel()], 1)


# ---------------------------------------------------------------------- remap into the virtual camera
#: below this fraction of the virtual view seen by the real camera, :class:`PartialViewWarning`
MIN_VIEW_COVERAGE = 0.95


class PartialViewWarning(UserWarning):
    """The real camera sees only part of the model's virtual view (its field of view is narrower, or
    its principal point is far off-centre): the rest of every remapped frame is black.

    Why a warning: the network was trained on frames that fill the view.  On two wide-world held-out
    drives whose sensors saw 76-79 % of it, a model trained on full views scored 36-43 % t_rel, and
    11-12 % on the same drives with the whole view seen (README, "The wide world").  Remedy: a
    model whose virtual camera (``preprocessing.camera`` in its manifest) lies inside this camera's
    view.  ``coverage`` is the fraction seen."""

    def __init__(self, coverage: float, camera: str):
        self.coverage = coverage
        super().__init__(f"the camera{(' (' + camera + ')') if camera else ''} sees {100 * coverage:.0f} % of the "
                         f"model's virtual view (< {100 * MIN_VIEW_COVERAGE:.0f} %): the rest of each frame is black, "
                         "which the network was not trained on; expect larger errors (use a model whose virtual "
                         "camera lies inside this camera's view)")


class CameraRemap:
    """One precomputed map from a real camera into the model's virtual camera (pinhole, or the
    training camera's own distortion when it had one).

    The output has the virtual camera's field of view at ``oversample`` times its resolution
    (default: about the real camera's own pixel density, at most 4x), so the odometer's
    ``cv2.INTER_AREA`` resize to the input size (the training pre-processing) then averages
    instead of aliasing.  Frames are remapped bilinearly, depth by nearest neighbour (depth
    must not blend a foreground edge with the background); pixels outside the real image are 0.
    """

    def __init__(self, source: CameraModel, target: CameraModel, oversample: int | None = None):
        import cv2

        if oversample is None:
            oversample = int(np.clip(np.round(min(source.fx / target.fx, source.fy / target.fy)), 1, 4))
        if isinstance(oversample, bool) or not isinstance(oversample, int) or not 1 <= oversample <= 16:
            raise InputError(f"oversample must be an int in [1, 16], got {oversample!r}")
        self.source, self.target, self.oversample = source, target, oversample
        self.output = target.scaled(target.height * oversample, target.width * oversample)
        #: the real camera already is the (oversampled) virtual one: frames pass unchanged
        self.identity = (source.distortion == self.output.distortion and source.size_hw == self.output.size_hw
                         and np.allclose(source.K, self.output.K, rtol=0, atol=1e-6)
                         and np.allclose(source.coeffs, self.output.coeffs))
        xy = self.output.unproject_normalised(self.output.pixel_grid())
        uv = source.project_normalised(xy).astype(np.float32).reshape(self.output.height, self.output.width, 2)
        mx, my = np.ascontiguousarray(uv[..., 0]), np.ascontiguousarray(uv[..., 1])
        outside = (mx < -0.5) | (mx > source.width - 0.5) | (my < -0.5) | (my > source.height - 0.5)
        mx[outside], my[outside] = -10.0, -10.0  # -> border value
        #: fraction of the virtual image the real camera sees
        self.coverage = float(1.0 - outside.mean())
        self._map_linear = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        self._map_nearest = (mx, my)

    def frame(self, image: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """A frame of the real camera (any channels) in the virtual camera, bilinear."""
        import cv2

        self.source.check_image(image, "frame")
        if self.identity:
            return image
        return cv2.remap(image, self._map_linear[0], self._map_linear[1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def depth(self, depth_m: NDArray[np.floating]) -> NDArray[np.float32]:
        """A depth map in the real camera's pixels, in the virtual camera (nearest; holes stay 0).

        The virtual camera shares the real one's centre and orientation (only the projection
        differs), so z-depth values carry over unchanged.
        """
        import cv2

        d = np.asarray(depth_m, dtype=np.float32)
        self.source.check_image(d, "depth")
        d = np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)
        if self.identity:
            return d
        return cv2.remap(d, self._map_nearest[0], self._map_nearest[1], cv2.INTER_NEAREST,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)


# ---------------------------------------------------------------------- rigid transforms
def check_rigid(T: Any, path: str | Path | None, key: str, atol: float = 1e-4) -> NDArray[np.float64]:
    """A 4x4 rigid transform from a calibration file, or :class:`CalibrationError` naming the key."""
    try:
        a = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError("expected a 4x4 matrix of numbers", path, key) from None
    if a.size == 16:
        a = a.reshape(4, 4)
    if a.shape == (3, 4):
        a = np.vstack([a, [0.0, 0.0, 0.0, 1.0]])
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise CalibrationError(f"expected a finite 4x4 (or 3x4) matrix, got shape {a.shape}", path, key)
    if not np.allclose(a[3], [0, 0, 0, 1]):
        raise CalibrationError(f"last row must be [0, 0, 0, 1], got {a[3].tolist()}", path, key)
    R = a[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > atol or np.linalg.det(R) <= 0:
        raise CalibrationError(f"rotation is not orthonormal with det +1 (|R^T R - I| = {err:.2e}, "
                               f"det {np.linalg.det(R):.4f})", path, key)
    # re-orthonormalise the few 1e-9s calibration files print
    U, _, Vt = np.linalg.svd(R)
    a[:3, :3] = U @ Vt
    return a


def _num_list(doc: dict, key: str, n: tuple[int, ...], path: Path, where: str = "") -> list[float]:
    full = f"{where}.{key}" if where else key
    if key not in doc or doc[key] is None:
        raise CalibrationError("missing key", path, full)
    v = doc[key]
    if not isinstance(v, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise CalibrationError(f"expected a list of numbers, got {v!r}", path, full)
    if len(v) not in n:
        raise CalibrationError(f"expected {' or '.join(map(str, n))} numbers, got {len(v)}", path, full)
    return [float(x) for x in v]


def _camera_from(doc: dict, path: Path, where: str, model_key: str, dist_model_key: str,
                 coeff_key: str) -> CameraModel:
    proj = doc.get(model_key, "pinhole")
    if str(proj).lower() != "pinhole":
        raise CalibrationError(f"unknown camera model {proj!r} (supported: pinhole with radtan / "
                               "equidistant distortion)", path, f"{where}.{model_key}" if where else model_key)
    fx, fy, cx, cy = _num_list(doc, "intrinsics", (4,), path, where)
    w, h = _num_list(doc, "resolution", (2,), path, where)
    dist = str(doc.get(dist_model_key, "none") or "none").lower()
    dkey = f"{where}.{dist_model_key}" if where else dist_model_key
    if dist not in DISTORTION_ALIASES:
        raise CalibrationError(f"unknown distortion model {dist!r}; known: {sorted(set(DISTORTION_ALIASES))}",
                               path, dkey)
    coeffs: list[float] = []
    if DISTORTION_ALIASES[dist] != "none":
        coeffs = _num_list(doc, coeff_key, _N_COEFFS[DISTORTION_ALIASES[dist]], path, where)
    if w != int(w) or h != int(h):
        raise CalibrationError(f"resolution must be integers, got {[w, h]}", path,
                               f"{where}.resolution" if where else "resolution")
    try:
        return CameraModel(int(w), int(h), fx, fy, cx, cy, dist, tuple(coeffs), source=f"{path}:{where or 'camera'}")
    except InputError as e:
        raise CalibrationError(str(e), path, where or "intrinsics") from None


# ---------------------------------------------------------------------- Kalibr
@dataclass(frozen=True)
class KalibrCamera:
    """One camera of a Kalibr camchain.

    ``T_cam_imu`` maps IMU-frame points into this camera (camera <- IMU, Kalibr's name);
    ``T_body_cam`` is its inverse (the odometer's convention, body = IMU).  ``T_cn_cnm1``:
    this camera <- the previous one.  ``timeshift_cam_imu``: Kalibr's sign, ``t_imu = t_cam + shift``.
    """

    name: str
    camera: CameraModel
    T_cam_imu: NDArray[np.float64] | None
    T_cn_cnm1: NDArray[np.float64] | None
    timeshift_cam_imu: float
    rostopic: str | None

    @property
    def T_body_cam(self) -> NDArray[np.float64]:
        if self.T_cam_imu is None:
            raise CalibrationError("no T_cam_imu: this is a camchain.yaml without the IMU (use "
                                   "camchain-imucam.yaml)", self.camera.source.rsplit(":", 1)[0], f"{self.name}.T_cam_imu")
        from .geometry import se3_inverse

        return se3_inverse(self.T_cam_imu)


def read_kalibr_camchain(path: str | Path) -> list[KalibrCamera]:
    """Every ``camN`` of a Kalibr ``camchain.yaml`` / ``camchain-imucam.yaml``, in order."""
    p = Path(path)
    doc = read_calib_yaml(p)
    names = sorted((k for k in doc if k.startswith("cam") and k[3:].isdigit()), key=lambda k: int(k[3:]))
    if not names:
        raise CalibrationError("no camN entries (is this a Kalibr camchain?)", p, "cam0")
    if names != [f"cam{i}" for i in range(len(names))]:
        raise CalibrationError(f"cameras must be cam0..cam{len(names) - 1}, got {names}", p, names[0])
    out = []
    for n in names:
        d = doc[n]
        if not isinstance(d, dict):
            raise CalibrationError("expected a mapping", p, n)
        cam = _camera_from(d, p, n, "camera_model", "distortion_model", "distortion_coeffs")
        T_ci = check_rigid(d["T_cam_imu"], p, f"{n}.T_cam_imu") if "T_cam_imu" in d else None
        T_cc = check_rigid(d["T_cn_cnm1"], p, f"{n}.T_cn_cnm1") if "T_cn_cnm1" in d else None
        shift = d.get("timeshift_cam_imu", 0.0)
        if isinstance(shift, bool) or not isinstance(shift, (int, float)) or not np.isfinite(shift):
            raise CalibrationError(f"expected seconds, got {shift!r}", p, f"{n}.timeshift_cam_imu")
        topic = d.get("rostopic")
        out.append(KalibrCamera(n, cam, T_ci, T_cc, float(shift), None if topic is None else str(topic)))
    if len(out) > 1:
        for c in out[1:]:
            if c.T_cn_cnm1 is None and c.T_cam_imu is None:
                raise CalibrationError("missing key (needed to relate it to cam0)", p, f"{c.name}.T_cn_cnm1")
    return out


def kalibr_T_cam_cam0(cams: list[KalibrCamera], i: int) -> NDArray[np.float64]:
    """camera i <- camera 0, by chaining ``T_cn_cnm1`` (or from the IMU extrinsics when absent)."""
    from .geometry import se3_inverse

    T = np.eye(4)
    for j in range(1, i + 1):
        c = cams[j]
        if c.T_cn_cnm1 is not None:
            T = c.T_cn_cnm1 @ T
        else:
            T = c.T_cam_imu @ se3_inverse(cams[j - 1].T_cam_imu) @ T
    return T


# ---------------------------------------------------------------------- EuRoC
def read_euroc_T_BS(path: str | Path) -> NDArray[np.float64]:
    """``T_BS`` (body <- sensor) of a EuRoC ``sensor.yaml``."""
    p = Path(path)
    doc = read_calib_yaml(p)
    tbs = doc.get("T_BS")
    if not isinstance(tbs, dict) or "data" not in tbs:
        raise CalibrationError("missing key (expected T_BS: {rows: 4, cols: 4, data: [16 numbers]})", p, "T_BS.data")
    data = tbs["data"]
    if not isinstance(data, list) or len(data) != 16:
        raise CalibrationError(f"expected 16 numbers, got {data!r:.60}", p, "T_BS.data")
    return check_rigid(data, p, "T_BS")


def read_euroc_camera(cam_yaml: str | Path, imu_yaml: str | Path | None = None
                      ) -> tuple[CameraModel, NDArray[np.float64]]:
    """``(CameraModel, T_body_cam)`` of a EuRoC camera: ``T_body_cam = inv(T_BS_imu) @ T_BS_cam``.

    EuRoC's body frame is the IMU's (``T_BS`` of imu0 is the identity there); when an
    ``imu_yaml`` with another ``T_BS`` is given it is taken out, so the result is IMU <- camera.
    """
    from .geometry import se3_inverse

    p = Path(cam_yaml)
    doc = read_calib_yaml(p)
    cam = _camera_from(doc, p, "", "camera_model", "distortion_model", "distortion_coefficients")
    T = read_euroc_T_BS(p)
    if imu_yaml is not None and Path(imu_yaml).is_file():
        T = se3_inverse(read_euroc_T_BS(imu_yaml)) @ T
    return cam, T


# ---------------------------------------------------------------------- KITTI
def read_kitti_calib_keys(path: str | Path) -> dict[str, tuple[NDArray[np.float64], int]]:
    """``KEY: v1 v2 ...`` lines -> {KEY: (values, line)}; non-numeric lines (calib_time) are skipped."""
    p = Path(path)
    if not p.is_file():
        raise CalibrationError("missing calibration file", p)
    out: dict[str, tuple[NDArray[np.float64], int]] = {}
    with open(p, encoding="utf-8", errors="replace") as f:
        for ln, raw in enumerate(f, start=1):
            key, sep, rest = raw.partition(":")
            if not sep:
                continue
            try:
                vals = np.array([float(x) for x in rest.split()])
            except ValueError:
                continue
            if vals.size and not np.all(np.isfinite(vals)):
                raise CalibrationError("holds NaN or Inf", p, key.strip(), ln)
            out[key.strip()] = (vals, ln)
    return out


def kitti_calib_value(keys: dict, key: str, size: int, path: str | Path) -> NDArray[np.float64]:
    if key not in keys:
        raise CalibrationError(f"no '{key}:' line", path, key)
    vals, ln = keys[key]
    if vals.size != size:
        raise CalibrationError(f"needs {size} numbers, got {vals.size}", path, key, ln)
    return vals


@dataclass(frozen=True)
class KittiStereo:
    """KITTI odometry's rectified colour pair: ``left`` (P2, image_2), ``right`` (P3, image_3).

    ``T_right_left``: right camera <- left camera (a pure translation, rectified);
    ``T_cam0_left``: rectified cam0 (the poses' frame) <- left camera.
    """

    left: CameraModel
    right: CameraModel
    T_right_left: NDArray[np.float64]
    T_cam0_left: NDArray[np.float64]


def read_kitti_calib(path: str | Path, image_size_hw: tuple[int, int], left: str = "P2",
                     right: str = "P3") -> KittiStereo:
    """Cameras of a KITTI odometry ``calib.txt`` (it has no resolution: give the images')."""
    p = Path(path)
    keys = read_kitti_calib_keys(p)
    P = {k: kitti_calib_value(keys, k, 12, p).reshape(3, 4) for k in (left, right)}
    cams, t = {}, {}
    for k, Pk in P.items():
        K = Pk[:, :3]
        if abs(K[0, 1]) > 1e-9 or abs(K[1, 0]) > 1e-9 or abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9 \
                or abs(K[2, 2] - 1) > 1e-9:
            raise CalibrationError("expected a rectified projection K [I | t] with K upper-triangular, "
                                   "K[2, 2] = 1", p, k, keys[k][1])
        try:
            cams[k] = CameraModel.pinhole(K, image_size_hw, source=f"{p}:{k}")
        except InputError as e:
            raise CalibrationError(str(e), p, k, keys[k][1]) from None
        t[k] = np.linalg.solve(K, Pk[:, 3])  # camera k <- cam0 translation
    T_l0 = np.eye(4)
    T_l0[:3, 3] = t[left]
    T_r0 = np.eye(4)
    T_r0[:3, 3] = t[right]
    from .geometry import se3_inverse

    return KittiStereo(cams[left], cams[right], T_r0 @ se3_inverse(T_l0), se3_inverse(T_l0))
