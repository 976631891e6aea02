"""``OdometerOptions``: the odometer's configuration, one frozen value validated on construction.

The session policy (threads, backend, memory arena, graph cache), the step's input limits and
the health-flag thresholds of :mod:`dbvio_runtime.health`.  Nothing here imports onnxruntime.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .errors import InputError
from .imu import DEFAULT_EDGE_TOLERANCE_S

__all__ = ["OdometerOptions"]

# The values a setting may take live beside the setting (sessions and selection import them), so
# this module imports nothing of the modules that read the options.
#: ``memory_arena``: how sessions get activation memory (see sessions.session_options)
ARENA_MODES = ("shared", "session", "off")
#: the libraries that can run a graph
BACKENDS = ("onnxruntime", "openvino")
#: ``backend``: "auto" = measure every installed backend on the conv graphs (see dbvio_runtime.selection)
BACKEND_CHOICES = ("auto", *BACKENDS)
#: ``int8_conv``: which form of a lowered int8 graph runs ("auto" = measured)
INT8_CONV_CHOICES = ("auto", "conv_gemm", "qlinearconv")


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
    #: off by default: on a small CPU spinning workers steal the core the next graph needs
    #: (measured: ``benchmarks/results/README.md``)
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
    # ---- standing still (dbvio_runtime.zero_velocity): the step's motion is zero when all three agree
    #: detect standing still and hold the pose (a zero-velocity update; StepStatus.ZERO_VELOCITY)
    zero_velocity: bool = True
    #: ... the norm of the mean angular rate over the frame interval is below this (rad/s; vibration
    #: and noise average out, a constant bias does not: raise it for a unit whose bias is larger) ...
    zupt_max_gyro_rad_s: float = 0.03
    #: ... the mean specific force's norm is within this of gravity (m/s^2: wide enough for the
    #: turn-on accelerometer bias of a MEMS unit, e.g. the ADIS16448's 16 mg = 0.16 m/s^2; a unit with a
    #: larger bias or scale error never passes: raise it to its datasheet figure) ...
    zupt_max_acc_deviation_m_s2: float = 0.25
    #: ... and the 90th percentile of tracked corners' displacement is below this (px of the frame
    #: shrunk to 128 px wide, zero_velocity.TRACK_WIDTH_PX: the same angle at every input size)
    zupt_max_disparity_px: float = 0.2
    #: ... or, once the IMU has agreed with rest for this many frame intervals, the same percentile
    #: tracked from the frame where that began is below ``zupt_max_anchor_disparity_px`` (a noisy
    #: sensor's jitter does not grow with the baseline, motion does; 0 turns the long test off)
    zupt_anchor_min_frames: int = 6
    zupt_max_anchor_disparity_px: float = 0.5

    @classmethod
    def low_memory(cls, **overrides: object) -> OdometerOptions:
        """The memory-first profile: every graph on onnxruntime, every int8 conv a ``QLinearConv``, one
        graph after the other (``overrides`` set any other field).

        Why: the speed-first default may put the encoders on OpenVINO (its libraries and CPU plugin
        cost ~50 MB before a graph is loaded), lowers large int8 convs to im2col + GEMM (larger
        activations), and runs the two encoders side by side, so both encoders' activations are live
        at once.  Measured on the paper int8 model (``benchmarks/run.py``, the same threads for the
        step time and the soak): the default's peak RSS ~290 MB, this profile's ~230 MB, for a
        slower step (benchmarks/results/README.md)."""
        fields = {"backend": "onnxruntime", "int8_conv": "qlinearconv", "parallel": False}
        fields.update(overrides)
        return cls(**fields)  # type: ignore[arg-type]

    def resolved_graph_cache(self) -> Path | None:
        if self.graph_cache is None:
            return None
        if self.graph_cache == "auto":
            from .ort_cache import default_cache_dir

            return default_cache_dir()
        return Path(self.graph_cache)

    def __post_init__(self) -> None:
        if self.memory_arena not in ARENA_MODES:
            raise InputError(f"OdometerOptions.memory_arena must be one of {ARENA_MODES}, got {self.memory_arena!r}")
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
        if not isinstance(self.zero_velocity, bool):
            raise InputError(f"OdometerOptions.zero_velocity must be a bool, got {self.zero_velocity!r}")
        v = self.zupt_anchor_min_frames
        if isinstance(v, bool) or not isinstance(v, int) or v < 0 or v == 1:
            raise InputError(f"OdometerOptions.zupt_anchor_min_frames must be 0 (off) or an int >= 2 "
                             f"(1 would be the one-frame test with a looser threshold), got {v!r}")
        for name in ("zupt_max_gyro_rad_s", "zupt_max_acc_deviation_m_s2", "zupt_max_disparity_px",
                     "zupt_max_anchor_disparity_px"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 < v < float("inf")):
                raise InputError(f"OdometerOptions.{name} must be a positive finite number, got {v!r}")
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


def fold_legacy_overrides(options: OdometerOptions | None, where: str,
                          providers: list[str] | tuple[str, ...] | None = None,
                          threads: int | None = None) -> OdometerOptions:
    """``options`` with the deprecated ``providers=`` / ``threads=`` arguments of ``where`` folded in.

    Why: a setting has one source, :class:`OdometerOptions`; the per-call overrides beside it are
    kept for one release (0.1.x) with a :class:`DeprecationWarning`, then removed.
    """
    if isinstance(options, (list, tuple)) and providers is None:
        # the old positional ``providers`` (e.g. ``OnnxDepthSource(path, preset, ["CPUExecutionProvider"])``)
        options, providers = None, options
    if options is not None and not isinstance(options, OdometerOptions):
        raise InputError(f"{where}: options must be an OdometerOptions (or None), got {type(options).__name__}")
    opts = options or OdometerOptions()
    if providers is None and threads is None:
        return opts
    import warnings
    from dataclasses import replace

    given = ", ".join(n for n, v in (("providers", providers), ("threads", threads)) if v is not None)
    warnings.warn(f"{where}({given}=...) is deprecated and will be removed: pass "
                  f"options=OdometerOptions({given}=...) instead", DeprecationWarning, stacklevel=3)
    return replace(opts, providers=tuple(providers) if providers is not None else opts.providers,
                   threads=threads if threads is not None else opts.threads)
