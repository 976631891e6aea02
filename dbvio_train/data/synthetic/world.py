"""`make_sequence`: a trajectory, the scene built around it, the IMU and a lazy renderer -> `Sequence`.

Presets (frame rate / IMU rate as the real datasets):

============== ======================================== ========= ======= ===========
preset         motion                                    frames    IMU     scene
============== ======================================== ========= ======= ===========
car            KITTI-like drive, 0-15 m/s, yaw dominant 10 Hz     100 Hz  street
mav            EuRoC-like 6-DoF flight                  20 Hz     200 Hz  room
kitti_replay   a window of real KITTI 00 camera motion  10 Hz     100 Hz  street
euroc_replay   a window of real EuRoC V1_02 body motion 20 Hz     200 Hz  room
car_stops      car that starts at rest, stops and waits, 10 Hz     100 Hz  street
               reverses, creeps (time-warped car)
mav_flight     on the ground, take-off, hover / slow /  20 Hz     200 Hz  room
               aggressive phases (time-warped mav)
handheld       walking camera: step bob, looking around, 20 Hz     200 Hz  room
               pauses, starts at rest
============== ======================================== ========= ======= ===========

The rig is a forward camera on an x-forward / z-up IMU with a small extra rotation and an
offset (``T_bc`` is deliberately not identity).  Everything is deterministic from ``seed``.
Frames are rendered on first access and cached (``Sequence.load_rgb`` / ``load_depth``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from dbvio_runtime.errors import InputError
from dbvio_runtime.geometry import se3_from_rt, so3_exp

from ..sequence import Sequence
from .depth_degrade import DepthDegradation, degrade_depth, sequence_depth_scale
from .imu_synth import ImuErrorModel, ImuNoise, synthesize_imu
from .render import render_frame
from .image_formation import ImagingParams, resolve_imaging, scene_image_formation
from .scene import Appearance, Scene, room_scene, street_scene
from .trajectories import (
    R_BODY_CAM_NOMINAL,
    SplineTrajectory,
    car_stop_and_go_trajectory,
    car_trajectory,
    euroc_replay_trajectory,
    handheld_trajectory,
    kitti_replay_trajectory,
    mav_flight_trajectory,
    mav_trajectory,
)

PRESETS = ("car", "mav", "kitti_replay", "euroc_replay", "car_stops", "mav_flight", "handheld")


def shared_data_dir() -> Path:
    """``../shared/data`` beside the repository (the real reference trajectories)."""
    return Path(__file__).resolve().parents[4] / "shared" / "data"


@dataclass(frozen=True)
class RigPreset:
    frame_rate_hz: float
    imu_per_frame: int
    T_body_cam: NDArray[np.float64]
    focal_per_width: float
    layout: str  # "street" | "room"


def _rig(offset_m, rotvec_rad) -> NDArray[np.float64]:
    return se3_from_rt(R_BODY_CAM_NOMINAL @ so3_exp(np.asarray(rotvec_rad, float)), np.asarray(offset_m, float))


_CAR_RIG = _rig([0.30, -0.06, 0.65], [0.012, -0.021, 0.008])  # camera 0.65 m above the IMU (1.65 m above road)
_MAV_RIG = _rig([0.07, -0.02, -0.01], [-0.015, 0.01, 0.02])
RIGS = {
    "car": RigPreset(10.0, 10, _CAR_RIG, 0.58, "street"),
    "kitti_replay": RigPreset(10.0, 10, _CAR_RIG, 0.58, "street"),
    "mav": RigPreset(20.0, 10, _MAV_RIG, 0.61, "room"),
    "euroc_replay": RigPreset(20.0, 10, _MAV_RIG, 0.61, "room"),
    "car_stops": RigPreset(10.0, 10, _CAR_RIG, 0.58, "street"),
    "mav_flight": RigPreset(20.0, 10, _MAV_RIG, 0.61, "room"),
    "handheld": RigPreset(20.0, 10, _MAV_RIG, 0.61, "room"),
}


class SyntheticSequence(Sequence):
    """A :class:`Sequence` that also keeps its generator's truth (trajectory, scene, IMU biases)."""

    trajectory: SplineTrajectory
    scene: Scene
    gyro_bias_rad_s: NDArray[np.float64]
    acc_bias_m_s2: NDArray[np.float64]
    frame_rate_hz: float
    imu_rate_hz: float
    preset: str
    replay_start_s: float | None
    #: the drawn IMU unit (``make_sequence(imu_errors=)``, :meth:`ImuErrors.to_dict`), None without one
    imu_errors: dict | None = None
    #: stereo (``stereo_baseline_m``): right camera <- left camera, and the right frame loader
    T_right_left: NDArray[np.float64] | None = None
    load_right_rgb = None

    @property
    def camera(self):
        """The rendering camera as a :class:`~dbvio_runtime.camera.CameraModel` (OpenCV pixel convention).

        The renderer casts pixel ``(u, v)`` through ``K^-1 [u + 0.5, v + 0.5, 1]`` (corner origin);
        OpenCV, Kalibr and EuRoC put pixel centres at integers, hence the half-pixel shift.
        """
        from dbvio_runtime.camera import CameraModel

        K = self.K.copy()
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        return CameraModel.pinhole(K, self.image_size, source=f"synthetic {self.name}")


