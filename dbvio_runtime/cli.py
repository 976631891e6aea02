"""``dbvio-run MODEL_DIR SEQUENCE_DIR --out traj.txt [--format tum|kitti]`` (torch-free).

Runs an exported model folder over a EuRoC-layout sequence (:mod:`dbvio_runtime.euroc_reader`)
frame by frame through :class:`~dbvio_runtime.odometer.Odometer` and writes the trajectory
(TUM: ``t x y z qx qy qz qw``; KITTI: 12 numbers a row plus ``OUT.times.txt``).

Initial attitude (AGE): as the training side's ``Sequence.initial_attitude`` for a stream
without gravity-aligned ground truth -- gravity alignment of the IMU samples in
``[t0 - 1 ms, t0 + --gravity-window-s]`` composed with the manifest's ``R_bc`` (a whole
sequence is at hand here, unlike in live streaming, where the odometer uses the first block).

Policy for a frame the odometer rejects (IMU gap, time jump): it is skipped with a warning
and its IMU block is handed on with the next frame; frames before the IMU stream starts
are skipped.  A progress bar is shown on stderr (tqdm if installed, else a counter).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .errors import DbvioRuntimeError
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


def run_sequence(model_dir: str | Path, seq_dir: str | Path, threads: int | None = None, quiet: bool = False,
                 depth_model: str | Path | None = None, depth_preset: str = "depth_anything_v2",
                 gravity_window_s: float = GRAVITY_ALIGN_WINDOW_S, on_step: Callable[..., None] | None = None):
    """Run the model over the sequence; returns the odometer (its ``trajectory`` holds the result).

    ``on_step(odo, result, frame, depth_m)`` is called after every accepted frame (the step log, the viewer).
    """
    from .euroc_reader import EurocSequence
    from .imu import initial_camera_attitude
    from .odometer import Odometer

    depth_source = None
    if depth_model is not None:
        from .depth import OnnxDepthSource

        depth_source = OnnxDepthSource(depth_model, depth_preset, threads=threads)
    odo = Odometer.from_dir(model_dir, threads=threads, depth_source=depth_source)
    seq = EurocSequence.open(seq_dir)
    use_depth = odo.manifest.depth_required and depth_source is None
    if use_depth and seq.depth_files is None:
        raise DbvioRuntimeError(f"{seq_dir}: the model needs depth (DGF) but the sequence has no mav0/depth0 "
                                "(pass --depth-model)")
    bar = _progress(len(seq), quiet)
    pending = np.empty((0, 7))
    t_imu0 = float(seq.imu[0, 0])
    skipped = 0
    for i, t_s, block in seq.imu_blocks():
        bar.update(1)
        block = np.concatenate([pending, block]) if pending.size else block
        if t_s < t_imu0:
            pending = block
            continue
        R0 = None
        if not odo.initialised:
            try:
                R0 = initial_camera_attitude(seq.imu, t_s, odo.manifest.R_bc, gravity_window_s)
            except DbvioRuntimeError as e:
                raise DbvioRuntimeError(f"{seq_dir}: cannot align the first frame with gravity: {e}") from e
        frame = seq.load_rgb(i)
        depth_m = seq.load_depth(i) if use_depth else None
        try:
            result = odo.step(frame, block, timestamp=t_s, depth=depth_m, R_world_cam0=R0)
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
    ap.add_argument("sequence_dir", help="EuRoC-layout sequence (SEQ/mav0/cam0, imu0[, depth0])")
    ap.add_argument("--out", required=True, help="trajectory file to write")
    ap.add_argument("--format", choices=("tum", "kitti"), default="tum")
    ap.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads per graph")
    ap.add_argument("--depth-model", default=None, help="monocular depth ONNX model (when the sequence has no depth)")
    ap.add_argument("--depth-preset", default="depth_anything_v2", help="depth_anything_v2 or metric3d")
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
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    try:
        hooks, closers = _step_hooks(args)
    except DbvioRuntimeError as e:
        print(f"dbvio-run: error: {e}", file=sys.stderr)
        return 2
    try:
        odo = run_sequence(args.model_dir, args.sequence_dir, args.threads, args.quiet, args.depth_model,
                           args.depth_preset, args.gravity_window_s,
                           on_step=(lambda *a: [h(*a) for h in hooks]) if hooks else None)
        odo.write_trajectory(args.out, args.format)
        if args.format == "kitti":
            from .trajectory_io import write_times

            write_times(Path(args.out).with_suffix(".times.txt"), odo.trajectory[0])
    except DbvioRuntimeError as e:
        print(f"dbvio-run: error: {e}", file=sys.stderr)
        return 2
    finally:
        for close in closers:
            close()
    n = len(odo.trajectory[0])
    if not args.quiet:
        print(f"wrote {n} poses to {args.out} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
