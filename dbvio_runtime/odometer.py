"""The streaming odometer: one camera frame and the IMU since the last one in, a pose out.

Usage (the README's embedding example)::

    odo = Odometer.from_dir("model/")              # manifest + sha256 + ONNX sessions
    for frame_rgb, imu_block, t_s in stream:       # uint8 HxWx3 RGB, (n, 7) [t_s, gyro, acc]
        r = odo.step(frame_rgb, imu_block, timestamp=t_s)
        r.pose, r.delta, r.attitude                # 4x4 T_world_cam, 4x4 T_prev_cur, 3x3

Step contract
-------------
* ``frame``: uint8 ``(H, W, 3)`` **RGB** (convert OpenCV BGR first) or grey ``(H, W)`` /
  ``(H, W, 1)`` (replicated to three channels), any size (resized to the manifest's input size);
  the size may not change within a stream.  With ``camera=`` (:meth:`from_dir`) the frame must
  have that camera's resolution and is first remapped into the manifest's virtual camera
  (depth too, nearest), and ``timestamp`` is moved into the IMU clock by ``time_offset_s``.
* ``imu``: ``(n, 7) = [t_s, gyro_xyz rad/s, acc_xyz m/s^2]`` body frame, the samples that
  arrived since the previous frame, at any rate.  The odometer keeps the tail of the
  previous block (from its last sample at or before the previous frame time), so the
  pair's window ``[t_prev, t]`` starts covered; the block must reach ``t`` (within
  ``options.edge_tolerance_s``): deliver the samples up to and including the first one at
  or after the frame time (samples beyond ``t`` are kept for the next window, never lost).
  If the stream gets stuck (e.g. the IMU starts after the first frame), call ``reset()``.  It is resampled to the manifest's ``k + 1`` samples
  with :func:`dbvio_runtime.imu.resample_imu` (the training side's window rule).  An IMU
  dropout longer than ``options.max_imu_gap_s`` inside the interval is refused
  (``ImuWindowError``), as is a frame interval longer than ``options.max_gap_s``
  (``TimestampError``): after either, call :meth:`Odometer.reset` and start a new stream, or
  skip the frame and pass its IMU block on with the next one.
* ``timestamp`` (s): the frame time; **if None, the time of the block's last IMU sample**.
  It must increase strictly and by at most ``options.max_gap_s`` per step.
* ``depth``: float ``(H, W)`` metres for models with DGF (or an :class:`OnnxDepthSource`
  given to :meth:`Odometer.from_dir`); ignored by models without DGF.
* The **first** call initialises: identity pose and delta; the AGE attitude ``R_world_cam0``
  is the caller's, or the gravity alignment of the first IMU block composed with ``R_bc``
  (then that block must not be empty).  No inference runs on the first frame.

Every step also reports ``status`` (:class:`~dbvio_runtime.health.StepStatus` flags: IMU gap
bridged, IMU saturated, frame dropped, low depth coverage, under/over-exposed, textureless;
thresholds in :class:`OdometerOptions`) and, for models with uncertainty heads, ``covariance``
(6x6 of ``[rotvec, trans]`` in the previous camera frame) and ``pose_covariance`` (propagated
over the stream, :mod:`dbvio_runtime.uncertainty`).

When to ``reset()``: after a step was refused (any :class:`DbvioRuntimeError` other than a bad
call you can fix), after a gap longer than ``max_gap_s``, or when degraded steps (visual flags,
``IMU_SATURATED``) persist; ``reset(keep_pose=True)`` restarts the stream from the last pose
(and its covariance) so a downstream map sees no jump to the origin.

Every argument is validated **before** any state changes; a bad call raises a specific
:class:`~dbvio_runtime.errors.DbvioRuntimeError` subclass and leaves the odometer exactly as
it was, so the next good call gives the result it would have given anyway.

Thread safety: an ``Odometer`` is **not** thread-safe -- use one per thread (or one per
stream behind your own lock).  Instances share nothing mutable, so two odometers in two
threads give the same results as run alone.
"""

from __future__ import annotations

import copy
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import (
    ImuWindowError,
    InferenceError,
    InputError,
    NonFiniteInputError,
    StateError,
    TimestampError,
)
from .geometry import se3_exp_rt
from .health import StepStatus, depth_coverage, frame_status, image_status, imu_status
from .imu import DEFAULT_EDGE_TOLERANCE_S, AttitudeIntegrator, age_relative_rotation, gravity_alignment, resample_imu
from .manifest import Manifest
from .preprocess import as_rgb_frame, check_depth_map, preprocess_depth, preprocess_rgb
from .schedule import CONV_GRAPHS, GraphRunner, graph_levels, resolve_threads, thread_plan
from .uncertainty import propagate_pose_covariance, step_covariance

#: private keys of the step environment: what the preparation functions computed for the commit
_NEW_RGB, _NEW_DEPTH, _AGE = "_new_rgb", "_new_depth", "_age_window"
_IMG_STATUS, _COVERAGE = "_image_status", "_depth_coverage"
#: frame intervals remembered for the FRAME_DROPPED check (their median is the nominal one)
_RECENT_INTERVALS = 15

__all__ = ["CONV_GRAPHS", "Odometer", "OdometerOptions", "OdometerState", "StepResult", "StepStatus",
           "load_sessions"]


