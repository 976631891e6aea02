"""Command-line metrics: ``dbvio-metrics {kitti,ate,rpe}`` and ``dbvio-motion``.

Thin wrappers (like evo's ``main_*``): read files with :mod:`dbvio_runtime.trajectory_io`,
associate, call the metric library, print text or one JSON object on stdout (``--json``;
human notes such as the alignment used then go to stderr).  Running a trained model over
sequences (``dbvio-eval``) belongs to the training side (``dbvio_train.train.evaluate``).

Association: when both files carry timestamps (TUM, EuRoC csv, KITTI with ``--*-times``)
poses are matched by time within ``--max-diff`` s (evo's rule); otherwise by row index,
which needs equal lengths.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from dbvio_runtime.errors import DbvioRuntimeError, InputError
from dbvio_runtime.trajectory_io import TrajectoryData, TrajectoryFormat, read_trajectory

from .ate_rpe import Alignment, DeltaUnit, absolute_trajectory_error, associate_timestamps, relative_pose_error
from .kitti_metric import EUROC_LENGTHS_M, KITTI_LENGTHS_M, KITTI_STEP_FRAMES, kitti_metric
from .motion import ACF_WINDOW_S, CUTOFF_HZ, VelocityFrame, motion_dynamics

__all__ = ["metrics_main", "motion_main"]


def _note(msg: str, as_json: bool) -> None:
    print(msg, file=sys.stderr if as_json else sys.stdout)


def _emit_json(obj: dict) -> None:
    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v

    print(json.dumps(clean(obj), indent=2, sort_keys=False))


def _add_io_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("gt", type=Path, help="ground-truth trajectory (TUM, KITTI or EuRoC csv)")
    p.add_argument("est", type=Path, help="estimated trajectory (TUM, KITTI or EuRoC csv)")
    fmts = [f.value for f in TrajectoryFormat]
    p.add_argument("--format", choices=fmts, default=None, help="format of both files (default: detected)")
    p.add_argument("--gt-format", choices=fmts, default=None, help="format of the ground truth only")
    p.add_argument("--est-format", choices=fmts, default=None, help="format of the estimate only")
    p.add_argument("--gt-times", type=Path, default=None, help="times file (s, one a row) for a KITTI ground truth")
    p.add_argument("--est-times", type=Path, default=None, help="times file for a KITTI estimate")
    p.add_argument("--max-diff", type=float, default=0.01, help="max timestamp difference for association (s)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def _load_pair(args) -> tuple[np.ndarray, np.ndarray, dict]:
    """Both trajectories, associated; TUM rows repeating a timestamp keep their first pose (as evo reads
    SLAM keyframe files), with a warning on stderr and the count in the result."""
    import warnings

    from dbvio_runtime.trajectory_io import RepeatedTimestampsWarning

    dropped = {}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RepeatedTimestampsWarning)
        gt = read_trajectory(args.gt, args.gt_format or args.format, args.gt_times, repeated="keep_first")
        est = read_trajectory(args.est, args.est_format or args.format, args.est_times, repeated="keep_first")
    for w in caught:
        if isinstance(w.message, RepeatedTimestampsWarning):
            dropped["gt" if Path(w.message.path) == Path(args.gt) else "est"] = w.message.dropped
            print(f"warning: {w.message}", file=sys.stderr)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    T_gt, T_est, info = _associate(gt, est, args.max_diff)
    if dropped:
        info["repeated_timestamps_dropped"] = dropped
    return T_gt, T_est, info


def _associate(gt: TrajectoryData, est: TrajectoryData, max_diff_s: float) -> tuple[np.ndarray, np.ndarray, dict]:
    if gt.times_s is not None and est.times_s is not None:
        gi, ei = associate_timestamps(gt.times_s, est.times_s, max_diff_s)
        info = {"association": "timestamps", "max_diff_s": max_diff_s, "num_matched": int(gi.size)}
        return gt.T_world_cam[gi], est.T_world_cam[ei], info
    if gt.T_world_cam.shape[0] != est.T_world_cam.shape[0]:
        raise InputError(
            f"without timestamps on both sides poses are matched by index, but the ground truth has "
            f"{gt.T_world_cam.shape[0]} and the estimate {est.T_world_cam.shape[0]} (give --gt-times/--est-times)"
        )
    return gt.T_world_cam, est.T_world_cam, {"association": "index", "num_matched": int(gt.T_world_cam.shape[0])}


def _parse_lengths(text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"lengths must be comma-separated metres, got {text!r}") from None
    if not vals or any(not (v > 0) for v in vals):
        raise argparse.ArgumentTypeError(f"lengths must be positive, got {text!r}")
    return vals


def _metrics_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dbvio-metrics", description="KITTI t_rel/r_rel, ATE and RPE of a trajectory")
    sub = parser.add_subparsers(dest="command", required=True)

    k = sub.add_parser("kitti", help="KITTI odometry devkit metric (t_rel %%, r_rel deg/100 m and deg/km)")
    _add_io_args(k)
    g = k.add_mutually_exclusive_group()
    g.add_argument("--lengths", type=_parse_lengths, default=None, help="segment lengths in m, e.g. 100,200,...")
    g.add_argument("--euroc-lengths", action="store_true", help="the paper's EuRoC segments 20..110 m")
    k.add_argument("--step-frames", type=int, default=KITTI_STEP_FRAMES, help="spacing of first frames (devkit: 10)")
    k.add_argument("--plot", type=Path, default=None, help="write error-vs-length PNG here")

    a = sub.add_parser("ate", help="absolute trajectory error (RMSE, m) after Umeyama alignment")
    _add_io_args(a)
    a.add_argument("--align", choices=[m.value for m in Alignment], default=Alignment.NONE.value,
                   help="alignment of the estimate (default none: metric-scale VIO)")
    a.add_argument("--n-to-align", type=int, default=None, help="align on the first N poses only")
    a.add_argument("--plot", type=Path, default=None, help="write a top-view PNG of GT vs aligned estimate here")

    r = sub.add_parser("rpe", help="relative pose error over frame or distance pairs")
    _add_io_args(r)
    d = r.add_mutually_exclusive_group()
    d.add_argument("--delta-m", type=float, default=None, help="pair distance along the path (m)")
    d.add_argument("--delta-frames", type=int, default=None, help="pair distance in frames (default 1)")
    r.add_argument("--all-pairs", action="store_true", help="all pairs instead of consecutive ones")
    r.add_argument("--pairs-from-est", action="store_true",
                   help="measure --delta-m on the estimate's path (evo's default) instead of the ground truth's")
    return parser


def _run_kitti(args) -> dict:
    T_gt, T_est, info = _load_pair(args)
    lengths = EUROC_LENGTHS_M if args.euroc_lengths else (args.lengths or KITTI_LENGTHS_M)
    res = kitti_metric(T_gt, T_est, lengths, args.step_frames)
    out = {**res.to_dict(), **info, "alignment": "none"}
    _note("alignment: none (the KITTI metric compares relative poses)", args.json)
    if args.plot is not None:
        from .plots import plot_error_vs_length

        plot_error_vs_length(args.plot, {args.est.name: res})
    if not args.json:
        print(f"segments: {res.num_segments} over lengths {', '.join(f'{v:g}' for v in res.lengths_m)} m "
              f"(first frames every {res.step_frames}); association: {info['association']}")
        for p in res.per_length:
            if p.num_segments:
                print(f"  {p.length_m:6g} m  n={p.num_segments:5d}  t_rel {p.t_rel_pct:7.3f} %  "
                      f"r_rel {p.r_rel_deg_per_100m:7.4f} deg/100m")
        print(f"t_rel {res.t_rel_pct:.4f} %   r_rel {res.r_rel_deg_per_100m:.5f} deg/100m "
              f"({res.r_rel_deg_per_km:.4f} deg/km)")
    return out


def _run_ate(args) -> dict:
    T_gt, T_est, info = _load_pair(args)
    res = absolute_trajectory_error(T_gt, T_est, args.align, args.n_to_align)
    _note(f"alignment: {res.alignment.value}" + (f" (scale {res.scale:.6f})" if res.alignment is Alignment.SIM3 else ""),
          args.json)
    out = {"ate_rmse_m": res.rmse_m, "alignment": res.alignment.value, **{f"ate_{k}_m": v for k, v in
           res.stats_m.to_dict().items() if k not in ("num",)}, "num_poses": res.stats_m.num, **info}
    if res.alignment is Alignment.SIM3:
        out["scale"] = res.scale
    if args.plot is not None:
        from .plots import plot_trajectories_top_view

        plot_trajectories_top_view(args.plot, T_gt, {f"{args.est.name} ({res.alignment.value})":
                                                     res.transform.apply(T_est)})
    if not args.json:
        print(f"ATE RMSE {res.rmse_m:.6f} m  (mean {res.stats_m.mean:.6f}, median {res.stats_m.median:.6f}, "
              f"max {res.stats_m.max:.6f}; {res.stats_m.num} poses, association: {info['association']})")
    return out


def _run_rpe(args) -> dict:
    T_gt, T_est, info = _load_pair(args)
    if args.delta_m is not None:
        delta, unit = args.delta_m, DeltaUnit.METERS
    else:
        delta, unit = (1 if args.delta_frames is None else args.delta_frames), DeltaUnit.FRAMES
    res = relative_pose_error(T_gt, T_est, delta, unit, args.all_pairs, pairs_from_reference=not args.pairs_from_est)
    _note("alignment: none (RPE of relative poses is invariant to a rigid alignment)", args.json)
    out = {
        "rpe_trans_mean_m": res.trans_stats_m.mean,
        "rpe_trans_rmse_m": res.trans_stats_m.rmse,
        "rpe_rot_mean_deg": res.rot_stats_deg.mean,
        "rpe_rot_rmse_deg": res.rot_stats_deg.rmse,
        "trans_stats_m": res.trans_stats_m.to_dict(),
        "rot_stats_deg": res.rot_stats_deg.to_dict(),
        "delta": res.delta,
        "delta_unit": res.delta_unit.value,
        "all_pairs": res.all_pairs,
        "num_pairs": int(res.pairs.shape[0]),
        "alignment": "none",
        **info,
    }
    if not args.json:
        print(f"RPE over {res.pairs.shape[0]} pairs, delta {res.delta:g} {res.delta_unit.value}: "
              f"trans mean {res.trans_stats_m.mean:.6f} m (rmse {res.trans_stats_m.rmse:.6f}), "
              f"rot mean {res.rot_stats_deg.mean:.6f} deg (rmse {res.rot_stats_deg.rmse:.6f})")
    return out


def metrics_main(argv: Sequence[str] | None = None) -> int:
    """``dbvio-metrics``; returns the exit status (0 ok, 2 bad input)."""
    args = _metrics_parser().parse_args(argv)
    try:
        out = {"kitti": _run_kitti, "ate": _run_ate, "rpe": _run_rpe}[args.command](args)
    except DbvioRuntimeError as exc:
        print(f"dbvio-metrics: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        _emit_json(out)
    return 0


def motion_main(argv: Sequence[str] | None = None) -> int:
    """``dbvio-motion``: the paper's PSD / ACF analysis of ground-truth rotation vs translation."""
    p = argparse.ArgumentParser(prog="dbvio-motion", description="motion-dynamics analysis of a ground truth")
    p.add_argument("gt", type=Path, help="trajectory (TUM, EuRoC csv, or KITTI with --times or --rate-hz)")
    p.add_argument("--format", choices=[f.value for f in TrajectoryFormat], default=None)
    p.add_argument("--times", type=Path, default=None, help="times file (s) for a KITTI trajectory")
    p.add_argument("--rate-hz", type=float, default=None,
                   help="resample to this rate; for a file without timestamps, its nominal row rate")
    p.add_argument("--velocity-frame", choices=[v.value for v in VelocityFrame], default=VelocityFrame.WORLD.value)
    p.add_argument("--cutoff-hz", type=float, default=CUTOFF_HZ)
    p.add_argument("--window-s", type=float, default=ACF_WINDOW_S)
    p.add_argument("--plot", type=Path, default=None, help="write the PSD + ACF figure (PNG) here")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    try:
        data = read_trajectory(args.gt, args.format, args.times)
        times_s, rate = data.times_s, args.rate_hz
        if times_s is None:
            if rate is None:
                raise InputError(f"{args.gt} has no timestamps: give --times FILE or --rate-hz R")
            times_s, rate = np.arange(data.T_world_cam.shape[0]) / rate, None
        res = motion_dynamics(times_s, data.T_world_cam, rate, args.cutoff_hz, args.window_s,
                              velocity_frame=args.velocity_frame)
        if args.plot is not None:
            from .plots import plot_motion_dynamics

            plot_motion_dynamics(args.plot, {args.gt.name: res})
    except DbvioRuntimeError as exc:
        print(f"dbvio-motion: error: {exc}", file=sys.stderr)
        return 2
    out = {**res.to_dict(), "velocity_frame": args.velocity_frame,
           "rot_acf_above_threshold_in_window": res.rot_acf_lag_s is None,
           "trans_acf_above_threshold_in_window": res.trans_acf_lag_s is None}
    if args.json:
        _emit_json(out)
    else:
        def lag(v):
            return f"> {res.window_s:g} s (window)" if v is None else f"{v:.3f} s"

        print(f"{args.gt.name}: {res.rate_hz:.3f} Hz, linear velocity in the {args.velocity_frame} frame")
        print(f"energy below {res.cutoff_hz:g} Hz: rotation {100 * res.rot_energy_below_cutoff:.1f} %, "
              f"translation {100 * res.trans_energy_below_cutoff:.1f} %")
        print(f"ACF < 0.5 after: rotation {lag(res.rot_acf_lag_s)}, translation {lag(res.trans_acf_lag_s)}")
    return 0
