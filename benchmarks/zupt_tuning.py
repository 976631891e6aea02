"""The zero-velocity detector's tests, measured on labelled frame intervals of recorded sequences.

    python benchmarks/zupt_tuning.py --data DEMO/data/* [--height 64 --width 128] [--json OUT]

Why: the runtime's detector (:mod:`dbvio_runtime.zero_velocity`) decides "still" from three tests
whose thresholds were set by hand; a hovering MAV's rotor vibration raised the gyro test's mean
rate norm above its threshold, so the detector never fired in a hover.  This script makes the
decision reproducible: for every frame interval of the given EuRoC-layout folders (a ``dbvio-demo``
writes its held-out, OOD and standing-still sequences so) it computes each test's statistic and
labels the interval still when the ground truth moves < 1 cm/s.  It then scores the detector
variants: the fraction of still intervals caught, the true motion (m) zeroed on moving intervals,
the fastest interval zeroed, per gyro statistic and threshold:

* ``mean_norm``: the mean of the angular-rate norms over the interval (the runtime before
  this script): vibration and white noise add to it, it does not average out;
* ``norm_mean``: the norm of the mean angular rate, i.e. the rotation over the interval / dt: a
  zero-mean vibration and the noise average out; a constant gyro bias does not.

Beside these one-frame variants it scores the detector as the runtime ships it
(:func:`dbvio_runtime.zero_velocity.detect_still`, run along each sequence with its long image
baseline), with the default options and with the long baseline off (``runtime_one_frame``).

Frames are pre-processed as the runtime does (:func:`dbvio_runtime.preprocess.preprocess_rgb` at
the network's input size, after the camera's undistortion by :func:`dbvio_train.data.euroc.load_euroc`).
No model is needed: the tests are the runtime's own functions.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

GYRO_STATS = ("mean_norm", "norm_mean")
GYRO_THRESHOLDS_RAD_S = (0.01, 0.02, 0.03, 0.04, 0.05, 0.07, 0.1)


def gyro_statistic(rows: np.ndarray, kind: str) -> float:
    """``rows`` ``(n, 7)`` ``[t, gyro, acc]`` -> the gyro test's statistic (rad/s)."""
    from dbvio_runtime.zero_velocity import imu_statistics

    if kind == "mean_norm":
        return float(np.linalg.norm(rows[:, 1:4], axis=1).mean()) if len(rows) >= 2 else np.inf
    if kind == "norm_mean":
        return imu_statistics(rows)[0]  # the runtime's own statistic
    raise ValueError(f"gyro statistic must be one of {GYRO_STATS}, got {kind!r}")


#: the shipped detector's variants scored along each sequence: name -> OdometerOptions overrides
#: (the defaults, the long baseline off, and a grid of the long baseline's two settings)
RUNTIME_VARIANTS: dict[str, dict[str, Any]] = {
    "runtime": {}, "runtime_one_frame": {"zupt_anchor_min_frames": 0},
    **{f"anchor{n}<{thr}": {"zupt_anchor_min_frames": n, "zupt_max_anchor_disparity_px": thr}
       for n in (3, 4, 6) for thr in (0.3, 0.4, 0.5, 0.6)}}


def interval_features(seq_dir: Path, height: int, width: int) -> dict[str, np.ndarray]:
    """Per frame interval of one folder: the tests' statistics and the true step (m) and speed (m/s)."""
    from dbvio_runtime.file_sequence import imu_blocks
    from dbvio_runtime.options import OdometerOptions
    from dbvio_runtime.preprocess import preprocess_rgb
    from dbvio_runtime.zero_velocity import StillRun, corner_disparity_px, detect_still, imu_statistics
    from dbvio_train.data.euroc import load_euroc

    seq = load_euroc(seq_dir)
    t_ns = np.round(seq.times_s * 1e9).astype(np.int64)
    blocks = [b for _, _, b in imu_blocks(t_ns, seq.imu)]
    step_m = np.linalg.norm(np.diff(seq.T_world_cam[:, :3, 3], axis=0), axis=1)
    speed = step_m / np.diff(seq.times_s)
    feats: dict[str, list[float]] = {k: [] for k in (*GYRO_STATS, "acc_dev_m_s2", "disparity_px", "imu_rows",
                                                      *RUNTIME_VARIANTS)}
    runtime = {k: (OdometerOptions(**o), StillRun()) for k, o in RUNTIME_VARIANTS.items()}
    prev = preprocess_rgb(seq.load_rgb(0), height, width)
    for i in range(1, len(seq)):
        rgb = preprocess_rgb(seq.load_rgb(i), height, width)
        rows = blocks[i]
        for k in GYRO_STATS:
            feats[k].append(gyro_statistic(rows, k))
        feats["acc_dev_m_s2"].append(imu_statistics(rows)[1])
        d = corner_disparity_px(prev, rgb)
        feats["disparity_px"].append(np.inf if d is None else d)
        feats["imu_rows"].append(len(rows))
        for k, (opts, run) in runtime.items():
            still, run = detect_still(rows, prev, rgb, run, opts)
            runtime[k] = (opts, run)
            feats[k].append(float(still))
        prev = rgb
    out = {k: np.asarray(v, dtype=np.float64) for k, v in feats.items()}
    out["step_m"], out["speed_m_s"] = step_m, speed
    return out


