"""``dbvio-run MODEL_DIR SEQUENCE_DIR --out traj.txt [--format tum|kitti] [--depth given|stereo|onnx:PATH[:PRESET]]
[--camchain camchain-imucam.yaml] [--focal-px F]`` (torch-free).

Runs an exported model folder over a EuRoC-layout sequence (:mod:`dbvio_runtime.euroc_reader`)
frame by frame through :class:`~dbvio_runtime.odometer.Odometer` and writes the trajectory
(TUM: ``t x y z qx qy qz qw``; KITTI: 12 numbers a row plus ``OUT.times.txt``).

The sequence's own rig (``sensor.yaml`` files or ``--camchain``; :mod:`dbvio_runtime.sequence_rig`):
its camera is remapped into the model's virtual camera, its ``T_body_cam`` drives AGE and the
gravity alignment, Kalibr's time shift moves the frames into the IMU clock, and a camera faster
than the training rate runs every n-th frame.  Depth for DGF models: ``--depth`` (see
:func:`run_sequence`); stereo depth comes from :class:`~dbvio_runtime.stereo.StereoDepthSource`.

Initial attitude (AGE): as the training side's ``Sequence.initial_attitude`` for a stream
without gravity-aligned ground truth -- gravity alignment of the IMU samples in
``[t0 - 1 ms, t0 + --gravity-window-s]`` composed with the rig's ``R_bc`` (a whole
sequence is at hand here, unlike in live streaming, where the odometer uses the first block).

Policy for a frame the odometer rejects (IMU gap, time jump): it is skipped with a warning
and its IMU block is handed on with the next frame; frames before the IMU stream starts
are skipped.  A progress bar is shown on stderr (tqdm if installed, else a counter).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .errors import DbvioRuntimeError, InputError
from .imu import GRAVITY_ALIGN_WINDOW_S


def _progress(total: int, disable: bool):
    try:
        from tqdm import tqdm

        return tqdm(total=total, unit="frame", disable=disable, file=sys.stderr)
    except ImportError:
        class _Counter:
            def __init__(self) -> None:
                self.n = 0

            def update(self, k: int = 1) -> None:
                self.n += k
                if not disable and (self.n % 50 == 0 or self.n == total):
                    print(f"\r{self.n}/{total} frames", end="", file=sys.stderr, flush=True)

            def close(self) -> None:
                if not disable:
                    print(file=sys.stderr)

        return _Counter()


#: what --depth accepts (besides onnx:PATH[:PRESET])
DEPTH_MODES = ("given", "stereo")


def parse_depth_mode(spec: str) -> tuple[str, str | None, str | None]:
    """``--depth`` -> ``(mode, onnx path, onnx preset)``: ``given``, ``stereo`` or ``onnx:PATH[:PRESET]``."""
    from .depth import PRESETS

    if spec in DEPTH_MODES:
        return spec, None, None
    if spec.startswith("onnx:") and len(spec) > 5:
        path, preset = spec[5:], "depth_anything_v2"
        head, sep, tail = path.rpartition(":")
        if sep and tail in PRESETS:
            path, preset = head, tail
        return "onnx", path, preset
    raise DbvioRuntimeError(f"--depth {spec!r}: expected given, stereo or onnx:PATH[:PRESET] "
                            f"(presets: {', '.join(sorted(PRESETS))})")


def _choose_depth(spec: str | None, seq, rig, seq_dir) -> tuple[str, str | None, str | None]:
    """The depth source for a DGF model: as asked, else given > stereo > a clear error."""
    if spec is None:
        if seq.depth_files is not None:
            return "given", None, None
        if seq.right_files is not None:
            spec = "stereo"
        else:
            raise DbvioRuntimeError(f"{seq_dir}: the model needs depth (DGF) and the sequence has neither mav0/depth0 "
                                    "nor a second camera mav0/cam1: pass --depth onnx:PATH[:PRESET] (a monocular "
                                    "depth network), or add depth0 (--depth given) or cam1 (--depth stereo); for a "
                                    "bag: --depth-topic or --right-image-topic")
    mode, path, preset = parse_depth_mode(spec)
    if mode == "given" and seq.depth_files is None:
        raise DbvioRuntimeError(f"{seq_dir}: --depth given, but the sequence has no mav0/depth0")
    if mode == "stereo":
        if seq.right_files is None:
            raise DbvioRuntimeError(f"{seq_dir}: --depth stereo, but the sequence has no second camera mav0/cam1")
        if rig.camera is None or rig.right is None or rig.T_right_left is None:
            raise DbvioRuntimeError(f"{seq_dir}: --depth stereo needs both cameras' calibration: mav0/cam0 and "
                                    "mav0/cam1 sensor.yaml, or --camchain with cam0 and cam1")
    return mode, path, preset


def run_sequence(model_dir: str | Path, seq_dir: str | Path, threads: int | None = None, quiet: bool = False,
                 depth_model: str | Path | None = None, depth_preset: str = "depth_anything_v2",
                 gravity_window_s: float = GRAVITY_ALIGN_WINDOW_S, depth: str | None = None,
                 camchain: str | Path | None = None, focal_px: float | None = None, remap: bool = True,
                 match_rate: bool = True, on_step: Callable[..., None] | None = None, sequence: Any = None,
                 kitti_raw: str | Path | None = None, stereo_scale: float = 1.0,
                 kitti_clock_offset_s: float | None = None, backend: str = "auto", int8_conv: str = "auto",
                 zero_velocity: bool = True, low_memory: bool = False):
    """Run the model over the sequence; returns the odometer (its ``trajectory`` holds the result).

    The sequence's own rig (:mod:`dbvio_runtime.sequence_rig`: ``sensor.yaml`` files, or the
    Kalibr ``camchain``) gives the camera (remapped into the model's virtual camera unless
    ``remap=False``), ``T_body_cam`` for AGE and gravity alignment (the training rig's only
    when the sequence has no calibration) and the clock offset.  ``depth``: ``given``,
    ``stereo`` or ``onnx:PATH[:PRESET]`` (None: given, else stereo, else an error);
    ``depth_model`` / ``depth_preset`` are the older spelling of ``onnx:``.  ``match_rate``:
    run every n-th frame of a camera n times faster than the training rate (the IMU of the
    frames in between is carried on), or refuse a rate that cannot be matched.  ``on_step(odo,
    result, frame, depth_m)`` is called after every accepted frame (the step log, the viewer).
    ``zero_velocity``: hold the pose while the platform stands still (:mod:`dbvio_runtime.zero_velocity`).
    ``low_memory``: :meth:`~dbvio_runtime.options.OdometerOptions.low_memory` (onnxruntime, QLinearConv,
    graphs one after the other); it sets the backend and conv form, so it refuses others than "auto".
    """
    from .euroc_reader import EurocSequence
    from .imu import initial_camera_attitude
    from .manifest import Manifest
    from .odometer import Odometer
    from .sequence_rig import decimation_factor, euroc_rig, kalibr_rig

    def note(msg: str) -> None:
        if not quiet:
            print(f"dbvio-run: {msg}", file=sys.stderr)

    manifest = Manifest.load(model_dir, verify=False)
    from .options import OdometerOptions
    from .sequence_rig import SequenceRig

    # one session policy for the model's graphs and a depth network
    common = {"threads": threads, "zero_velocity": zero_velocity,
              **({} if match_rate else {"min_interval_fraction": None})}
    if low_memory:
        if (backend, int8_conv) != ("auto", "auto"):
            raise InputError(f"low_memory sets backend and int8_conv itself; got backend={backend!r}, "
                             f"int8_conv={int8_conv!r}")
        opts = OdometerOptions.low_memory(**common)
    else:
        opts = OdometerOptions(backend=backend, int8_conv=int8_conv, **common)

    # ``sequence``: an opened source with EurocSequence's interface (a BagSequence); it carries
    # no calibration files, so its rig comes from ``camchain`` only
    from .kitti_reader import KittiSequence, is_kitti_sequence

    if sequence is None and is_kitti_sequence(seq_dir):  # KITTI odometry sequences/XX (+ raw OXTS IMU)
        sequence = KittiSequence(seq_dir, kitti_raw, clock_offset_s=kitti_clock_offset_s)
    seq = sequence if sequence is not None else EurocSequence.open(seq_dir)
    if camchain is not None:
        rig = kalibr_rig(camchain)
    elif sequence is not None:
        rig = getattr(sequence, "rig", None) or SequenceRig()
    else:
        rig = euroc_rig(seq_dir)
    if depth_model is not None and depth is None:
        depth = f"onnx:{depth_model}:{depth_preset}"
    mode = "none"
    depth_source = stereo = None
    if manifest.depth_required:
        mode, onnx_path, preset = _choose_depth(depth, seq, rig, seq_dir)
        from .depth_provenance import depth_source_mismatch, source_in_use

        # a DGF model learned its training depth's error profile: say so when another source feeds it
        mismatch = depth_source_mismatch(manifest.meta.get("depth_source"),
                                         source_in_use(mode, getattr(seq, "depth_files", None), onnx_path, preset))
        if mismatch:
            warnings.warn(f"dbvio-run: {mismatch}", stacklevel=2)
        if mode == "onnx":
            from .depth import OnnxDepthSource, get_preset

            p = get_preset(preset, **({"focal_px": float(focal_px)} if focal_px is not None else {}))
            depth_source = OnnxDepthSource(onnx_path, p, options=opts)
        elif mode == "stereo":
            from .stereo import StereoDepthSource

            stereo = StereoDepthSource(rig.camera, rig.right, rig.T_right_left, rectified_scale=stereo_scale)
    camera = None
    if rig.camera is not None and remap:
        if manifest.camera is None:
            note("the model folder records no virtual camera: frames are resized to the input size, not remapped")
        else:
            camera = rig.camera
    if rig.T_body_cam is None:
        note("the sequence gives no camera-IMU extrinsics (sensor.yaml T_BS / --camchain): using the training "
             "rig's T_body_cam from the manifest")
    odo = Odometer.from_dir(model_dir, options=opts, depth_source=depth_source, camera=camera,
                            T_body_cam=rig.T_body_cam, time_offset_s=rig.time_offset_s)
    if depth_source is not None and depth_source.preset.canonical_focal_px is not None and focal_px is None:
        # a metric preset needs the focal length of the frames it gets: the remapped (virtual) camera's
        # when the odometer remaps, else the sequence camera's; --focal-px overrides
        from dataclasses import replace

        remap = odo.rig.remap
        f = remap.output.fx if remap is not None else (rig.camera.fx if rig.camera is not None else None)
        if f is None:
            note("metric depth preset without a focal length (no calibration, no --focal-px): depth is not rescaled")
        else:
            depth_source.preset = replace(depth_source.preset, focal_px=float(f))
    every = decimation_factor(seq.frame_times_ns * 1e-9, manifest.frame_interval_s) if match_rate else 1
    if every > 1:
        note(f"the camera runs {every}x the model's training rate: every {every}th frame is used")
    bar = _progress(len(seq), quiet)
    pending = np.empty((0, 7))
    t_imu0 = float(seq.imu[0, 0])
    skipped = used = 0
    for i, t_s, block in seq.imu_blocks(rig.time_offset_s):
        bar.update(1)
        block = np.concatenate([pending, block]) if pending.size else block
        if t_s + rig.time_offset_s < t_imu0 - 1e-6:  # (1 us: the offset's float rounding)
            pending = block
            continue
        used += 1
        if (used - 1) % every:
            pending = block  # decimated: its IMU goes on with the next frame used
            continue
        if not odo.initialised:  # the AGE start for this frame (a refused first frame: again for the next)
            try:
                R0 = initial_camera_attitude(seq.imu, t_s + rig.time_offset_s, odo.R_bc, gravity_window_s)
            except DbvioRuntimeError as e:
                raise DbvioRuntimeError(f"{seq_dir}: cannot align the first frame with gravity: {e}") from e
            odo.reset(R_world_cam0=R0)
        frame = seq.load_rgb(i)
        depth_m = None
        if mode == "given":
            depth_m = seq.load_depth(i)
        elif mode == "stereo":
            depth_m = stereo(frame, seq.load_right(i))
        try:
            result = odo.step(frame, block, timestamp=t_s, depth=depth_m)
            pending = np.empty((0, 7))
            if on_step is not None:
                on_step(odo, result, frame, depth_m)
        except DbvioRuntimeError as e:
            skipped += 1
            pending = block
            if not quiet:
                print(f"\nframe {i} (t={t_s:.6f} s) skipped: {e}", file=sys.stderr)
    bar.close()
    if skipped and not quiet:
        print(f"{skipped} frame(s) skipped", file=sys.stderr)
    return odo


def _step_hooks(args: argparse.Namespace) -> tuple[list[Callable[..., None]], list[Callable[[], None]]]:
    """The per-step consumers the options ask for (step log, rerun) and how to close them."""
    hooks: list[Callable[..., None]] = []
    closers: list[Callable[[], None]] = []
    if args.steps_out:
        from .steplog import StepLog

        log = StepLog(args.steps_out)
        hooks.append(lambda odo, r, frame, depth: log(r))
        closers.append(log.close)
    if args.rerun or args.rerun_save:
        from .viz import RerunLogger, read_euroc_ground_truth

        viz = RerunLogger(save=args.rerun_save, live=args.rerun, url=args.rerun_url,
                          recording_name=Path(args.sequence_dir).name)
        gt = read_euroc_ground_truth(args.sequence_dir)

        def to_viewer(odo: Any, r: Any, frame: Any, depth: Any) -> None:
            if r.index == 0 and gt is not None and len(odo.trajectory[0]) <= 1:
                T_bc = getattr(odo, "T_body_cam", odo.manifest.T_body_cam)  # the sequence's rig where known
                viz.log_ground_truth(gt[0], gt[1], T_bc, r.timestamp)
            viz.log_step(r, frame, depth)

        hooks.append(to_viewer)
        closers.append(viz.close)
    return hooks, closers


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="dbvio-run", description="Run an exported DB-VIO model over a EuRoC-layout "
                                 "sequence (torch-free) and write the trajectory.")
    ap.add_argument("model_dir", help="folder with manifest.json and the ONNX graphs (dbvio-export)")
    ap.add_argument("sequence_dir", nargs="?", default=None,
                    help="EuRoC-layout sequence (SEQ/mav0/cam0, imu0[, depth0, cam1]), or a KITTI odometry "
                         "sequences/XX folder (image_2[, image_3, depth_2], times.txt, calib.txt; IMU from the raw "
                         "drive, see --kitti-raw); or give --bag")
    ap.add_argument("--kitti-raw", default=None, help="a KITTI odometry SEQUENCE_DIR (sequences/XX): the raw "
                    "recordings' folder with the OXTS IMU (default: <odometry root>/raw)")
    ap.add_argument("--kitti-clock-offset", type=float, default=None, metavar="S",
                    help="KITTI without <drive>_sync/image_02/timestamps.txt: raw time of the first odometry frame "
                         "minus the drive's first OXTS stamp (s); the camera-IMU tie is never guessed")
    ap.add_argument("--bag", default=None, help="a ROS 1 (.bag) or ROS 2 (folder) bag instead of SEQUENCE_DIR "
                    "(extra [ros]: pip install 'dbvio-runtime[ros]'); calibration from --camchain")
    ap.add_argument("--image-topic", default=None, help="with --bag: sensor_msgs/Image or CompressedImage topic")
    ap.add_argument("--imu-topic", default=None, help="with --bag: sensor_msgs/Imu topic")
    ap.add_argument("--right-image-topic", default=None, help="with --bag: the stereo partner's image topic")
    ap.add_argument("--depth-topic", default=None, help="with --bag: depth images (16UC1 mm or 32FC1 m)")
    ap.add_argument("--out", required=True, help="trajectory file to write")
    ap.add_argument("--format", choices=("tum", "kitti"), default="tum")
    ap.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads per graph")
    ap.add_argument("--backend", choices=("auto", "onnxruntime", "openvino"), default="auto",
                    help="library of the conv graphs (auto: measured on this machine at first load, cached)")
    ap.add_argument("--int8-conv", choices=("auto", "conv_gemm", "qlinearconv"), default="auto",
                    help="form of an int8 model's lowered convolutions (auto: measured on this machine)")
    ap.add_argument("--low-memory", action="store_true",
                    help="the memory-first profile (OdometerOptions.low_memory(): onnxruntime, QLinearConv, graphs "
                         "one after the other; ~230 MB peak against ~290 for the paper int8 model, for a slower step)")
    ap.add_argument("--depth", default=None, metavar="given|stereo|onnx:PATH[:PRESET]",
                    help="depth for DGF models: the sequence's depth0, stereo from cam0/cam1, or a monocular depth "
                         "ONNX network (presets depth_anything_v2, metric3d); default: given if the sequence has "
                         "depth0, else stereo if it has cam1")
    ap.add_argument("--camchain", default=None, help="Kalibr camchain-imucam.yaml (camera model, T_cam_imu, "
                    "timeshift_cam_imu; cam1 for stereo): overrides the sequence's sensor.yaml files")
    ap.add_argument("--stereo-scale", type=float, default=1.0, help="--depth stereo: match at this fraction of the "
                    "camera's resolution (0.5: ~8x faster, ~1.4x the error; benchmarks/stereo_depth.py)")
    ap.add_argument("--focal-px", type=float, default=None, help="the camera's focal length in pixels, for metric "
                    "depth presets (metric3d rescales its canonical-focal output by it)")
    ap.add_argument("--no-remap", action="store_true", help="resize frames to the input size instead of "
                    "remapping them into the model's virtual camera")
    ap.add_argument("--keep-rate", action="store_true", help="feed every frame even if the camera is faster than "
                    "the model's training rate (default: use every n-th frame, or refuse)")
    ap.add_argument("--depth-model", default=None, help="(older spelling of --depth onnx:PATH) monocular depth ONNX")
    ap.add_argument("--depth-preset", default="depth_anything_v2", help="preset of --depth-model")
    ap.add_argument("--gravity-window-s", type=float, default=GRAVITY_ALIGN_WINDOW_S,
                    help="IMU seconds after the first frame averaged for the initial gravity alignment")
    ap.add_argument("--steps-out", default=None, metavar="FILE.csv", help="also write one row per frame: outputs, "
                    "predicted variances, pose covariance diagonal, status flags, depth coverage (dbvio_runtime.steplog)")
    ap.add_argument("--rerun", action="store_true", help="stream the run to a rerun viewer (extra [viz]): frames, depth, "
                    "trajectory, ground truth, covariance, status; spawns one if a display exists, else uses --rerun-url")
    ap.add_argument("--rerun-save", default=None, metavar="FILE.rrd", help="write the rerun recording to a file "
                    "(no display needed; open it later with `rerun FILE.rrd`)")
    ap.add_argument("--rerun-url", default=None, help="gRPC address of a running viewer for --rerun "
                    "(default: rerun's, rerun+http://127.0.0.1:9876/proxy)")
    ap.add_argument("--no-zero-velocity", action="store_true",
                    help="never hold the pose while the platform stands still (dbvio_runtime.zero_velocity): "
                         "every step's motion is the network's")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if (args.bag is None) == (args.sequence_dir is None):
        ap.error("give either SEQUENCE_DIR or --bag FILE")
    if args.bag is not None and not (args.image_topic and args.imu_topic):
        ap.error("--bag needs --image-topic and --imu-topic")
    if args.bag is not None:
        args.sequence_dir = args.bag
    t0 = time.perf_counter()
    try:
        hooks, closers = _step_hooks(args)
    except DbvioRuntimeError as e:
        print(f"dbvio-run: error: {e}", file=sys.stderr)
        return 2
    try:
        bag = None
        if args.bag is not None:
            from .bag_reader import BagSequence

            bag = BagSequence(args.bag, args.image_topic, args.imu_topic, args.right_image_topic, args.depth_topic)
            closers.append(bag.close)  # its readers stay open while frames stream
        odo = run_sequence(args.model_dir, args.sequence_dir, args.threads, args.quiet, args.depth_model,
                           args.depth_preset, args.gravity_window_s, depth=args.depth, camchain=args.camchain,
                           focal_px=args.focal_px, remap=not args.no_remap, match_rate=not args.keep_rate,
                           on_step=(lambda *a: [h(*a) for h in hooks]) if hooks else None, sequence=bag,
                           kitti_raw=args.kitti_raw, stereo_scale=args.stereo_scale,
                           kitti_clock_offset_s=args.kitti_clock_offset, backend=args.backend,
                           int8_conv=args.int8_conv, zero_velocity=not args.no_zero_velocity,
                           low_memory=args.low_memory)
        odo.write_trajectory(args.out, args.format)
        if args.format == "kitti":
            from .trajectory_io import write_times

            write_times(Path(args.out).with_suffix(".times.txt"), odo.trajectory[0])
    except DbvioRuntimeError as e:
        print(f"dbvio-run: error: {e}", file=sys.stderr)
        return 2
    finally:
        for close in closers:
            try:
                close()
            except DbvioRuntimeError as e:  # the trajectory is written; the viewer is a side channel
                print(f"dbvio-run: warning: {e}", file=sys.stderr)
    n = len(odo.trajectory[0])
    if not args.quiet:
        print(f"wrote {n} poses to {args.out} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
