"""`Sequence`: one recorded (or synthesised) run -- frames, IMU stream, GT poses, calibration.

Every data source (synthetic world, EuRoC, KITTI) produces this one abstraction, and every
derived training quantity (IMU windows, AGE attitudes, relative-pose labels) is computed
here with the runtime's own NumPy functions, so training sees exactly what deployment sees.

Conventions (docs/ARCHITECTURE.md): camera frame x right / y down / z forward; poses
``T_world_cam`` 4x4 float64; ``T_bc = T_body_cam`` maps camera-frame points into the IMU
(body) frame; IMU ``(M, 7) = [t_s, gyro_xyz rad/s, acc_xyz m/s^2]`` (specific force, body
frame); labels ``[rotvec, trans]`` of ``delta_t = inv(T_{t-1}) @ T_t``.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dbvio_runtime.errors import InputError
from dbvio_runtime.geometry import se3_relative, se3_to_rotvec_trans
from dbvio_runtime.imu import AttitudeIntegrator, initial_camera_attitude, resample_imu, validate_imu

#: IMU kept around a segment cut out of a sequence (s): AGE's gravity alignment reads its first samples
IMU_SEGMENT_MARGIN_S = 1.0

RgbLoader = Callable[[int], NDArray[np.uint8]]
DepthLoader = Callable[[int], NDArray[np.float32]]


class Sequence:
    """Frames, IMU and ground truth of one run, with the derived training targets.

    ``rgb_loader(i)`` returns frame *i* as uint8 ``(H, W, 3)`` **RGB**; ``depth_loader(i)``
    float32 ``(H, W)`` metres (holes 0/NaN) or the loader is ``None`` when the source has no
    depth.  The AGE start comes from the IMU, never from the GT world (:attr:`initial_attitude`).
    """

    def __init__(
        self,
        name: str,
        times_s: ArrayLike,
        T_world_cam: ArrayLike,
        imu: ArrayLike,
        T_bc: ArrayLike,
        K: ArrayLike,
        image_size: tuple[int, int],
        rgb_loader: RgbLoader,
        depth_loader: DepthLoader | None = None,
        cache_images: bool = False,
    ):
        self.name = str(name)
        self.times_s = np.asarray(times_s, dtype=np.float64)
        self.T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
        n = self.times_s.shape[0]
        if self.times_s.ndim != 1 or n < 2:
            raise InputError(f"{name}: times_s must be (N,) with N >= 2, got {self.times_s.shape}")
        if np.any(np.diff(self.times_s) <= 0) or not np.all(np.isfinite(self.times_s)):
            raise InputError(f"{name}: frame times must be finite and strictly increasing")
        if self.T_world_cam.shape != (n, 4, 4) or not np.all(np.isfinite(self.T_world_cam)):
            raise InputError(f"{name}: T_world_cam must be finite (N, 4, 4) = ({n}, 4, 4), got {self.T_world_cam.shape}")
        self.imu = validate_imu(imu, name=f"{name}: imu", min_samples=2)
        if self.imu[0, 0] > self.times_s[0] + 1e-3 or self.imu[-1, 0] < self.times_s[-1] - 1e-3:
            raise InputError(
                f"{name}: IMU covers [{self.imu[0, 0]:.6f}, {self.imu[-1, 0]:.6f}] s but frames span "
                f"[{self.times_s[0]:.6f}, {self.times_s[-1]:.6f}] s"
            )
        self.T_bc = np.asarray(T_bc, dtype=np.float64)
        self.K = np.asarray(K, dtype=np.float64)
        if self.T_bc.shape != (4, 4) or self.K.shape != (3, 3):
            raise InputError(f"{name}: T_bc must be (4, 4) and K (3, 3), got {self.T_bc.shape}, {self.K.shape}")
        self.image_size = (int(image_size[0]), int(image_size[1]))  # (H, W)
        self._rgb_loader = rgb_loader
        self._depth_loader = depth_loader
        self.cache_images = bool(cache_images)
        self._rgb_cache: dict[int, NDArray[np.uint8]] = {}
        self._depth_cache: dict[int, NDArray[np.float32]] = {}
        self._phi_cache: dict[int, NDArray[np.float64]] = {}
        #: frame ranges ``[(a, b), ...]`` free of gaps (IMU, ground truth) and broken records; None: all
        self.segments: list[tuple[int, int]] | None = None
        #: what the loader cut out (one line each), reported by :func:`split_segments`
        self.dropped: list[str] = []

    # ----------------------------------------------------------------- basics
    def __len__(self) -> int:
        return int(self.times_s.shape[0])

    def __repr__(self) -> str:
        return (
            f"Sequence({self.name!r}, frames={len(self)}, imu={self.imu.shape[0]}, "
            f"image_size={self.image_size}, depth={self.has_depth})"
        )

    @property
    def R_bc(self) -> NDArray[np.float64]:
        """Rotation camera -> body (IMU) frame."""
        return self.T_bc[:3, :3]

    @property
    def has_depth(self) -> bool:
        return self._depth_loader is not None

    def _check_index(self, i: int) -> int:
        i = int(i)
        if not 0 <= i < len(self):
            raise InputError(f"{self.name}: frame index {i} out of range [0, {len(self)})")
        return i

    def load_rgb(self, i: int) -> NDArray[np.uint8]:
        """Frame *i* as uint8 ``(H, W, 3)`` RGB."""
        i = self._check_index(i)
        if i in self._rgb_cache:
            return self._rgb_cache[i]
        img = self._rgb_loader(i)
        if self.cache_images:
            self._rgb_cache[i] = img
        return img

    def load_depth(self, i: int) -> NDArray[np.float32] | None:
        """Depth of frame *i*, float32 ``(H, W)`` metres (holes 0), or ``None`` without depth."""
        i = self._check_index(i)
        if self._depth_loader is None:
            return None
        if i in self._depth_cache:
            return self._depth_cache[i]
        d = self._depth_loader(i)
        if self.cache_images:
            self._depth_cache[i] = d
        return d

    def subsequence(self, a: int, b: int, name: str | None = None) -> "Sequence":
        """Frames ``a <= i < b`` as a sequence of their own (IMU cut to them plus a margin).

        Why: a gap must end one training sequence and start another; AGE then restarts from the
        gravity alignment of the segment's own first samples, as ``dbvio-run`` does after a reset.
        """
        if not 0 <= a < b <= len(self) or b - a < 2:
            raise InputError(f"{self.name}: segment [{a}, {b}) must hold >= 2 of the {len(self)} frames")
        t0, t1 = self.times_s[a], self.times_s[b - 1]
        t = self.imu[:, 0]
        lo = max(int(np.searchsorted(t, t0 - IMU_SEGMENT_MARGIN_S, side="left")) - 1, 0)
        hi = min(int(np.searchsorted(t, t1 + IMU_SEGMENT_MARGIN_S, side="right")) + 1, t.shape[0])
        sub = Sequence(name or f"{self.name}#{a}-{b}", self.times_s[a:b], self.T_world_cam[a:b], self.imu[lo:hi],
                       self.T_bc, self.K, self.image_size, lambda i: self.load_rgb(a + i),
                       None if self._depth_loader is None else (lambda i: self.load_depth(a + i)), False)
        for attr in ("camera", "virtual_camera", "depth_provenance", "time_origin_ns", "T_right_left"):
            if hasattr(self, attr):
                setattr(sub, attr, getattr(self, attr))
        for attr in ("frame_files", "raw_frames", "depth_files"):
            if getattr(self, attr, None) is not None:
                setattr(sub, attr, getattr(self, attr)[a:b])
        sub.parent, sub.parent_range = self.name, (a, b)
        return sub

    # -------------------------------------------------------- derived targets
    @property
    def initial_attitude(self) -> NDArray[np.float64]:
        """``R_world_cam`` of frame 0 in a gravity-aligned (z up, yaw 0) world: AGE's start.

        Computed exactly as the runtime does (``dbvio-run``; an application passes the same):
        gravity alignment of the accelerometer over the first ``GRAVITY_ALIGN_WINDOW_S`` (``dbvio_runtime.imu``),
        composed with ``R_bc`` -- never from ground truth, even where it is gravity aligned,
        so training sees the attitude sequences the deployed odometer will compute.
        """
        return initial_camera_attitude(self.imu, float(self.times_s[0]), self.R_bc)

    def imu_windows(self, k: int) -> NDArray[np.float64]:
        """``(N-1, k+1, 7)``: the runtime's window rule (``resample_imu``) for every frame pair."""
        if int(k) < 1:
            raise InputError(f"k must be >= 1, got {k}")
        k = int(k)
        t_imu = self.imu[:, 0]
        out = np.empty((len(self) - 1, k + 1, 7))
        for i in range(len(self) - 1):
            ta, tb = self.times_s[i], self.times_s[i + 1]
            # a slice with one sample of margin each side interpolates identically and keeps this O(N)
            lo = max(int(np.searchsorted(t_imu, ta, side="right")) - 2, 0)
            hi = min(int(np.searchsorted(t_imu, tb, side="left")) + 2, t_imu.shape[0])
            out[i] = resample_imu(self.imu[lo:hi], ta, tb, k + 1)
        return out

    def age_phi(self, k: int) -> NDArray[np.float64]:
        """``(N-1, k+1, 3)`` AGE attitude logs, integrated once over the whole sequence.

        Exactly the runtime's procedure: one :class:`AttitudeIntegrator` started at
        :attr:`initial_attitude`, stepped window after window.
        """
        k = int(k)
        if k not in self._phi_cache:
            integ = AttitudeIntegrator(self.R_bc, self.initial_attitude)
            wins = self.imu_windows(k)
            self._phi_cache[k] = np.stack([integ.step(w) for w in wins])
        return self._phi_cache[k]

    def relative_poses(self) -> NDArray[np.float64]:
        """``(N-1, 4, 4)`` ``delta_t = inv(T_{t-1}) @ T_t`` (frame t in camera frame t-1)."""
        return se3_relative(self.T_world_cam[:-1], self.T_world_cam[1:])

    def relative_pose_labels(self) -> NDArray[np.float64]:
        """``(N-1, 6)`` labels ``[rotvec(3), trans(3)]`` of :meth:`relative_poses`."""
        return se3_to_rotvec_trans(self.relative_poses())


def split_segments(seq: Sequence, min_frames: int = 2) -> list[Sequence]:
    """The sequence's valid segments (``seq.segments``) as sequences; segments shorter than
    ``min_frames`` are dropped.  What is cut out is reported (``warnings.warn``, once per sequence).

    Why: a gap in the IMU or the ground truth, or a truncated record, must not reject a whole
    drive, and no training window may span it; cutting sequences there gives both.
    """
    import warnings

    segs = seq.segments
    if segs is None or segs == [(0, len(seq))]:
        return [seq] if len(seq) >= min_frames else []
    keep = [(a, b) for a, b in segs if b - a >= min_frames]
    short = [(a, b) for a, b in segs if b - a < min_frames]
    n_kept = sum(b - a for a, b in keep)
    warnings.warn(f"{seq.name}: {len(keep)} valid segment(s) {keep} keep {n_kept} of {len(seq)} frames"
                  + (f"; segments shorter than {min_frames} frames dropped: {short}" if short else "")
                  + (f"; {'; '.join(seq.dropped)}" if seq.dropped else ""), stacklevel=2)
    if len(keep) == 1 and keep[0] == (0, len(seq)):
        return [seq]
    return [seq.subsequence(a, b) for a, b in keep]
