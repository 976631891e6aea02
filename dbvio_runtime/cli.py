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
                 gravity_window_s: float = GRAVITY_ALIGN_WINDOW_S):
    """Run the model over the sequence; returns the odometer (its ``trajectory`` holds the result)."""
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
        try:
            odo.step(seq.load_rgb(i), block, timestamp=t_s, depth=seq.load_depth(i) if use_depth else None,
                     R_world_cam0=R0)
            pending = np.empty((0, 7))
        except DbvioRuntimeError as e:
            skipped += 1
            pending = block
            if not quiet:
                print(f"\nframe {i} (t={t_s:.6f} s) skipped: {e}", file=sys.stderr)
    bar.close()
    if skipped and not quiet:
        print(f"{skipped} frame(s) skipped", file=sys.stderr)
    return odo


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
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    try:
        odo = run_sequence(args.model_dir, args.sequence_dir, args.threads, args.quiet, args.depth_model,
                           args.depth_preset, args.gravity_window_s)
        odo.write_trajectory(args.out, args.format)
        if args.format == "kitti":
            from .trajectory_io import write_times

            write_times(Path(args.out).with_suffix(".times.txt"), odo.trajectory[0])
    except DbvioRuntimeError as e:
        print(f"dbvio-run: error: {e}", file=sys.stderr)
        return 2
    n = len(odo.trajectory[0])
    if not args.quiet:
        print(f"wrote {n} poses to {args.out} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