def load_sessions(manifest: Manifest, opts: "OdometerOptions", choices: dict[str, Any] | None = None) -> dict[str, Any]:
    """One sha256-verified, I/O-checked session per graph, with the options' thread policy.

    Each conv graph runs the fastest backend / variant measured on this machine
    (:func:`dbvio_runtime.selection.open_chosen`); ``choices``, if given, receives what was chosen.
    """
    from .selection import open_chosen

    plan = thread_plan(graph_levels(manifest), opts.threads, opts.small_graph_threads, opts.parallel)
    sessions = {}
    for g in manifest.graphs:
        sessions[g.name], choice = open_chosen(manifest, g, plan[g.name], opts)
        if choices is not None:
            choices[g.name] = choice
    return sessions


@dataclass(frozen=True)
class OdometerOptions:
    """Runtime configuration (never changed by a call)."""

    #: the step's core budget (None: the CPUs this process may use).  Sequential: the conv
    #: graphs' intra-op threads; parallel: shared by the conv graphs of a level
    threads: int | None = None
    #: intra-op threads of the small graphs (inertial encoders, decoder branches; None: ``threads``):
    #: they gain nothing from a second thread, and every graph has its own pool, which on a
    #: 2-core CPU contends with the next graph's (benchmarks/run.py measures it)
    small_graph_threads: int | None = 1
    #: run independent graphs (the two encoders, the two branches) concurrently, one core each
    #: (see dbvio_runtime.schedule); False: one graph after the other
    parallel: bool = True
    #: let idle onnxruntime workers busy-wait after their graph (see sessions.session_options);
    #: off by default: on 2 cores it cut the paper-size int8 step from ~165-197 ms to ~56-71 ms
    spin: bool = False
    #: activation memory: "shared" (one onnxruntime arena for all graphs: lowest, flat RSS),
    #: "session" (onnxruntime's default: an arena per graph) or "off" (see sessions.session_options)
    memory_arena: str = "shared"
    #: folder of optimised graphs (see dbvio_runtime.ort_cache): "auto" = $DBVIO_CACHE_DIR or
    #: ~/.cache/dbvio/ort; None = optimise at every load (more memory, slower start)
    graph_cache: str | Path | None = "auto"
    #: onnxruntime execution providers (None: CPU)
    providers: tuple[str, ...] | None = None
    #: which library runs the conv graphs: "auto" (onnxruntime, and OpenVINO when installed --
    #: ``pip install dbvio-runtime[openvino]`` -- measured on this machine at first load and
    #: cached, see dbvio_runtime.selection), "onnxruntime" or "openvino" (every graph)
    backend: str = "auto"
    #: int8 graphs whose convolutions were lowered to integer GEMMs also carry their QLinearConv
    #: form: "auto" (measured per machine), "conv_gemm" or "qlinearconv" forces one
    int8_conv: str = "auto"
    #: the largest frame interval accepted (s); longer gaps raise TimestampError
    max_gap_s: float = 1.0
    #: how far (s) the IMU may miss the frame interval's ends and still be served
    edge_tolerance_s: float = DEFAULT_EDGE_TOLERANCE_S
    #: the largest gap (s) between consecutive IMU samples inside a frame interval; a longer
    #: dropout would be bridged by linear interpolation, so the step is refused instead
    max_imu_gap_s: float = 0.1
    #: IMU blocks with more samples than this are refused (a wedged driver, not a sensor)
    max_imu_samples: int = 100_000
    #: physically implausible magnitudes are refused before they overflow float32 graphs
    max_abs_gyro_rad_s: float = 1000.0
    max_abs_acc_m_s2: float = 10_000.0
    #: a frame interval shorter than this fraction of the model's training interval
    #: (``manifest.frame_interval_s``) is refused with FrameRateError: the camera is faster than
    #: the rate the model predicts displacements for; run every n-th frame and pass the skipped
    #: frames' IMU on (``sequence_rig.decimation_factor``).  None: no check.  Longer intervals
    #: (dropped frames) are not refused here (``max_gap_s``, the FRAME_DROPPED flag)
    min_interval_fraction: float | None = 0.75
    #: keep the accumulated trajectory in memory for :meth:`Odometer.write_trajectory`
    keep_trajectory: bool = True
    # ---- health flags (StepResult.status, dbvio_runtime.health); they never refuse a step
    #: IMU_GAP_BRIDGED: a gap between IMU samples of the interval longer than this many times
    #: their median spacing (shorter than max_imu_gap_s, else the step is refused)
    imu_gap_factor: float = 2.5
    #: IMU_SATURATED: any gyro axis |w| >= this (rad/s; default just under a +-2000 deg/s range) ...
    gyro_saturation_rad_s: float = 34.0
    #: ... or any accelerometer axis |a| >= this (m/s^2; default just under +-16 g): set both to your IMU's range
    acc_saturation_m_s2: float = 156.0
    #: FRAME_DROPPED: the frame interval exceeds this many times the median of the last 15
    frame_drop_factor: float = 1.5
    #: LOW_DEPTH_COVERAGE: fewer valid (finite, > 0) depth pixels than this fraction (models with depth)
    min_depth_coverage: float = 0.2
    #: UNDEREXPOSED: more than max_dark_fraction of the (network-size) frame's grey values <= dark_level
    dark_level: float = 10.0
    max_dark_fraction: float = 0.6
    #: OVEREXPOSED: more than max_bright_fraction of them >= bright_level (grey levels 0-255)
    bright_level: float = 245.0
    max_bright_fraction: float = 0.6
    #: TEXTURELESS: mean absolute difference of neighbouring grey values (network-size frame,
    #: sub-sampled to <= 4096 pixels) below this many grey levels
    min_texture: float = 1.0

    def resolved_graph_cache(self) -> Path | None:
        if self.graph_cache is None:
            return None
        if self.graph_cache == "auto":
            from .ort_cache import default_cache_dir

            return default_cache_dir()
        return Path(self.graph_cache)

    def __post_init__(self) -> None:
        from .sessions import ARENA_MODES  # no onnxruntime import: sessions loads it lazily

        if self.memory_arena not in ARENA_MODES:
            raise InputError(f"OdometerOptions.memory_arena must be one of {ARENA_MODES}, got {self.memory_arena!r}")
        from .selection import BACKEND_CHOICES, INT8_CONV_CHOICES

        if self.backend not in BACKEND_CHOICES:
            raise InputError(f"OdometerOptions.backend must be one of {BACKEND_CHOICES}, got {self.backend!r}")
        if self.int8_conv not in INT8_CONV_CHOICES:
            raise InputError(f"OdometerOptions.int8_conv must be one of {INT8_CONV_CHOICES}, got {self.int8_conv!r}")
        if not isinstance(self.graph_cache, (str, Path, type(None))):
            raise InputError(f"OdometerOptions.graph_cache must be a folder, 'auto' or None, got {self.graph_cache!r}")
        for name in ("threads", "small_graph_threads"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise InputError(f"OdometerOptions.{name} must be a positive int or None, got {v!r}")
        mif = self.min_interval_fraction
        if mif is not None and (isinstance(mif, bool) or not isinstance(mif, (int, float)) or not 0 < mif < 1):
            raise InputError(f"OdometerOptions.min_interval_fraction must be in (0, 1) or None, got {mif!r}")
        for name in ("max_gap_s", "max_imu_gap_s", "max_abs_gyro_rad_s", "max_abs_acc_m_s2"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 < v < float("inf")):
                raise InputError(f"OdometerOptions.{name} must be a positive finite number, got {v!r}")
        tol = self.edge_tolerance_s
        if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (0 <= tol < float("inf")):
            raise InputError(f"OdometerOptions.edge_tolerance_s must be >= 0, got {tol!r}")
        for name in ("imu_gap_factor", "gyro_saturation_rad_s", "acc_saturation_m_s2", "frame_drop_factor",
                     "min_texture", "dark_level", "bright_level", "min_depth_coverage", "max_dark_fraction",
                     "max_bright_fraction"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 <= v < float("inf")):
                raise InputError(f"OdometerOptions.{name} must be a finite number >= 0, got {v!r}")
        for name in ("min_depth_coverage", "max_dark_fraction", "max_bright_fraction"):
            if getattr(self, name) > 1:
                raise InputError(f"OdometerOptions.{name} is a fraction in [0, 1], got {getattr(self, name)!r}")
        if isinstance(self.max_imu_samples, bool) or not isinstance(self.max_imu_samples, int) \
                or self.max_imu_samples < 2:
            raise InputError(f"OdometerOptions.max_imu_samples must be an int >= 2, got {self.max_imu_samples!r}")


@dataclass(frozen=True)
class StepResult:
    """One step's output; arrays are read-only float64."""

    index: int  #: frame index in the stream, 0 for the first
    timestamp: float  #: frame time (s)
    delta: NDArray[np.float64]  #: 4x4 pose of this frame in the previous camera frame
    pose: NDArray[np.float64]  #: 4x4 accumulated T_world_cam (world = first camera frame)
    attitude: NDArray[np.float64]  #: 3x3 AGE attitude R_world_cam (gravity-aligned world)
    rotvec: NDArray[np.float64]  #: network rotation output (rad), so(3) log of delta's rotation
    trans: NDArray[np.float64]  #: network translation output (m)
    #: 6x6 covariance of [rotvec, trans] (rad^2, m^2; previous camera frame, rotation first), SPD;
    #: None for models without uncertainty heads; zeros on the first frame (see dbvio_runtime.uncertainty)
    covariance: NDArray[np.float64] | None = None
    #: 6x6 covariance of the pose's right perturbation [omega, v] (current camera frame), first-order
    #: propagation over the stream since the last reset (dbvio_runtime.uncertainty)
    pose_covariance: NDArray[np.float64] | None = None
    #: input health flags of this step (StepStatus.OK when none)
    status: StepStatus = StepStatus.OK
    #: fraction of valid depth pixels of this frame (None for models without depth)
    depth_coverage: float | None = None


@dataclass(frozen=True)
class OdometerState:
    """A deep snapshot of everything the odometer carries between steps."""

    model_id: str
    initialised: bool
    index: int
    last_time_s: float | None
    frame_shape: tuple[int, ...] | None
    prev_rgb: NDArray[np.float32] | None
    prev_depth: NDArray[np.float32] | None
    hidden: dict[str, NDArray[np.float32]]
    attitude: NDArray[np.float64]
    imu_tail: NDArray[np.float64]
    pose: NDArray[np.float64]
    times_s: tuple[float, ...] = field(default=())
    poses: tuple[NDArray[np.float64], ...] = field(default=())
    pose_covariance: NDArray[np.float64] | None = None
    recent_intervals: tuple[float, ...] = field(default=())


def _asarray(x: object, name: str) -> NDArray:
    """``np.asarray`` that turns NumPy's own failures (ragged lists, odd objects) into InputError."""
    if isinstance(x, np.ndarray):
        return x
    try:
        return np.asarray(x)
    except (ValueError, TypeError) as e:
        raise InputError(f"{name}: not convertible to an array: {e}") from None


def _ro(a: NDArray) -> NDArray:
    a = np.array(a, dtype=np.float64)
    a.flags.writeable = False
    return a


class Odometer:
    """Torch-free DB-VIO streaming inference over the manifest's ONNX graphs."""

    def __init__(self, manifest: Manifest, sessions: dict[str, Any], options: OdometerOptions | None = None,
                 depth_source: Any = None, camera: Any = None, T_body_cam: ArrayLike | None = None,
                 time_offset_s: float = 0.0):
        self.manifest = manifest
        self.options = options or OdometerOptions()
        self._sessions = sessions
        #: how each graph runs here (backend, variant, trial timings; see dbvio_runtime.selection)
        self.graph_choices: dict[str, dict[str, Any]] = {}
        self.depth_source = depth_source
        self._k1 = manifest.imu_samples
        self._h, self._w = manifest.input_height, manifest.input_width
        self._uncertain = bool(manifest.logvar_outputs)
        self._pose = np.eye(4)  # reset() below keeps these when asked to (not on construction)
        self._pose_cov = np.zeros((6, 6))
        self._times, self._poses = [], []
        self._setup_rig(camera, T_body_cam, time_offset_s)
        self._model_id = manifest.raw.get("model_id") or "|".join(g.sha256 for g in manifest.graphs)
        workers = resolve_threads(self.options.threads) if self.options.parallel else 1
        self._runner = GraphRunner(sessions, graph_levels(manifest), workers)
        self.reset()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_dir(cls, model_dir: str | Path, providers: list[str] | tuple[str, ...] | None = None,
                 threads: int | None = None, options: OdometerOptions | None = None,
                 depth_source: Any = None, camera: Any = None, T_body_cam: ArrayLike | None = None,
                 time_offset_s: float = 0.0) -> Odometer:
        """Load ``model_dir`` (manifest, sha256-checked graphs, I/O-checked sessions).

        ``providers`` / ``threads`` override the options' fields; ``depth_source`` (e.g. an
        :class:`~dbvio_runtime.depth.OnnxDepthSource`) supplies depth when step gets none.

        The rig (see :meth:`_setup_rig`): ``camera`` (a :class:`~dbvio_runtime.camera.CameraModel`)
        is the real camera, whose frames (and depth maps) are remapped into the manifest's virtual
        camera; ``T_body_cam`` (4x4, IMU <- camera) the real rig's extrinsics for AGE and gravity
        alignment (default: the training rig's, ``manifest.T_body_cam``); ``time_offset_s`` is added
        to every frame timestamp (Kalibr's ``timeshift_cam_imu``: ``t_imu = t_cam + shift``).
        """
        opts = options or OdometerOptions()
        if providers is not None or threads is not None:
            from dataclasses import replace

            opts = replace(opts, providers=tuple(providers) if providers is not None else opts.providers,
                           threads=threads if threads is not None else opts.threads)
        manifest = Manifest.load(model_dir, verify=False)
        choices: dict[str, Any] = {}
        odo = cls(manifest, load_sessions(manifest, opts, choices), opts, depth_source, camera, T_body_cam,
                  time_offset_s)
        odo.graph_choices = {k: c.to_dict() for k, c in choices.items()}
        return odo

    @property
    def initialised(self) -> bool:
        """Whether the first frame of the current stream has been accepted."""
        return self._initialised

    @property
    def index(self) -> int:
        """Index of the last accepted frame (0 after the first)."""
        return self._index

    @property
    def providers(self) -> dict[str, tuple[str, ...]]:
        """The execution providers each session really runs on."""
        return {n: s.providers for n, s in self._sessions.items()}

    # ------------------------------------------------------------------ state
    def reset(self, keep_pose: bool = False) -> None:
        """Back to before the first frame (a new stream): recurrent state, AGE, IMU tail cleared.

        ``keep_pose=True``: the last pose (and its covariance) becomes the new stream's origin and the
        recorded trajectory is kept, so a downstream map sees no jump; otherwise the origin is identity.
        Call it after a refused step you cannot fix by skipping, or when degraded steps persist
        (see the module docstring and :mod:`dbvio_runtime.health`).
        """
        origin = self._pose.copy() if keep_pose else np.eye(4)
        origin_cov = self._pose_cov.copy() if keep_pose else np.zeros((6, 6))
        times, poses = (self._times, self._poses) if keep_pose else ([], [])
        self._initialised = False
        self._index = 0
        self._last_time_s: float | None = None
        self._frame_shape: tuple[int, ...] | None = None
        self._prev_rgb: NDArray[np.float32] | None = None
        self._prev_depth: NDArray[np.float32] | None = None
        self._hidden = {s.input: np.zeros(s.concrete_shape(1), dtype=np.float32) for s in self.manifest.states}
        self._age = AttitudeIntegrator(self._R_bc, np.eye(3))
        self._imu_tail = np.empty((0, 7))
        self._pose = origin
        self._pose_cov = origin_cov
        self._intervals: tuple[float, ...] = ()
        self._times: list[float] = times
        self._poses: list[NDArray[np.float64]] = poses

    def state(self) -> OdometerState:
        """A deep copy of the streaming state (restore it with :meth:`load_state`)."""
        cp = lambda a: None if a is None else a.copy()  # noqa: E731
        return OdometerState(
            model_id=self._model_id, initialised=self._initialised, index=self._index,
            last_time_s=self._last_time_s, frame_shape=self._frame_shape,
            prev_rgb=cp(self._prev_rgb), prev_depth=cp(self._prev_depth),
            hidden={k: v.copy() for k, v in self._hidden.items()}, attitude=self._age.attitude.copy(),
            imu_tail=self._imu_tail.copy(), pose=self._pose.copy(),
            times_s=tuple(self._times), poses=tuple(p.copy() for p in self._poses),
            pose_covariance=self._pose_cov.copy(), recent_intervals=self._intervals,
        )

    def load_state(self, s: OdometerState) -> None:
        """Restore a snapshot of this model's odometer; later steps give identical outputs."""
        if not isinstance(s, OdometerState):
            raise StateError(f"expected an OdometerState, got {type(s).__name__}")
        if s.model_id != self._model_id:
            raise StateError("state snapshot belongs to a different model")
        want = {st.input: st.concrete_shape(1) for st in self.manifest.states}
        if set(s.hidden) != set(want) or any(np.shape(s.hidden[k]) != v for k, v in want.items()):
            raise StateError("state snapshot's hidden tensors do not match this model")
        if s.initialised and (s.prev_rgb is None or np.shape(s.prev_rgb) != (3, self._h, self._w)):
            raise StateError("state snapshot's previous frame does not match this model")
        if np.shape(s.attitude) != (3, 3) or np.shape(s.pose) != (4, 4) or np.ndim(s.imu_tail) != 2 \
                or (s.pose_covariance is not None and np.shape(s.pose_covariance) != (6, 6)):
            raise StateError("state snapshot is malformed")
        self._initialised = s.initialised
        self._index = s.index
        self._last_time_s = s.last_time_s
        self._frame_shape = s.frame_shape
        self._prev_rgb = None if s.prev_rgb is None else np.array(s.prev_rgb, dtype=np.float32)
        self._prev_depth = None if s.prev_depth is None else np.array(s.prev_depth, dtype=np.float32)
        self._hidden = {k: np.array(v, dtype=np.float32) for k, v in s.hidden.items()}
        self._age = AttitudeIntegrator(self._R_bc, np.array(s.attitude, dtype=np.float64))
        self._imu_tail = np.array(s.imu_tail, dtype=np.float64)
        self._pose = np.array(s.pose, dtype=np.float64)
        self._times = list(s.times_s)
        self._poses = [np.array(p, dtype=np.float64) for p in s.poses]
        self._pose_cov = np.zeros((6, 6)) if s.pose_covariance is None else np.array(s.pose_covariance, dtype=np.float64)
        self._intervals = tuple(float(v) for v in s.recent_intervals)

    # ------------------------------------------------------------------ trajectory
    @property
    def trajectory(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(times_s (N,), T_world_cam (N, 4, 4))`` of every accepted frame so far."""
        return np.array(self._times, dtype=np.float64), np.array(self._poses, dtype=np.float64).reshape(-1, 4, 4)

    def write_trajectory(self, path: str | Path, fmt: str = "tum") -> None:
        """Write the trajectory as TUM (``t x y z qx qy qz qw``) or KITTI (12 numbers a row)."""
        from . import trajectory_io

        times, poses = self.trajectory
        if fmt == "tum":
            trajectory_io.write_tum(path, times, poses)
        elif fmt == "kitti":
            trajectory_io.write_kitti(path, poses)
        else:
            raise InputError(f"unknown trajectory format {fmt!r} (tum or kitti)")

    # ------------------------------------------------------------------ validation (pure)
    def _check_imu_block(self, imu: object) -> NDArray[np.float64]:
        a = _asarray(imu, "imu")
        if a.dtype.kind not in "fiu" or a.dtype == np.bool_:
            raise InputError(f"imu: expected a real numeric array of shape (n, 7), got dtype {a.dtype}")
        if a.ndim == 1 and a.size == 0:
            a = a.reshape(0, 7)
        if a.ndim != 2 or a.shape[1] != 7:
            raise InputError(f"imu: expected shape (n, 7) = [t_s, gyro_xyz, acc_xyz], got {a.shape}")
        if a.shape[0] > self.options.max_imu_samples:
            raise ImuWindowError(f"imu: {a.shape[0]} samples in one block exceed max_imu_samples "
                                 f"{self.options.max_imu_samples}")
        a = np.array(a, dtype=np.float64)  # own copy: the caller may reuse its buffer
        if not np.all(np.isfinite(a)):
            bad = int(np.argwhere(~np.isfinite(a))[0, 0])
            raise NonFiniteInputError(f"imu: row {bad} holds NaN or Inf")
        if a.shape[0] and (np.abs(a[:, 1:4]).max() > self.options.max_abs_gyro_rad_s
                           or np.abs(a[:, 4:7]).max() > self.options.max_abs_acc_m_s2):
            raise InputError("imu: gyro/acc magnitudes beyond max_abs_gyro_rad_s / max_abs_acc_m_s2 "
                             "(units must be rad/s and m/s^2)")
        if a.shape[0] > 1 and np.any(np.diff(a[:, 0]) <= 0):
            bad = int(np.argmax(np.diff(a[:, 0]) <= 0)) + 1
            raise TimestampError(f"imu: timestamps must be strictly increasing; row {bad} has t={a[bad, 0]!r}")
        return a

    @staticmethod
    def _check_time(timestamp: object, imu: NDArray[np.float64]) -> float:
        if timestamp is None:
            if imu.shape[0] == 0:
                raise ImuWindowError("timestamp is None and the IMU block is empty: no time for this frame")
            return float(imu[-1, 0])
        if isinstance(timestamp, (bool, np.bool_)) or not isinstance(timestamp, numbers.Real):
            raise InputError(f"timestamp: expected seconds as a real number, got {type(timestamp).__name__}")
        t = float(timestamp)
        if not np.isfinite(t):
            raise NonFiniteInputError(f"timestamp: {t!r} is not finite")
        return t

    @staticmethod
    def _check_rotation(R: object) -> NDArray[np.float64]:
        a = _asarray(R, "R_world_cam0")
        if a.dtype.kind not in "fiu" or a.shape != (3, 3):
            raise InputError(f"R_world_cam0: expected a (3, 3) rotation matrix, got {a.shape} {a.dtype}")
        a = a.astype(np.float64)
        if not np.all(np.isfinite(a)):
            raise NonFiniteInputError("R_world_cam0 holds NaN or Inf")
        if not np.allclose(a.T @ a, np.eye(3), atol=1e-6) or np.linalg.det(a) <= 0:
            raise InputError("R_world_cam0 is not a rotation (orthonormal, det +1)")
        return a

    def _check_depth(self, frame: NDArray[np.uint8], depth: object) -> NDArray[np.float32] | None:
        """The validated depth map (None: not needed, or the depth source will make it)."""
        if not self.manifest.depth_required:
            return None
        if depth is None:
            if self.depth_source is None:
                raise InputError("this model uses depth (DGF): pass depth= (metres) or give the odometer a depth_source")
            return None
        d = check_depth_map(_asarray(depth, "depth"))
        if d.shape[:2] != frame.shape[:2]:
            raise InputError(f"depth: shape {d.shape} differs from the frame's {frame.shape[:2]}")
        return d

    def _depth_input(self, frame: NDArray[np.uint8], depth: NDArray[np.float32] | None) -> NDArray[np.float32] | None:
        """Network depth input from a :meth:`_check_depth`-ed map, or from the depth source."""
        if not self.manifest.depth_required:
            return None
        if depth is not None:
            return preprocess_depth(depth, self._h, self._w, self.manifest.depth_normalisation)
        return self.depth_source(frame, self._h, self._w, self.manifest.depth_normalisation)

    # ------------------------------------------------------------------ rig
    def _setup_rig(self, camera: Any, T_body_cam: ArrayLike | None, time_offset_s: float) -> None:
        """The real rig: camera remap, extrinsics and clock offset (validated once, here).

        Why: the network was trained on one camera and one rig.  A sequence from another rig
        must show the network the virtual camera's geometry (``CameraRemap``) and must integrate
        AGE and align gravity with its own ``R_bc``; with the training rig's the attitude prior
        would be rotated by the difference between the two mountings.
        """
        from .camera import CameraModel, CameraRemap, check_rigid
        from .errors import CameraMismatchError, DbvioRuntimeError

        self.camera, self._remap = camera, None
        if camera is not None:
            if not isinstance(camera, CameraModel):
                raise InputError(f"camera: expected a dbvio_runtime.camera.CameraModel, got {type(camera).__name__}")
            if self.manifest.camera is None:
                raise CameraMismatchError("camera given, but the model folder records no virtual camera "
                                          "(preprocessing.camera): re-export it with this version to remap frames")
            self._remap = CameraRemap(camera, self.manifest.camera)
        if T_body_cam is None:
            self.T_body_cam = np.array(self.manifest.T_body_cam, dtype=np.float64)
        else:
            try:
                self.T_body_cam = check_rigid(_asarray(T_body_cam, "T_body_cam"), None, "T_body_cam")
            except DbvioRuntimeError as e:
                raise InputError(str(e)) from None
        self._R_bc = self.T_body_cam[:3, :3].copy()
        if isinstance(time_offset_s, bool) or not isinstance(time_offset_s, numbers.Real) \
                or not np.isfinite(float(time_offset_s)) or abs(float(time_offset_s)) > 10.0:
            raise InputError(f"time_offset_s must be a finite number of seconds (|offset| <= 10), got {time_offset_s!r}")
        self.time_offset_s = float(time_offset_s)

    @property
    def R_bc(self) -> NDArray[np.float64]:
        """The rotation this odometer integrates AGE with (the real rig's, else the training rig's)."""
        return self._R_bc.copy()

    def _to_virtual_camera(self, frame: NDArray[np.uint8], depth: object) -> tuple[NDArray[np.uint8], object]:
        """Frame (and, for DGF models, depth) remapped into the model's virtual camera (pure)."""
        if self._remap is None:
            return frame, depth
        frame = self._remap.frame(frame)
        if depth is not None and self.manifest.depth_required:
            depth = self._remap.depth(check_depth_map(_asarray(depth, "depth")))
        return frame, depth

    # ------------------------------------------------------------------ step
    def step(self, frame: ArrayLike, imu: ArrayLike, timestamp: float | None = None,
             depth: ArrayLike | None = None, R_world_cam0: ArrayLike | None = None) -> StepResult:
        """Process one frame and the IMU since the previous one (see the module docstring)."""
        frame_a = as_rgb_frame(_asarray(frame, "frame"))  # grey (H, W) / (H, W, 1) -> 3 channels
        if frame_a.dtype != np.uint8 or frame_a.ndim != 3 or frame_a.shape[2] != 3:
            raise InputError(f"frame: expected uint8 (H, W, 3) RGB or (H, W) grey, got {frame_a.dtype} {frame_a.shape}")
        frame_a, depth = self._to_virtual_camera(frame_a, depth)  # checks the camera's resolution
        if self._frame_shape is not None and frame_a.shape != self._frame_shape:
            raise InputError(f"frame: size {frame_a.shape} differs from the stream's {self._frame_shape}")
        block = self._check_imu_block(imu)
        t = self._check_time(timestamp, block)
        if timestamp is not None:
            t += self.time_offset_s  # camera clock -> IMU clock (Kalibr: t_imu = t_cam + shift)
        if not self._initialised:
            return self._first_step(frame_a, block, t, depth, R_world_cam0)
        if R_world_cam0 is not None:
            raise InputError("R_world_cam0 is only accepted on the first frame (or after reset())")

        t_prev = float(self._last_time_s)  # set by the first step
        if t <= t_prev:
            raise TimestampError(f"frame time {t!r} s is not after the previous frame's {t_prev!r} s")
        if t - t_prev > self.options.max_gap_s:
            raise TimestampError(f"frame interval {t - t_prev:.6f} s exceeds max_gap_s {self.options.max_gap_s}")
        trained = self.manifest.frame_interval_s
        if trained is not None and self.options.min_interval_fraction is not None \
                and t - t_prev < self.options.min_interval_fraction * trained:
            from .errors import FrameRateError

            raise FrameRateError(f"frame interval {(t - t_prev) * 1e3:.1f} ms is far below the model's training "
                                 f"interval {trained * 1e3:.1f} ms: run every n-th frame and pass the skipped frames' "
                                 "IMU on with the next one (dbvio_runtime.sequence_rig.decimation_factor)")
        if block.shape[0] and self._imu_tail.shape[0] and block[0, 0] <= self._imu_tail[-1, 0]:
            raise TimestampError(f"imu: first sample t={block[0, 0]!r} is not after the previous block's last "
                                 f"t={self._imu_tail[-1, 0]!r}")
        stream = np.concatenate([self._imu_tail, block]) if self._imu_tail.shape[0] else block
        if stream.shape[0] < 2:
            raise ImuWindowError(f"imu: need >= 2 samples spanning [{t_prev}, {t}] s, have {stream.shape[0]}")
        window = resample_imu(stream, t_prev, t, self._k1, edge_tolerance_s=self.options.edge_tolerance_s)
        i0 = max(int(np.searchsorted(stream[:, 0], t_prev, side="right")) - 1, 0)
        i1 = int(np.searchsorted(stream[:, 0], t, side="left")) + 1
        gaps = np.diff(stream[i0:i1, 0])
        if gaps.size and gaps.max() > self.options.max_imu_gap_s:
            raise ImuWindowError(f"imu: a {gaps.max():.4f} s gap between samples inside [{t_prev:.6f}, {t:.6f}] s "
                                 f"exceeds max_imu_gap_s {self.options.max_imu_gap_s}")
        status = imu_status(stream[i0:i1], self.options) | frame_status(t - t_prev, self._intervals, self.options)

        depth_m = self._check_depth(frame_a, depth)  # validated before any graph runs
        raw = window[:, 1:7].astype(np.float32)
        prev_rgb, prev_depth = self._prev_rgb, self._prev_depth

        # each input is prepared in the worker of the graph that reads it (schedule.GraphRunner)
        def rgb_input() -> dict[str, Any]:
            rgb = preprocess_rgb(frame_a, self._h, self._w)
            return {"rgb_pair": np.concatenate([prev_rgb, rgb], axis=0)[None], _NEW_RGB: rgb,
                    _IMG_STATUS: image_status(rgb, self.options)}

        def depth_input() -> dict[str, Any]:
            d = self._depth_input(frame_a, depth_m)
            return {"depth_pair": np.concatenate([prev_depth, d], axis=0)[None], _NEW_DEPTH: d,
                    _COVERAGE: self._coverage(depth_m, d)}

        def age_input() -> dict[str, Any]:
            age = self._age.peek(window)  # committed below, after inference succeeded
            return {"imu_phi": np.concatenate([raw, age.phi.astype(np.float32)], axis=1)[None],
                    "rot_prior": age_relative_rotation(age.phi).astype(np.float32)[None], _AGE: age}

        env: dict[str, Any] = dict(self._hidden)
        env["imu"] = raw[None]
        prepare = {"rgb_encoder": rgb_input, "inertial_age": age_input}
        if self.manifest.depth_required:
            prepare["depth_encoder"] = depth_input
        missing = [g for g in prepare if g not in self._sessions]
        for g in missing:  # a model without that graph: prepare its inputs up front
            env.update(prepare.pop(g)())
        env = self._runner.run(env, prepare)
        rgb, depth_in, age = env[_NEW_RGB], env.get(_NEW_DEPTH), env[_AGE]
        pose_vec = np.concatenate([np.asarray(env[n], dtype=np.float64).reshape(-1) for n in self.manifest.pose_outputs])
        new_hidden = {s.input: env[s.output] for s in self.manifest.states}
        if not np.all(np.isfinite(pose_vec)) or not all(np.all(np.isfinite(h)) for h in new_hidden.values()):
            raise InferenceError("the model produced NaN/Inf; step rejected, state unchanged")
        delta = se3_exp_rt(pose_vec)
        pose = self._pose @ delta
        cov = pose_cov = None
        if self._uncertain:
            logvar = np.concatenate([np.asarray(env[n], dtype=np.float64).reshape(-1)
                                     for n in self.manifest.logvar_outputs])
            if not np.all(np.isfinite(logvar)):
                raise InferenceError("the model produced a NaN/Inf log-variance; step rejected, state unchanged")
            cov = step_covariance(logvar, self.manifest.variance_scale)
            pose_cov = propagate_pose_covariance(self._pose_cov, pose_vec[:3], pose_vec[3:6], cov, R=delta[:3, :3])
        coverage = env.get(_COVERAGE)
        status |= env[_IMG_STATUS] | self._coverage_status(coverage)

        # ---- commit (nothing below can fail on input)
        keep = int(np.searchsorted(stream[:, 0], t, side="right")) - 1
        self._imu_tail = stream[max(keep, 0):].copy()
        self._hidden = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in new_hidden.items()}
        self._prev_rgb, self._prev_depth = rgb, depth_in
        self._age.attitude = age.R_end
        self._pose = pose
        if pose_cov is not None:
            self._pose_cov = pose_cov
        self._intervals = (self._intervals + (t - t_prev,))[-_RECENT_INTERVALS:]
        self._last_time_s = t
        self._index += 1
        self._record(t, pose)
        return StepResult(index=self._index, timestamp=t, delta=_ro(delta), pose=_ro(pose),
                          attitude=_ro(self._age.attitude), rotvec=_ro(pose_vec[:3]), trans=_ro(pose_vec[3:6]),
                          covariance=None if cov is None else _ro(cov),
                          pose_covariance=None if pose_cov is None else _ro(pose_cov),
                          status=StepStatus(status), depth_coverage=coverage)

    def _first_step(self, frame: NDArray[np.uint8], block: NDArray[np.float64], t: float, depth: object,
                    R_world_cam0: object) -> StepResult:
        if R_world_cam0 is not None:
            R0 = self._check_rotation(R_world_cam0)
        else:
            if block.shape[0] == 0:
                raise ImuWindowError("first frame: no IMU samples to align with gravity; pass R_world_cam0 or IMU")
            R0 = gravity_alignment(block[:, 4:7]) @ self._R_bc
        rgb = preprocess_rgb(frame, self._h, self._w)
        depth_m = self._check_depth(frame, depth)
        depth_in = self._depth_input(frame, depth_m)
        keep = int(np.searchsorted(block[:, 0], t, side="right")) - 1 if block.shape[0] else 0
        coverage = self._coverage(depth_m, depth_in)
        status = imu_status(block, self.options) | image_status(rgb, self.options) | self._coverage_status(coverage)
        # commit (the pose stays the origin reset() chose: identity, or the last pose with keep_pose)
        self._imu_tail = block[max(keep, 0):].copy()
        self._prev_rgb, self._prev_depth = rgb, depth_in
        self._age = AttitudeIntegrator(self._R_bc, R0)
        self._last_time_s = t
        self._frame_shape = frame.shape
        self._initialised = True
        self._index = 0
        self._record(t, self._pose)
        zero6 = _ro(np.zeros((6, 6))) if self._uncertain else None
        return StepResult(index=0, timestamp=t, delta=_ro(np.eye(4)), pose=_ro(self._pose),
                          attitude=_ro(self._age.attitude), rotvec=_ro(np.zeros(3)), trans=_ro(np.zeros(3)),
                          covariance=zero6, pose_covariance=_ro(self._pose_cov) if self._uncertain else None,
                          status=StepStatus(status), depth_coverage=coverage)

    @staticmethod
    def _coverage(depth_m: NDArray[np.float32] | None, depth_in: NDArray[np.float32] | None) -> float | None:
        """Valid-depth fraction of the given map, else of the depth source's network input (None: no depth)."""
        if depth_m is not None:
            return depth_coverage(depth_m)
        if depth_in is not None:
            return float(np.count_nonzero(depth_in > 0) / depth_in.size)
        return None

    def _coverage_status(self, coverage: float | None) -> StepStatus:
        if coverage is not None and coverage < self.options.min_depth_coverage:
            return StepStatus.LOW_DEPTH_COVERAGE
        return StepStatus.OK

    def _record(self, t: float, pose: NDArray[np.float64]) -> None:
        if self.options.keep_trajectory:
            self._times.append(t)
            self._poses.append(pose.copy())

    def __deepcopy__(self, memo: dict) -> Odometer:  # sessions are shared, state is copied
        other = copy.copy(self)
        other.load_state(self.state())
        return other
