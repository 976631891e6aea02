"""The demo's standing-still check, rerun on a finished demo folder with the current runtime.

    python benchmarks/static_check.py --demo DIR [--json OUT] [--held-out]

Why: the zero-velocity detector lives in the runtime, so its settings can change without
retraining; this renders the demo's static-check sequences again (same plan, seed and world as the
folder's ``results.json``), runs the folder's fp32 model through ``dbvio-run`` with and without the
detector and scores both (:func:`dbvio_train.demo.run_static_check`).  ``--held-out`` also reruns the
held-out table's static columns: the folder's written held-out sequences (``data/test_*``, read back
with their ground truth), the runtime with and without the detector, the static metric over their
segments where the ground truth moves < 1 cm/s, t_rel, and the detector's flags.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def held_out_static(demo_dir: Path, plan) -> dict:
    """The held-out table's static columns and t_rel with the current runtime, with and without the detector."""
    from dbvio_train import demo
    from dbvio_train.data.euroc import load_euroc
    from dbvio_train.demo_static import detector_quality, pooled_quality, zero_velocity_flags
    from dbvio_train.eval.static import combine_static_motion, static_motion
    from dbvio_train.train.evaluate import evaluate_sequence

    seqs = [load_euroc(d, name=d.name) for d in sorted((demo_dir / "data").glob("test_*"))]
    out: dict = {"sequences": [q.name for q in seqs]}
    quality = {}
    for key, zv in (("with_zero_velocity", True), ("network_only", False)):
        scores, static = {}, {}
        for seq in seqs:
            T, steps = demo._runtime_trajectory(demo_dir, f"recheck_{key}", seq, steps_csv=True, zero_velocity=zv)
            v = evaluate_sequence(seq.T_world_cam, T, plan.lengths_m)
            scores[seq.name] = {k: v[k] for k in demo.SCORE_KEYS}
            static[seq.name] = static_motion(seq.times_s, T, seq.T_world_cam)
            if zv:
                quality[seq.name] = detector_quality(seq.times_s, seq.T_world_cam, zero_velocity_flags(steps))
        out[key] = {**demo.method_entry(scores), "static": {**combine_static_motion(list(static.values())).summary(),
                                                            "per_sequence": {k: v.summary() for k, v in static.items()}}}
    out["detector"] = {**pooled_quality(quality), "per_sequence": quality}
    return out


def main(argv: list[str] | None = None) -> int:
    from dbvio_runtime import cpu
    from dbvio_train import demo
    from dbvio_train.data.synthetic import write_euroc
    from dbvio_train.train.checkpoint import git_commit

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", type=Path, required=True, help="a dbvio-demo output folder (results.json, model/)")
    ap.add_argument("--json", type=Path, default=None, help="write the result here (default: stdout only)")
    ap.add_argument("--held-out", action="store_true", help="also rerun the held-out table's static columns")
    args = ap.parse_args(argv)
    results = json.loads((args.demo / "results.json").read_text())
    plan = demo.PLANS[(results["preset"], bool(results["plan"].get("config", "").endswith("_quick.toml")))]
    world = results.get("world", {})
    name, without = world.get("name", "default"), tuple(world.get("without", ()))
    seqs = demo.make_static_sequences(plan, 0, False, name, without)
    for seq in seqs:
        write_euroc(seq, args.demo / "data" / seq.name, depth=True)
    res = demo.run_static_check(args.demo, plan, seqs)
    out = {"demo": str(args.demo), "demo_commit": results.get("commit"), "commit": git_commit(),
           "cpu": cpu.cpu_model(), "cpu_flags": cpu.reported_flags(), "static_check": res}
    if args.held_out:
        out["held_out"] = held = held_out_static(args.demo, plan)
        for key in ("with_zero_velocity", "network_only"):
            st = held[key]["static"]
            print(f"held-out {key:21s} static {st['static_s']:.1f} s  speed median {st['speed_median_m_s']} "
                  f"p95 {st['speed_p95_m_s']}  path {st['path_m']}  t_rel {held[key]['t_rel_pct']}")
        print("held-out detector", {k: v for k, v in held["detector"].items() if k != "per_sequence"})
    text = json.dumps(out, indent=1, default=float)
    if args.json:
        args.json.write_text(text)
    sc = res
    for key in ("with_zero_velocity", "network_only", "imu_dead_reckoning_restarted"):
        st = sc[key]["static"]
        print(f"{key:30s} static {st['static_s']:.1f} s  speed median {st['speed_median_m_s']} p95 {st['speed_p95_m_s']}  "
              f"path {st['path_m']}  t_rel {sc[key].get('t_rel_pct')}")
    print("detector", {k: v for k, v in sc["detector"].items() if k != "per_sequence"}, "target met:", sc["meets_target"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
