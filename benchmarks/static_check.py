"""The demo's standing-still check, rerun on a finished demo folder with the current runtime.

    python benchmarks/static_check.py --demo DIR [--json OUT]

Why: the zero-velocity detector lives in the runtime, so its settings can change without
retraining; this renders the demo's static-check sequences again (same plan, seed and world as the
folder's ``results.json``), runs the folder's fp32 model through ``dbvio-run`` with and without the
detector and scores both (:func:`dbvio_train.demo.run_static_check`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv: list[str] | None = None) -> int:
    from dbvio_runtime import cpu
    from dbvio_train import demo
    from dbvio_train.data.synthetic import write_euroc
    from dbvio_train.train.checkpoint import git_commit

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", type=Path, required=True, help="a dbvio-demo output folder (results.json, model/)")
    ap.add_argument("--json", type=Path, default=None, help="write the result here (default: stdout only)")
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
