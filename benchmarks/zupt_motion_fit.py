"""Can a fitted image motion tell a noisy sensor's jitter from slow motion? The image test's statistic, measured.

    python benchmarks/zupt_motion_fit.py --data DEMO/data/* [--height 64 --width 128] [--json OUT]

Why: the runtime's image test (:mod:`dbvio_runtime.zero_velocity`) thresholds the 90th percentile
of the corners' own displacements.  Sensor noise moves each corner on its own, so on the OOD
imaging set (1.3 px p90 of jitter at rest) no threshold separates rest from slow motion.  Motion
moves the corners together: a 2-D motion model fitted to all of them by least squares averages the
independent jitter down (by ~sqrt(corners / parameters)) and keeps the coherent part.  This script
scores, on the labelled frame intervals of recorded folders (as ``benchmarks/zupt_tuning.py``), the
shipped detector's logic -- the IMU test, the one-frame image test, the long baseline from the
start of the IMU's rest with its restart -- with the image statistic swapped for:

* ``p90``: the 90th percentile of the corners' displacements (the runtime as shipped);
* ``mean``: the norm of the mean displacement (a translation fitted to the corners);
* ``similarity`` / ``affine``: the 90th percentile of the displacement that a least-squares
  similarity (4 parameters) / affine (6) motion predicts at the corners.

Each statistic gets a grid of thresholds for the one-frame and the long test.  Frames are
pre-processed as the runtime does and tracked shrunk to the runtime's tracking width
(``--track-width 0``: at the input size, as the runtime did before); no model is needed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.zupt_tuning import _pool, score_flags, score_line  # noqa: E402
from dbvio_runtime.zero_velocity import tracks_disparity_px  # noqa: E402


def _fit_displacement(p: np.ndarray, q: np.ndarray, model: str) -> np.ndarray:
    """The displacement (n,) px that the least-squares ``model`` from ``p`` to ``q`` predicts at ``p``."""
    c = p - p.mean(axis=0)
    n = len(p)
    if model == "similarity":  # [x -y 1 0; y x 0 1] [a b tx ty]
        A = np.zeros((2 * n, 4))
        A[0::2, 0], A[0::2, 1], A[0::2, 2] = c[:, 0], -c[:, 1], 1
        A[1::2, 0], A[1::2, 1], A[1::2, 3] = c[:, 1], c[:, 0], 1
    elif model == "affine":
        A = np.zeros((2 * n, 6))
        A[0::2, 0], A[0::2, 1], A[0::2, 2] = c[:, 0], c[:, 1], 1
        A[1::2, 3], A[1::2, 4], A[1::2, 5] = c[:, 0], c[:, 1], 1
    else:
        raise ValueError(model)
    target = (q - p.mean(axis=0)).reshape(-1)
    x, *_ = np.linalg.lstsq(A, target, rcond=None)
    pred = (A @ x).reshape(-1, 2) + p.mean(axis=0)
    return np.linalg.norm(pred - p, axis=1)


def statistic(tracks: tuple[np.ndarray, np.ndarray] | None, kind: str) -> float:
    """The image statistic ``kind`` (px) of corner tracks (inf: too few corners tracked)."""
    if tracks is None:
        return np.inf
    if kind == "p90":  # the runtime's own statistic
        return tracks_disparity_px(tracks, 90.0)
    p, q = (t.astype(np.float64) for t in tracks)
    if kind == "mean":
        return float(np.linalg.norm((q - p).mean(axis=0)))
    return float(np.percentile(_fit_displacement(p, q, kind), 90))


STATS = ("p90", "mean", "similarity", "affine")
ONE_FRAME_PX = (0.1, 0.2, 0.3)
LONG_PX = (0.2, 0.3, 0.4, 0.5, 0.7)
ANCHOR_FRAMES = 6


#: the growth test's grid: (intervals it needs, largest ratio of the full baseline's statistic to
#: the half baseline's, largest full-baseline statistic px)
GROWTH = tuple((n, r, cap) for n in (8, 12) for r in (1.2, 1.4) for cap in (2.0, 3.0, 5.0))


def simulate(imu_ok: np.ndarray, stat: Callable[[int, int], float], one_px: float, long_px: float,
             min_frames: int = ANCHOR_FRAMES, growth: tuple[int, float, float] | None = None) -> np.ndarray:
    """:func:`dbvio_runtime.zero_velocity.detect_still` along a sequence, its image statistic
    ``stat(i, j)`` (frame i to frame j) and thresholds swapped: per frame interval, still or not.

    ``growth`` = ``(n, ratio, cap_px)`` adds a test for a sensor whose jitter exceeds the long
    test's threshold: motion makes the statistic from the run's first frame grow with the baseline
    (x2 from half to full at constant velocity), noise does not.  Where the long test fails, the
    run is kept (not restarted) until it is ``n`` intervals long; from then on the interval is still
    when the statistic over the whole run is below ``cap_px`` and below ``ratio`` times that over
    its first half, else the run restarts as in the runtime."""
    flags = np.zeros(len(imu_ok), bool)
    anchor, frames = None, 0
    for k, ok in enumerate(imu_ok):  # interval k: frame k -> k + 1
        if not ok:
            anchor, frames = None, 0
            continue
        anchor, frames = (k if anchor is None else anchor), frames + 1
        if stat(k, k + 1) < one_px:
            flags[k] = True
            continue
        if frames < min_frames:
            continue
        if stat(anchor, k + 1) < long_px:
            flags[k] = True
            continue
        if growth is not None:
            n, ratio, cap = growth
            if frames < n:
                continue
            full, half = stat(anchor, k + 1), stat(anchor, anchor + (frames + 1) // 2)
            if full < cap and full < ratio * half:
                flags[k] = True
                continue
        anchor, frames = k, 1
    return flags


def sequence_flags(seq_dir: Path, height: int, width: int,
                   track_width_px: int | None = 128) -> dict[str, np.ndarray]:
    """Per frame interval of one folder: each variant's flags, the true step (m) and speed (m/s)
    (``track_width_px``: the frames are tracked shrunk to it, as the runtime does; None: at the input size)."""
    from dbvio_runtime.file_sequence import imu_blocks
    from dbvio_runtime.options import OdometerOptions
    from dbvio_runtime.preprocess import preprocess_rgb
    from dbvio_runtime.zero_velocity import corner_tracks, imu_still
    from dbvio_train.data.euroc import load_euroc

    seq = load_euroc(seq_dir)
    t_ns = np.round(seq.times_s * 1e9).astype(np.int64)
    blocks = [b for _, _, b in imu_blocks(t_ns, seq.imu)]
    opts = OdometerOptions()
    imu_ok = np.array([imu_still(blocks[i], opts) for i in range(1, len(seq))])
    frames = [preprocess_rgb(seq.load_rgb(i), height, width) for i in range(len(seq))]
    memo: dict[tuple[int, int], Any] = {}

    def tracks(i: int, j: int):
        if (i, j) not in memo:
            memo[(i, j)] = corner_tracks(frames[i], frames[j], track_width_px)
        return memo[(i, j)]

    out: dict[str, np.ndarray] = {}
    for kind in STATS:
        cache: dict[tuple[int, int], float] = {}

        def stat(i: int, j: int, kind: str = kind) -> float:
            if (i, j) not in cache:
                cache[(i, j)] = statistic(tracks(i, j), kind)
            return cache[(i, j)]

        for one in ONE_FRAME_PX:
            for long in LONG_PX:
                out[f"{kind} one<{one} long<{long}"] = simulate(imu_ok, stat, one, long).astype(np.float64)
        if kind == "p90":  # the growth test beside the shipped thresholds
            for g in GROWTH:
                out[f"p90 0.2/0.5 growth n{g[0]} r{g[1]} cap{g[2]}"] = simulate(
                    imu_ok, stat, 0.2, 0.5, growth=g).astype(np.float64)
    step_m = np.linalg.norm(np.diff(seq.T_world_cam[:, :3, 3], axis=0), axis=1)
    out["step_m"], out["speed_m_s"] = step_m, step_m / np.diff(seq.times_s)
    return out


def main(argv: list[str] | None = None) -> int:
    from dbvio_runtime import cpu
    from dbvio_train.train.checkpoint import git_commit

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, nargs="+", required=True,
                    help="EuRoC-layout sequence folders with ground truth")
    ap.add_argument("--height", type=int, default=64)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--track-width", type=int, default=128,
                    help="track on frames shrunk to this width (the runtime's TRACK_WIDTH_PX); 0: at the input size")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    width = args.track_width or None
    per = {f"{d.resolve().parent.parent.name}/{d.name}": sequence_flags(d, args.height, args.width, width)
           for d in args.data}
    variants = [k for k in next(iter(per.values())) if k not in ("step_m", "speed_m_s")]
    groups = {"all": per, "ood": {k: v for k, v in per.items() if "/ood_" in k},
              "in_distribution": {k: v for k, v in per.items() if "/ood_" not in k}}
    table = {g: {v: score_flags(_pool(group), _pool(group)[v] > 0) for v in variants}
             for g, group in groups.items() if group}
    per_seq = {name: {v: score_flags(f, f[v] > 0) for v in variants} for name, f in per.items()}
    doc = {"commit": git_commit(), "data": [str(d) for d in args.data], "input_hw": [args.height, args.width],
           "track_width_px": width, "anchor_min_frames": ANCHOR_FRAMES,
           "environment": {"cpu_flags": cpu.reported_flags()}, "groups": table, "per_sequence": per_seq}
    for g, rows in table.items():
        print(f"== {g}")
        for name, s in rows.items():
            print(score_line(name, s, 32))
    if args.json:
        args.json.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