def score(feats: dict[str, np.ndarray], gyro: str, gyro_max: float, acc_max: float, disp_max: float,
          still_m_s: float = 0.01) -> dict[str, Any]:
    """The one-frame detector with these settings against the labels (still: true speed < ``still_m_s``)."""
    flags = (feats[gyro] < gyro_max) & (feats["acc_dev_m_s2"] < acc_max) & (feats["disparity_px"] < disp_max)
    return score_flags(feats, flags, still_m_s)


def score_flags(feats: dict[str, np.ndarray], flags: np.ndarray, still_m_s: float = 0.01) -> dict[str, Any]:
    """Flagged intervals against the labels (still: true speed < ``still_m_s``)."""
    still = feats["speed_m_s"] < still_m_s
    wrong = flags & ~still
    return {"still_intervals": int(still.sum()), "caught_fraction": float((flags & still).sum() / max(1, still.sum())),
            "false_flags": int(wrong.sum()), "true_motion_zeroed_m": float(feats["step_m"][wrong].sum()),
            "fastest_zeroed_m_s": float(feats["speed_m_s"][wrong].max()) if wrong.any() else 0.0}


def score_line(name: str, s: dict[str, Any], width: int = 16) -> str:
    """One scored variant as a printed line."""
    return (f"  {name:{width}s} caught {s['caught_fraction']:.3f} of {s['still_intervals']:5d}  "
            f"false {s['false_flags']:4d}  zeroed {s['true_motion_zeroed_m']:.3f} m  "
            f"fastest {s['fastest_zeroed_m_s']:.3f} m/s")


def _pool(per: dict[str, dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([f[k] for f in per.values()]) for k in next(iter(per.values()))}


def main(argv: list[str] | None = None) -> int:
    from dbvio_runtime import cpu
    from dbvio_runtime.options import OdometerOptions
    from dbvio_train.train.checkpoint import git_commit

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, nargs="+", required=True, help="EuRoC-layout sequence folders with ground truth")
    ap.add_argument("--height", type=int, default=64)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    # keyed by demo folder and sequence: two demos write sequences of the same name
    per = {f"{d.resolve().parent.parent.name}/{d.name}": interval_features(d, args.height, args.width)
           for d in args.data}
    opts = OdometerOptions()
    acc, disp = opts.zupt_max_acc_deviation_m_s2, opts.zupt_max_disparity_px
    groups = {"all": per,
              "mav": {k: v for k, v in per.items() if "mav" in k.split("/")[-1] or "euroc" in k},
              "car": {k: v for k, v in per.items() if "car" in k.split("/")[-1] or "kitti" in k}}
    for demo in sorted({k.split("/")[0] for k in per}):
        groups[demo] = {k: v for k, v in per.items() if k.split("/")[0] == demo}
    table: dict[str, Any] = {}
    for gname, group in groups.items():
        if not group:
            continue
        pooled = _pool(group)
        still = pooled["speed_m_s"] < 0.01
        table[gname] = {
            "sequences": sorted(group), "intervals": int(still.size), "still_intervals": int(still.sum()),
            "still_statistics": {k: [float(x) for x in np.percentile(pooled[k][still], [50, 90, 99])]
                                 for k in (*GYRO_STATS, "acc_dev_m_s2", "disparity_px")} if still.any() else None,
            "variants": {f"{g}<{thr}": score(pooled, g, thr, acc, disp)
                         for g in GYRO_STATS for thr in GYRO_THRESHOLDS_RAD_S},
            "runtime": {k: score_flags(pooled, pooled[k] > 0) for k in RUNTIME_VARIANTS},
            "runtime_per_sequence": {name: {k: score_flags(group[name], group[name][k] > 0) for k in RUNTIME_VARIANTS}
                                     for name in sorted(group)},
        }
    doc = {"commit": git_commit(), "data": [str(d) for d in args.data], "input_hw": [args.height, args.width],
           "acc_max_m_s2": acc, "disparity_max_px": disp, "anchor_min_frames": opts.zupt_anchor_min_frames,
           "anchor_disparity_max_px": opts.zupt_max_anchor_disparity_px,
           "environment": {"cpu_flags": cpu.reported_flags()}, "groups": table}
    for gname, g in table.items():
        print(f"== {gname}: {g['intervals']} intervals, {g['still_intervals']} still; still p50/p90/p99: "
              + ", ".join(f"{k} {np.round(v, 4).tolist()}" for k, v in (g["still_statistics"] or {}).items()))
        for name, s in {**g["variants"], **g["runtime"]}.items():
            print(score_line(name, s))
    if args.json:
        args.json.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