def intrinsics(height: int, width: int, focal_per_width: float) -> NDArray[np.float64]:
    f = focal_per_width * width
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def make_trajectory(preset: str, seconds: float, seed: int, start_s: float | None = None,
                    data_dir: Path | None = None, speed_scale: float = 1.0) -> tuple[SplineTrajectory, float | None]:
    """The body trajectory of ``preset`` over at least ``[-1, seconds + 1]`` s (and its replay start).

    ``speed_scale`` (> 0) makes the motion faster or slower: the car's speed cap is scaled, and a
    replay runs the recorded path at ``speed_scale`` times real time (same path, velocities x s,
    accelerations x s^2).  Training sets use it to cover a wider range of speeds than a few
    seeds happen to draw (speed randomisation); 1.0 is the motion as generated / recorded.
    """
    if not speed_scale > 0:
        raise InputError(f"speed_scale must be > 0, got {speed_scale}")
    rig = RIGS[preset]
    data_dir = shared_data_dir() if data_dir is None else Path(data_dir)
    if preset == "car":
        return car_trajectory(seconds, seed, max_speed_m_s=15.0 * speed_scale), None
    if preset == "car_stops":
        return car_stop_and_go_trajectory(seconds, seed, max_speed_m_s=15.0 * speed_scale), None
    if preset == "mav_flight":
        return mav_flight_trajectory(seconds, seed, speed_scale=speed_scale), None
    if preset == "handheld":
        return handheld_trajectory(seconds, seed, speed_scale=speed_scale), None
    if preset == "mav":
        if speed_scale != 1.0:
            raise InputError("speed_scale is not supported for the mav preset")
        return mav_trajectory(seconds, seed), None
    if preset == "kitti_replay":
        return kitti_replay_trajectory(data_dir / "KITTI_00_gt.txt", data_dir / "KITTI_00_gt_times.txt", seconds,
                                       start_s, seed, rig.T_body_cam, time_scale=speed_scale)
    return euroc_replay_trajectory(data_dir / "V102_groundtruth.csv", seconds, start_s, seed, rig.T_body_cam,
                                   time_scale=speed_scale)


def _scene_path(traj: SplineTrajectory, T_bc: NDArray) -> NDArray[np.float64]:
    """Camera positions over the trajectory, extended 40 m straight ahead (structure at the end)."""
    t = np.arange(traj.t_start_s, traj.t_end_s, 0.05)
    cam = (traj.T_world_body(t) @ T_bc)[:, :3, 3]
    v = traj.velocity_m_s(np.array([traj.t_end_s]))[0]
    heading = v / max(np.linalg.norm(v), 1e-6) if np.linalg.norm(v) > 0.5 else traj.R_world_body(np.array([traj.t_end_s]))[0, :, 0]
    heading = np.r_[heading[:2], 0.0] / max(np.linalg.norm(heading[:2]), 1e-6)
    ahead = cam[-1] + np.arange(2.0, 41.0, 2.0)[:, None] * heading
    back = cam[0] - np.arange(2.0, 21.0, 2.0)[:, None] * _initial_heading(traj)
    return np.vstack([back[::-1], cam, ahead])


def _initial_heading(traj: SplineTrajectory) -> NDArray:
    x = traj.R_world_body(np.array([traj.t_start_s]))[0, :, 0]
    return np.r_[x[:2], 0.0] / max(np.linalg.norm(x[:2]), 1e-6)


