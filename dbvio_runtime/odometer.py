"""The streaming odometer: one camera frame and the IMU since the last one in, a pose out.

Usage (the README's embedding example)::

    odo = Odometer.from_dir("model/")              # manifest + sha256 + ONNX sessions
    for frame_rgb, imu_block, t_s in stream:       # uint8 HxWx3 RGB, (n, 7) [t_s, gyro, acc]
        r = odo.step(frame_rgb, imu_block, timestamp=t_s)
        r.T_world_cam, r.T_prev_cur, r.R_world_cam  # 4x4, 4x4, 3x3 (aliases: pose, delta, attitude)

A step reads: **validate** (:func:`dbvio_runtime.inputs.validate_step`; the step contract for frame,
IMU block, timestamp and depth is documented there) -> **prepare** (:mod:`dbvio_runtime.prepare`) ->
**run** (:class:`~dbvio_runtime.schedule.GraphRunner`) -> **commit**: the next
:class:`~dbvio_runtime.stream_state.OdometerState`, the odometer's only mutable field, is assigned
last, so a refused call (a :class:`~dbvio_runtime.errors.DbvioRuntimeError`) changes nothing and the
next good call gives the result it would have given anyway.  A stream's first frame initialises
(the origin ``reset`` chose; AGE attitude from ``reset(R_world_cam0=)`` or gravity), no inference.
Flags (``status``), covariances and when to ``reset()``: :mod:`dbvio_runtime.health`, the README.

Thread safety: an ``Odometer`` is **not** thread-safe -- use one per thread (or a lock).  Instances
share nothing mutable, so two odometers in two threads give the same results as run alone.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Mapping
from functools import partial
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .geometry import se3_exp_rt
from .health import StepStatus, frame_status, imu_status
from .imu_buffer import ImuBuffer
from .inputs import Rig, StepInput, validate_step
from .manifest import Manifest
from .options import OdometerOptions, fold_legacy_overrides
from .prepare import coverage_status, prepare_age, prepare_depth, prepare_rgb, read_outputs
from .results import StepResult, TrajectoryData, TrajectoryFormat, TrajectoryRecorder, read_only
from .schedule import CONV_GRAPHS, GraphRunner, graph_levels, resolve_threads
from .selection import load_sessions
from .stream_state import FrozenDict, OdometerState, checked_state, frozen_array, initial_state, sealed
from .uncertainty import propagate_pose_covariance, step_covariance
from .zero_velocity import StillRun, detect_still

#: frame intervals remembered for the FRAME_DROPPED check (their median is the nominal one)
_RECENT_INTERVALS = 15

__all__ = ["CONV_GRAPHS", "Odometer", "OdometerOptions", "OdometerState", "StepResult", "StepStatus",
           "TrajectoryFormat", "load_sessions"]


class Odometer:
    """Torch-free DB-VIO streaming inference over the manifest's ONNX graphs."""

    def __init__(self, manifest: Manifest, sessions: dict[str, Any], options: OdometerOptions | None = None,
                 depth_source: Any = None, camera: Any = None, T_body_cam: ArrayLike | None = None,
                 time_offset_s: float = 0.0):
        self.manifest = manifest
        self.options = opts = options or OdometerOptions()
        self.depth_source = depth_source
        self.rig = Rig.create(manifest, camera, T_body_cam, time_offset_s)
        #: how each graph runs here (backend, variant, trial timings; see dbvio_runtime.selection)
        self.graph_choices: dict[str, dict[str, Any]] = {}
        self._sessions = sessions
        workers = resolve_threads(opts.threads) if opts.parallel else 1
        self._runner = GraphRunner(sessions, graph_levels(manifest), workers)
        self._buffer = ImuBuffer(manifest.imu_samples, opts.edge_tolerance_s, opts.max_imu_gap_s)
        self._model_id = manifest.model_id
        self._recorder = TrajectoryRecorder(opts.keep_trajectory)
        self._state = initial_state(manifest, self._model_id)

    @classmethod
    def from_dir(cls, model_dir: str | Path, *, options: OdometerOptions | None = None,
                 depth_source: Any = None, camera: Any = None, T_body_cam: ArrayLike | None = None,
                 time_offset_s: float = 0.0, providers: list[str] | tuple[str, ...] | None = None,
                 threads: int | None = None) -> Odometer:
        """Load ``model_dir`` (manifest, sha256-checked graphs, I/O-checked sessions) under ``options``.

        ``depth_source`` (e.g. an :class:`~dbvio_runtime.depth.OnnxDepthSource`) supplies depth when
        step gets none.  The rig (:class:`~dbvio_runtime.inputs.Rig`): ``camera`` (a
        :class:`~dbvio_runtime.camera.CameraModel`) is the real camera, remapped into the manifest's
        virtual camera; ``T_body_cam`` (4x4, IMU <- camera) the real extrinsics for AGE and gravity
        alignment (default: ``manifest.T_body_cam``); ``time_offset_s`` is added to every frame time
        (Kalibr's ``timeshift_cam_imu``).  ``providers`` / ``threads`` are deprecated (one release,
        with a DeprecationWarning): set them in ``options``.
        """
        opts = fold_legacy_overrides(options, "Odometer.from_dir", providers, threads)
        manifest = Manifest.load(model_dir, verify=False)
        choices: dict[str, Any] = {}
        odo = cls(manifest, load_sessions(manifest, opts, choices), opts, depth_source, camera, T_body_cam,
                  time_offset_s)
        odo.graph_choices = {k: c.to_dict() for k, c in choices.items()}
        return odo

    # ------------------------------------------------------------------ what it is
    camera = property(lambda self: self.rig.camera, doc="The real camera (None: frames are in the virtual one).")
    T_body_cam = property(lambda self: self.rig.T_body_cam, doc="4x4 IMU <- camera this odometer uses (read-only).")
    time_offset_s = property(lambda self: self.rig.time_offset_s, doc="Added to frame times (s).")

    @property
    def R_bc(self) -> NDArray[np.float64]:
        """The rotation this odometer integrates AGE with (the real rig's, else the training rig's)."""
        return self.rig.R_bc.copy()

    @property
    def sessions(self) -> Mapping[str, Any]:
        """The graph sessions by name (a read-only view; ``copy.deepcopy`` shares them)."""
        return MappingProxyType(self._sessions)

    @property
    def graph_workers(self) -> int:
        """How many graphs of one level run at once (1: one after the other; see dbvio_runtime.schedule)."""
        return self._runner.workers

    @property
    def providers(self) -> dict[str, tuple[str, ...]]:
        """The execution providers each session really runs on."""
        return {n: s.providers for n, s in self._sessions.items()}

    @property
    def initialised(self) -> bool:
        """Whether the first frame of the current stream has been accepted."""
        return self._state.initialised

    @property
    def index(self) -> int:
        """Index of the last accepted frame (0 after the first)."""
        return self._state.index

    # ------------------------------------------------------------------ state
    def reset(self, keep_pose: bool = False, R_world_cam0: ArrayLike | None = None) -> None:
        """Back to before the first frame (a new stream): recurrent state, AGE, IMU tail cleared.

        ``keep_pose=True``: the last pose (and its covariance) becomes the new stream's origin and the
        recorded trajectory is kept, so a downstream map sees no jump; otherwise the origin is identity.
        ``R_world_cam0`` (3x3): the new stream's AGE start (default: its first IMU block's gravity
        alignment).  Call it after a refused step you cannot fix by skipping, or when degraded steps
        persist (see :mod:`dbvio_runtime.health`).
        """
        from .inputs import check_rotation

        R0 = None if R_world_cam0 is None else check_rotation(R_world_cam0)
        s = self._state
        if not keep_pose:
            self._recorder.clear()
        self._state = initial_state(self.manifest, self._model_id, s.pose if keep_pose else None,
                                    s.pose_covariance if keep_pose else None, R0)

    def state(self) -> OdometerState:
        """The streaming state (immutable, so not copied; restore it with :meth:`load_state`)."""
        return self._state

    def load_state(self, s: OdometerState) -> None:
        """Restore a snapshot of this model's odometer; later steps give identical outputs.

        The recorded trajectory is not part of a snapshot: frames after the snapshot's last one are dropped."""
        self._state = checked_state(s, self.manifest, self._model_id)
        if self._state.last_time_s is not None:
            self._recorder.truncate_after(self._state.last_time_s)

    @property
    def trajectory(self) -> TrajectoryData:
        """``TrajectoryData(times_s (N,), T_world_cam (N, 4, 4))`` of every accepted frame (a tuple)."""
        return self._recorder.data()

    def write_trajectory(self, path: str | Path, fmt: TrajectoryFormat | str = TrajectoryFormat.TUM) -> None:
        """Write the trajectory as ``TrajectoryFormat.TUM`` (``"tum"``) or ``KITTI`` (``"kitti"``)."""
        self._recorder.write(path, fmt)

    # ------------------------------------------------------------------ step
    def step(self, frame: ArrayLike, imu: ArrayLike, timestamp: float | None = None,
             depth: ArrayLike | None = None, R_world_cam0: ArrayLike | None = None) -> StepResult:
        """Process one frame and the IMU since the previous one (contract: :mod:`dbvio_runtime.inputs`).

        ``R_world_cam0`` is deprecated (a DeprecationWarning; removed after one release): call
        ``reset(R_world_cam0=)`` before the stream's first frame, which sets the same AGE start.
        """
        if R_world_cam0 is not None:
            warnings.warn("Odometer.step(R_world_cam0=) is deprecated and will be removed: call "
                          "reset(R_world_cam0=) before the stream's first frame", DeprecationWarning, stacklevel=2)
        s = self._state
        inp = validate_step(frame, imu, timestamp, depth, R_world_cam0, state=s, manifest=self.manifest,
                            opts=self.options, rig=self.rig, buffer=self._buffer,
                            has_depth_source=self.depth_source is not None)
        new, result = self._first(s, inp) if not s.initialised else self._next(s, inp)
        self._state = new  # the commit: nothing after this can fail
        self._recorder.append(result.t_s, result.T_world_cam)
        return result

    def _first(self, s: OdometerState, inp: StepInput) -> tuple[OdometerState, StepResult]:
        """A stream's first frame: no inference; the pose stays the origin ``reset`` chose."""
        rgb = prepare_rgb(inp.frame, None, self.manifest, self.options)
        dep = prepare_depth(inp.frame, inp.depth_m, None, self.manifest, self.depth_source)
        status = imu_status(inp.imu, self.options) | rgb.status | coverage_status(dep.coverage, self.options)
        R0 = sealed(inp.R_world_cam0, np.float64)
        new = s.replace(initialised=True, index=0, last_time_s=inp.t_s, frame_shape=inp.frame.shape,
                        prev_rgb=sealed(rgb.rgb, np.float32), prev_depth=_opt_frozen(dep.depth),
                        attitude=R0, imu_tail=self._buffer.start(inp.imu, inp.t_s), recent_intervals=(),
                        still_run=StillRun())
        uncertain = bool(self.manifest.logvar_outputs)
        return new, StepResult(
            index=0, t_s=inp.t_s, T_prev_cur=read_only(np.eye(4)), T_world_cam=s.pose, R_world_cam=R0,
            rotvec=read_only(np.zeros(3)), trans=read_only(np.zeros(3)),
            covariance=read_only(np.zeros((6, 6))) if uncertain else None,
            pose_covariance=s.pose_covariance if uncertain else None,
            status=StepStatus(status), depth_coverage=dep.coverage)

    def _next(self, s: OdometerState, inp: StepInput) -> tuple[OdometerState, StepResult]:
        """Prepare -> run -> the next state; nothing is assigned here."""
        win, opts, m = inp.imu_window, self.options, self.manifest
        assert win is not None and s.attitude is not None and s.last_time_s is not None
        interval = inp.t_s - s.last_time_s
        status = imu_status(win.rows, opts) | frame_status(interval, s.recent_intervals, opts)
        # each input is prepared in the worker of the graph that reads it (schedule.GraphRunner)
        prepare = {"rgb_encoder": partial(prepare_rgb, inp.frame, s.prev_rgb, m, opts),
                   "inertial_age": partial(prepare_age, win.window, s.attitude, self.rig.R_bc)}
        if m.depth_required:
            prepare["depth_encoder"] = partial(prepare_depth, inp.frame, inp.depth_m, s.prev_depth, m,
                                               self.depth_source)
        env: dict[str, Any] = {**s.hidden, "imu": win.window[:, 1:7].astype(np.float32)[None]}
        made: dict[str, Any] = {}
        for g in [g for g in prepare if g not in self._sessions]:  # a model without that graph: up front
            made[g] = prepare.pop(g)()
            env.update(made[g].feeds)
        out = read_outputs(self._runner.run(env, prepare, made), m)
        rgb, age, dep = made["rgb_encoder"], made["inertial_age"], made.get("depth_encoder")
        still, still_run = detect_still(win.rows, s.prev_rgb, rgb.rgb, s.still_run, opts)
        pose_vec = np.zeros(6) if still else out.pose_vec  # standing still: the motion is zero, not the network's
        T_prev_cur = se3_exp_rt(pose_vec)
        T_world_cam = sealed(s.pose @ T_prev_cur, np.float64)
        cov = P = None
        if still:
            status |= StepStatus.ZERO_VELOCITY
            if out.logvar is not None:  # a known zero motion: the pose's uncertainty does not grow
                cov, P = np.zeros((6, 6)), s.pose_covariance
        elif out.logvar is not None:
            cov = step_covariance(out.logvar, m.variance_scale)
            P = propagate_pose_covariance(s.pose_covariance, out.pose_vec[:3], out.pose_vec[3:6], cov,
                                          R=T_prev_cur[:3, :3])
        coverage = None if dep is None else dep.coverage
        status |= rgb.status | coverage_status(coverage, opts)
        R_end = sealed(age.age.R_end, np.float64)
        new = s.replace(
            index=s.index + 1, last_time_s=inp.t_s, prev_rgb=sealed(rgb.rgb, np.float32),
            prev_depth=None if dep is None else _opt_frozen(dep.depth),
            hidden=FrozenDict({k: frozen_array(v, np.float32) for k, v in out.hidden.items()}),  # copies
            attitude=R_end, imu_tail=win.tail, pose=T_world_cam,
            pose_covariance=s.pose_covariance if P is None else sealed(P, np.float64),
            recent_intervals=(s.recent_intervals + (interval,))[-_RECENT_INTERVALS:], still_run=still_run)
        return new, StepResult(
            index=new.index, t_s=inp.t_s, T_prev_cur=read_only(T_prev_cur), T_world_cam=T_world_cam,
            R_world_cam=R_end, rotvec=read_only(pose_vec[:3]), trans=read_only(pose_vec[3:6]),
            covariance=None if cov is None else read_only(cov),
            pose_covariance=None if P is None else new.pose_covariance,
            status=StepStatus(status), depth_coverage=coverage)

    def __deepcopy__(self, memo: dict) -> Odometer:  # sessions are shared, the state is immutable
        other = copy.copy(self)
        other._recorder = self._recorder.copy()
        return other


def _opt_frozen(a: NDArray[np.float32] | None) -> NDArray[np.float32] | None:
    """A depth input as a read-only copy (a depth source may hand out a buffer it reuses)."""
    return None if a is None else frozen_array(a, np.float32)
