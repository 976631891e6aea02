"""What a camera that sees only part of the model's virtual view costs: the same drives, with and without.

    python benchmarks/partial_view.py --demo DEMO_DIR --model NAME=MODEL_DIR [NAME=MODEL_DIR ...] [--json OUT]

Why: the wide world drew sensors with up to 1.25x the virtual camera's focal length; remapped into the
virtual camera (as ``dbvio-run`` does), such a sensor leaves the border of every frame black.  This
re-renders each of ``DEMO_DIR``'s held-out sequences whose recorded sensor (``results.json``
``world.imaging_per_sequence``) sees less than ``camera.MIN_VIEW_COVERAGE`` of the view twice: as
drawn, and with the same imaging chain (noise, blur, exposure, distortion, resolution) but the focal
length scaled to ``--full-view-ratio`` of the virtual one, so that the whole view is seen.  Each model
runs the torch-free runtime on both, scored with the demo's metric.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def recorded_imaging(d: dict[str, Any]):
    """An :class:`ImagingParams` from its ``to_dict`` record."""
    from dbvio_runtime.camera import CameraModel
    from dbvio_train.data.synthetic.image_formation import ImagingParams

    s = d["sensor"]
    (fx, _, cx), (_, fy, cy), _ = s["K"]
    h, w = s["size_hw"]
    sensor = CameraModel(w, h, fx, fy, cx, cy, s["distortion"], tuple(s["coeffs"]))
    return ImagingParams(**{**d, "sensor": sensor})


def recorded_plan(res: dict[str, Any]):
    """``(plan, specs)`` of a demo's ``results.json``: its full plan with the rig its depth source needs (the
    right camera of a stereo demo), and each sequence's ``make_sequence`` kwargs by name, drawn with the
    demo's ``--seed`` (``results.json`` ``seed``; runs before it was recorded used 0)."""
    from dbvio_train import demo

    plan = demo.plan_for_depth(demo.PLANS[(res["preset"], False)], res.get("depth_source", "rendered"))
    world = res["world"]
    specs = {f"{split}_{kw['preset']}_s{kw['seed']}": kw
             for split, kw in demo.dataset_specs(plan, int(res.get("seed", 0)), world["name"],
                                                 tuple(world.get("without", ())))}
    return plan, specs


def main(argv: list[str] | None = None) -> int:
    from dbvio_runtime import cpu
    from dbvio_runtime.camera import MIN_VIEW_COVERAGE, CameraRemap
    from dbvio_runtime.trajectory_io import read_tum
    from dbvio_train import demo
    from dbvio_train.data.synthetic.writer import write_euroc
    from dbvio_train.train.checkpoint import git_commit
    from dbvio_train.train.evaluate import evaluate_sequence

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", type=Path, required=True, help="a finished dbvio-demo folder of the wide world")
    ap.add_argument("--model", nargs="+", required=True, metavar="NAME=DIR", help="exported fp32 model folders")
    ap.add_argument("--full-view-ratio", type=float, default=0.92, help="sensor focal / virtual focal of the rerender")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    models = dict(m.split("=", 1) for m in args.model)
    res = json.loads((args.demo / "results.json").read_text())
    plan, specs = recorded_plan(res)
    out: dict[str, Any] = {"demo": str(args.demo), "demo_commit": res["commit"], "commit": git_commit(),
                           "models": models, "environment": {"cpu_flags": cpu.reported_flags()}, "sequences": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name in res["held_out_sequences"]:
            drawn = recorded_imaging(res["world"]["imaging_per_sequence"][name])
            virtual = demo._render(plan, name, {**specs[name], "seconds": 0.3}).camera
            if CameraRemap(drawn.sensor, virtual, oversample=1).coverage >= MIN_VIEW_COVERAGE:
                continue
            s = drawn.sensor
            scale = args.full_view_ratio / (s.fx / (virtual.fx * s.width / virtual.width))
            full = dataclasses.replace(drawn, sensor=dataclasses.replace(s, fx=s.fx * scale, fy=s.fy * scale))
            for variant, params in (("as_drawn", drawn), ("full_view", full)):
                seq = demo._render(plan, name, {**specs[name], "imaging": params})
                folder = Path(tmp) / variant / name
                write_euroc(seq, folder)
                row = {"coverage": CameraRemap(params.sensor, virtual, oversample=1).coverage,
                       "focal_ratio": params.sensor.fx / (virtual.fx * params.sensor.width / virtual.width)}
                true_path = float(np.linalg.norm(np.diff(seq.T_world_cam[:, :3, 3], axis=0), axis=1).sum())
                for mname, mdir in models.items():
                    tum = Path(tmp) / "traj" / variant / mname / f"{name}.tum.txt"
                    tum.parent.mkdir(parents=True, exist_ok=True)
                    demo.run_runtime(Path(mdir), folder, tum)
                    T = seq.T_world_cam[0] @ read_tum(tum).T_world_cam  # the runtime starts at identity
                    m = evaluate_sequence(seq.T_world_cam, T, plan.lengths_m)
                    path = float(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum())
                    row[mname] = {"t_rel_pct": m["t_rel_pct"], "ate_rmse_m": m["ate_rmse_m"],
                                  "path_est_over_true": path / true_path}
                    print(f"{name} {variant} coverage {row['coverage']:.3f} {mname}: t_rel {m['t_rel_pct']:.2f} % "
                          f"path x{path / true_path:.3f}", flush=True)
                out["sequences"].setdefault(name, {})[variant] = row
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