def make_sequence(
    preset: str = "car",
    seconds: float = 30.0,
    height: int = 64,
    width: int = 128,
    seed: int = 0,
    noise: ImuNoise = ImuNoise(),
    frame_rate_hz: float | None = None,
    imu_per_frame: int | None = None,
    exposure_jitter: bool = False,
    start_s: float | None = None,
    data_dir: str | Path | None = None,
    name: str | None = None,
    depth_degradation: DepthDegradation | None = None,
    speed_scale: float = 1.0,
    stereo_baseline_m: float | None = None,
    stereo_depth: bool = False,
    imu_errors: ImuErrorModel | None = None,
    appearance: Appearance | None = None,
    imaging: str | ImagingParams | None = None,
) -> SyntheticSequence:
    """One synthetic run (see the module docstring for the presets); frames render lazily.

    ``speed_scale``: faster / slower motion, see :func:`make_trajectory`.

    ``stereo_baseline_m``: also render a right camera (same intrinsics, ``baseline`` metres along
    the left camera's x axis, rectified): ``seq.load_right_rgb(i)``, ``seq.T_right_left``.
    ``stereo_depth`` (needs ``stereo_baseline_m``): ``load_depth`` is the runtime's stereo depth
    (:class:`dbvio_runtime.stereo.StereoDepthSource` on the rendered pair) instead of the rendered
    depth, so a model trains on the depth it will get from a stereo rig; ``seq.rendered_depth(i)``
    keeps the exact one.  With ``imaging`` both cameras go through the drawn sensor and imaging
    chain (one sensor model and exposure series, independent noise), each remapped into the
    training camera; the pair stays rectified there (same pinhole, an x baseline), and the stereo
    depth is matched on it, as ``dbvio-run --depth stereo`` does on the written folder.

    ``imu_errors`` (default none: noise and bias random walk only) draws this sequence's IMU unit
    from a datasheet model (turn-on biases, scale, misalignment, vibration, saturation, clock
    shift; :class:`~.imu_synth.ImuErrorModel`), recorded as ``seq.imu_errors`` (a dict).

    ``appearance`` (default: the first world's materials and light; :meth:`.scene.Appearance.wide`)
    and ``imaging`` (default none: the pinhole training camera rendered directly; ``"train"`` /
    ``"ood"`` draw a sensor and imaging chain from :mod:`.image_formation`'s families, or pass
    :class:`~.image_formation.ImagingParams`): frames are the sensor's, remapped into the training
    camera as ``dbvio-run`` does; ``seq.imaging`` records the draw, ``seq.load_sensor_rgb(i)`` is
    the raw sensor frame (``seq.sensor_camera``).

    ``depth_degradation`` (default none: exact metric depth) degrades every depth map from
    ``seed`` and the frame index (:mod:`.depth_degrade`); ``seq.depth_scale`` is its factor.
    """
    if preset not in RIGS:
        raise InputError(f"unknown preset {preset!r}; choose one of {PRESETS}")
    if seconds <= 0 or height < 8 or width < 8:
        raise InputError(f"need seconds > 0 and an image >= 8x8, got {seconds}, {height}x{width}")
    rig = RIGS[preset]
    fps = rig.frame_rate_hz if frame_rate_hz is None else float(frame_rate_hz)
    kpf = rig.imu_per_frame if imu_per_frame is None else int(imu_per_frame)
    traj, replay_start = make_trajectory(preset, seconds, seed, start_s, None if data_dir is None else Path(data_dir),
                                         speed_scale)
    n = int(np.floor(seconds * fps + 1e-6)) + 1
    times = np.arange(n) / fps
    T_bc = rig.T_body_cam
    T_wc = traj.T_world_body(times) @ T_bc
    path = _scene_path(traj, T_bc)
    scene = (street_scene(path, seed + 7919, appearance=appearance) if rig.layout == "street"
             else room_scene(path, seed + 7919, appearance=appearance))
    unit = None if imu_errors is None else imu_errors.draw(seed + 15_485_863)
    imu = synthesize_imu(traj, 0.0, float(times[-1]), fps * kpf, noise, seed + 104729, errors=unit)
    K = intrinsics(height, width, rig.focal_per_width)
    if exposure_jitter:
        rng = np.random.default_rng(seed + 3)
        gains = 1.0 + 0.1 * np.sin(2 * np.pi * times / rng.uniform(3, 10) + rng.uniform(0, 6.3)) + rng.normal(0, 0.02, n)
    else:
        gains = np.ones(n)
    cache: dict[int, tuple[NDArray, NDArray]] = {}

    formation: dict[str, object] = {}
    T_lr = None  # left camera <- right camera (stereo only)

    def chain(camera: str = "left"):  # the imaging chain of each camera, built on first use
        if camera not in formation:
            T_cam = T_bc if camera == "left" else T_bc @ T_lr
            formation[camera] = scene_image_formation(seq.imaging_params, seq.camera, scene,
                                                      lambda t: traj.T_world_body(t) @ T_cam, n,
                                                      noise_stream=2 if camera == "left" else 3)
        return formation[camera]

    def render(i: int) -> tuple[NDArray, NDArray]:
        if i not in cache:
            if imaging is not None:
                rgb, depth = chain().model_frame(i, float(times[i]))
            else:
                rgb, depth = render_frame(scene, T_wc[i], K, height, width, float(gains[i]))
            if depth_degradation is not None:
                depth = degrade_depth(depth, depth_degradation, seed, i)
            cache[i] = (rgb, depth)
        return cache[i]

    right_cache: dict[int, NDArray] = {}
    T_rl = None
    if stereo_baseline_m is not None:
        if not stereo_baseline_m > 0:
            raise InputError(f"stereo_baseline_m must be > 0, got {stereo_baseline_m}")
        T_rl = se3_from_rt(np.eye(3), np.array([-float(stereo_baseline_m), 0.0, 0.0]))
        T_lr = se3_from_rt(np.eye(3), np.array([float(stereo_baseline_m), 0.0, 0.0]))

    def render_right(i: int) -> NDArray:
        if i not in right_cache:
            if imaging is not None:  # the same sensor, lens and exposure, its own noise (see the docstring)
                right_cache[i] = chain("right").model_frame(i, float(times[i]))[0]
            else:
                right_cache[i] = render_frame(scene, T_wc[i] @ T_lr, K, height, width, float(gains[i]))[0]
        return right_cache[i]

    if stereo_depth and (T_rl is None or depth_degradation is not None):
        raise InputError("stereo_depth needs stereo_baseline_m and no depth_degradation")
    stereo_cache: dict[int, NDArray] = {}
    stereo_src: list = []

    def stereo(i: int) -> NDArray:
        if i not in stereo_cache:
            if not stereo_src:
                from dbvio_runtime.stereo import StereoDepthSource

                cam = seq.camera
                stereo_src.append(StereoDepthSource(cam, cam, T_rl, min_depth_m=1.0))
            stereo_cache[i] = stereo_src[0](render(i)[0], render_right(i))
        return stereo_cache[i]

    seq = SyntheticSequence(
        name=name or f"{preset}_s{seed}",
        times_s=times,
        T_world_cam=T_wc,
        imu=imu.imu,
        T_bc=T_bc,
        K=K,
        image_size=(height, width),
        rgb_loader=lambda i: render(i)[0],
        depth_loader=stereo if stereo_depth else (lambda i: render(i)[1]),
        cache_images=False,  # the renderer's own cache holds both
    )
    seq.trajectory, seq.scene = traj, scene
    seq.gyro_bias_rad_s, seq.acc_bias_m_s2 = imu.gyro_bias_rad_s, imu.acc_bias_m_s2
    seq.imu_errors = None if unit is None else unit.to_dict()
    seq.frame_rate_hz, seq.imu_rate_hz, seq.preset, seq.replay_start_s = fps, fps * kpf, preset, replay_start
    if T_rl is not None:
        seq.T_right_left, seq.load_right_rgb = T_rl, render_right
    if stereo_depth:  # recorded in a trained model's manifest; dbvio-run warns when it is fed another source
        from dbvio_runtime.depth_provenance import describe_source

        seq.depth_provenance = describe_source("stereo")
    seq.rendered_depth = lambda i: render(i)[1]
    seq.imaging_params = None if imaging is None else resolve_imaging(imaging, seq.camera, seed)
    seq.imaging = None if imaging is None else seq.imaging_params.to_dict()
    if imaging is not None:
        seq.sensor_camera = seq.imaging_params.sensor
        seq.load_sensor_rgb = lambda i: chain().sensor_frame(i, float(times[i]))[0]
    seq.depth_scale = 1.0 if depth_degradation is None else sequence_depth_scale(depth_degradation, seed)
    return seq
