"""``dbvio-eval``: run a trained model over whole sequences and score it.

The streaming protocol is the runtime's: the LSTM state is carried across windows and
reset only at the start of a sequence; the trajectory is accumulated from the ground-truth
initial pose (``T_world_cam[0]``), so metrics compare like with like.  Windows only batch
the work: in eval mode a window of any length gives the same poses as pair-by-pair steps.

    dbvio-eval --checkpoint runs/small/checkpoints/final.pt --out runs/small/eval
    dbvio-eval --checkpoint CKPT --config configs/kitti.toml --out DIR [--sequences 05 07]
    dbvio-eval --checkpoint CKPT --config configs/kitti.toml --out DIR --kitti-devkit-layout results/dbvio

Writes per sequence ``<name>_est.kitti.txt``, ``<name>_est.tum.txt`` (and ``_gt``), a top-view
plot, an error-vs-length plot; for all: ``metrics.json`` and ``results.md``.  With
``--kitti-devkit-layout DIR``: ``DIR/data/05.txt``, ... -- one ``3x4`` row-major pose per frame of
the whole sequence, the layout the official KITTI odometry devkit (``evaluate_odometry``) reads
as a result folder (a sequence split by a gap has no pose for its dropped frames: refused).
``--device`` defaults to CUDA when torch sees a GPU.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from dbvio_runtime.errors import InputError
from dbvio_runtime.geometry import accumulate_poses, se3_exp_rt, se3_relative, se3_to_rotvec_trans
from dbvio_train.errors import DBVIO_ERRORS


@torch.no_grad()
def predict_relative_poses(model, sequence, decoder: str | None = None, window: int = 32,
                           cache_dir: str | Path | None = None, carry_state: bool = True) -> NDArray[np.float64]:
    """``(N-1, 6)`` predicted ``[rotvec rad, trans m]`` for every frame pair, state carried throughout.

    ``cache_dir``: the training run's frame cache (``data.cache_dir``), reused instead of decoding again.
    ``carry_state=False``: every window of ``window`` pairs starts from a zero state, as a training
    window does (a diagnostic of what the carried state adds; the runtime always carries it).
    """
    from dbvio_train.data.windows import VioWindowDataset

    if window < 1:
        raise InputError(f"window must be >= 1 frame pair, got {window}")
    cfg = model.cfg
    # one item per pair (seq_len 2, stride 1); windows are stitched from consecutive pairs
    pairs = VioWindowDataset([sequence], seq_len=2, stride=1, k=cfg.imu_samples - 1, height=cfg.height,
                             width=cfg.width, use_depth=cfg.use_dgf, augment=False,
                             depth_norm=cfg.depth_normalisation, cache_dir=cache_dir)
    n_pairs = len(pairs)
    dev = next(model.parameters()).device
    was_training = model.training
    model.eval()
    try:
        state = None
        out = []
        for a in range(0, n_pairs, window):
            items = [pairs[j] for j in range(a, min(a + window, n_pairs))]
            rgb = torch.cat([items[0]["rgb"][:1]] + [it["rgb"][1:] for it in items])[None].to(dev)
            depth = torch.cat([items[0]["depth"][:1]] + [it["depth"][1:] for it in items])[None].to(dev)
            imu = torch.cat([it["imu"] for it in items])[None].to(dev)
            phi = torch.cat([it["phi"] for it in items])[None].to(dev)
            poses, state = model(rgb, depth if cfg.use_dgf else None, imu, phi if cfg.needs_phi else None,
                                 state=state if carry_state else None, decoder=decoder)
            out.append(poses[0].double().cpu().numpy())
    finally:
        model.train(was_training)
    return np.concatenate(out, 0)


def predict_sequence(model, sequence, decoder: str | None = None, window: int = 32,
                     cache_dir: str | Path | None = None) -> NDArray[np.float64]:
    """``T_world_cam (N, 4, 4)`` estimated over the whole ``sequence`` from its GT first pose."""
    rel = predict_relative_poses(model, sequence, decoder=decoder, window=window, cache_dir=cache_dir)
    return accumulate_poses(se3_exp_rt(rel), sequence.T_world_cam[0])


def evaluate_sequence(
    T_world_cam_gt: NDArray[np.float64],
    T_world_cam_est: NDArray[np.float64],
    lengths_m: tuple[float, ...] | None = None,
) -> dict[str, Any]:
    """KITTI t_rel / r_rel (over ``lengths_m``, skipped when the run is too short) and ATE RMSE, both
    unaligned (``ate_rmse_m``: the estimate starts at the GT first pose) and SE(3)-aligned as evo's
    ``--align`` reports it (``ate_se3_rmse_m``: Umeyama rotation + translation, no scale; None with
    ``ate_se3_skipped`` for a ground truth on a line, where the rotation about it is undefined)."""
    from dbvio_train.eval.ate_rpe import absolute_trajectory_error
    from dbvio_train.eval.kitti_metric import KITTI_LENGTHS_M, kitti_metric

    out: dict[str, Any] = {}
    try:
        km = kitti_metric(T_world_cam_gt, T_world_cam_est, lengths_m or KITTI_LENGTHS_M)
        out["kitti"] = km
        out.update(t_rel_pct=km.t_rel_pct, r_rel_deg_per_100m=km.r_rel_deg_per_100m,
                   r_rel_deg_per_km=km.r_rel_deg_per_km, num_segments=km.num_segments)
    except InputError as e:  # shorter than the shortest segment
        out.update(t_rel_pct=None, r_rel_deg_per_100m=None, r_rel_deg_per_km=None, num_segments=0,
                   kitti_skipped=str(e))
    ate = absolute_trajectory_error(T_world_cam_gt, T_world_cam_est, "none")
    out.update(ate_rmse_m=ate.rmse_m, ate_alignment="none")
    try:
        out["ate_se3_rmse_m"] = absolute_trajectory_error(T_world_cam_gt, T_world_cam_est, "se3").rmse_m
    except InputError as e:  # degenerate (straight-line) ground truth
        out.update(ate_se3_rmse_m=None, ate_se3_skipped=str(e))
    return out


def _lengths_for(kind: str, gt: NDArray[np.float64]) -> tuple[float, ...]:
    """Segment lengths: KITTI's 100..800 m, EuRoC's 20..110 m; synthetic runs use whichever fits."""
    from dbvio_train.eval.kitti_metric import EUROC_LENGTHS_M, KITTI_LENGTHS_M, trajectory_distances_m

    if kind == "euroc":
        return EUROC_LENGTHS_M
    if kind == "kitti":
        return KITTI_LENGTHS_M
    total_m = float(trajectory_distances_m(gt)[-1])
    return KITTI_LENGTHS_M if total_m > KITTI_LENGTHS_M[0] else EUROC_LENGTHS_M


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dbvio-eval", description="Run a trained DB-VIO checkpoint over test sequences.")
    p.add_argument("--checkpoint", required=True, type=Path)
    p.add_argument("--config", type=Path, default=None,
                   help="TOML config naming the test data (default: the config stored in the checkpoint)")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--sequences", nargs="*", default=None, help="override the config's test sequences")
    p.add_argument("--decoder", choices=("single", "dual"), default=None, help="default: the model's")
    p.add_argument("--window", type=int, default=32, help="frame pairs per forward call (state carried)")
    p.add_argument("--device", choices=("cpu", "cuda"), default=None, help="default: cuda when available")
    p.add_argument("--kitti-devkit-layout", type=Path, default=None, metavar="DIR",
                   help="also write DIR/data/<XX>.txt per KITTI sequence, as the official odometry devkit reads")
    p.add_argument("--no-plots", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _run(args)
    except DBVIO_ERRORS as e:
        print(f"dbvio-eval: error: {e}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    import dataclasses

    from dbvio_runtime.trajectory_io import write_kitti, write_tum
    from dbvio_train.eval.tables import results_table_markdown, scores_from_metric

    from .checkpoint import load_checkpoint
    from .config import TrainConfig, load_config
    from .sources import build_sequences

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda, but torch sees no CUDA device")
    model, ckpt = load_checkpoint(args.checkpoint)
    model.to(device)
    cfg = load_config(args.config) if args.config else TrainConfig.from_dict(ckpt["train_config"])
    data = cfg.data
    if args.sequences:
        data = dataclasses.replace(data, test_sequences=tuple(args.sequences))
    sequences = build_sequences(data, "test")
    if not sequences:
        raise InputError("no test sequences (config data.test_sequences / synthetic_num_test)")
    if args.kitti_devkit_layout is not None:
        if data.kind != "kitti":
            raise InputError(f"--kitti-devkit-layout needs KITTI test data, the config's dataset is {data.kind!r}")
        split = [s.name for s in sequences if getattr(s, "parent", None)]
        if split:
            raise InputError(f"--kitti-devkit-layout: {split} are segments of a sequence split at a gap; the devkit "
                             "needs a pose for every frame of the whole sequence")
        (args.kitti_devkit_layout / "data").mkdir(parents=True, exist_ok=True)
    args.out.mkdir(parents=True, exist_ok=True)

    metrics: dict[str, Any] = {}
    scores = {}
    kitti_results = {}
    for seq in sequences:
        T_est = predict_sequence(model, seq, decoder=args.decoder, window=args.window, cache_dir=data.cache_dir)
        T_gt = seq.T_world_cam
        if args.kitti_devkit_layout is not None:
            write_kitti(args.kitti_devkit_layout / "data" / f"{seq.name.removeprefix('kitti_')}.txt", T_est)
        write_kitti(args.out / f"{seq.name}_est.kitti.txt", T_est)
        write_kitti(args.out / f"{seq.name}_gt.kitti.txt", T_gt)
        write_tum(args.out / f"{seq.name}_est.tum.txt", seq.times_s, T_est)
        write_tum(args.out / f"{seq.name}_gt.tum.txt", seq.times_s, T_gt)
        m = evaluate_sequence(T_gt, T_est, _lengths_for(data.kind, T_gt))
        km = m.pop("kitti", None)
        if km is not None:
            kitti_results[seq.name] = km
        metrics[seq.name] = {**m, "num_frames": len(seq)}
        scores[seq.name] = scores_from_metric(km, m["ate_rmse_m"], m["ate_se3_rmse_m"])
        if not args.no_plots:
            _plots(args.out, seq, T_gt, T_est, km)
        print(f"{seq.name}: t_rel {_f(m['t_rel_pct'])} %, r_rel {_f(m['r_rel_deg_per_km'])} deg/km, "
              f"ATE {m['ate_rmse_m']:.3f} m, SE(3)-aligned {_f(m['ate_se3_rmse_m'])} m ({len(seq)} frames)")
    method = f"DB-VIO ({Path(args.checkpoint).name})"
    table = results_table_markdown({method: scores}, sequences=[s.name for s in sequences])
    (args.out / "results.md").write_text(table + "\n")
    summary = {"checkpoint": str(args.checkpoint), "decoder": args.decoder or model.default_decoder,
               "dataset": data.kind, "device": device, "sequences": metrics}
    (args.out / "metrics.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(table)
    return 0


def _plots(out: Path, seq, T_gt, T_est, km) -> None:
    from dbvio_train.eval.plots import plot_error_vs_length, plot_rpe_per_axis, plot_trajectories_top_view

    plot_trajectories_top_view(out / f"{seq.name}_top_view.png", T_gt, {"DB-VIO": T_est}, title=seq.name)
    if km is not None:
        plot_error_vs_length(out / f"{seq.name}_error_vs_length.png", {"DB-VIO": km}, title=seq.name)
    err = se3_to_rotvec_trans(np.linalg.inv(se3_relative(T_gt[:-1], T_gt[1:])) @ se3_relative(T_est[:-1], T_est[1:]))
    plot_rpe_per_axis(out / f"{seq.name}_rpe_per_axis.png", seq.times_s[1:], err[:, :3], err[:, 3:], title=seq.name)


def _f(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.2f}"


if __name__ == "__main__":
    raise SystemExit(main())
