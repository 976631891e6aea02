"""Which part of the OOD imaging costs a demo model its per-step accuracy: one factor at a time.

    python benchmarks/ood_factors.py --demo DEMO_DIR [--json OUT]

Why: the car demo's OOD held-out set (the ``ood`` imaging family: other lenses, grayscale, long exposures,
noise, harder JPEG, rolling shutter, darker and vignetted) makes each step's translation 26-52 % worse
(README, the Zen 5 runs), but all of those change at once. This re-renders each OOD trajectory of
``DEMO_DIR`` (same scene, motion, IMU and seeds) through a neutral imaging chain -- the model's own pinhole
camera, no blur, no noise, display gamma, no JPEG -- with one factor of the recorded OOD draw put back at a
time, runs the demo's fp32 model over each with the torch-free runtime (stereo depth, as the demo does, is
computed from the same degraded pair), and pairs its 1-frame errors with the in-distribution run's on the
same frames (:func:`dbvio_train.eval.paired.paired_step_gap`). Rows: ``neutral`` (the chain itself, the
control), each factor alone, ``all`` (the recorded OOD draw, as the demo ran it).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: the OOD draw's fields each factor puts back into the neutral chain
FACTORS: dict[str, tuple[str, ...]] = {
    "lens": ("sensor",),  # intrinsics, distortion, resolution (remapped into the model's camera by the runtime)
    "grayscale": ("grayscale",),
    "motion_blur": ("exposure_s",),
    "noise": ("gain", "full_well_e", "read_noise_e"),
    "photometric": ("brightness", "brightness_jitter", "brightness_step_prob", "gamma", "vignetting"),
    # ... and its parts
    "exposure_level": ("brightness",),  # the sequence's mean exposure x gain
    "exposure_flicker": ("brightness_jitter", "brightness_step_prob"),  # frame-to-frame auto-exposure changes
    "gamma": ("gamma",),
    "vignetting": ("vignetting",),
    "jpeg": ("jpeg_quality",),
    "rolling_shutter": ("readout_s",),
}


def neutral_imaging(recorded, virtual):
    """The recorded draw with every factor neutral: the model's camera as the sensor, no blur or noise."""
    from dbvio_runtime.camera import CameraModel
    from dbvio_train.data.synthetic.image_formation import DISPLAY_GAMMA

    sensor = CameraModel(virtual.width, virtual.height, virtual.fx, virtual.fy, virtual.cx, virtual.cy,
                         source="neutral sensor (the virtual camera)")
    return dataclasses.replace(recorded, family="custom", sensor=sensor, grayscale=False, exposure_s=0.0, gain=1.0,
                               brightness=1.0, brightness_jitter=0.0, brightness_step_prob=0.0, gamma=DISPLAY_GAMMA,
                               full_well_e=1e12, read_noise_e=0.0, vignetting=0.0, jpeg_quality=0, readout_s=0.0)


def variants(recorded, virtual, only: tuple[str, ...] | None = None) -> dict[str, Any]:
    """``neutral``, each factor of ``recorded`` alone on it, and ``all`` (``recorded`` itself);
    ``only``: just these rows (names of :data:`FACTORS`, ``neutral``, ``all``)."""
    base = neutral_imaging(recorded, virtual)
    out = {"neutral": base}
    for name, fields in FACTORS.items():
        out[name] = dataclasses.replace(base, **{f: getattr(recorded, f) for f in fields})
    out["all"] = recorded
    if only is not None:
        unknown = sorted(set(only) - set(out))
        if unknown:
            raise ValueError(f"unknown rows {unknown}; choose from {list(out)}")
        out = {k: v for k, v in out.items() if k in only}
    return out


