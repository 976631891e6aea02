"""Score one demo's exported model on another demo's held-out folders: before/after on the same sequences.

``python benchmarks/cross_world.py --model demo_out/model --demo demo_wide --json out.json`` runs the
torch-free runtime (``dbvio-run``, as the demo does) with ``--model`` on every held-out folder of
``--demo`` (its ``results.json`` names them) and scores the trajectories against that demo's ground
truth with the demo's own metric (:func:`dbvio_train.train.evaluate.evaluate_sequence`), beside the
scores ``--demo``'s own model got there.  Why: a demo run on a wider world draws new held-out
sequences as well, so "the model trained on the old world, on the new world's held-out set" is the
number that says what the wider training changed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def cross_world(model_dir: Path, demo_dir: Path, work: Path) -> dict:
    from dbvio_runtime.trajectory_io import read_tum
    from dbvio_train.demo import run_runtime
    from dbvio_train.eval.tables import mean_or_none
    from dbvio_train.train.evaluate import evaluate_sequence

    res = json.loads((demo_dir / "results.json").read_text())
    lengths = tuple(res["plan"]["lengths_m"])
    per: dict[str, dict] = {}
    for name in res["held_out_sequences"]:
        gt = read_tum(demo_dir / "trajectories" / "ground_truth" / f"{name}.tum.txt").T_world_cam
        tum = work / f"{name}.runtime.tum.txt"
        run_runtime(model_dir, demo_dir / "data" / name, tum)
        est = gt[0] @ read_tum(tum).T_world_cam  # the runtime starts at the identity
        per[name] = {k: v for k, v in evaluate_sequence(gt, est, lengths).items()
                     if k in ("t_rel_pct", "r_rel_deg_per_km", "ate_rmse_m", "ate_se3_rmse_m")}
    # the demo's own average (None where a sequence lacks the metric), so the two columns compare
    mean = {k: mean_or_none([v.get(k) for v in per.values()])
            for k in ("t_rel_pct", "r_rel_deg_per_km", "ate_rmse_m", "ate_se3_rmse_m")}
    own = {k: res["dbvio_fp32"].get(k) for k in mean}
    return {"model": str(model_dir), "demo": str(demo_dir), "demo_commit": res.get("commit"),
            "demo_world": res.get("world", {}).get("name", "default"), "per_sequence": per, "mean": mean,
            "demo_model_mean": own}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, required=True, help="exported model folder (fp32) to score")
    ap.add_argument("--demo", type=Path, required=True, help="a finished dbvio-demo output folder")
    ap.add_argument("--json", type=Path, required=True)
    args = ap.parse_args(argv)
    work = args.json.with_suffix("")
    work.mkdir(parents=True, exist_ok=True)
    out = cross_world(args.model, args.demo, work)
    args.json.write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    print(json.dumps({"mean": out["mean"], "demo_model_mean": out["demo_model_mean"]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