def main(argv: list[str] | None = None) -> int:
    from benchmarks.partial_view import recorded_imaging, recorded_plan
    from dbvio_runtime import cpu
    from dbvio_runtime.trajectory_io import read_kitti, read_tum
    from dbvio_train import demo
    from dbvio_train.data.synthetic.writer import write_euroc
    from dbvio_train.eval.ate_rpe import relative_pose_error
    from dbvio_train.eval.paired import gap_text, paired_step_gap
    from dbvio_train.train.checkpoint import git_commit
    from dbvio_train.train.evaluate import evaluate_sequence

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", type=Path, required=True, help="a finished dbvio-demo folder with its OOD set")
    ap.add_argument("--only", nargs="+", default=None, help="just these rows (factor names, neutral, all)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    res = json.loads((args.demo / "results.json").read_text())
    ood = res.get("ood")
    if not ood:
        raise SystemExit(f"{args.demo}: results.json has no OOD set")
    plan, specs = recorded_plan(res)
    model = args.demo / "model"
    traj = args.demo / "trajectories"
    t0 = time.perf_counter()
    rows: dict[str, dict[str, Any]] = {}
    errors: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for base, ood_name in ood["sequences"].items():
            T_gt = read_kitti(traj / "ground_truth" / f"{base}.kitti.txt").T_world_cam
            T_id = read_kitti(traj / "dbvio_fp32" / f"{base}.kitti.txt").T_world_cam
            e_id = 100 * relative_pose_error(T_gt, T_id, delta=1).trans_errors_m
            recorded = recorded_imaging(ood["imaging"][ood_name])
            virtual = demo._render(plan, base, {**specs[base], "seconds": 0.3}).camera
            for name, params in variants(recorded, virtual, tuple(args.only) if args.only else None).items():
                seq = demo._render(plan, base, {**specs[base], "imaging": params})
                if not np.allclose(seq.T_world_cam, T_gt, atol=1e-6):
                    raise SystemExit(f"{base}: the re-render's trajectory is not the recorded ground truth")
                folder = Path(tmp) / name / base
                write_euroc(seq, folder, depth=plan.stereo_baseline_m is None)
                tum = Path(tmp) / "traj" / name / f"{base}.tum.txt"
                tum.parent.mkdir(parents=True, exist_ok=True)
                demo.run_runtime(model, folder, tum)
                T = T_gt[0] @ read_tum(tum).T_world_cam
                e = 100 * relative_pose_error(T_gt, T, delta=1).trans_errors_m
                errors.setdefault(name, {})[base] = (e_id, e)
                m = evaluate_sequence(T_gt, T, plan.lengths_m)
                rows.setdefault(name, {"per_sequence": {}})["per_sequence"][base] = {
                    "t_rel_pct": m["t_rel_pct"], "step_trans_err_mean_cm": float(e.mean())}
                print(f"{base} {name}: t_rel {m['t_rel_pct']:.2f} %, per-step {e.mean():.2f} cm "
                      f"(in distribution {e_id.mean():.2f})", flush=True)
    for name, per in errors.items():
        g = paired_step_gap(list(per.values()), "rpe_1frame_trans_cm")
        rows[name]["per_step_gap"] = g.to_dict()
        rows[name]["t_rel_pct"] = float(np.mean([v["t_rel_pct"] for v in rows[name]["per_sequence"].values()]))
    out = {"demo": str(args.demo), "demo_commit": res.get("commit"), "commit": git_commit(),
           "environment": {"cpu_flags": cpu.reported_flags()}, "wall_s": round(time.perf_counter() - t0, 1),
           "in_distribution_t_rel_pct": ood["dbvio_fp32_in_distribution"]["t_rel_pct"],
           "factors": {k: list(v) for k, v in FACTORS.items()}, "rows": rows}
    print("\n| imaging | t_rel | per-step translation error | gap vs in distribution (95 % interval) |")
    print("|---|---:|---:|---:|")
    first = next(iter(rows.values()))["per_step_gap"]
    print(f"| in distribution (the demo's run) | {out['in_distribution_t_rel_pct']:.2f} % | "
          f"{first['mean_a']:.2f} cm | |")
    for name, r in rows.items():
        g = r["per_step_gap"]
        print(f"| {name} | {r['t_rel_pct']:.2f} % | {g['mean_b']:.2f} cm | {gap_text(g, unit='cm')} |")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
